"""Score a finished run of a capture that had no ground truth against a synthetic copy's ``gt/``.

A capture ingested from a landing folder carries no ``gt/``, so the pipeline computes only its
GT-free checks. When the landing folder was written by ``hostpg synth --landing``, the synthetic
capture it came from holds the truth (same cameras, same frames). This module reads what the run
committed (``track/``, ``hopg/``, ``export/``) and measures it against that truth, the way the HOPG
job measures a synthetic capture from the inside: object rotation / translation per frame (median,
in tracking's canonical frame: R_0 = I), Surface Accuracy (median distance of the predicted object
and hand surfaces to the true ones, per frame), the object mesh's completeness (the other way: the
share of the true object surface near the predicted one) and hand MPVPE.

Translation is scored in the same gauge as rotation: a template-free track's canonical origin is
where its fused points put it (re-anchored to HOST's translations), not where the synthetic mesh
file put its origin. A constant offset o of the origin in the object frame moves every frame's t
by R_f o, so it is fitted (least squares, like a SLAM trajectory alignment) and reported on its own
(``canonical_origin_offset_mm``); the translation figures are what remains after it.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import trimesh

from models.hopg.evaluate import pose_errors
from storage.asset_store import AssetRun
from storage.capture_store import Capture
from tasks.gt_predictions import align_to_first_frame, surface_accuracy_m
from tasks.hopg import _hand_vertices, surface_distances


def origin_aligned_errors(estimated: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rotation deg [F], translation mm [F] after the best constant origin offset, that offset [3] m)."""
    rot, _ = pose_errors(estimated, truth)
    A = truth[:, :3, :3].reshape(-1, 3)
    b = (estimated[:, :3, 3] - truth[:, :3, 3]).reshape(-1)
    offset = np.linalg.lstsq(A, b, rcond=None)[0]
    residual = estimated[:, :3, 3] - truth[:, :3, 3] - truth[:, :3, :3] @ offset
    return rot, 1000 * np.linalg.norm(residual, axis=1), offset
from tasks.hopg_inputs import gt_hands


class JourneyScoreError(ValueError):
    """The run and the truth capture do not match, or the run lacks what is scored."""


def _check_match(capture: Capture, truth: Capture) -> None:
    if not truth.has_ground_truth:
        raise JourneyScoreError(f"{truth.capture_id!r} has no gt/: nothing to score against")
    if (truth.n_views, truth.n_frames) != (capture.n_views, capture.n_frames):
        raise JourneyScoreError(f"{capture.capture_id!r} has {capture.n_views} views x {capture.n_frames} frames, "
                                f"the truth {truth.capture_id!r} {truth.n_views} x {truth.n_frames}")
    if not np.allclose(capture.cameras.world_to_cam, truth.cameras.world_to_cam, atol=1e-6):
        raise JourneyScoreError(f"{capture.capture_id!r} and {truth.capture_id!r} have different cameras")


def score_run(run: AssetRun, capture: Capture, truth: Capture, frame_stride: int = 2,
              samples: int = 2000) -> dict[str, Any]:
    """Figures of ``run`` (of ``capture``) against ``truth``'s gt/; missing stages are left out."""
    _check_match(capture, truth)
    gt = truth.group["gt"]
    gt_poses = align_to_first_frame(np.asarray(gt["object_to_world"][:], np.float64))
    out: dict[str, Any] = {}
    if run.has_stage("track"):
        track = run.read_stage("track")
        for key, label in (("object_to_world_pgo", "pgo"), ("object_to_world", "icp")):
            if key in track:
                rot, trans, _ = origin_aligned_errors(np.asarray(track[key][:], np.float64), gt_poses)
                out[f"object_rotation_err_deg_{label}"] = float(np.median(rot))
                out[f"object_translation_err_mm_{label}"] = float(np.median(trans))
    if not run.has_stage("hopg"):
        return out
    hopg = run.read_stage("hopg")
    poses = np.asarray(hopg["object_to_world"][:], np.float64)
    rot, trans, offset = origin_aligned_errors(poses, gt_poses)
    out["object_rotation_err_deg"] = float(np.median(rot))
    out["object_translation_err_mm"] = float(np.median(trans))
    out["canonical_origin_offset_mm"] = float(1000 * np.linalg.norm(offset))
    truth_hands, present = gt_hands(truth)
    pred = {}
    if "hands" in hopg:
        for side in hopg["hands"]:
            h = hopg["hands"][side]
            pred[side] = (np.asarray(h["vertices"][:], np.float64), np.asarray(h["faces"][:]),
                          np.asarray(h["present"][:], bool))
    errors = []
    for side, (verts, _, shown) in pred.items():
        if side in truth_hands and (both := shown & present[side]).any():
            true = _hand_vertices(side, *truth_hands[side])
            errors.append(np.linalg.norm(verts[both] - true[both], axis=-1).mean(-1))
    if errors:
        out["hand_mpvpe_mm"] = float(1000 * np.mean(np.concatenate(errors)))
    if run.has_stage("export") and "object_mesh" in run.read_stage("export"):
        mesh = run.read_stage("export")["object_mesh"]
        if mesh["vertices"].shape[0]:
            obj = trimesh.Trimesh(np.asarray(mesh["vertices"][:]), np.asarray(mesh["faces"][:]), process=False)
            object_d, all_d = surface_distances(obj, poses, pred, truth, frame_stride, samples)
            out["object_surface_accuracy_mm_median"] = float(1000 * np.median(object_d))
            out["surface_accuracy_mm_median"] = float(1000 * np.median(all_d))
            out["object_completeness_5mm"] = object_completeness(obj, poses, truth, frame_stride, samples)
    return out


def object_completeness(obj: trimesh.Trimesh, poses: np.ndarray, truth: Capture, frame_stride: int = 2,
                        samples: int = 2000, within_m: float = 0.005) -> float:
    """Share of the true object surface (its mesh at the true poses, sampled every ``frame_stride``-th
    frame) that lies within ``within_m`` of the predicted mesh at ``poses``. Surface Accuracy measures
    from the prediction only, so a fragment of the object scores as well as the whole; this measures
    from the truth (a mesh that covers a third of the object scores ~0.3)."""
    gt = truth.group["gt"]
    gt_poses = np.asarray(gt["object_to_world"][:], np.float64)
    true = trimesh.Trimesh(np.asarray(gt["object_mesh/vertices"][:]), np.asarray(gt["object_mesh/faces"][:]),
                           process=False)
    near = []
    for f in range(0, min(len(poses), len(gt_poses)), frame_stride):
        points = trimesh.sample.sample_surface(true, samples, seed=f)[0] @ gt_poses[f, :3, :3].T + gt_poses[f, :3, 3]
        near.append(surface_accuracy_m(points, obj.copy().apply_transform(poses[f])) <= within_m)
    return float(np.mean(np.concatenate(near)))


__all__ = ["score_run", "object_completeness", "JourneyScoreError"]
