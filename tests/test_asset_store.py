"""Asset store: stage outputs commit atomically; failures are recorded and leave nothing."""

from pathlib import Path

import numpy as np
import pytest

from storage.asset_store import AssetError, AssetStore


def test_stage_commits_only_when_its_writer_succeeds(tmp_path: Path) -> None:
    store = AssetStore(tmp_path)
    run = store.create_run("cap", "r1", model_version="host-tiny@1", config_hash="abc")
    with run.write_stage("track", config_hash="cfg1") as g:
        g.create_array("object_to_world", data=np.tile(np.eye(4), (3, 1, 1)))
        assert not run.has_stage("track")  # not visible while being written
    assert run.has_stage("track")
    np.testing.assert_array_equal(run.read_stage("track")["object_to_world"][:], np.tile(np.eye(4), (3, 1, 1)))
    assert run.stage_states == {"track": "succeeded"}
    assert run.attrs["stage_config_hashes"] == {"track": "cfg1"}

    with pytest.raises(ValueError, match="boom"):
        with run.write_stage("hopg") as g:
            g.create_array("partial", data=np.zeros(10))
            raise ValueError("boom")
    assert not run.has_stage("hopg")
    assert run.stage_states["hopg"] == "failed"
    assert run.attrs["stage_errors"]["hopg"] == "ValueError: boom"
    assert not [p for p in run.path.iterdir() if p.name.startswith(".tmp-")]
    with pytest.raises(AssetError, match="stage 'hopg' has no committed output"):
        run.read_stage("hopg")


def test_rerun_of_a_stage_replaces_its_output(tmp_path: Path) -> None:
    run = AssetStore(tmp_path).create_run("cap", "r1")
    for value in (1.0, 2.0):
        with run.write_stage("host") as g:
            g.create_array("x", data=np.full(4, value))
    np.testing.assert_array_equal(run.read_stage("host")["x"][:], np.full(4, 2.0))


def test_runs_are_listed_and_reopened(tmp_path: Path) -> None:
    store = AssetStore(tmp_path)
    store.create_run("a", "r1")
    run = store.create_run("b")
    run.set_metrics({"psnr": 30.2})
    run.set_outcome(False, "quality: PSNR below 25 dB")
    assert store.list_runs() == [("a", "r1"), ("b", run.run_id)]
    again = store.open_run("b", run.run_id, mode="r")
    assert again.attrs["metrics"] == {"psnr": 30.2}
    assert again.attrs["failure_reason"] == "quality: PSNR below 25 dB"
    with pytest.raises(AssetError, match="already exists"):
        store.create_run("a", "r1")
