"""Scoring a run of a truth-less capture against a synthetic copy: exact inputs score zero, a known
rotation scores its angle, and a capture that is not the copy is refused by name."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from storage.asset_store import AssetStore
from storage.capture_store import CaptureStore
from tasks.gt_predictions import align_to_first_frame
from tasks.journey import JourneyScoreError, score_run
from tasks.synth.capture import SynthConfig, write_synthetic_capture


def test_track_poses_scored_against_the_truth(tmp_path) -> None:
    store = CaptureStore(tmp_path / "captures")
    truth = write_synthetic_capture(store, SynthConfig(views=3, frames=4, size=32, seed=2, supersample=1), "truth")
    other = write_synthetic_capture(store, SynthConfig(views=4, frames=4, size=32, seed=2, supersample=1), "other")
    poses = align_to_first_frame(np.asarray(truth.group["gt"]["object_to_world"][:], np.float64))
    turned = poses.copy()
    turned[:, :3, :3] = poses[:, :3, :3] @ Rotation.from_rotvec([0.0, 0.0, np.radians(5.0)]).as_matrix()
    turned[:, :3, 3] += np.array([0.003, 0.0, 0.004]) * np.array([1, -1, 1, -1])[:, None]  # +-5 mm per frame
    # The canonical origin elsewhere on the object (a constant offset in its frame) is a gauge, not an error.
    shifted = poses.copy()
    shifted[:, :3, 3] += poses[:, :3, :3] @ np.array([0.02, -0.01, 0.005])
    run = AssetStore(tmp_path / "assets").create_run("truth")
    with run.write_stage("track") as group:
        group.create_array("object_to_world_pgo", data=turned)
        group.create_array("object_to_world", data=shifted)
    scores = score_run(run, truth, truth)
    assert scores["object_rotation_err_deg_icp"] < 1e-6 and scores["object_translation_err_mm_icp"] < 1e-6
    assert scores["object_rotation_err_deg_pgo"] == pytest.approx(5.0, abs=1e-6)
    assert scores["object_translation_err_mm_pgo"] == pytest.approx(5.0, abs=1.0)  # no constant offset absorbs it
    assert "object_rotation_err_deg" not in scores  # no hopg/ yet: nothing claimed for it
    with pytest.raises(JourneyScoreError, match=r"'truth' has 3 views x 4 frames, the truth 'other' 4 x 4"):
        score_run(run, truth, other)


def test_exact_assets_have_zero_surface_accuracy(tmp_path) -> None:
    """hopg/ poses and an export/ mesh that are the truth (in tracking's canonical frame) score ~0."""
    store = CaptureStore(tmp_path / "captures")
    truth = write_synthetic_capture(store, SynthConfig(views=3, frames=4, size=32, seed=4, hands=0, supersample=1), "t")
    gt = truth.group["gt"]
    poses = align_to_first_frame(np.asarray(gt["object_to_world"][:], np.float64))
    R0 = np.asarray(gt["object_to_world"][0], np.float64)[:3, :3]
    run = AssetStore(tmp_path / "assets").create_run("t")
    with run.write_stage("hopg") as group:
        group.create_array("object_to_world", data=poses)
    with run.write_stage("export") as group:
        mesh = group.create_group("object_mesh")
        mesh.create_array("vertices", data=np.asarray(gt["object_mesh/vertices"][:], np.float64) @ R0.T)
        mesh.create_array("faces", data=np.asarray(gt["object_mesh/faces"][:]))
    scores = score_run(run, truth, truth, frame_stride=1, samples=500)
    assert scores["object_rotation_err_deg"] < 1e-6 and scores["object_translation_err_mm"] < 1e-6
    assert scores["canonical_origin_offset_mm"] < 1e-6
    assert scores["object_surface_accuracy_mm_median"] < 1e-3 and scores["surface_accuracy_mm_median"] < 1e-3
    assert scores["object_completeness_5mm"] > 0.99


def test_a_fragment_of_the_object_scores_low_completeness(tmp_path) -> None:
    """Half the true mesh at the true poses: Surface Accuracy (from the prediction) stays ~0, the
    completeness (from the truth) falls to about a half."""
    store = CaptureStore(tmp_path / "captures")
    truth = write_synthetic_capture(store, SynthConfig(views=3, frames=4, size=32, seed=4, hands=0, supersample=1), "t")
    gt = truth.group["gt"]
    poses = align_to_first_frame(np.asarray(gt["object_to_world"][:], np.float64))
    R0 = np.asarray(gt["object_to_world"][0], np.float64)[:3, :3]
    vertices = np.asarray(gt["object_mesh/vertices"][:], np.float64)
    faces = np.asarray(gt["object_mesh/faces"][:])
    half = faces[vertices[faces].mean(axis=1)[:, 0] > np.median(vertices[:, 0])]
    run = AssetStore(tmp_path / "assets").create_run("t")
    with run.write_stage("hopg") as group:
        group.create_array("object_to_world", data=poses)
    with run.write_stage("export") as group:
        mesh = group.create_group("object_mesh")
        mesh.create_array("vertices", data=vertices @ R0.T)
        mesh.create_array("faces", data=half)
    scores = score_run(run, truth, truth, frame_stride=1, samples=500)
    assert scores["object_surface_accuracy_mm_median"] < 1e-3
    assert 0.3 < scores["object_completeness_5mm"] < 0.7
