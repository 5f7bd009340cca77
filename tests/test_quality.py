"""The quality gate on hand-built runs: each check passes on good assets and fails, naming the metric
and the values, on a run broken in exactly that way.

Runs are written with the real hopg/ and export/ layouts (small arrays, metrics set by hand), over a
tiny synthetic capture with gt/ and a copy of it without gt/ (what a real capture looks like).
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from storage.asset_store import AssetRun, AssetStore
from storage.capture_store import Capture, CaptureStore
from storage.settings import QualityThresholds, get_settings
from tasks.quality import QUALITY_STAGE, assess_run, input_frames, quality_stage
from tasks.synth.capture import SynthConfig, write_synthetic_capture
from tasks.tracking_types import FLAG_REJECTED

F, HELD_OUT = 6, [0, 2]
GOOD_METRICS = {"max_penetration_mm": 0.5, "object_rotation_err_deg_after": 2.4,
                "object_translation_err_mm_after": 3.6, "hand_mpvpe_mm_after": 6.8,
                "surface_accuracy_mm_median": 2.2, "object_albedo_psnr_db": 18.3}


@pytest.fixture(scope="module")
def captures(tmp_path_factory) -> tuple[Path, Capture, Capture]:
    root = tmp_path_factory.mktemp("quality")
    store = CaptureStore(root / "captures")
    gt = write_synthetic_capture(store, SynthConfig(views=4, frames=F, size=24, hands=1, seed=3, object="box"), "gt")
    with store.create("real", gt.cameras, F, gt.height, gt.width, gt.fps, source="test") as writer:
        for f in range(F):
            writer.write_frame(f, gt.chunk(f, 1)[0])
        real = writer.commit()
    return root, gt, real


def smooth_poses(n: int = F) -> np.ndarray:
    """A slow screw motion: 2 deg and 3 mm per frame (jitter ~0)."""
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.from_rotvec(np.outer(np.radians(2.0) * np.arange(n), [0, 0, 1])).as_matrix()
    poses[:, :3, 3] = np.outer(np.arange(n), [0.003, 0.0, 0.001])
    return poses


def hand_vertices(n: int = F) -> np.ndarray:
    base = np.random.default_rng(0).normal(scale=0.03, size=(40, 3))
    return (base[None] + np.outer(np.arange(n), [0.0, 0.002, 0.0])[:, None]).astype(np.float32)


def make_run(root: Path, capture: Capture, *, poses: np.ndarray | None = None, vertices: np.ndarray | None = None,
             render_noise: float = 6.0, metrics: dict[str, Any] | None = None, mesh_vertices: int | None = None,
             track: dict[str, np.ndarray] | None = None, export_hash: str = "h1", means: np.ndarray | None = None,
             stages: tuple[str, ...] = ("hopg", "export"), hand_faces: np.ndarray | None = None) -> AssetRun:
    """A run with the hopg/ (and export/, track/) layout; defaults are a good run."""
    run = AssetStore(root / "assets").create_run(capture.capture_id)
    poses = smooth_poses() if poses is None else poses
    vertices = hand_vertices() if vertices is None else vertices
    ico = trimesh.creation.icosphere(subdivisions=2, radius=0.04)
    if "hopg" in stages:
        with run.write_stage("hopg", config_hash="h1") as g:
            g.create_array("object_to_world", data=poses)
            g.create_array("object_to_world_initial", data=smooth_poses(len(poses)))
            g.create_array("fields/object/means", data=np.zeros((30, 3), np.float32) if means is None else means)
            g.create_array("fields/object/opacity_logit", data=np.zeros(30, np.float32))
            h = g.create_group("hands/right")
            h.create_array("pose", data=np.zeros((F, 16, 3)))
            h.create_array("transl", data=np.zeros((F, 3)))
            h.create_array("betas", data=np.zeros(10))
            h.create_array("present", data=np.ones(F, bool))
            h.create_array("vertices", data=vertices)
            h.create_array("faces", data=np.array([[0, 1, 2]]) if hand_faces is None else hand_faces)
            images = input_frames(capture, HELD_OUT, 0, F, (capture.width, capture.height)).astype(np.float64)
            noise = np.random.default_rng(1).normal(scale=render_noise, size=images.shape)
            r = g.create_array("heldout_renders", data=np.clip(images + noise, 0, 255).round().astype(np.uint8))
            r.attrs["views"] = HELD_OUT
            g.attrs.update({"metrics": GOOD_METRICS if metrics is None else metrics, "source": "test"})
    if "export" in stages:
        with run.write_stage("export", config_hash=export_hash) as g:
            n = len(ico.vertices) if mesh_vertices is None else mesh_vertices
            g.create_array("object_mesh/vertices", data=np.asarray(ico.vertices)[:n])
            g.create_array("object_mesh/faces", data=np.asarray(ico.faces) if n else np.zeros((0, 3), np.int64))
            g.create_array("object_mesh/vertex_normals", data=np.asarray(ico.vertex_normals)[:n])
            if n == 0:
                g["object_mesh"].attrs["empty_reason"] = "no voxel observed twice"
            g.create_array("hand_meshes/right/vertices", data=vertices)
            g.create_array("hand_meshes/right/faces", data=np.array([[0, 1, 2]]))
    if track is not None:
        with run.write_stage("track", config_hash="t1") as g:
            g.create_array("object_to_world", data=poses)
            for name, value in track.items():
                g.create_array(name, data=value)
    return run


def failing(report) -> dict[str, str]:
    return {c.name: c.message for c in report.checks if not c.passed}


def test_a_good_run_passes_every_check(captures) -> None:
    root, gt, _ = captures
    report = assess_run(make_run(root, gt), gt, QualityThresholds())
    assert report.success and report.reason is None, failing(report)
    names = {c.name for c in report.checks}
    assert {"heldout_psnr_db", "object_jitter_mm", "hand_jitter_mm", "max_penetration_mm",
            "finite.hopg/object_to_world", "finite.hopg/fields/object", "object_rotation_err_deg",
            "surface_accuracy_mm"} <= names
    assert {c.kind for c in report.checks} == {"self", "gt"}
    # 6 grey levels of noise on the renders: PSNR = 20 log10(255 / ~6) ~ 32.5 dB, recomputed from the arrays
    assert 31.0 < report.metrics["quality.heldout_psnr_db"] < 34.0
    assert report.metrics["quality.object_jitter_mm"] < 1e-6 and report.metrics["quality.success"] == 1.0
    assert "mask_iou" in report.skipped and "icp_fitness_median" in report.skipped


def _jumpy_poses() -> np.ndarray:
    p = smooth_poses()
    p[1::2, 0, 3] += 0.02  # 2 cm back and forth every frame
    return p


def _flipping_poses() -> np.ndarray:
    p = smooth_poses()
    p[1::2, :3, :3] = p[1::2, :3, :3] @ Rotation.from_rotvec([0.2, 0, 0]).as_matrix()  # 11.5 deg
    return p


def _shaky_hand() -> np.ndarray:
    v = hand_vertices().copy()
    v[1::2] += np.float32(0.012)  # 21 mm back and forth
    return v


FAILURES = [  # (case, make_run kwargs, failing check, message pattern)
    ("psnr", {"render_noise": 60.0}, "heldout_psnr_db", r"held-out PSNR 1\d\.\d dB < 20\.0 dB"),
    ("penetration", {"metrics": {**GOOD_METRICS, "max_penetration_mm": 13.4}}, "max_penetration_mm",
     r"max hand-object penetration 13\.4 mm > 2\.00 mm"),
    ("object_jitter", {"poses": _jumpy_poses()}, "object_jitter_mm", r"object translation jitter \d\d\.\d mm > 15\.0 mm"),
    ("rotation_jitter", {"poses": _flipping_poses()}, "object_jitter_deg", r"object rotation jitter \d\d\.\d deg > 6\.00 deg"),
    ("hand_jitter", {"vertices": _shaky_hand()}, "hand_jitter_mm", r"hand jitter \(right\) \d+\.\d mm > 30\.0 mm"),
    ("empty_mesh", {"mesh_vertices": 0}, "object_mesh_vertices", r"object mesh vertices 0 < 100 \(no voxel observed twice\)"),
    ("icp_fitness", {"track": {"icp_fitness": np.full(F, 0.6), "flags": np.zeros(F, np.uint8)}}, "icp_fitness_median",
     r"median ICP fitness 0\.60 < 0\.80"),
    ("icp_rejected", {"track": {"icp_fitness": np.ones(F), "flags": np.array([FLAG_REJECTED] * 5 + [0], np.uint8)}},
     "icp_rejected_fraction", r"ICP rejected-frame fraction 0\.83 > 0\.25"),
    ("rotation_err", {"metrics": {**GOOD_METRICS, "object_rotation_err_deg_after": 5.0}}, "object_rotation_err_deg",
     r"object rotation error vs gt 5\.00 deg > 4\.00 deg"),
    ("translation_err", {"metrics": {**GOOD_METRICS, "object_translation_err_mm_after": 9.5}},
     "object_translation_err_mm", r"object translation error vs gt 9\.50 mm > 6\.00 mm"),
    ("mpvpe", {"metrics": {**GOOD_METRICS, "hand_mpvpe_mm_after": 14.0}}, "hand_mpvpe_mm",
     r"hand MPVPE vs gt 14\.0 mm > 10\.0 mm"),
    ("surface", {"metrics": {**GOOD_METRICS, "surface_accuracy_mm_median": 7.25}}, "surface_accuracy_mm",
     r"surface accuracy \(median\) vs gt 7\.25 mm > 4\.00 mm"),
    ("albedo", {"metrics": {**GOOD_METRICS, "object_albedo_psnr_db": 12.0}}, "albedo_psnr_db",
     r"held-out albedo PSNR vs gt 12\.0 dB < 15\.0 dB"),
    ("gt_metric_missing", {"metrics": {k: v for k, v in GOOD_METRICS.items() if k != "object_rotation_err_deg_after"}},
     "object_rotation_err_deg", r"object rotation error vs gt: hopg\.object_rotation_err_deg_after was not recorded "
     r"by the HOPG job"),
    ("stale_export", {"export_hash": "track-hash"}, "stage.export_from_hopg",
     r"export/ was not written by this run's HOPG job \(config hash track-hash != hopg/ h1\): "
     r"a stale export \(e\.g\. the tracking stage's\); rerun hopg"),
    ("frames", {"poses": smooth_poses(F - 1)}, "frames", rf"hopg/object_to_world has {F - 1} frames, capture 'gt' has {F}"),
]


@pytest.mark.parametrize("case,kwargs,check,pattern", FAILURES, ids=[f[0] for f in FAILURES])
def test_each_check_fails_alone_with_its_values(captures, case, kwargs, check, pattern) -> None:
    root, gt, _ = captures
    report = assess_run(make_run(root, gt, **kwargs), gt, QualityThresholds(min_albedo_psnr_db=15.0))
    assert not report.success
    assert set(failing(report)) == {check}, failing(report)
    assert re.fullmatch(pattern, report.reason), report.reason
    assert report.metrics["quality.failed_checks"] == 1.0


@pytest.mark.parametrize("where", ["pose", "hand", "field"])
def test_non_finite_values_fail_naming_the_array(captures, where) -> None:
    root, gt, _ = captures
    kwargs: dict[str, Any] = {}
    if where == "pose":
        poses = smooth_poses()
        poses[2, 0, 3] = np.nan
        kwargs["poses"], name = poses, "hopg/object_to_world"
    elif where == "hand":
        vertices = hand_vertices()
        vertices[3, 5] = np.inf
        kwargs["vertices"], name = vertices, "hopg/hands/right/vertices"
    else:
        means = np.zeros((30, 3), np.float32)
        means[0] = np.nan
        kwargs["means"], name = means, "hopg/fields/object"
    report = assess_run(make_run(root, gt, **kwargs), gt)
    assert not report.success and report.reason.startswith(name + " has ")
    assert "non-finite values (NaN/inf)" in report.reason
    if where == "field":
        assert "hopg/fields/object/means (3)" in report.reason
    assert report.metrics["quality.non_finite_values"] >= 1


def test_missing_hopg_stage_fails_naming_the_stage_and_its_error(captures) -> None:
    root, gt, _ = captures
    run = make_run(root, gt, stages=())
    with pytest.raises(RuntimeError):
        with run.write_stage("hopg"):
            raise RuntimeError("fit diverged at step 12")
    report = assess_run(run, gt)
    assert not report.success
    assert report.reason == ("stage hopg/ has no committed output (state: failed; "
                             "error: RuntimeError: fit diverged at step 12)")
    assert [c.name for c in report.checks] == ["stage.hopg", "stage.export"]
    only_hopg = make_run(root, gt, stages=("hopg",))
    assert assess_run(only_hopg, gt).reason == "stage export/ has no committed output (state: never run)"


def test_ground_truth_checks_only_with_gt(captures) -> None:
    root, gt, real = captures
    bad_accuracy = {**GOOD_METRICS, "object_rotation_err_deg_after": 50.0}
    on_real = assess_run(make_run(root, real, metrics=bad_accuracy), real)
    assert on_real.success, on_real.reason
    assert all(c.kind == "self" for c in on_real.checks) and on_real.skipped["gt"] == "the capture has no gt/"
    assert "heldout_psnr_db" in {c.name for c in on_real.checks}
    on_gt = assess_run(make_run(root, gt, metrics=bad_accuracy), gt)
    assert set(failing(on_gt)) == {"object_rotation_err_deg"}


def test_thresholds_come_from_the_environment(captures, home, monkeypatch) -> None:
    root, gt, _ = captures
    run = make_run(root, gt)
    assert assess_run(run, gt, get_settings().quality).success
    monkeypatch.setenv("HOSTPG_QUALITY__MIN_HELDOUT_PSNR_DB", "40")
    monkeypatch.setenv("HOSTPG_QUALITY__MAX_PENETRATION_MM", "0.25")
    thresholds = get_settings().quality
    assert thresholds.min_heldout_psnr_db == 40.0 and thresholds.max_hand_mpvpe_mm == 10.0
    report = assess_run(run, gt, thresholds)
    assert set(failing(report)) == {"heldout_psnr_db", "max_penetration_mm"}
    assert re.fullmatch(r"held-out PSNR 3\d\.\d dB < 40\.0 dB", report.reason)
    assert get_settings().describe()["quality.max_penetration_mm"] == 0.25
    monkeypatch.setenv("HOSTPG_QUALITY__MIN_PSNR", "1")  # a typo is refused, not ignored
    with pytest.raises(Exception, match="min_psnr"):
        get_settings()


def test_quality_stage_commits_the_report_and_the_outcome(captures) -> None:
    root, gt, _ = captures
    good, bad = make_run(root, gt), make_run(root, gt, metrics={**GOOD_METRICS, "max_penetration_mm": 9.0})
    summary = quality_stage(good, gt)
    assert summary["success"] and summary["failed_checks"] == []
    assert good.attrs["success"] is True and good.attrs["failure_reason"] is None
    assert good.stage_states[QUALITY_STAGE] == "succeeded"
    summary = quality_stage(bad, gt)
    assert not summary["success"] and summary["failed_checks"] == ["max_penetration_mm"]
    assert bad.attrs["success"] is False
    assert bad.attrs["failure_reason"] == "max hand-object penetration 9.00 mm > 2.00 mm"
    stage = bad.read_stage(QUALITY_STAGE)
    attrs = json.loads(json.dumps(dict(stage.attrs)))  # JSON-able as stored
    assert attrs["success"] is False and attrs["reason"] == bad.attrs["failure_reason"]
    failed = [c for c in attrs["checks"] if not c["passed"]]
    assert failed == [{"name": "max_penetration_mm", "value": 9.0, "threshold": 2.0, "passed": False, "kind": "self",
                       "comparison": "<=", "message": bad.attrs["failure_reason"]}]
    assert bad.attrs["metrics"]["quality.max_penetration_mm"] == 9.0
    assert bad.attrs["metrics"]["quality.success"] == 0.0
    assert attrs["thresholds"]["max_penetration_mm"] == 2.0


def _ball_silhouettes(capture: Capture, centres: np.ndarray, radius: float) -> np.ndarray:
    """[F, V, H, W] f4: 1 where a pixel's ray passes within ``radius`` of the frame's centre (analytic)."""
    from tasks.quality import world_pixel_rays

    cams = capture.cameras
    K, dist, w2c = (np.asarray(getattr(cams, k), np.float64) for k in ("K", "dist", "world_to_cam"))
    masks = np.zeros((F, len(K), capture.height, capture.width), np.float32)
    for v in range(len(K)):
        origin, d = world_pixel_rays(K[v], dist[v], w2c[v], (capture.width, capture.height))
        for f in range(F):
            to_centre = centres[f] - origin
            miss = np.linalg.norm(to_centre - (d @ to_centre)[:, None] * d, axis=1)
            masks[f, v] = (miss < radius).reshape(capture.height, capture.width)
    return masks


HAND_RADIUS = 0.03


def _add_host_masks(run: AssetRun, capture: Capture, poses: np.ndarray, radius: float = 0.04,
                    hand_in_front: bool = False, class_maps: bool = True, hand_at: np.ndarray | None = None) -> None:
    """A host/ stage whose object masks are the analytic silhouettes of a ball of ``radius`` at
    ``poses`` (the runs' object mesh is an icosphere of 4 cm): a pixel is inside when its ray passes
    within the radius of the centre. hand_in_front: HOST sees a hand over the upper half of every
    silhouette (class maps say right hand there, and the object mask stops). class_maps: write
    seg_prob (without it the gate leaves out the fitted hands' pixels instead). hand_at: [F, 3]
    centres of a ball hand of ``HAND_RADIUS`` that HOST sees (class right hand)."""
    cams = capture.cameras
    K, dist, w2c = (np.asarray(getattr(cams, k), np.float64) for k in ("K", "dist", "world_to_cam"))
    masks = _ball_silhouettes(capture, poses[:, :3, 3], radius)
    seg = np.stack([1 - masks, np.zeros_like(masks), np.zeros_like(masks), masks], axis=2)  # bg, left, right, object
    if hand_at is not None:  # a ball hand HOST sees in front of everything
        hand = _ball_silhouettes(capture, hand_at, HAND_RADIUS) > 0
        masks[hand] = 0
        seg = np.where(hand[:, :, None], np.array([0, 0, 1, 0], np.float32)[None, None, :, None, None], seg)
    if hand_in_front:
        rows = np.arange(capture.height)[:, None]
        for f, v in np.ndindex(F, len(K)):
            ys = np.flatnonzero(masks[f, v].any(axis=1))
            if len(ys):
                hand = (masks[f, v] > 0) & (rows < np.median(ys))
                masks[f, v][hand] = 0
                seg[f, v, :, hand] = [0, 0, 1, 0]
    with run.write_stage("host", config_hash="x1") as g:
        arrays = {"K": K, "dist": dist, "world_to_cam": w2c, "object_mask_prob": masks}
        for name, value in (arrays | {"seg_prob": seg.astype(np.float16)} if class_maps else arrays).items():
            g.create_array(name, data=value)


def test_the_object_silhouette_must_agree_with_host_masks(captures) -> None:
    root, gt, real = captures
    for capture in (gt, real):  # a GT-free check: the same on a capture without gt/
        good = make_run(root, capture)
        _add_host_masks(good, capture, smooth_poses())
        report = assess_run(good, capture, QualityThresholds())
        assert report.metrics["quality.mask_iou"] > 0.95 and "mask_iou" not in failing(report)
        moved = smooth_poses()
        moved[:, 0, 3] += 0.03  # the object 3 cm off where HOST sees it (radius 4 cm)
        bad = make_run(root, capture, poses=moved)
        _add_host_masks(bad, capture, smooth_poses(), class_maps=capture is gt)  # both ways of leaving hands out
        report = assess_run(bad, capture, QualityThresholds())
        assert report.metrics["quality.mask_iou"] < 0.6
        assert re.search(r"object silhouette vs HOST mask IoU 0\.\d+ < 0\.70", failing(report)["mask_iou"])
        hidden = make_run(root, capture)  # HOST sees a hand over half the object: those pixels say nothing
        _add_host_masks(hidden, capture, smooth_poses(), hand_in_front=True)
        report = assess_run(hidden, capture, QualityThresholds())
        assert report.metrics["quality.mask_iou"] > 0.95 and "mask_iou" not in failing(report)


def test_the_fitted_hands_must_cover_hosts_hand_pixels(captures) -> None:
    """A ball hand (icosphere, 3 cm) fitted where HOST's class maps see it passes; fitted 5 cm off,
    as HOST's hand parameters leave it on the journey captures, it fails by name."""
    root, gt, real = captures
    ball = trimesh.creation.icosphere(subdivisions=3, radius=HAND_RADIUS)
    centres = smooth_poses()[:, :3, 3] + np.array([0.0, 0.0, 0.08])
    for capture in (gt, real):
        fitted = (np.asarray(ball.vertices)[None] + centres[:, None]).astype(np.float32)
        good = make_run(root, capture, vertices=fitted, hand_faces=np.asarray(ball.faces))
        _add_host_masks(good, capture, smooth_poses(), hand_at=centres)
        report = assess_run(good, capture, QualityThresholds())
        assert report.metrics["quality.hand_mask_iou"] > 0.85 and "hand_mask_iou" not in failing(report)
        off = make_run(root, capture, vertices=fitted + np.float32([0.05, 0.0, 0.0]), hand_faces=np.asarray(ball.faces))
        _add_host_masks(off, capture, smooth_poses(), hand_at=centres)
        report = assess_run(off, capture, QualityThresholds())
        assert report.metrics["quality.hand_mask_iou"] < 0.3
        assert re.search(r"hand silhouettes vs HOST hand mask IoU 0\.\d+ < 0\.60", failing(report)["hand_mask_iou"])
