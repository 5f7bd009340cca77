"""Pseudo ground truth from successful HOPG runs: the labels HOST is fine-tuned on.

For a run whose quality gate passed, the fitted scene is restored from ``hopg/fields`` and rendered
in every view and frame (at the job's resolution): class masks from the per-label alpha (pixels
whose foreground alpha is ambiguous are left unlabelled, 255, and get no depth), the median depth
of the hands and object, the refined object poses and hand parameters. Frames whose render does
not reproduce the captured images (PSNR over all views, background included, below
``min_frame_psnr_db``) are dropped by ``frame_valid``; HOST's training windows never span them.

The labels go to the run's ``pseudo/`` stage in the layout of a synthetic capture's ``gt/``, so
:meth:`models.host.data.CaptureTensors.load` reads either. Points follow from depth and cameras.
"""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import zarr

from models.hopg.fields import BACKGROUND_LABEL
from models.hopg.fit import SceneFit
from models.hopg.losses import psnr
from models.hopg.scene import render_frame
from models.host.network import HAND_ORDER
from storage.asset_store import AssetRun, AssetStore
from storage.capture_store import Capture
from storage.manifest import Manifest
from storage.settings import Settings
from tasks.hopg import HOPG_STAGE, HopgProfile, build_fit
from tasks.hopg_inputs import GtNoise, HopgInputs, inputs_from_gt_noise, inputs_from_run
from tasks.tracking_types import HOST_STAGE, TRACK_STAGE

log = logging.getLogger(__name__)

PSEUDO_STAGE = "pseudo"
UNLABELLED = 255
"""Mask value HOST's mask loss ignores."""


class PseudoLabelError(ValueError):
    """A run that cannot give pseudo-labels; the message names the capture, the run and why."""


@dataclass(frozen=True)
class PseudoLabelConfig:
    """How labels are rendered and which frames are kept."""

    min_frame_psnr_db: float = 22.0
    """A frame is kept when its render (all views, background included) reaches this PSNR against
    the captured images. Successful cpu-profile runs render held-out views at 24-26 dB."""
    foreground_alpha: float = 0.5
    """A pixel belongs to a hand or the object where their rendered alpha exceeds this."""
    uncertain_band: float = 0.25
    """Pixels with foreground alpha within this of ``foreground_alpha`` are left unlabelled."""

    def config_hash(self) -> str:
        blob = json.dumps(asdict(self), sort_keys=True)
        return "blake2b:" + hashlib.blake2b(blob.encode(), digest_size=16).hexdigest()


@dataclass
class PseudoLabels:
    """Rendered labels of one run, in ``gt/`` layout: masks/depth [V, F, H, W]; object_to_world
    [F, 4, 4]; hand betas [2, 10], pose [F, 2, 16, 3], trans [F, 2, 3], present [F, 2] (HOST's
    hand order); frame_psnr_db / frame_valid [F]."""

    masks: np.ndarray
    depth: np.ndarray
    object_to_world: np.ndarray
    hand_betas: np.ndarray
    hand_pose: np.ndarray
    hand_trans: np.ndarray
    hand_present: np.ndarray
    frame_psnr_db: np.ndarray
    frame_valid: np.ndarray


# ---- restoring a fit --------------------------------------------------------------------------
def _job_inputs(capture: Capture, run: AssetRun, hopg: zarr.Group, prof: HopgProfile) -> HopgInputs:
    """The job's inputs, rebuilt as the job built them (same source, resolution and views)."""
    source = hopg.attrs.get("source")
    where = f"capture {capture.capture_id!r} run {run.run_id!r}"
    if source == "track":
        if not run.has_stage(TRACK_STAGE):
            raise PseudoLabelError(f"{where}: hopg/ came from track/, which this run no longer has")
        host = run.read_stage(HOST_STAGE) if run.has_stage(HOST_STAGE) else None
        return inputs_from_run(capture, run.read_stage(TRACK_STAGE), host, where, prof.max_size)
    if source == "gt_noise":
        noise = GtNoise(**run.attrs.get("noise", {}))
        return inputs_from_gt_noise(capture, noise, prof.max_size, list(hopg.attrs["train_views"]))
    raise PseudoLabelError(f"{where}: hopg/ has an unknown input source {source!r}")


def restore_fit(capture: Capture, run: AssetRun, cache_dir: Path | None = None,
                device: str = "cpu") -> SceneFit:
    """The run's fitted scene (object, hands, background, appearance) from ``hopg/fields``."""
    where = f"capture {capture.capture_id!r} run {run.run_id!r}"
    if not run.has_stage(HOPG_STAGE):
        raise PseudoLabelError(f"{where}: no committed hopg/ stage")
    hopg = run.read_stage(HOPG_STAGE)
    prof = HopgProfile(**hopg.attrs["profile"])
    inputs = _job_inputs(capture, run, hopg, prof)
    fit = build_fit(inputs, prof, int(hopg.attrs["seed"]), None, hopg.attrs.get("appearance", "decomposed"),
                    False, list(hopg.attrs["train_views"]), device, cache_dir, hopg.attrs.get("arap", "tet"))
    fields = {name: {key: torch.as_tensor(np.asarray(array[...]), device=fit.device)
                     for key, array in group.arrays()}
              for name, group in hopg["fields"].groups()}
    try:
        fit.load_fields(fields)
    except (KeyError, RuntimeError) as exc:
        raise PseudoLabelError(f"{where}: hopg/fields do not fit the job's scene: {exc}") from exc
    return fit


# ---- rendering labels ---------------------------------------------------------------------------
@torch.no_grad()
def render_pseudo_labels(fit: SceneFit, config: PseudoLabelConfig = PseudoLabelConfig()) -> PseudoLabels:
    """Masks, depth and the per-frame photometric check of every view and frame of ``fit``."""
    F, V, H, W = fit.n_frames, len(fit.K), fit.height, fit.width
    masks = np.zeros((V, F, H, W), np.uint8)
    depth = np.zeros((V, F, H, W), np.float32)
    frame_psnr = np.zeros(F, np.float64)
    lo, hi = config.foreground_alpha - config.uncertain_band, config.foreground_alpha + config.uncertain_band
    backend = fit.config.backend
    for f in range(F):
        sides = fit.sides_in(f)
        fg = render_frame(fit.obj, None, f, fit.w2c, fit.K, W, H, backend, hands=fit.hands, hand_sides=sides,
                          antialias=fit.config.antialias).output
        alpha = fg.alpha
        label = fg.label_alpha[..., BACKGROUND_LABEL + 1:].argmax(-1) + BACKGROUND_LABEL + 1
        cls = torch.where(alpha > config.foreground_alpha, label, torch.zeros_like(label))
        uncertain = (alpha > lo) & (alpha < hi)
        cls = torch.where(uncertain, torch.full_like(cls, UNLABELLED), cls)
        d = torch.where(alpha >= hi, fg.median_depth, torch.zeros_like(fg.median_depth))
        masks[:, f] = cls.to(torch.uint8).cpu().numpy()
        depth[:, f] = d.float().cpu().numpy()
        full = render_frame(fit.obj, fit.background, f, fit.w2c, fit.K, W, H, backend, hands=fit.hands,
                            hand_sides=sides, antialias=fit.config.antialias, sun=fit.sun)
        frame_psnr[f] = psnr(full.image.clamp(0, 1), fit.target[f])
    betas = np.zeros((2, 10), np.float32)
    pose = np.zeros((F, 2, 16, 3), np.float32)
    trans = np.zeros((F, 2, 3), np.float32)
    present = np.zeros((F, 2), bool)
    if fit.hands is not None:
        for side, params in fit.hands.parameters_per_frame().items():
            h = HAND_ORDER.index(side)
            betas[h], pose[:, h], trans[:, h] = params.betas, params.pose, params.transl
            present[:, h] = fit.hand_present[side]
    poses = fit.obj.poses().double().cpu().numpy()
    return PseudoLabels(masks, depth, poses, betas, pose, trans, present, frame_psnr,
                        frame_psnr >= config.min_frame_psnr_db)


def write_labels(group: zarr.Group, labels: PseudoLabels) -> None:
    """``labels`` into ``group`` in ``gt/`` layout (maps chunked one image per chunk)."""
    V, F, H, W = labels.masks.shape
    group.create_array("masks", data=labels.masks, chunks=(1, 1, H, W))
    group.create_array("depth", data=labels.depth, chunks=(1, 1, H, W))
    group.create_array("object_to_world", data=labels.object_to_world)
    hands = group.create_group("hands")
    for name, value in (("betas", labels.hand_betas), ("pose", labels.hand_pose), ("trans", labels.hand_trans),
                        ("present", labels.hand_present)):
        hands.create_array(name, data=value)
    group.create_array("frame_psnr_db", data=labels.frame_psnr_db)
    group.create_array("frame_valid", data=labels.frame_valid)


def read_labels(group: zarr.Group) -> PseudoLabels:
    """The arrays :func:`write_labels` wrote (a committed ``pseudo/`` group)."""
    hands = group["hands"]
    return PseudoLabels(np.asarray(group["masks"][...]), np.asarray(group["depth"][...]),
                        np.asarray(group["object_to_world"][...]), np.asarray(hands["betas"][...]),
                        np.asarray(hands["pose"][...]), np.asarray(hands["trans"][...]),
                        np.asarray(hands["present"][...]), np.asarray(group["frame_psnr_db"][...]),
                        np.asarray(group["frame_valid"][...]))


def make_pseudo_labels(capture: Capture, run: AssetRun, config: PseudoLabelConfig = PseudoLabelConfig(),
                       cache_dir: Path | None = None, device: str = "cpu", force: bool = False) -> dict[str, Any]:
    """Render and commit ``pseudo/`` for one successful run (skipped when it exists for this config)."""
    where = f"capture {capture.capture_id!r} run {run.run_id!r}"
    if not run.attrs.get("success"):
        raise PseudoLabelError(f"{where}: the run did not pass the quality gate "
                               f"({run.attrs.get('failure_reason') or 'no outcome recorded'})")
    key = _labels_key(run, config)
    if not force and run.has_stage(PSEUDO_STAGE) and run.read_stage(PSEUDO_STAGE).attrs.get("config_hash") == key:
        return {"capture_id": capture.capture_id, "run_id": run.run_id, "skipped": True,
                **run.read_stage(PSEUDO_STAGE).attrs["summary"]}
    fit = restore_fit(capture, run, cache_dir, device)
    labels = render_pseudo_labels(fit, config)
    kept = int(labels.frame_valid.sum())
    summary = {"frames": int(len(labels.frame_valid)), "frames_kept": kept,
               "median_frame_psnr_db": float(np.median(labels.frame_psnr_db)),
               "unlabelled_fraction": float((labels.masks == UNLABELLED).mean()),
               "resolution": [int(fit.height), int(fit.width)]}
    if capture.has_ground_truth:
        summary.update(label_accuracy(capture, labels))
    with run.write_stage(PSEUDO_STAGE, config_hash=key) as group:
        write_labels(group, labels)
        group.attrs.update({"config": asdict(config), "summary": summary,
                            "hopg_config_hash": run.read_stage(HOPG_STAGE).attrs.get("config_hash")})
    log.info("%s: pseudo-labels, %d of %d frames kept", where, kept, len(labels.frame_valid))
    return {"capture_id": capture.capture_id, "run_id": run.run_id, "skipped": False, **summary}


def _labels_key(run: AssetRun, config: PseudoLabelConfig) -> str:
    """Labels are redone when the config or the HOPG result they come from changes."""
    hopg_hash = run.read_stage(HOPG_STAGE).attrs.get("config_hash") if run.has_stage(HOPG_STAGE) else None
    blob = json.dumps([config.config_hash(), hopg_hash], sort_keys=True)
    return "blake2b:" + hashlib.blake2b(blob.encode(), digest_size=16).hexdigest()


def label_accuracy(capture: Capture, labels: PseudoLabels) -> dict[str, float]:
    """How close the labels are to a synthetic capture's gt/ (kept frames, labels' resolution):
    class-mask accuracy over labelled pixels, object and hand IoU, depth AbsRel on foreground."""
    from models.host.data import resize_depth, resize_nearest

    V, F, H, W = labels.masks.shape
    keep = labels.frame_valid
    if not keep.any():
        return {}
    gt = capture.group["gt"]
    gt_masks = np.stack([resize_nearest(torch.from_numpy(np.asarray(gt["masks"][v], np.uint8)), H).numpy()
                         for v in range(V)])[:, keep] if H == W else None
    if gt_masks is None:
        return {}
    gt_depth = np.stack([resize_depth(torch.from_numpy(np.asarray(gt["depth"][v], np.float32)), H).numpy()
                         for v in range(V)])[:, keep]
    masks, depth = labels.masks[:, keep], labels.depth[:, keep]
    labelled = masks != UNLABELLED
    out = {"label_pixel_accuracy": float((masks[labelled] == gt_masks[labelled]).mean())}
    for name, classes in (("object", (3,)), ("hand", (1, 2))):
        p, g = np.isin(masks, classes) & labelled, np.isin(gt_masks, classes) & labelled
        union = (p | g).sum()
        out[f"label_{name}_iou"] = float((p & g).sum() / union) if union else float("nan")
    both = (depth > 0) & (gt_depth > 0)
    out["label_depth_absrel"] = float(np.mean(np.abs(depth[both] - gt_depth[both]) / gt_depth[both])) if both.any() else float("nan")
    return out


# ---- which runs ---------------------------------------------------------------------------------
def successful_runs(settings: Settings) -> list[tuple[str, str]]:
    """(capture_id, run_id) of the newest successful run with a committed hopg/ of each capture."""
    assets = AssetStore(settings.assets_dir)
    newest: dict[str, tuple[str, str]] = {}
    for row in sorted(Manifest(settings.manifest_dir).rows(), key=lambda r: str(r.get("updated_at") or "")):
        cid, rid = row["capture_id"], row["run_id"]
        if not rid or not row.get("success"):
            continue
        path = assets.path(cid, rid)
        if path.exists() and assets.open_run(cid, rid, mode="r").has_stage(HOPG_STAGE):
            newest[cid] = (cid, rid)
    return [newest[c] for c in sorted(newest)]


def read_pseudo_labels(run: AssetRun) -> zarr.Group:
    """The committed ``pseudo/`` group (for CaptureTensors.load(capture, size, labels=...))."""
    if not run.has_stage(PSEUDO_STAGE):
        raise PseudoLabelError(f"capture {run.capture_id!r} run {run.run_id!r}: no committed pseudo/ stage")
    return run.read_stage(PSEUDO_STAGE)


def corrupt_labels(labels: PseudoLabels, seed: int = 0) -> PseudoLabels:
    """Deliberately wrong labels (a test of the promotion gate): classes permuted, depth scaled by
    a random factor per frame, object poses and hand translations scrambled."""
    rng = np.random.default_rng(seed)
    masks = labels.masks.copy()
    labelled = masks != UNLABELLED
    masks[labelled] = np.array([3, 0, 3, 1], np.uint8)[masks[labelled]]
    F = labels.depth.shape[1]
    depth = labels.depth * rng.uniform(1.5, 3.0, (1, F, 1, 1)).astype(np.float32)
    poses = labels.object_to_world.copy()
    poses[:, :3, 3] += rng.normal(0, 0.1, (F, 3))
    poses[:, :3, :3] = poses[rng.permutation(F), :3, :3]
    trans = labels.hand_trans + rng.normal(0, 0.1, labels.hand_trans.shape).astype(np.float32)
    return replace(labels, masks=masks, depth=depth, object_to_world=poses, hand_trans=trans)


__all__ = ["PSEUDO_STAGE", "UNLABELLED", "PseudoLabelConfig", "PseudoLabels", "PseudoLabelError", "restore_fit",
           "render_pseudo_labels", "write_labels", "read_labels", "make_pseudo_labels", "label_accuracy", "successful_runs",
           "read_pseudo_labels", "corrupt_labels"]
