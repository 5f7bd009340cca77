"""``hostpg view``: a real small run (stand-in HOST outputs, PGO, ICP, a 2-step HOPG job, the quality
gate) written as a Rerun recording, then read back through Rerun's own reader."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from storage.asset_store import AssetStore
from storage.capture_store import CaptureStore
from storage.settings import get_settings
from tasks.gt_predictions import NoiseModel
from tasks.hopg import HopgProfile, run_hopg
from tasks.quality import quality_stage
from tasks.synth.capture import SynthConfig, write_synthetic_capture
from tasks.track import TrackConfig, icp_stage, pose_graph_stage, write_gt_noise_host
from tasks.viewer import VIEW_FILE, write_recording

PROFILE = HopgProfile("test", steps=2, views_per_frame=2, max_size=None, pose_warmup_steps=1, prune_every=0,
                      background_splats=200, collision_iterations=10, checkpoint_every=2, tsdf_voxel_m=0.006,
                      tsdf_frame_stride=2, backend="tile")
VIEWS, FRAMES, SIZE = 6, 6, 64


@pytest.fixture(scope="module")
def small_run(tmp_path_factory, pytestconfig):
    """(settings, capture, run) of a capture processed through every stage, small enough for seconds."""
    settings = get_settings(home=tmp_path_factory.mktemp("viewer") / "home")
    captures, assets = CaptureStore(settings.captures_dir), AssetStore(settings.assets_dir)
    capture = write_synthetic_capture(captures, SynthConfig(views=VIEWS, frames=FRAMES, size=SIZE, hands=2, seed=20,
                                                            object="box", texture="checker"), "cap")
    run = assets.create_run("cap")
    config = TrackConfig()
    write_gt_noise_host(run, capture, NoiseModel(seed=1), config)
    pose_graph_stage(run, capture, config)
    icp_stage(run, capture, config)
    run_hopg(capture, assets, profile=PROFILE, run=run, cache_dir=pytestconfig.cache.mkdir("hopg_tetproxy"))
    quality_stage(run, capture)
    return settings, capture, assets.open_run("cap", run.run_id, mode="r")


def _read_back(path: Path) -> dict[str, list]:
    """Entity path -> the record batches Rerun's reader gives for it."""
    import rerun as rr

    out: dict[str, list] = {}
    for chunk in rr.chunk.RrdReader(path).stream():
        out.setdefault(chunk.entity_path, []).append(chunk)
    return out


def _column(chunks: list, suffix: str) -> list:
    """One component's value per logged row (each row holds one instance here)."""
    values = []
    for chunk in chunks:
        batch = chunk.to_record_batch()
        for name in batch.schema.names:
            if name.endswith(suffix):
                values += [row[0] for row in batch.column(name).to_pylist()]
    return values


def _frames(chunks: list) -> set[int]:
    return {int(f) for chunk in chunks if "frame" in chunk.timeline_names
            for f in chunk.to_record_batch().column("frame").to_pylist()}


def test_recording_holds_every_entity_on_a_timeline_of_frames(small_run, tmp_path: Path) -> None:
    _, capture, run = small_run
    summary = write_recording(capture, run, tmp_path / "run.rrd")
    assert summary.missing == [] and summary.path.stat().st_size > 0
    got = _read_back(tmp_path / "run.rrd")
    names = capture.cameras.names
    expected = {"/world", "/world/object", "/world/object/mesh", "/world/object/gaussians", "/quality",
                "/world/trajectory/pgo", "/world/trajectory/icp", "/world/trajectory/hopg",
                "/world/hands/left", "/world/hands/right"}
    for name in names:
        expected |= {f"/world/cameras/{name}", f"/world/cameras/{name}/image", f"/world/cameras/{name}/host/classes",
                     f"/world/cameras/{name}/host/depth"}
    assert expected <= set(got), sorted(expected - set(got))
    for entity in ("/world/object", f"/world/cameras/{names[0]}/image", f"/world/cameras/{names[-1]}/host/depth"):
        assert _frames(got[entity]) == set(range(FRAMES)), entity
    # one camera's intrinsics as Rerun stores them (column-major 3x3), and its image size
    (K,) = _column(got[f"/world/cameras/{names[1]}"], "Pinhole:image_from_camera")
    K = np.array(K).reshape(3, 3).T
    np.testing.assert_allclose(K, capture.cameras.K[1], rtol=1e-6)
    assert _column(got[f"/world/cameras/{names[1]}"], "Pinhole:resolution") == [[SIZE, SIZE]]
    # the object's pose per frame is HOPG's refined trajectory
    hopg = run.read_stage("hopg")["object_to_world"][:]
    translations = _column(got["/world/object"], "Transform3D:translation")
    np.testing.assert_allclose(np.array(translations), hopg[:, :3, 3], atol=1e-5)
    (text,) = _column(got["/quality"], "TextDocument:text")
    assert "| check | value | limit | result |" in text and run.run_id in text


def test_view_command_writes_the_runs_recording_the_dashboard_links(small_run, monkeypatch) -> None:
    from flows.cli import app
    from flows.dashboard import make_app

    settings, _, run = small_run
    monkeypatch.setenv("HOSTPG_HOME", str(settings.home))
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    result = CliRunner().invoke(app, ["view", "cap"])
    assert result.exit_code == 0, result.output
    rrd = run.path.with_suffix(".files") / VIEW_FILE
    assert rrd.is_file() and str(rrd) in result.output and "no display" in result.output
    page = make_app(get_settings(home=settings.home)).get("/capture/cap").body.decode()
    assert f'href="/files/assets/cap/{run.run_id}.files/{VIEW_FILE}" download' in page
    unknown = CliRunner().invoke(app, ["view", "cap", "--run", "nope"])
    assert unknown.exit_code == 1 and "no run 'nope' of capture 'cap'" in unknown.output
