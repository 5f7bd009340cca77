"""Held-out accuracy of a HOST model on synthetic captures, next to trivial baselines.

Each capture runs through the same sliding-window inference as production (into an in-memory
group), and its outputs are compared with the capture's ``gt/`` (depth at the network resolution):

* mask IoU: object class, and the mean of the left- and right-hand class IoUs (so a model that
  swaps left and right scores low), pixels pooled over all frames and views, at the capture's own
  resolution (labels nearest-upsampled);
* depth AbsRel: mean |d - d_gt| / d_gt over foreground pixels (hands and object), of the dense
  map; with stereo also the tracking input's object pixels: the share kept by the geometric filter
  and their median error, mm;
* object rotation error within a window: geodesic angle between the predicted and true
  R_{w->w+k} (k >= 1), degrees, mean and median; object translation error: ||t - t_gt||, mm, per window frame;
* hand MPJPE: the 21 keypoints of the window-averaged hand parameters vs ground truth, mm,
  in world (absolute) and after subtracting the wrist (root-relative), present hands only.

Baselines (no image evidence): identity rotation; the mean object translation of the training
captures; the mean training hand (shape, pose, translation per side); a constant depth (the
median foreground depth of the training captures).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
import zarr

from models.hand import hand_model
from models.host.checkpoint import load_checkpoint
from models.host.data import ground_truth_maps, resize_nearest
from storage.capture_store import Capture, CaptureStore
from tasks.host_inference import InferenceConfig, run_inference
from tasks.tracking_types import read_host_predictions

SIDES = ("left", "right")


@dataclass
class TrainingPrior:
    """What the baselines may know: statistics of the training captures' ground truth."""

    object_translation: np.ndarray  # [3]
    hand_betas: np.ndarray  # [2, 10]
    hand_pose: np.ndarray  # [2, 16, 3]
    hand_trans: np.ndarray  # [2, 3]
    depth: float

    @classmethod
    def from_captures(cls, captures: Sequence[Capture], depth_captures: int = 4) -> "TrainingPrior":
        trans, betas, pose, htrans, depths = [], [], [], [], []
        for i, cap in enumerate(captures):
            gt = cap.group["gt"]
            trans.append(np.asarray(gt["object_to_world"][:, :3, 3]))
            hands = gt["hands"]
            present = np.asarray(hands["present"][:])
            betas.append(np.asarray(hands["betas"][:]))
            p, t = np.asarray(hands["pose"][:]), np.asarray(hands["trans"][:])
            for h in range(2):
                pose.append((h, p[present[:, h], h]))
                htrans.append((h, t[present[:, h], h]))
            if i < depth_captures:
                d = cap.ground_truth_block("depth", 0, cap.n_frames)
                m = cap.ground_truth_block("masks", 0, cap.n_frames)
                depths.append(d[(m > 0) & (d > 0)])
        side_mean = lambda rows: np.stack([np.concatenate([r for h, r in rows if h == s]).mean(0)  # noqa: E731
                                           for s in range(2)])
        return cls(np.concatenate(trans).mean(0), np.mean(betas, axis=0), side_mean(pose), side_mean(htrans),
                   float(np.median(np.concatenate(depths))))


@dataclass
class CaptureMetrics:
    capture_id: str
    views: int
    values: dict[str, float] = field(default_factory=dict)
    baselines: dict[str, float] = field(default_factory=dict)


def _iou(pred: np.ndarray, gt: np.ndarray) -> float:
    union = np.logical_or(pred, gt).sum()
    return float(np.logical_and(pred, gt).sum() / union) if union else float("nan")


def _geodesic_deg(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Angle of A B^T in degrees, from the chordal distance (well conditioned near 0, unlike arccos)."""
    chord = np.linalg.norm(np.asarray(A) - np.asarray(B), axis=(-2, -1))
    return np.degrees(2.0 * np.arcsin(np.clip(chord / (2.0 * np.sqrt(2.0)), 0.0, 1.0)))


def _keypoints(side: str, betas: np.ndarray, pose: np.ndarray, trans: np.ndarray) -> np.ndarray:
    hand = hand_model(side)
    with torch.no_grad():
        out = hand(torch.as_tensor(betas, dtype=torch.float32), torch.as_tensor(pose, dtype=torch.float32),
                   torch.as_tensor(trans, dtype=torch.float32))
    return out.keypoints.double().numpy()


def evaluate_capture(model, capture: Capture, prior: TrainingPrior | None, views: Sequence[int] | None = None,
                     config: InferenceConfig = InferenceConfig(), device: str = "cpu") -> CaptureMetrics:
    """Run HOST on one capture (optionally a view subset) and score it against gt/ (baselines
    only with a ``prior``)."""
    config = dataclasses.replace(config, views=tuple(views) if views is not None else None)
    group = zarr.open_group(zarr.storage.MemoryStore(), mode="w", zarr_format=3)
    run_inference(capture, model, group, config, device=device)
    return score_host_outputs(group, capture, prior)


def score_host_outputs(group: zarr.Group, capture: Capture, prior: TrainingPrior | None = None) -> CaptureMetrics:
    """Score a ``host/`` group (tasks/host_inference.py's layout) against ``capture``'s gt/ (the
    capture HOST ran on, or a synthetic original with the same cameras and frames); baselines
    only with a ``prior``."""
    S = int(group["depth"].shape[-1])
    view_ids = list(group.attrs.get("view_ids", range(capture.n_views)))
    depth_maps, mask_maps = ground_truth_maps(capture, S, view_ids)  # [V, N, S, S]
    gt_masks, gt_depth = mask_maps.transpose(0, 1).numpy(), depth_maps.transpose(0, 1).numpy()
    labels = np.asarray(group["seg_prob"][:], np.float32).argmax(axis=2)  # [N, V, S, S]
    # With stereo, ``depth`` holds only the pixels several views agree on; the figure is of the dense map.
    depth = np.asarray(group["depth_dense" if "depth_dense" in group else "depth"][:])
    m = CaptureMetrics(capture.capture_id, len(view_ids))
    # Masks are scored at the capture's resolution (labels nearest-upsampled), where a user uses them.
    full, full_gt = labels, gt_masks
    if capture.height == capture.width:  # else (non-square frames) at the network resolution
        N, H = capture.n_frames, capture.height
        full_gt = np.stack([capture.ground_truth_block("masks", 0, N, [v])[:, 0] for v in view_ids], axis=1)
        full = resize_nearest(torch.from_numpy(labels.reshape(-1, S, S).astype(np.uint8)), H).numpy()
        full = full.reshape(full_gt.shape)
    m.values["object_iou"] = _iou(full == 3, full_gt == 3)
    m.values["hand_iou"] = float(np.nanmean([_iou(full == c, full_gt == c) for c in (1, 2)]))
    fg = (gt_masks > 0) & (gt_depth > 0)
    m.values["depth_absrel"] = float(np.mean(np.abs(depth[fg] - gt_depth[fg]) / gt_depth[fg]))
    if "depth_dense" in group:
        kept_depth = np.asarray(group["depth"][:])
        obj = (gt_masks == 3) & (gt_depth > 0)
        kept = obj & (kept_depth > 0)
        m.values["object_depth_kept"] = float(kept.sum() / max(obj.sum(), 1))
        if kept.any():
            m.values["object_depth_err_mm"] = 1000 * float(np.median(np.abs(kept_depth[kept] - gt_depth[kept])))
    if prior is not None:
        m.baselines["depth_absrel"] = float(np.mean(np.abs(prior.depth - gt_depth[fg]) / gt_depth[fg]))
    windows, _ = read_host_predictions(group, capture.capture_id)
    poses = np.asarray(capture.group["gt"]["object_to_world"][:], np.float64)
    rot_err, trans_err, base_trans = [], [], []
    for w, s in enumerate(windows.window_starts):
        for k in range(windows.window_size):
            f = int(s) + k
            true_rel = poses[f, :3, :3] @ poses[int(s), :3, :3].T
            if k > 0:
                rot_err.append(_geodesic_deg(windows.rotations[w, k], true_rel))
            trans_err.append(np.linalg.norm(windows.translations[w, k] - poses[f, :3, 3]))
            if prior is not None:
                base_trans.append(np.linalg.norm(prior.object_translation - poses[f, :3, 3]))
    base_rot = [_geodesic_deg(np.eye(3), poses[int(s) + k, :3, :3] @ poses[int(s), :3, :3].T)
                for s in windows.window_starts for k in range(1, windows.window_size)]
    m.values["rotation_err_deg"] = float(np.mean(rot_err))
    m.baselines["rotation_err_deg"] = float(np.mean(base_rot))
    m.values["rotation_err_deg_median"] = float(np.median(rot_err))
    m.baselines["rotation_err_deg_median"] = float(np.median(base_rot))
    m.values["translation_err_mm"] = 1000 * float(np.mean(trans_err))
    if prior is not None:
        m.baselines["translation_err_mm"] = 1000 * float(np.mean(base_trans))
    hands = capture.group["gt"]["hands"]
    present, betas = np.asarray(hands["present"][:], bool), np.asarray(hands["betas"][:])
    true_pose, true_trans = np.asarray(hands["pose"][:]), np.asarray(hands["trans"][:])
    pred_betas, pred_pose, pred_trans = (np.asarray(group[k][:]) for k in ("hand_betas", "hand_pose", "hand_trans"))
    errs = {"mpjpe_mm": [], "mpjpe_rr_mm": []}
    base = {"mpjpe_mm": [], "mpjpe_rr_mm": []}
    for h, side in enumerate(SIDES):
        sel = present[:, h]
        if not sel.any():
            continue
        n = int(sel.sum())
        true = _keypoints(side, np.repeat(betas[h][None], n, 0), true_pose[sel, h], true_trans[sel, h])
        pred = _keypoints(side, pred_betas[sel, h], pred_pose[sel, h], pred_trans[sel, h])
        pairs = [(errs, pred)]
        if prior is not None:
            pairs.append((base, _keypoints(side, np.repeat(prior.hand_betas[h][None], n, 0),
                                           np.repeat(prior.hand_pose[h][None], n, 0),
                                           np.repeat(prior.hand_trans[h][None], n, 0))))
        for out, p in pairs:
            out["mpjpe_mm"].append(np.linalg.norm(p - true, axis=-1).reshape(-1))
            rr = (p - p[:, :1]) - (true - true[:, :1])
            out["mpjpe_rr_mm"].append(np.linalg.norm(rr, axis=-1).reshape(-1))
    for key in errs:
        if errs[key]:
            m.values[key] = 1000 * float(np.mean(np.concatenate(errs[key])))
        if base[key]:
            m.baselines[key] = 1000 * float(np.mean(np.concatenate(base[key])))
    return m


AIMS = {"object_iou": (">=", 0.85), "hand_iou": (">=", 0.85), "depth_absrel": ("<=", 0.03),
        "rotation_err_deg": ("<=", 5.0), "rotation_err_deg_median": ("<=", 3.0), "translation_err_mm": ("<=", 10.0),
        "mpjpe_mm": ("<=", 15.0)}
LABELS = {"object_iou": "object mask IoU", "hand_iou": "hand mask IoU (left/right apart)", "depth_absrel": "depth AbsRel (fg)",
          "object_depth_kept": "object pixels with filtered depth (share)",
          "object_depth_err_mm": "their depth error, mm (median)",
          "rotation_err_deg": "object rotation err, deg (in window)",
          "rotation_err_deg_median": "object rotation err, deg (in window, median)", "translation_err_mm": "object translation err, mm",
          "mpjpe_mm": "hand MPJPE, mm (world)", "mpjpe_rr_mm": "hand MPJPE, mm (root-relative)"}


PROMOTION_FIGURES = {"object_iou": "higher", "hand_iou": "higher", "depth_absrel": "lower",
                     "rotation_err_deg_median": "lower", "mpjpe_mm": "lower"}
"""The held-out figures a retrained HOST must improve (and not worsen) to replace the champion."""


def promotion_verdict(champion: dict[str, float], candidate: dict[str, float], iou_margin: float = 0.01,
                      relative_margin: float = 0.02) -> tuple[bool, str]:
    """(promote?, reason) from two models' held-out figures (:data:`PROMOTION_FIGURES`).

    A figure counts as better (worse) when it moves the right (wrong) way by more than its margin:
    ``iou_margin`` absolute for IoUs, ``relative_margin`` of the champion's value for errors. The
    candidate is promoted when at least one figure is better and none is worse; a total loss that
    moves by 0.1 % says nothing, and a gain in one figure bought by a loss in another is no gain.
    """
    better, worse, parts = [], [], []
    for key, direction in PROMOTION_FIGURES.items():
        a, b = champion.get(key), candidate.get(key)
        if a is None or b is None or not (np.isfinite(a) and np.isfinite(b)):
            continue
        margin = iou_margin if key.endswith("_iou") else relative_margin * abs(a)
        gain = (b - a) if direction == "higher" else (a - b)
        verdict = "better" if gain > margin else "worse" if gain < -margin else "same"
        (better if verdict == "better" else worse if verdict == "worse" else []).append(key)
        parts.append(f"{key} {b:.4g} vs {a:.4g} ({verdict})")
    if not parts:
        return False, "no held-out figure could be compared"
    promote = bool(better) and not worse
    rule = f"margins: IoU {iou_margin:+.3f}, errors {relative_margin:.0%}"
    return promote, "; ".join(parts) + f" [{rule}]"


def summarise(results: Sequence[CaptureMetrics]) -> dict[str, dict[str, float]]:
    """Mean over captures of each metric and its baseline."""
    keys = [k for k in LABELS if any(k in r.values for r in results)]
    out = {}
    for k in keys:
        vals = [r.values[k] for r in results if k in r.values]
        bases = [r.baselines[k] for r in results if k in r.baselines]
        out[k] = {"model": float(np.nanmean(vals)), "baseline": float(np.mean(bases)) if bases else float("nan")}
    return out


def markdown_table(summary: dict[str, dict[str, float]]) -> str:
    lines = ["| metric | HOST tiny | trivial baseline | aim | met |", "|---|---|---|---|---|"]
    for k, row in summary.items():
        aim = AIMS.get(k)
        met = "-"
        if aim:
            op, bound = aim
            met = "yes" if (row["model"] >= bound if op == ">=" else row["model"] <= bound) else "no"
        base = "-" if np.isnan(row["baseline"]) else f"{row['baseline']:.3f}"
        lines.append(f"| {LABELS[k]} | {row['model']:.3f} | {base} | {f'{aim[0]} {aim[1]}' if aim else '-'} | {met} |")
    return "\n".join(lines)


def evaluate_model(model_path: Path, store: CaptureStore, eval_ids: Sequence[str], train_ids: Sequence[str],
                   views: Sequence[int] | None = None, device: str = "cpu") -> tuple[list[CaptureMetrics], dict]:
    model = load_checkpoint(model_path, device=device)
    prior = TrainingPrior.from_captures([store.open(c) for c in train_ids])
    results = [evaluate_capture(model, store.open(c), prior, views=views, device=device) for c in eval_ids]
    return results, summarise(results)


__all__ = ["TrainingPrior", "CaptureMetrics", "evaluate_capture", "evaluate_model", "summarise", "markdown_table",
           "AIMS", "score_host_outputs", "PROMOTION_FIGURES", "promotion_verdict"]
