"""The quality gate: decide whether a run's 4D assets are usable, and say why not.

``assess_run`` reads a run's committed ``hopg/`` and ``export/`` (and ``track/`` when the run has
one) and checks, in this order, so the first failure is the most basic one:

1. structure: the stages exist (a missing one is named with its recorded state and error), the
   ``export/`` was written by this run's HOPG job, frame counts agree with the capture;
2. finiteness: no NaN/inf in the key arrays (poses, hand parameters and vertices, mesh vertices,
   Gaussian fields); the failing array is named;
3. self-consistency, usable on real captures: held-out-view PSNR (recomputed here from the stored
   renders and the captured images), the object mesh's and the fitted hands' silhouettes vs HOST's
   masks (IoUs, with host/), hand-object penetration, temporal jitter of object poses and hands
   (recomputed from the arrays), ICP fitness and rejected frames (with ``track/``), a non-empty
   object mesh;
4. accuracy against ``gt/`` (synthetic captures only): object rotation/translation error, hand MPVPE,
   Surface Accuracy and held-out albedo PSNR, as recorded by the HOPG job (which knows the frames'
   gauge and the hand model the capture was rendered with).

Cheap, independent quantities are recomputed from the arrays; those that need the job's models
(penetration against the object mesh, posed GT hands, surface sampling) come from the job's
metrics. ``quality_stage`` commits the report as a small ``quality/`` stage and sets the run's
metrics (``quality.*``) and outcome.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
from dataclasses import asdict, dataclass, field
from typing import Any, Callable, Iterator, Literal

import cv2
import numpy as np
import zarr
from scipy.spatial.transform import Rotation

from storage.asset_store import AssetRun
from storage.cameras import pixel_rays
from storage.capture_store import Capture
from storage.settings import QualityThresholds
from tasks.tracking_types import EXPORT_STAGE, FLAG_REJECTED, HOST_STAGE, TRACK_STAGE

log = logging.getLogger(__name__)

HOPG_STAGE = "hopg"  # tasks.hopg.HOPG_STAGE; not imported so the gate never loads the fitting stack
QUALITY_STAGE = "quality"
REQUIRED_STAGES = (HOPG_STAGE, EXPORT_STAGE)
CheckKind = Literal["self", "gt"]
Comparison = Literal[">=", "<=", "=="]
_FAILED_OP = {">=": "<", "<=": ">", "==": "!="}


@dataclass(frozen=True)
class Check:
    """One test of the gate: ``value`` compared with ``threshold``; ``message`` says it in words."""

    name: str
    value: float
    threshold: float
    passed: bool
    kind: CheckKind
    comparison: Comparison = ">="
    message: str = ""

    def to_dict(self) -> dict[str, Any]:
        """JSON-able (NaN/inf become None)."""
        out = asdict(self)
        for key in ("value", "threshold"):
            out[key] = out[key] if math.isfinite(out[key]) else None
        return out


@dataclass
class QualityReport:
    """The gate's decision. ``reason`` is the first failing check's message (None on success);
    ``skipped`` names checks that could not apply to this run and why."""

    success: bool
    reason: str | None
    checks: list[Check]
    metrics: dict[str, float]
    skipped: dict[str, str] = field(default_factory=dict)

    @property
    def failed(self) -> list[Check]:
        return [c for c in self.checks if not c.passed]

    def to_attrs(self) -> dict[str, Any]:
        return {"success": self.success, "reason": self.reason, "checks": [c.to_dict() for c in self.checks],
                "skipped": dict(self.skipped),
                "metrics": {k: (v if math.isfinite(v) else None) for k, v in self.metrics.items()}}


# ---- check construction ---------------------------------------------------------------------------
def _fmt(x: float) -> str:
    if not math.isfinite(x):
        return str(x)
    if abs(x) >= 100:
        return f"{x:.0f}"
    return f"{x:.1f}" if abs(x) >= 10 else f"{x:.2f}"


def _fmt_count(x: float) -> str:
    return f"{x:.0f}"


def limit(name: str, label: str, value: float, threshold: float, comparison: Comparison, unit: str = "",
          kind: CheckKind = "self", fmt: Callable[[float], str] = _fmt) -> Check:
    """A check of a measured value against a limit; a non-finite value always fails."""
    value, threshold = float(value), float(threshold)
    ok = {">=": value >= threshold, "<=": value <= threshold, "==": value == threshold}[comparison]
    passed = bool(math.isfinite(value) and ok)
    if math.isfinite(value):
        op = comparison if passed else _FAILED_OP[comparison]
        message = f"{label} {fmt(value)}{unit} {op} {fmt(threshold)}{unit}"
    else:
        message = f"{label} is {value} (not a finite value; limit {comparison} {fmt(threshold)}{unit})"
    return Check(name, value, threshold, passed, kind, comparison, message)


def _fact(name: str, ok: bool, message: str, kind: CheckKind = "self") -> Check:
    """A yes/no check (a stage exists, frame counts agree)."""
    return Check(name, 1.0 if ok else 0.0, 1.0, bool(ok), kind, "==", message)


# ---- inputs ---------------------------------------------------------------------------------------
def input_frames(capture: Capture, views: list[int], start: int, n: int, size: tuple[int, int]) -> np.ndarray:
    """Captured frames [n, len(views), h, w, 3] uint8 as HOPG saw them: undistorted, then resized
    (area averaging) to ``size`` = (w, h), the fit resolution of its renders."""
    images = capture.chunk(start, n, views)
    cams = capture.cameras
    w, h = size
    out = np.empty(images.shape[:2] + (h, w, 3), np.uint8)
    for j, v in enumerate(views):
        dist = np.asarray(cams.dist[v], np.float64)
        for i in range(len(images)):
            im = images[i, j]
            if np.any(dist != 0):
                im = cv2.undistort(im, np.asarray(cams.K[v], np.float64), dist)
            if im.shape[:2] != (h, w):
                shrink = h < im.shape[0]
                im = cv2.resize(im, (w, h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
            out[i, j] = im
    return out


def job_metric(hopg: zarr.Group, run: AssetRun, name: str) -> float | None:
    """A metric of the committed HOPG job: its ``hopg/`` attrs first (tied to that commit), then the
    run's ``hopg.<name>`` metric; None when neither has it."""
    value = dict(hopg.attrs.get("metrics", {})).get(name)
    if value is None:
        value = run.attrs.get("metrics", {}).get(f"hopg.{name}")
    return None if value is None else float(value)


def world_pixel_rays(K: np.ndarray, dist: np.ndarray, world_to_cam: np.ndarray,
                     size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """The world-frame rays of one camera's pixel centres (``storage.cameras.pixel_rays``, through
    the lens distortion): origin [3] and unit directions [h * w, 3], row-major."""
    R, t = world_to_cam[:3, :3], world_to_cam[:3, 3]
    rays = pixel_rays(K, dist, *size) @ R  # R^T d, as rows
    return -R.T @ t, rays / np.linalg.norm(rays, axis=1, keepdims=True)


def covered(scene, origin: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Which rays from ``origin`` meet the open3d RaycastingScene's triangles. [len(directions)] bool"""
    import open3d as o3d

    rays = np.concatenate([np.broadcast_to(origin, directions.shape), directions], 1).astype(np.float32)
    return scene.test_occlusions(o3d.core.Tensor(rays)).numpy().astype(bool)


def _scene(*meshes: tuple[np.ndarray, np.ndarray]):
    """An open3d RaycastingScene of the given (vertices, faces) meshes."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    for vertices, faces in meshes:
        scene.add_triangles(o3d.core.Tensor(np.asarray(vertices, np.float32)), o3d.core.Tensor(np.asarray(faces, np.uint32)))
    return scene


def host_hand_pixels(host: zarr.Group, f: int) -> np.ndarray | None:
    """[V, h*w] bool: pixels of frame f that HOST calls a hand (left + right probability > 0.5);
    None when host/ has no class maps."""
    if "seg_prob" not in host:
        return None
    seg = np.asarray(host["seg_prob"][f, :, 1:3], np.float32)  # [V, 2, h, w]
    return (seg.sum(axis=1) > 0.5).reshape(seg.shape[0], -1)


def host_rays(host: zarr.Group, size: tuple[int, int]) -> list[tuple[np.ndarray, np.ndarray]]:
    """``world_pixel_rays`` of every view of host/'s cameras at ``size`` (w, h)."""
    K, dist, w2c = (np.asarray(host[k][:], np.float64) for k in ("K", "dist", "world_to_cam"))
    return [world_pixel_rays(K[v], dist[v], w2c[v], size) for v in range(len(K))]


def fitted_hands(hopg: zarr.Group) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per fitted hand: (vertices [F, V, 3], faces, present [F])."""
    return [(np.asarray(hopg[f"hands/{s}/vertices"][:], np.float64), np.asarray(hopg[f"hands/{s}/faces"][:], np.int64),
             np.asarray(hopg[f"hands/{s}/present"][:], bool)) for s in hand_sides(hopg)]


def hands_scene(hands: list[tuple[np.ndarray, np.ndarray, np.ndarray]], f: int):
    """A RaycastingScene of the hands present in frame f, or None when none is."""
    shown = [(v[f], faces) for v, faces, present in hands if f < len(present) and present[f]]
    return _scene(*shown) if shown else None


def object_mask_iou(hopg: zarr.Group, export: zarr.Group, host: zarr.Group) -> float | None:
    """IoU of the exported object mesh's silhouette, posed by HOPG's object poses, with HOST's object
    masks (probability > 0.5), in every view and frame, outside the hands: HOST's object mask stops
    where a hand is in front, the mesh's silhouette does not. A pixel is left out where HOST calls it
    hand (``seg_prob``: left + right > 0.5): the pixels its object mask gave to a hand. Only a host/
    without class maps falls back to the fitted hands' silhouettes, which are a poorer stand-in: on
    the journey capture, whose fitted hands are ~9 cm off, the GT mesh at GT poses scored 0.62
    against the GT masks with the fitted hands left out and 0.88 with HOST's hand pixels, and
    leaving out both lost the pixels the misplaced hands cover. Silhouettes are ray cast per pixel
    centre (open3d), the rays taken into the object's canonical frame so its scene is built once.
    Needs no ground truth, only the run's arrays: a misplaced object or a mesh that is not the
    object's shape shows as a low IoU. None without a mesh."""
    vertices = np.asarray(export["object_mesh/vertices"][:], np.float64)
    faces = np.asarray(export["object_mesh/faces"][:], np.int64)
    if len(vertices) == 0 or len(faces) == 0:
        return None
    poses = np.asarray(hopg["object_to_world"][:], np.float64)
    probs = host["object_mask_prob"]
    n_frames, n_views, h, w = probs.shape
    rays = host_rays(host, (w, h))
    obj = _scene((vertices, faces))
    hands = [] if "seg_prob" in host else fitted_hands(hopg)
    inter = union = 0
    for f in range(min(n_frames, len(poses))):
        R, t = poses[f, :3, :3], poses[f, :3, 3]
        masks = np.asarray(probs[f]).reshape(n_views, -1) > 0.5
        left_out = host_hand_pixels(host, f)
        if left_out is None and (scene := hands_scene(hands, f)) is not None:
            left_out = np.stack([covered(scene, origin, directions) for origin, directions in rays])
        for v, (origin, directions) in enumerate(rays):
            silhouette = covered(obj, R.T @ (origin - t), directions @ R)  # canonical frame: R^T (x - t)
            keep = ~left_out[v] if left_out is not None else np.ones_like(silhouette)
            inter += int((silhouette & masks[v] & keep).sum())
            union += int(((silhouette | masks[v]) & keep).sum())
    return inter / union if union else None


def hand_mask_iou(hopg: zarr.Group, host: zarr.Group, frame_stride: int = 2) -> float | None:
    """IoU of the fitted hands' silhouettes (both hands, where present) with the pixels HOST calls
    hand (``host_hand_pixels``), over every view and every ``frame_stride``-th frame. HOST's hand
    parameters can be far off while its hand masks are right, and a fit started from them stays off
    without the held-out PSNR or the jitter noticing; the masks notice. None without HOST's class
    maps or without a fitted hand."""
    if "seg_prob" not in host:
        return None
    hands = fitted_hands(hopg)
    n_frames, _, _, h, w = host["seg_prob"].shape
    rays = host_rays(host, (w, h))
    inter = union = 0
    for f in range(0, n_frames, frame_stride):
        scene = hands_scene(hands, f)
        if scene is None:
            continue
        seen = host_hand_pixels(host, f)
        for v, (origin, directions) in enumerate(rays):
            fitted = covered(scene, origin, directions)
            inter += int((fitted & seen[v]).sum())
            union += int((fitted | seen[v]).sum())
    return inter / union if union else None


def hand_sides(group: zarr.Group, key: str = "hands") -> list[str]:
    return sorted(group[key].group_keys()) if key in group else []


# ---- 1. structure ---------------------------------------------------------------------------------
def structure_checks(run: AssetRun, capture: Capture) -> list[Check]:
    """Required stages committed, export/ from this HOPG job, frame counts equal to the capture's."""
    checks = []
    errors = dict(run.attrs.get("stage_errors", {}))
    for stage in REQUIRED_STAGES:
        ok = run.has_stage(stage)
        state = run.stage_states.get(stage, "never run")
        detail = f"state: {state}" + (f"; error: {errors[stage]}" if stage in errors and state == "failed" else "")
        checks.append(_fact(f"stage.{stage}", ok, f"stage {stage}/ " + ("committed" if ok else
                                                                        f"has no committed output ({detail})")))
    if not all(c.passed for c in checks):
        return checks
    hopg, export = run.read_stage(HOPG_STAGE), run.read_stage(EXPORT_STAGE)
    same = export.attrs.get("config_hash") == hopg.attrs.get("config_hash")
    checks.append(_fact("stage.export_from_hopg", same,
                        "export/ was written by this run's HOPG job" if same else
                        f"export/ was not written by this run's HOPG job (config hash "
                        f"{export.attrs.get('config_hash')} != hopg/ {hopg.attrs.get('config_hash')}): "
                        "a stale export (e.g. the tracking stage's); rerun hopg"))
    frames = int(hopg["object_to_world"].shape[0])
    checks.append(Check("frames", float(frames), float(capture.n_frames), frames == capture.n_frames, "self", "==",
                        f"hopg/object_to_world has {frames} frames, capture {capture.capture_id!r} has "
                        f"{capture.n_frames}"))
    return checks


# ---- 2. finiteness --------------------------------------------------------------------------------
def key_arrays(hopg: zarr.Group, export: zarr.Group, track: zarr.Group | None) -> Iterator[tuple[str, np.ndarray]]:
    """(name, values) of the poses, hand parameters/vertices and mesh vertices a consumer of the
    assets relies on. Hand arrays are taken at the frames where the hand is present (absent frames
    carry no meaning)."""
    yield "hopg/object_to_world", hopg["object_to_world"][:]
    for side in hand_sides(hopg):
        h = hopg[f"hands/{side}"]
        present = np.asarray(h["present"][:], bool)
        for key in ("pose", "transl", "vertices"):
            yield f"hopg/hands/{side}/{key}", h[key][:][present]
        yield f"hopg/hands/{side}/betas", h["betas"][:]
    yield "export/object_mesh/vertices", export["object_mesh/vertices"][:]
    for side in hand_sides(export, "hand_meshes"):
        present = np.asarray(hopg[f"hands/{side}/present"][:], bool) if f"hands/{side}" in hopg else slice(None)
        yield f"export/hand_meshes/{side}/vertices", export[f"hand_meshes/{side}/vertices"][:][present]
    if track is not None:
        yield "track/object_to_world", track["object_to_world"][:]


def _non_finite(values: np.ndarray) -> int:
    return int(values.size - np.count_nonzero(np.isfinite(values)))


def finite_checks(arrays: Iterator[tuple[str, np.ndarray]]) -> list[Check]:
    """One check per key array: the count of NaN/inf values must be zero."""
    checks = []
    for name, values in arrays:
        bad = _non_finite(values)
        message = (f"{name} is finite" if bad == 0 else
                   f"{name} has {bad} non-finite values (NaN/inf) of {values.size}")
        checks.append(Check(f"finite.{name}", float(bad), 0.0, bad == 0, "self", "<=", message))
    return checks


def field_finite_checks(hopg: zarr.Group) -> list[Check]:
    """One check per Gaussian field (object, hands, background), naming its non-finite arrays."""
    checks = []
    fields = hopg["fields"] if "fields" in hopg else None
    for name in sorted(fields.group_keys()) if fields is not None else []:
        bad = {key: _non_finite(arr[:]) for key, arr in sorted(fields[name].arrays())
               if np.issubdtype(arr.dtype, np.floating)}
        bad = {k: n for k, n in bad.items() if n}
        total = sum(bad.values())
        where = f"hopg/fields/{name}"
        message = (f"{where} is finite" if not bad else f"{where} has {total} non-finite values (NaN/inf) in "
                   + ", ".join(f"{where}/{k} ({n})" for k, n in bad.items()))
        checks.append(Check(f"finite.{where}", float(total), 0.0, not bad, "self", "<=", message))
    return checks


# ---- 3. self-consistency --------------------------------------------------------------------------
def heldout_psnr_db(hopg: zarr.Group, capture: Capture, chunk: int = 8) -> float | None:
    """PSNR (dB) of the stored held-out renders vs the captured images of those views, over all
    frames; None without held-out views."""
    renders = hopg["heldout_renders"]
    views = [int(v) for v in renders.attrs.get("views", [])]
    if not views or renders.shape[1] == 0:
        return None
    F, _, h, w, _ = renders.shape
    sse, count = 0.0, 0
    for start in range(0, F, chunk):
        n = min(chunk, F - start)
        pred = renders[start:start + n].astype(np.float64)
        target = input_frames(capture, views, start, n, (w, h)).astype(np.float64)
        sse += float((((pred - target) / 255.0) ** 2).sum())
        count += pred.size
    return float(-10 * np.log10(max(sse / count, 1e-12)))


def object_jitter(poses: np.ndarray) -> tuple[float, float]:
    """Mean |second difference| per frame of the translation (mm) and of the rotation (deg,
    the change of the frame-to-frame rotation vector); zero below three frames."""
    if len(poses) < 3:
        return 0.0, 0.0
    if not np.isfinite(poses).all():
        return math.nan, math.nan
    mm = 1000 * np.linalg.norm(np.diff(poses[:, :3, 3], 2, axis=0), axis=1).mean()
    steps = Rotation.from_matrix(poses[1:, :3, :3] @ np.swapaxes(poses[:-1, :3, :3], 1, 2)).as_rotvec()
    deg = np.degrees(np.linalg.norm(np.diff(steps, axis=0), axis=1).mean())
    return float(mm), float(deg)


def hand_jitter(hopg: zarr.Group) -> dict[str, float]:
    """Per side: mean |second difference| of the hand vertices (mm) over frame triples where the
    hand is present in all three (entering or leaving is not jitter)."""
    out = {}
    for side in hand_sides(hopg):
        v = np.asarray(hopg[f"hands/{side}/vertices"][:], np.float64)
        present = np.asarray(hopg[f"hands/{side}/present"][:], bool)
        if len(v) < 3:
            continue
        triple = present[:-2] & present[1:-1] & present[2:]
        if triple.any():
            out[side] = float(1000 * np.linalg.norm(np.diff(v, 2, axis=0), axis=-1).mean(-1)[triple].mean())
    return out


def self_checks(run: AssetRun, capture: Capture, hopg: zarr.Group, export: zarr.Group, track: zarr.Group | None,
                t: QualityThresholds, skipped: dict[str, str]) -> list[Check]:
    checks = []
    psnr = heldout_psnr_db(hopg, capture)
    if psnr is None:
        skipped["heldout_psnr_db"] = "the HOPG job held out no views"
    else:
        checks.append(limit("heldout_psnr_db", "held-out PSNR", psnr, t.min_heldout_psnr_db, ">=", " dB"))
    host = run.read_stage(HOST_STAGE) if run.has_stage(HOST_STAGE) else None
    iou = object_mask_iou(hopg, export, host) if host is not None else None
    if iou is None:
        skipped["mask_iou"] = "no host/ masks or no object mesh in the run"
    else:
        checks.append(limit("mask_iou", "object silhouette vs HOST mask IoU", iou, t.min_mask_iou, ">="))
    hand_iou = hand_mask_iou(hopg, host) if host is not None else None
    if hand_iou is None:
        skipped["hand_mask_iou"] = "no HOST class maps or no fitted hand in the run"
    else:
        checks.append(limit("hand_mask_iou", "hand silhouettes vs HOST hand mask IoU", hand_iou,
                            t.min_hand_mask_iou, ">="))
    penetration = job_metric(hopg, run, "max_penetration_mm")
    if penetration is None:
        skipped["max_penetration_mm"] = "no hands or no closed object mesh in the HOPG job"
    else:
        checks.append(limit("max_penetration_mm", "max hand-object penetration", penetration,
                            t.max_penetration_mm, "<=", " mm"))
    mm, deg = object_jitter(np.asarray(hopg["object_to_world"][:], np.float64))
    checks.append(limit("object_jitter_mm", "object translation jitter", mm, t.max_object_jitter_mm, "<=", " mm"))
    checks.append(limit("object_jitter_deg", "object rotation jitter", deg, t.max_object_jitter_deg, "<=", " deg"))
    jitter = hand_jitter(hopg)
    if jitter:
        side = max(jitter, key=jitter.get)
        checks.append(limit("hand_jitter_mm", f"hand jitter ({side})", jitter[side], t.max_hand_jitter_mm, "<=", " mm"))
    else:
        skipped["hand_jitter_mm"] = "no hand present in three consecutive frames"
    n_vertices = int(export["object_mesh/vertices"].shape[0])
    mesh = limit("object_mesh_vertices", "object mesh vertices", n_vertices, t.min_object_mesh_vertices, ">=",
                 fmt=_fmt_count)
    if not mesh.passed and "empty_reason" in export["object_mesh"].attrs:
        mesh = Check(**{**asdict(mesh), "message": f"{mesh.message} ({export['object_mesh'].attrs['empty_reason']})"})
    checks.append(mesh)
    if track is None:
        skipped["icp_fitness_median"] = skipped["icp_rejected_fraction"] = \
            f"no track/ stage (HOPG inputs: {hopg.attrs.get('source', 'unknown')})"
    else:
        fitness = np.asarray(track["icp_fitness"][:], np.float64)
        median = float(np.nanmedian(fitness)) if np.isfinite(fitness).any() else math.nan
        checks.append(limit("icp_fitness_median", "median ICP fitness", median, t.min_icp_fitness_median, ">="))
        flags = np.asarray(track["flags"][:])
        rejected = float(np.mean((flags & FLAG_REJECTED) != 0)) if len(flags) else math.nan
        checks.append(limit("icp_rejected_fraction", "ICP rejected-frame fraction", rejected,
                            t.max_icp_rejected_fraction, "<="))
    return checks


# ---- 4. ground truth ------------------------------------------------------------------------------
GT_CHECKS = (  # (check name, job metric, label, threshold field, comparison, unit, required)
    ("object_rotation_err_deg", "object_rotation_err_deg_after", "object rotation error vs gt",
     "max_object_rotation_err_deg", "<=", " deg", True),
    ("object_translation_err_mm", "object_translation_err_mm_after", "object translation error vs gt",
     "max_object_translation_err_mm", "<=", " mm", True),
    ("hand_mpvpe_mm", "hand_mpvpe_mm_after", "hand MPVPE vs gt", "max_hand_mpvpe_mm", "<=", " mm", False),
    ("surface_accuracy_mm", "surface_accuracy_mm_median", "surface accuracy (median) vs gt",
     "max_surface_accuracy_mm", "<=", " mm", False),
    ("albedo_psnr_db", "object_albedo_psnr_db", "held-out albedo PSNR vs gt", "min_albedo_psnr_db", ">=", " dB",
     False),
)


def gt_checks(run: AssetRun, hopg: zarr.Group, t: QualityThresholds, skipped: dict[str, str]) -> list[Check]:
    """Accuracy checks from the job's GT metrics. The object errors are always computed by the job on
    a capture with gt/, so their absence fails; the others depend on hands, mesh and resolution."""
    checks = []
    for name, metric, label, threshold, comparison, unit, required in GT_CHECKS:
        value = job_metric(hopg, run, metric)
        if value is None and not required:
            skipped[name] = f"the HOPG job recorded no hopg.{metric}"
            continue
        check = limit(name, label, math.nan if value is None else value, getattr(t, threshold), comparison, unit, "gt")
        if value is None:
            check = Check(**{**asdict(check), "message": f"{label}: hopg.{metric} was not recorded by the HOPG job"})
        checks.append(check)
    return checks


# ---- the gate -------------------------------------------------------------------------------------
def assess_run(run: AssetRun, capture: Capture, thresholds: QualityThresholds | None = None) -> QualityReport:
    """Check a run's assets (module docstring); never raises for a bad run, only reports it."""
    if run.capture_id != capture.capture_id:
        raise ValueError(f"run {run.run_id!r} is of capture {run.capture_id!r}, not {capture.capture_id!r}")
    t = thresholds or QualityThresholds()
    skipped: dict[str, str] = {}
    checks = structure_checks(run, capture)
    if all(c.passed for c in checks):
        hopg, export = run.read_stage(HOPG_STAGE), run.read_stage(EXPORT_STAGE)
        track = run.read_stage(TRACK_STAGE) if run.has_stage(TRACK_STAGE) else None
        checks += finite_checks(key_arrays(hopg, export, track)) + field_finite_checks(hopg)
        checks += self_checks(run, capture, hopg, export, track, t, skipped)
        if capture.has_ground_truth:
            checks += gt_checks(run, hopg, t, skipped)
        else:
            skipped["gt"] = "the capture has no gt/"
    return _report(checks, skipped)


def _report(checks: list[Check], skipped: dict[str, str]) -> QualityReport:
    failed = [c for c in checks if not c.passed]
    metrics = {f"quality.{c.name}": c.value for c in checks
               if not c.name.startswith(("stage.", "finite.")) and c.name != "frames"}
    metrics["quality.non_finite_values"] = float(sum(c.value for c in checks if c.name.startswith("finite.")))
    metrics["quality.failed_checks"] = float(len(failed))
    metrics["quality.success"] = 0.0 if failed else 1.0
    report = QualityReport(not failed, failed[0].message if failed else None, checks, metrics, skipped)
    log.debug("quality: %s", report.reason or "passed")
    return report


def thresholds_hash(thresholds: QualityThresholds, run: AssetRun) -> str:
    """The quality stage's config hash: thresholds plus the config of the hopg/ it judged."""
    hopg_hash = run.read_stage(HOPG_STAGE).attrs.get("config_hash") if run.has_stage(HOPG_STAGE) else None
    blob = json.dumps([thresholds.model_dump(), hopg_hash], sort_keys=True)
    return "blake2b:" + hashlib.blake2b(blob.encode(), digest_size=16).hexdigest()


def quality_stage(run: AssetRun, capture: Capture, thresholds: QualityThresholds | None = None) -> dict[str, Any]:
    """Assess, commit ``quality/`` (attrs only), record ``quality.*`` metrics and the run's outcome.

    Returns a summary: ids, success, reason, failed check names and the metrics."""
    t = thresholds or QualityThresholds()
    report = assess_run(run, capture, t)
    with run.write_stage(QUALITY_STAGE, config_hash=thresholds_hash(t, run)) as group:
        group.attrs.update({**report.to_attrs(), "thresholds": t.model_dump()})
    run.set_metrics({k: v for k, v in report.metrics.items() if math.isfinite(v)})
    run.set_outcome(report.success, report.reason)
    return {"capture_id": run.capture_id, "run_id": run.run_id, "success": report.success, "reason": report.reason,
            "failed_checks": [c.name for c in report.failed], "skipped": sorted(report.skipped),
            **report.metrics}


__all__ = ["Check", "QualityReport", "QUALITY_STAGE", "assess_run", "quality_stage", "input_frames",
           "heldout_psnr_db", "object_jitter", "hand_jitter"]
