"""The tracking stage on a synthetic capture with GT-derived window predictions (F=5, stride 1,
150 frames) under the issue's noise: 2 deg per-window rotation noise, 0.1 deg/frame rotation bias,
5 mm translation noise, 10% outlier windows, 2 mm depth noise, 5% missing depth pixels.

Rotation errors are measured after fitting the one constant canonical rotation (the canonical
orientation of an unknown object is a convention, the first frame; see fit_canonical_rotation)."""

from dataclasses import replace

import numpy as np
import pytest
import trimesh

from storage.asset_store import AssetStore
from storage.capture_store import CaptureStore
from tasks.gt_predictions import (NoiseModel, canonical_gt_mesh, surface_accuracy_m, trajectory_errors,
                                  window_predictions_from_gt)
from tasks.pose_graph import naive_chain, optimise_pose_graph
from tasks.synth.capture import SynthConfig, write_synthetic_capture
from tasks.track import track_capture
from tasks.tracking_types import FLAG_DEGENERATE, FLAG_REJECTED

NOISE = NoiseModel(rotation_noise_deg=2.0, rotation_drift_deg_per_frame=0.1, translation_noise_m=0.005,
                   outlier_fraction=0.1, depth_noise_m=0.002, depth_missing_fraction=0.05, seed=0)


@pytest.fixture(scope="module")
def tracked(tmp_path_factory: pytest.TempPathFactory) -> dict:
    root = tmp_path_factory.mktemp("tracking")
    captures, assets = CaptureStore(root / "captures"), AssetStore(root / "assets")
    capture = write_synthetic_capture(captures, SynthConfig(views=8, frames=150, size=80, seed=3, object="box",
                                                            texture="checker", hands=1), "box")
    summary = track_capture(capture, assets, from_gt_noise=NOISE)
    run = assets.open_run("box", summary["run_id"], mode="r")
    track = run.read_stage("track")
    gt = capture.group["gt"]["object_to_world"][:]
    clean, _ = window_predictions_from_gt(gt, replace(NOISE, outlier_fraction=0.0))
    noisy, outliers = window_predictions_from_gt(gt, NOISE)
    return {"capture": capture, "assets": assets, "captures": captures, "summary": summary, "run": run,
            "track": track, "gt": gt, "pgo_clean": optimise_pose_graph(clean).object_to_world,
            "chain": naive_chain(noisy), "outliers": outliers}


def _rot(poses: np.ndarray, gt: np.ndarray, frames=None) -> np.ndarray:
    return trajectory_errors(poses, gt, "fit", frames)["rotation_deg"]


def test_pgo_is_robust_to_outlier_windows(tracked: dict) -> None:
    track, gt = tracked["track"], tracked["gt"]
    with_outliers = np.median(_rot(track["object_to_world_pgo"][:], gt))
    without = np.median(_rot(tracked["pgo_clean"], gt))
    assert with_outliers <= 1.2 * without, (with_outliers, without)
    assert np.array_equal(track["window_outlier"][:], tracked["outliers"])  # residuals expose them


def test_pgo_is_accurate_before_drift_builds_up(tracked: dict) -> None:
    first30 = np.median(_rot(tracked["track"]["object_to_world_pgo"][:], tracked["gt"], slice(0, 30)))
    assert first30 <= 1.5, first30


def test_icp_removes_the_drift(tracked: dict) -> None:
    track, gt = tracked["track"], tracked["gt"]
    err = trajectory_errors(track["object_to_world_icp"][:], gt, "fit")
    rot, trans = err["rotation_deg"], err["translation_m"]
    pgo = _rot(track["object_to_world_pgo"][:], gt)
    assert np.median(rot) <= 1.0 and np.median(trans) <= 0.002, (np.median(rot), np.median(trans))
    n = len(rot) // 5
    assert np.median(rot[-n:]) <= 1.5 * np.median(rot[:n]) + 0.2, (np.median(rot[:n]), np.median(rot[-n:]))
    assert np.median(pgo[-n:]) > 3 * np.median(rot[-n:])  # PGO alone drifts; ICP does not
    assert (track["flags"][:] & (FLAG_REJECTED | FLAG_DEGENERATE)).sum() == 0
    assert np.nanmedian(track["icp_fitness"][:]) > 0.9 and np.nanmedian(track["icp_rmse"][:]) < 0.003


def test_naive_chain_is_clearly_worse(tracked: dict) -> None:
    track, gt = tracked["track"], tracked["gt"]
    chain = np.median(_rot(tracked["chain"], gt))
    assert chain > 3 * np.median(_rot(track["object_to_world_pgo"][:], gt))
    assert chain > 10 * np.median(_rot(track["object_to_world_icp"][:], gt))


def test_canonical_cloud_surface_accuracy(tracked: dict) -> None:
    cloud = tracked["track"]["canonical"]
    points = cloud["points"][:]
    assert len(points) > 2000 and cloud["normals"].shape == points.shape and cloud["colours"].shape == points.shape
    sa = surface_accuracy_m(points, canonical_gt_mesh(tracked["capture"]))
    assert np.median(sa) <= 0.0015, np.median(sa)
    assert np.isclose(tracked["summary"]["surface_accuracy_mm_median"], 1000 * np.median(sa))


def test_stage_writes_track_export_and_ply(tracked: dict) -> None:
    run, track, summary = tracked["run"], tracked["track"], tracked["summary"]
    assert run.stage_states == {"host": "succeeded", "pgo": "succeeded", "track": "succeeded", "export": "succeeded"}
    assert np.array_equal(run.read_stage("pgo")["object_to_world"][:], track["object_to_world_pgo"][:])
    for name in ("object_to_world_pgo", "object_to_world_icp"):
        assert track[name].shape == (150, 4, 4)
    assert track["icp_fitness"].shape == (150,) and track["flags"].shape == (150,)
    assert track["window_residual_deg"].shape == (146,)
    assert not summary["ambiguous"] and summary["n_frames"] == 150 and summary["frames_per_second"] > 1
    mesh = trimesh.load(summary["mesh_ply"], force="mesh")
    export = run.read_stage("export")["object_mesh"]
    assert len(mesh.vertices) == export["vertices"].shape[0] > 500
    dist = surface_accuracy_m(mesh.vertices, canonical_gt_mesh(tracked["capture"]))
    assert np.median(dist) < 0.002, np.median(dist)
    assert run.attrs["metrics"]["track.icp_rotation_err_deg_median"] == summary["icp_rotation_err_deg_median"]


def test_host_outputs_are_read_back_by_a_new_run(tracked: dict) -> None:
    """Without from_gt_noise the stage reads host/ from the newest run that has it (here the GT-noise
    run, whose host/ follows the HOST layout) and reproduces the same trajectory."""
    again = track_capture("box", tracked["assets"], tracked["captures"])
    assert again["source"] == "host" and again["run_id"] != tracked["summary"]["run_id"]
    poses = tracked["assets"].open_run("box", again["run_id"], mode="r").read_stage("track")["object_to_world"][:]
    assert np.allclose(poses, tracked["track"]["object_to_world"][:], atol=1e-6)
