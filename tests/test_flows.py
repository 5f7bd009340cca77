"""The factory's flows with real Prefect (test harness server), a real local Ray and real MLflow.

Tiny synthetic captures with stand-in HOST predictions (ground truth + tracking noise), so every
later stage (PGO, ICP, HOPG on Ray, export, quality) runs for real in seconds. One module-scoped
home: the end-to-end run, the batch with a corrupted capture, the re-run and the killed worker
share the Ray instance and the Prefect server.
"""

from __future__ import annotations

import io
import json
import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from storage.settings import get_settings
from tasks.synth.capture import SynthConfig, write_synthetic_capture

HOPG_STEPS = 3
# lenient gates: these tests check the plumbing; the gate's own limits are tested in test_quality.py
LENIENT = {"HOSTPG_QUALITY__MIN_HELDOUT_PSNR_DB": "5", "HOSTPG_QUALITY__MAX_OBJECT_ROTATION_ERR_DEG": "20",
           "HOSTPG_QUALITY__MAX_OBJECT_TRANSLATION_ERR_MM": "50", "HOSTPG_QUALITY__MAX_HAND_MPVPE_MM": "60",
           "HOSTPG_QUALITY__MAX_SURFACE_ACCURACY_MM": "50", "HOSTPG_QUALITY__MIN_ALBEDO_PSNR_DB": "0",
           "HOSTPG_QUALITY__MAX_PENETRATION_MM": "50", "HOSTPG_QUALITY__MAX_HAND_JITTER_MM": "500",
           "HOSTPG_QUALITY__MAX_OBJECT_JITTER_MM": "500", "HOSTPG_QUALITY__MAX_OBJECT_JITTER_DEG": "90",
           "HOSTPG_QUALITY__MIN_OBJECT_MESH_VERTICES": "10", "HOSTPG_QUALITY__MIN_ICP_FITNESS_MEDIAN": "0.5",
           "HOSTPG_QUALITY__MAX_ICP_REJECTED_FRACTION": "1.0", "HOSTPG_QUALITY__MIN_MASK_IOU": "0.2",
           "HOSTPG_QUALITY__MIN_HAND_MASK_IOU": "0.0"}


@pytest.fixture(scope="module")
def factory(tmp_path_factory: pytest.TempPathFactory):
    """A home with four tiny captures, the Prefect test server, the quality limits relaxed."""
    home = tmp_path_factory.mktemp("factory") / "home"
    saved = {k: os.environ.get(k) for k in ["HOSTPG_HOME", "HOSTPG_STAGE_RETRY_DELAY_S", *LENIENT]}
    os.environ.update({"HOSTPG_HOME": str(home), "HOSTPG_STAGE_RETRY_DELAY_S": "0", **LENIENT})
    from flows.runtime import configure

    settings = configure(get_settings())
    from storage.capture_store import CaptureStore

    store = CaptureStore(settings.captures_dir)
    for i, cid in enumerate(["cap-a", "cap-b", "cap-bad", "cap-kill"]):
        write_synthetic_capture(store, SynthConfig(views=6, frames=6, size=64, seed=20 + i, hands=1, object="box"), cid)
    from prefect.testing.utilities import prefect_test_harness

    with prefect_test_harness(server_startup_timeout=120):
        yield settings
    import ray

    ray.shutdown()
    for key, value in saved.items():
        if value is None:
            os.environ.pop(key, None)
        else:
            os.environ[key] = value


def _corrupt_frames(settings, capture_id: str) -> None:
    """Overwrite every frame chunk of one capture with garbage (a damaged store on disk)."""
    frames = settings.captures_dir / f"{capture_id}.zarr" / "frames"
    chunks = [p for p in frames.rglob("*") if p.is_file() and p.name != "zarr.json"]
    assert chunks
    for path in chunks:
        path.write_bytes(b"\x00garbage" * 7)


def _mlflow_runs(settings):
    from mlflow.tracking import MlflowClient

    from flows.tracking import EXPERIMENT

    client = MlflowClient(tracking_uri=settings.effective_mlflow_uri)
    experiment = client.get_experiment_by_name(EXPERIMENT)
    return client, client.search_runs([experiment.experiment_id], max_results=1000)


def test_process_capture_end_to_end(factory) -> None:
    from flows.process import process_capture
    from storage.asset_store import AssetStore
    from storage.manifest import Manifest

    from rich.console import Console

    from flows.job_progress import JobBars

    shown = io.StringIO()
    with JobBars(console=Console(file=shown, force_terminal=True, width=140)):  # as `hostpg run` on a terminal
        result = process_capture("cap-a", predictions="gt-noise", hopg_steps=HOPG_STEPS)
    assert result["success"], result["failure_reason"]
    assert "HOPG cap-a" in shown.getvalue() and f"{HOPG_STEPS}/{HOPG_STEPS}" in shown.getvalue()
    assert result["stage_states"] == {s: "succeeded" for s in
                                      ("host_inference", "pose_graph", "icp", "hopg", "export", "quality")}
    run = AssetStore(factory.assets_dir).open_run("cap-a", result["run_id"], mode="r")
    for group in ("host", "pgo", "track", "hopg", "export", "quality"):
        assert run.has_stage(group), group
    exports = run.attrs["exports"]
    for name in ("object_mesh_ply", "object_mesh_obj", "object_mesh_glb", "poses_parquet", "hands_parquet",
                 "preview_mp4"):
        assert (run.path.parent / exports[name]).is_file(), name
    poses = run.read_stage("hopg")["object_to_world"][:]
    assert poses.shape == (6, 4, 4) and np.isfinite(poses).all()
    row = Manifest(factory.manifest_dir).get("cap-a", result["run_id"])
    assert row["success"] is True and row["stage_states"]["quality"] == "succeeded"
    assert row["stage_timings"]["hopg"] > 0 and "quality.heldout_psnr_db" in row["metrics"]
    client, runs = _mlflow_runs(factory)
    mine = [r for r in runs if r.data.tags.get("hostpg.capture_id") == "cap-a"]
    assert len(mine) == 1 and mine[0].info.status == "FINISHED"
    assert mine[0].data.metrics["success"] == 1.0 and "time.hopg" in mine[0].data.metrics


def test_batch_with_a_bad_capture_then_rerun_skips(factory) -> None:
    from flows.process import process_batch
    from storage.asset_store import AssetStore

    _corrupt_frames(factory, "cap-bad")
    ids = ["cap-a", "cap-b", "cap-bad"]
    first = process_batch(ids, predictions="gt-noise", hopg_steps=HOPG_STEPS, batch_name="batch-1")
    by_id = {r["capture_id"]: r for r in first["results"]}
    assert first["succeeded"] == 2 and set(first["failed"]) == {"cap-bad"}
    reason = first["failed"]["cap-bad"]
    assert "cap-bad.zarr/frames" in reason and "damaged" in reason, reason
    assert by_id["cap-a"]["stage_states"]["hopg"] == "skipped"  # finished by the previous test
    client, runs = _mlflow_runs(factory)
    parent = next(r for r in runs if r.info.run_name == "batch-1")
    history = client.get_metric_history(parent.info.run_id, "success_rate")
    assert [m.step for m in history] == [1, 2, 3]
    assert history[-1].value == pytest.approx(2 / 3)
    children = [r for r in runs if r.data.tags.get("mlflow.parentRunId") == parent.info.run_id]
    assert sorted(r.data.tags["hostpg.capture_id"] for r in children) == sorted(ids)
    assert next(r for r in children if r.data.tags["hostpg.capture_id"] == "cap-bad").info.status == "FAILED"
    from storage.batches import read_batch

    record = read_batch(factory.batches_dir, "batch-1")  # what the dashboard reads
    assert record["state"] == "finished" and record["captures"] == ids and record["mlflow_run_id"] == parent.info.run_id
    assert record["finished"]["cap-bad"]["success"] is False and record["finished"]["cap-bad"]["failure_reason"] == reason
    assert [t["finished"] for t in record["timeline"]] == [1, 2, 3]
    assert record["timeline"][-1]["success_rate"] == pytest.approx(2 / 3)

    again = process_batch(ids, predictions="gt-noise", hopg_steps=HOPG_STEPS, batch_name="batch-2")
    assert again["succeeded"] == 2 and set(again["failed"]) == {"cap-bad"}
    for cid in ("cap-a", "cap-b"):
        result = next(r for r in again["results"] if r["capture_id"] == cid)
        assert set(result["stage_states"].values()) == {"skipped"}, result["stage_states"]
        assert result["run_id"] == by_id[cid]["run_id"]
        run = AssetStore(factory.assets_dir).open_run(cid, result["run_id"], mode="r")
        assert run.attrs["success"] is True


def test_a_killed_hopg_worker_is_retried_and_the_job_resumes(factory) -> None:
    from flows.hopg_jobs import PID_FILE
    from flows.process import process_batch
    from storage.asset_store import AssetStore

    killed: list[int] = []
    stop = threading.Event()

    def killer() -> None:
        base = factory.assets_dir / "cap-kill"
        while not stop.is_set():
            for files in base.glob("*.files"):
                pid_file, checkpoint = files / PID_FILE, files / "hopg-checkpoint.pt"
                if pid_file.is_file() and checkpoint.is_file():
                    pid = int(pid_file.read_text())
                    os.kill(pid, signal.SIGKILL)
                    killed.append(pid)
                    return
            time.sleep(0.2)

    thread = threading.Thread(target=killer, daemon=True)
    thread.start()
    try:
        summary = process_batch(["cap-kill"], predictions="gt-noise", hopg_steps=6, hopg_checkpoint_every=1,
                                batch_name="batch-kill")
    finally:
        stop.set()
        thread.join(5)
    assert killed, "the HOPG worker was never seen running with a checkpoint"
    result = summary["results"][0]
    assert summary["succeeded"] == 1, result["failure_reason"]
    hopg = AssetStore(factory.assets_dir).open_run("cap-kill", result["run_id"], mode="r").read_stage("hopg")
    assert hopg.attrs["resumed_from_step"] >= 1  # the retry picked up the dead worker's checkpoint
    assert json.loads(json.dumps(hopg.attrs["metrics"]))["steps"] == 6


def test_watch_landing_ingests_complete_folders_once(factory, tmp_path: Path) -> None:
    from conftest import make_landing
    from flows.landing import READY_MARKER, watch_landing
    from storage.capture_store import CaptureStore

    landing = tmp_path / "landing"
    ready, _, _ = make_landing(landing / "rig-ready", n_views=4, n_frames=4)  # the writer puts READY last
    assert (ready / READY_MARKER).is_file()
    quiet, _, _ = make_landing(landing / "rig-quiet", n_views=4, n_frames=4)
    (quiet / READY_MARKER).unlink()  # no marker: must stay unchanged for one scan first
    broken, _, _ = make_landing(landing / "rig-broken", n_views=4, n_frames=4)
    (broken / "calibration.json").unlink()

    first = watch_landing(str(landing), stable_s=0.0, process=False)
    assert first["ingested"] == ["rig-ready"]
    assert "no calibration found" in first["failed"]["rig-broken"]
    second = watch_landing(str(landing), stable_s=0.0, process=False)  # rig-quiet unchanged since the last scan
    assert second["ingested"] == ["rig-quiet"] and second["failed"] == {}
    third = watch_landing(str(landing), stable_s=0.0, process=False)
    assert third == {"ingested": [], "failed": {}, "processed": {}}
    assert {"rig-ready", "rig-quiet"} <= set(CaptureStore(factory.captures_dir).list())


# ---- the pseudo-label retraining loop (flows/retrain.py) --------------------------------------------
RETRAIN = {"HOSTPG_RETRAIN__SYNTHETIC_SEEDS": "31", "HOSTPG_RETRAIN__VALIDATION_SEEDS": "41",
           "HOSTPG_RETRAIN__SYNTHETIC_VIEWS": "6", "HOSTPG_RETRAIN__SYNTHETIC_FRAMES": "6",
           "HOSTPG_RETRAIN__SYNTHETIC_SIZE": "64", "HOSTPG_RETRAIN__MIN_FRAME_PSNR_DB": "5",
           "HOSTPG_RETRAIN__PSEUDO_VALIDATION_FRACTION": "0", "HOSTPG_RETRAIN__WARMUP_STEPS": "1"}


def _corrupt_pseudo_labels(settings, capture_id: str, run_id: str) -> None:
    """Replace a run's committed pseudo/ with deliberately wrong labels under the same key."""
    from storage.asset_store import AssetStore
    from tasks.pseudo_labels import PSEUDO_STAGE, corrupt_labels, read_labels, write_labels

    run = AssetStore(settings.assets_dir).open_run(capture_id, run_id)
    old = run.read_stage(PSEUDO_STAGE)
    attrs = {k: old.attrs[k] for k in ("config", "summary", "hopg_config_hash")}
    key, labels = old.attrs["config_hash"], corrupt_labels(read_labels(old), seed=1)
    with run.write_stage(PSEUDO_STAGE, config_hash=key) as group:
        write_labels(group, labels)
        group.attrs.update(attrs)


def test_pseudo_labels_retraining_and_promotion_gate(factory, monkeypatch: pytest.MonkeyPatch) -> None:
    """Real HOPG runs -> pseudo-labels close to gt/ -> a fine-tuned candidate measured against the
    champion and registered; a candidate trained on corrupted labels is not promoted."""
    for key, value in RETRAIN.items():
        monkeypatch.setenv(key, value)
    from flows.process import process_capture
    from flows.retrain import PRIMARY, retrain_host
    from storage.asset_store import AssetStore
    from tasks.host_evaluation import promotion_verdict
    from storage.registry import CHAMPION, model_versions
    from tasks.pseudo_labels import PSEUDO_STAGE, successful_runs

    for cid in ("cap-a", "cap-b"):  # done already by the tests above (their stages are skipped), or now
        assert process_capture(cid, predictions="gt-noise", hopg_steps=HOPG_STEPS)["success"]
    runs = dict(successful_runs(factory))
    assert {"cap-a", "cap-b"} <= set(runs)

    clean = retrain_host(steps=2, name="loop-clean")
    assert sorted(i.split("@")[0] for i in clean["pseudo_train"]) == sorted(runs)
    for cid in ("cap-a", "cap-b"):  # the labels are rendered from the fit and agree with the truth
        summary = AssetStore(factory.assets_dir).open_run(cid, runs[cid], mode="r").read_stage(PSEUDO_STAGE).attrs["summary"]
        assert summary["frames_kept"] == 6
        assert summary["label_pixel_accuracy"] > 0.9 and summary["label_depth_absrel"] < 0.05, summary
    before, after = clean["champion_metrics"][PRIMARY], clean["candidate_metrics"][PRIMARY]
    assert np.isfinite(before) and np.isfinite(after) and before > 0
    figures = (clean["champion_figures"], clean["candidate_figures"])
    assert set(figures[0]) >= {"object_iou", "hand_iou", "depth_absrel", "rotation_err_deg", "mpjpe_mm"}
    assert clean["promoted"] == promotion_verdict(*figures, 0.01, 0.02)[0]
    assert "object_iou" in clean["decision"] and "mpjpe_mm" in clean["decision"]
    versions = model_versions(factory)
    assert [v["version"] for v in versions] == [clean["candidate_version"]]
    assert float(versions[0][PRIMARY]) == pytest.approx(after, abs=1e-5)
    assert (CHAMPION in versions[0]["aliases"]) == clean["promoted"]

    for cid, rid in runs.items():
        _corrupt_pseudo_labels(factory, cid, rid)
    monkeypatch.setenv("HOSTPG_RETRAIN__LR", "3e-3")
    bad = retrain_host(steps=4, pseudo_fraction=1.0, name="loop-corrupted")
    assert bad["candidate_metrics"][PRIMARY] > bad["champion_metrics"][PRIMARY]
    assert "(worse)" in bad["decision"]
    assert not bad["promoted"] and bad["decision"].startswith("kept the champion")
    versions = {v["version"]: v for v in model_versions(factory)}
    assert CHAMPION not in versions[bad["candidate_version"]]["aliases"]
    assert versions[bad["candidate_version"]]["decision"] == bad["decision"]
    if clean["promoted"]:  # the champion the corrupted run was compared with came from the registry
        assert bad["champion"] == f"registry:host/{clean['candidate_version']}"
        assert CHAMPION in versions[clean["candidate_version"]]["aliases"]

    # processing flows load models:/host@champion once it exists: the registered file, byte for byte
    from flows.pipeline import resolve_host_model
    from storage.registry import promote

    promote(factory, clean["candidate_version"])
    chosen = resolve_host_model("champion", factory)
    assert chosen.version == f"registry:host/{clean['candidate_version']}"
    assert chosen.path.read_bytes() == Path(clean["candidate_path"]).read_bytes()


def test_pseudo_validation_split_is_stable() -> None:
    from flows.retrain import held_out

    ids = [f"capture-{i:03d}" for i in range(400)]
    split = [held_out(cid, 0.2) for cid in ids]
    assert split == [held_out(cid, 0.2) for cid in ids]  # the same every time
    assert 0.12 < np.mean(split) < 0.28
    assert all(held_out(cid, 0.5) for cid, h in zip(ids, split) if h)  # a larger share keeps those held out
