"""Score a finished run of a capture that had no ground truth against a synthetic copy's ``gt/``.

A capture ingested from a landing folder carries no ``gt/``, so the pipeline computes only its
GT-free checks. When the landing folder was written by ``hostpg synth --landing``, the synthetic
capture it came from holds the truth (same cameras, same frames). This module reads what the run
committed (``track/``, ``hopg/``, ``export/``) and measures it against that truth, the way the HOPG
job measures a synthetic capture from the inside: object rotation / translation per frame (median,
in tracking's canonical frame: R_0 = I), Surface Accuracy (median distance of the predicted object
and hand surfaces to the true ones, per frame) and hand MPVPE.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import trimesh

from models.hopg.evaluate import pose_errors
from storage.asset_store import AssetRun
from storage.capture_store import Capture
from tasks.gt_predictions import align_to_first_frame, surface_accuracy_m
from tasks.hopg import _hand_vertices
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
                rot, trans = pose_errors(np.asarray(track[key][:], np.float64), gt_poses)
                out[f"object_rotation_err_deg_{label}"] = float(np.median(rot))
                out[f"object_translation_err_mm_{label}"] = float(np.median(trans))
    if not run.has_stage("hopg"):
        return out
    hopg = run.read_stage("hopg")
    poses = np.asarray(hopg["object_to_world"][:], np.float64)
    rot, trans = pose_errors(poses, gt_poses)
    out["object_rotation_err_deg"] = float(np.median(rot))
    out["object_translation_err_mm"] = float(np.median(trans))
    truth_hands, present = gt_hands(truth)
    true_verts = {s: _hand_vertices(s, *truth_hands[s]) for s in truth_hands}
    pred = {}
    if "hands" in hopg:
        for side in hopg["hands"]:
            h = hopg["hands"][side]
            pred[side] = (np.asarray(h["vertices"][:], np.float64), np.asarray(h["faces"][:]),
                          np.asarray(h["present"][:], bool))
    errors = [np.linalg.norm(v[shown] - true_verts[s][shown], axis=-1).mean(-1)
              for s, (v, _, p) in pred.items() if s in true_verts for shown in [p & present[s]] if shown.any()]
    if errors:
        out["hand_mpvpe_mm"] = float(1000 * np.mean(np.concatenate(errors)))
    if run.has_stage("export") and "object_mesh" in run.read_stage("export"):
        mesh = run.read_stage("export")["object_mesh"]
        if mesh["vertices"].shape[0]:
            out.update(_surface_accuracy(trimesh.Trimesh(np.asarray(mesh["vertices"][:]), np.asarray(mesh["faces"][:]),
                                                         process=False), poses, pred, truth, frame_stride, samples))
    return out


def _surface_accuracy(obj: trimesh.Trimesh, poses: np.ndarray, hands: dict, truth: Capture, stride: int,
                      samples: int) -> dict[str, float]:
    """The paper's Surface Accuracy (as tasks.hopg.surface_accuracy, from stored outputs)."""
    gt = truth.group["gt"]
    gt_poses = np.asarray(gt["object_to_world"][:], np.float64)
    gt_obj = trimesh.Trimesh(np.asarray(gt["object_mesh/vertices"][:]), np.asarray(gt["object_mesh/faces"][:]),
                             process=False)
    truth_hands, present = gt_hands(truth)
    from models.hand import hand_model

    gt_faces = {s: hand_model(s).faces.numpy() for s in truth_hands}
    gt_verts = {s: _hand_vertices(s, *truth_hands[s]) for s in truth_hands}
    rng = np.random.default_rng(0)
    object_d, all_d = [], []
    for f in range(0, len(poses), stride):
        parts = [gt_obj.copy().apply_transform(gt_poses[f])]
        parts += [trimesh.Trimesh(gt_verts[s][f], gt_faces[s], process=False) for s in gt_verts if present[s][f]]
        combined = trimesh.util.concatenate(parts)
        pts = trimesh.sample.sample_surface(obj.copy().apply_transform(poses[f]), samples,
                                            seed=int(rng.integers(1 << 31)))[0]
        d_obj = surface_accuracy_m(pts, combined)
        object_d.append(d_obj)
        all_d.append(d_obj)
        for side, (v, faces, shown) in hands.items():
            if shown[f]:
                hp = trimesh.sample.sample_surface(trimesh.Trimesh(v[f], faces, process=False), samples // 2,
                                                   seed=int(rng.integers(1 << 31)))[0]
                all_d.append(surface_accuracy_m(hp, combined))
    return {"object_surface_accuracy_mm_median": float(1000 * np.median(np.concatenate(object_d))),
            "surface_accuracy_mm_median": float(1000 * np.median(np.concatenate(all_d)))}


__all__ = ["score_run", "JourneyScoreError"]
