"""The HOPG stage: one per-sequence job that fits object, hands and background as 2D Gaussians.

``run_hopg`` reads the capture's frames and, either the tracking stage's ``track/`` and HOST's
``host/`` of the latest run that has them (production), or ground truth perturbed by a
:class:`~tasks.hopg_inputs.GtNoise` (synthetic captures, for the acceptance figures). It fits the
scene (:class:`models.hopg.fit.SceneFit`) with a profile's schedule, checkpointing every
``checkpoint_every`` steps so a killed job resumes where it stopped, and commits:

* ``hopg/``: refined object poses, hand parameters and posed hand vertices per frame, the
  Gaussian fields (object canonical, hands anchored, background) and the light, held-out-view
  renders, metrics, collision-phase summaries;
* ``export/``: the object mesh by TSDF fusion of HOPG's rendered object depth (the tracking
  stage's TSDF code), hand meshes per frame, and the files (object mesh PLY, object Gaussians PLY).

Deterministic for a seed (fields, batches, views); CPU by default, CUDA when asked.
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import trimesh

from models.hand import hand_model
from models.hand.collision import ReferenceSurface
from models.hopg.evaluate import error_by_region
from models.hopg.fields import OBJECT_LABEL
from models.hopg.fit import STATE_VERSION as FIT_STATE_VERSION, FitConfig, SceneFit
from models.hopg.hands import ARAP_KINDS, ArapKind, HandField, shown_triples
from models.hopg.losses import LossWeights, psnr, ssim
from models.hopg.ply import save_object_field
from models.hopg.pose_choice import heldout_renders, keep_better_object_poses
from models.hopg.scene import render_frame, render_reflectance
from models.host.data import evenly_spaced_views
from storage.asset_store import AssetRun, AssetStore
from storage.capture_store import Capture, CaptureError, CaptureStore
from tasks.gt_predictions import surface_accuracy_m
from tasks.hopg_inputs import GtNoise, HopgInputError, HopgInputs, inputs_from_gt_noise, inputs_from_run
from tasks.hopg_progress import ProgressWriter, progress_file_of
from tasks.track import files_dir
from tasks.tracking_types import (EXPORT_STAGE, HOST_STAGE, TRACK_STAGE, ArrayObservations, DepthCameras,
                                  ObjectMesh)
from tasks.tsdf import TsdfConfig, integrate_tsdf, write_ply

log = logging.getLogger(__name__)

HOPG_STAGE = "hopg"
CHECKPOINT = "hopg-checkpoint.pt"


@dataclass(frozen=True)
class HopgProfile:
    """A schedule of the job. ``cpu`` finishes a 21-view x 30-frame 128 px capture in minutes on
    this machine; ``paper`` is the paper's 30k steps for a GPU."""

    name: str
    steps: int
    views_per_frame: int
    max_size: int | None = 128
    """Frames larger than this are downscaled (None: native resolution)."""
    held_out_views: int = 4
    """Evenly spaced views never fitted, for the held-out figures."""
    lr_final_factor: float = 0.01
    pose_warmup_steps: int = 20
    pose_decay_after_warmup: bool = False
    """Decay the pose rates from the warm-up's end (``FitConfig.pose_decay_after_warmup``)."""
    pose_ramp_steps: int = 0
    """Steps over which the pose rates rise from 0 after the warm-up (``FitConfig.pose_ramp_steps``)."""
    coarse_to_fine_steps: int = 0
    """Steps from the start with the coarse-to-fine L1 levels (``FitConfig.coarse_to_fine_steps``)."""
    normal_every: int = 1
    """The normal-depth term on every n-th step, at n times its weight (``FitConfig.normal_every``)."""
    prune_every: int = 100
    background_splats: int = 1000
    collision_every: int = 0
    collision_iterations: int = 60
    collision_self: bool = False
    """Self-collision in the offline phase (convex hulls of 16 segments per frame and iteration:
    ~10x the cost of hand-object alone on this CPU, so only the paper profile has it)."""
    checkpoint_every: int = 25
    hand_per_face: int = 1
    hand_face_stride: int = 2
    """Every n-th face anchor of the hands (about one splat per pixel at 128 px with 2)."""
    hand_vertex_anchors: bool = False
    tsdf_voxel_m: float = 0.002
    tsdf_frame_stride: int = 3
    max_object_splats: int | None = 3000
    """A tracking cloud with more points is thinned (voxel averages) to this many object splats:
    its size follows the object's area and the depth coverage (1.1k then 4.8k points on the journey
    box once lone stereo pixels were fused), and every splat costs every render. The GT stand-in
    samples 3000. None: all of them."""
    backend: str = "auto"
    antialias: bool = True
    """Low-pass compensation of sub-pixel surfels (``FitConfig.antialias``)."""
    transfer_degree: int | None = None
    """SH degree of the decomposed appearance's transfer and light, object and hands (None: the
    model's default, 2); the baseline colour model keeps its own degree. Degree 4 in the cpu
    profile's job: 31.44 dB, object 1.03 deg / 1.45 mm, MPVPE 3.89 mm, against 31.38, 1.00 /
    1.48, 3.95 with 2, at 1.33x the time per step (RESULTS.md, 2026-12-20 04:30)."""
    sun_direction: tuple[float, float, float] | None = None
    """The key light's initial direction where known (``FitConfig.sun_direction``)."""
    sun_light: bool = False
    """A key light with ray-cast shadows in the decomposed appearance (``FitConfig.sun_light``);
    the baseline appearance ablation runs without it."""
    learning_rates: dict[str, float] = field(default_factory=dict)
    """Overrides of the default Adam rates (``optim.default_learning_rates``, ``hands.hand_learning_rates``)."""

    def with_steps(self, steps: int) -> "HopgProfile":
        """This schedule over ``steps`` steps: the pose warm-up and ramp and the coarse-to-fine
        levels keep their share of the run (a short demo would otherwise spend all of it with the
        poses held)."""
        if steps < 1:
            raise ValueError(f"hopg: steps must be >= 1, got {steps}")
        share = steps / self.steps
        return replace(self, steps=steps, pose_warmup_steps=round(self.pose_warmup_steps * share),
                       pose_ramp_steps=round(self.pose_ramp_steps * share),
                       coarse_to_fine_steps=round(self.coarse_to_fine_steps * share))

    def fit_config(self, seed: int, weights: LossWeights | None = None, appearance: str = "decomposed") -> FitConfig:
        return FitConfig(steps=self.steps, views_per_frame=self.views_per_frame, appearance=appearance,
                         sh_degree=self.transfer_degree if appearance == "decomposed" else None,
                         weights=weights or LossWeights(), lr_final_factor=self.lr_final_factor,
                         pose_warmup_steps=self.pose_warmup_steps, pose_ramp_steps=self.pose_ramp_steps,
                         pose_decay_after_warmup=self.pose_decay_after_warmup,
                         coarse_to_fine_steps=self.coarse_to_fine_steps, normal_every=self.normal_every,
                         prune_every=self.prune_every,
                         background_splats=self.background_splats, collision_every=self.collision_every,
                         collision_iterations=self.collision_iterations, collision_self=self.collision_self,
                         backend=self.backend, antialias=self.antialias, seed=seed,
                         sun_light=self.sun_light and appearance == "decomposed",
                         sun_direction=self.sun_direction,
                         learning_rates=dict(self.learning_rates))


PROFILES = {
    # Each frame is in ~25 of the cpu profile's 150 batches, so its poses move ~lr per visit for
    # few visits: 3x the default pose rates. Object: 2.28 deg / 3.45 mm -> 1.51 / 2.62 (RESULTS.md,
    # 2026-12-18 07:37); hands, once the normal term no longer reaches them: MPVPE 4.74 mm at step
    # 100 against 5.29 with 3x translation only (RESULTS.md, 2026-12-18 09:10); the benchmark
    # job's MPVPE 6.47 -> 5.42 mm (2026-12-18 09:25 / 09:59 rows).
    # The coarse-to-fine levels for the first 100 steps: 28.12 dB, object 1.62 deg / 2.26 mm, MPVPE
    # 5.34 mm, penetration 0.33 mm against 27.99, 1.62 / 2.61, 5.42, 0.65 without (RESULTS.md,
    # 2026-12-18 16:45).
    # The normal-depth term on every second step (at twice its weight): 3.42 s per step against
    # 3.93, with the same figures within 0.1 mm (RESULTS.md, 2026-12-18 19:55).
    # 300 steps (levels for 200) with the normalised background: held-out 31.31 dB, object
    # 1.02 deg / 1.47 mm, MPVPE 4.36 mm, against 29.87, 1.43 / 1.44, 5.07 with 150 (100); 29.28,
    # 1.01 / 1.48, 4.41 with 300 and the composited background (ad-hoc runs, RESULTS.md
    # 2026-12-20 02:10).
    # Poses held for the first 60 steps (appearance settles on the perturbed poses first), their
    # rates decayed from there, and the coarse-to-fine levels for the whole run: object 0.72 deg /
    # 0.78 mm, MPVPE 3.06 mm, 32.93 dB against 0.82 / 0.78, 3.93, 32.05 with the 60-step warm-up
    # alone and 0.81 / 0.76, 3.20, 32.86 before (ad-hoc runs, RESULTS.md 2026-12-21 12:30). On a second
    # capture (seed 7) the object is 0.04 deg worse with it and the hands better (13:22 section).
    # The key light with ray-cast shadows (models/hopg/sun.py), started from the rig's up 15.6 deg
    # off the capture's sun: 33.16 dB, object 0.66 deg / 0.72 mm, MPVPE 2.98 mm, albedo 20.15 dB
    # against 32.92, 0.72 / 0.77, 3.05, 19.41 without (ad-hoc runs, RESULTS.md 2026-12-21 15:40).
    # 200 collision iterations (frames leave the loop once free): on the seed-7 job's start state
    # the max penetration goes 12.4 -> 1.18 mm with 60 and -> 0.81 mm with 200 (RESULTS.md,
    # 2026-12-21 21:30).
    "cpu": HopgProfile("cpu", steps=300, views_per_frame=3, pose_warmup_steps=60, pose_decay_after_warmup=True,
                       coarse_to_fine_steps=300, normal_every=2, sun_light=True, collision_iterations=200,
                       learning_rates={"pose_rotation": 6e-3, "pose_translation": 9e-4,
                                       "hand_pose": 6e-3, "hand_transl": 9e-4}),
    "paper": HopgProfile("paper", steps=30000, views_per_frame=17, max_size=None, lr_final_factor=0.01,
                         pose_warmup_steps=1000, prune_every=1000, background_splats=4000, collision_every=15000,
                         collision_iterations=1000, collision_self=True, checkpoint_every=1000, hand_vertex_anchors=True, hand_face_stride=1,
                         tsdf_voxel_m=0.001, tsdf_frame_stride=1, max_object_splats=None),
}


def profile_named(name: str) -> HopgProfile:
    if name not in PROFILES:
        raise ValueError(f"unknown HOPG profile {name!r}; choose one of {sorted(PROFILES)}")
    return PROFILES[name]


# ---- inputs and runs ------------------------------------------------------------------------------
def _latest_run_with(assets: AssetStore, capture_id: str, stage: str) -> AssetRun | None:
    for cid, run_id in reversed(assets.list_runs(capture_id)):
        run = assets.open_run(cid, run_id)
        if run.has_stage(stage):
            return run
    return None


def _resumable_run(assets: AssetStore, capture_id: str, config_hash: str) -> AssetRun | None:
    """The newest run of this job's config that has a checkpoint and no committed hopg/."""
    for cid, run_id in reversed(assets.list_runs(capture_id)):
        run = assets.open_run(cid, run_id)
        if run.attrs.get("hopg_config_hash") == config_hash and not run.has_stage(HOPG_STAGE) \
                and (files_dir(run) / CHECKPOINT).is_file():
            return run
    return None


def job_hash(capture: Capture, profile: HopgProfile, seed: int, source: str, extra: dict) -> str:
    blob = json.dumps([asdict(profile), seed, capture.content_hash, source, extra], sort_keys=True, default=str)
    return "blake2b:" + hashlib.blake2b(blob.encode(), digest_size=16).hexdigest()


# ---- the job --------------------------------------------------------------------------------------
def run_hopg(capture: str | Capture, assets: AssetStore, captures: CaptureStore | None = None, *,
             profile: str | HopgProfile = "cpu", from_gt_noise: GtNoise | None = None, seed: int = 0,
             steps: int | None = None, weights: LossWeights | None = None, appearance: str = "decomposed",
             collisions: bool = True, arap: ArapKind = "tet", device: str = "cpu", cache_dir: Path | None = None,
             progress: bool = False, stop_after: int | None = None, run: AssetRun | None = None) -> dict[str, Any]:
    """Run (or resume) the HOPG job of one capture; returns a summary with the metrics.

    steps / weights / appearance / collisions / arap override the profile (ablations; arap
    "surface" swaps Tet-ARAP for surface ARAP of the embedded hand surface). ``stop_after``
    ends the process's work after that many steps with the checkpoint written (a test of resuming).
    ``run``: the asset run to read track/ + host/ from and write into (the pipeline's run); by
    default the latest run with track/ (or, from GT noise, a new run), resuming a matching checkpoint.
    """
    prof = profile_named(profile) if isinstance(profile, str) else profile
    if arap not in ARAP_KINDS:
        raise ValueError(f"hopg: arap must be one of {ARAP_KINDS}, got {arap!r}")
    if steps is not None:
        prof = prof.with_steps(steps)
    if isinstance(capture, str):
        if captures is None:
            raise HopgInputError(f"capture {capture!r}: pass the CaptureStore to open it by id")
        try:
            capture = captures.open(capture)
        except CaptureError as exc:
            raise HopgInputError(f"hopg: capture {capture!r}: {exc}") from exc
    cid = capture.capture_id
    views = list(range(capture.n_views))
    held_out = evenly_spaced_views(capture.n_views, prof.held_out_views) if capture.n_views > prof.held_out_views else []
    train = [v for v in views if v not in held_out]
    target_run = None
    if from_gt_noise is not None:
        inputs = inputs_from_gt_noise(capture, from_gt_noise, prof.max_size, train)
    else:
        target_run = run if run is not None else _latest_run_with(assets, cid, TRACK_STAGE)
        if target_run is None:
            raise HopgInputError(f"capture {cid!r}: no asset run under {assets.root / cid} has tracking outputs "
                                 "(track/); run `hostpg track` first, or use --from-gt-noise on a synthetic capture")
        if not target_run.has_stage(TRACK_STAGE):
            raise HopgInputError(f"capture {cid!r} run {target_run.run_id!r}: no committed track/ "
                                 f"(state: {target_run.stage_states.get(TRACK_STAGE, 'never run')})")
        host_run = target_run if target_run.has_stage(HOST_STAGE) else _latest_run_with(assets, cid, HOST_STAGE)
        where = f"capture {cid!r} run {target_run.run_id!r}"
        inputs = inputs_from_run(capture, target_run.read_stage(TRACK_STAGE),
                                 host_run.read_stage(HOST_STAGE) if host_run else None, where, prof.max_size,
                                 max_points=prof.max_object_splats)
    options = {"fit_state": FIT_STATE_VERSION, "weights": asdict(weights or LossWeights()), "appearance": appearance,
               "collisions": collisions, "source_attrs": inputs.source_attrs, "track_run": target_run.run_id if target_run else None}
    if arap != "tet":  # only then: the hashes of existing (tet) jobs stay valid
        options["arap"] = arap
    config_hash = job_hash(capture, prof, seed, inputs.source, options)
    if run is not None:
        if run.attrs.get("hopg_config_hash") != config_hash:  # a checkpoint of another config is stale
            (files_dir(run) / CHECKPOINT).unlink(missing_ok=True)
            run.group.attrs["hopg_config_hash"] = config_hash
    else:
        run = _resumable_run(assets, cid, config_hash)
    if run is None:
        run = target_run or assets.create_run(cid, config_hash=config_hash, extra_attrs={"hopg_source": inputs.source,
                                                                                        **inputs.source_attrs})
        run.group.attrs["hopg_config_hash"] = config_hash
    run.set_stage_state(HOPG_STAGE, "running")
    try:
        return _fit_and_commit(capture, run, inputs, prof, seed, weights, appearance, collisions, arap, train,
                               held_out, config_hash, device, cache_dir or assets.root.parent / "cache" / "tetproxy",
                               progress, stop_after)
    except Exception as exc:
        run.set_stage_state(HOPG_STAGE, "failed", reason=f"{type(exc).__name__}: {exc}")
        raise


def build_fit(inputs: HopgInputs, prof: HopgProfile, seed: int, weights: LossWeights | None, appearance: str,
              collisions: bool, train: list[int], device: str = "cpu", cache_dir: Path | None = None,
              arap: ArapKind = "tet", learning_rates: dict[str, float] | None = None) -> SceneFit:
    """The SceneFit of a job's inputs (hands anchored on the tet proxies of their shapes, with
    the ``arap`` regulariser of :class:`~models.hopg.hands.HandField`); ``learning_rates``
    overrides the profile's rates (benchmarks)."""
    cfg = prof.fit_config(seed, weights, appearance)
    cfg = replace(cfg, learning_rates={**cfg.learning_rates, **(learning_rates or {})})
    if not collisions:
        cfg = replace(cfg, collision_every=0, collision_self=False, weights=replace(cfg.weights, collision=0.0))
    hands = None
    if inputs.hands:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            hands = HandField(inputs.hands, appearance=appearance, sh_degree=cfg.sh_degree, per_face=prof.hand_per_face,
                              face_stride=prof.hand_face_stride, with_vertices=prof.hand_vertex_anchors, arap=arap,
                              cache_dir=cache_dir, device=device)
    return SceneFit(inputs.images, inputs.K, inputs.world_to_cam, inputs.object_poses, inputs.points, inputs.normals,
                    inputs.colours, train, cfg, hands=hands, hand_present=inputs.hand_present,
                    object_mesh=inputs.object_mesh if collisions else None, device=device)


def _fit_and_commit(capture: Capture, run: AssetRun, inputs: HopgInputs, prof: HopgProfile, seed: int,
                    weights: LossWeights | None, appearance: str, collisions: bool, arap: ArapKind, train: list[int],
                    held_out: list[int], config_hash: str, device: str, cache_dir: Path, progress: bool,
                    stop_after: int | None) -> dict[str, Any]:
    clock = _PhaseClock()
    fit = build_fit(inputs, prof, seed, weights, appearance, collisions, train, device, cache_dir, arap)
    clock.mark("build")
    ckpt = files_dir(run) / CHECKPOINT
    resumed_from = 0
    if ckpt.is_file():
        fit.load(ckpt)
        resumed_from = fit.step_index
        log.info("hopg %s: resumed at step %d from %s", capture.capture_id, resumed_from, ckpt)
    end = prof.steps if stop_after is None else min(prof.steps, stop_after)
    live = ProgressWriter(progress_file_of(run.path), prof.steps, fit.step_index)  # the CLI and dashboard read it

    def on_step(f: SceneFit) -> None:
        if f.step_index % prof.checkpoint_every == 0 or f.step_index == end:
            f.save(ckpt)
        live.update(f.step_index, f.losses[-1])

    if progress and fit.step_index < end:
        from rich.progress import Progress

        with Progress(transient=True) as bar:
            task = bar.add_task(f"HOPG {capture.capture_id}", total=prof.steps, completed=fit.step_index)
            fit.run(end, on_step=lambda f: (on_step(f), bar.update(task, completed=f.step_index)))
    else:
        fit.run(end, on_step=on_step)
    clock.mark("steps")
    if fit.step_index < prof.steps:
        fit.save(ckpt)
        return {"capture_id": capture.capture_id, "run_id": run.run_id, "stopped_at_step": fit.step_index,
                "resumed_from_step": resumed_from, "checkpoint": str(ckpt)}
    if fit.hands is not None and collisions and not (fit.collisions and fit.collisions[-1]["step"] == fit.step_index):
        fit.resolve_collisions()  # the last offline phase, after the last step
        fit.save(ckpt)
    clock.mark("collisions")
    # Never worse than the input: per frame, the object pose with the lower held-out error stays.
    refined_poses = fit.obj.poses().detach().double().cpu().numpy()  # what the fit proposed, kept for the record
    choice = keep_better_object_poses(fit, held_out) if held_out else None
    clock.mark("pose_choice")
    if choice is not None:
        log.info("hopg %s: %s", capture.capture_id, choice.summary())
    metrics, renders = evaluate_fit(fit, inputs, capture, held_out, train, choice.renders if choice else None)
    if choice is not None:
        metrics.update(choice.metrics())
    clock.mark("evaluation")
    mesh = object_mesh_from_fit(fit, inputs, prof)
    clock.mark("mesh")
    if capture.has_ground_truth and len(mesh.vertices):
        metrics.update(surface_accuracy(fit, mesh, capture, prof.tsdf_frame_stride))
        clock.mark("surface_accuracy")
    metrics.update({"steps": fit.step_index, "seconds_per_step": float(np.median(fit.step_seconds)) if fit.step_seconds else 0.0,
                    "pruned_splats": fit.pruned})
    with run.write_stage(HOPG_STAGE, config_hash=config_hash) as group:
        write_hopg_group(group, fit, inputs, renders, held_out, metrics)
        group.create_array("object_to_world_refined", data=refined_poses)
        group.attrs.update({"profile": asdict(prof), "seed": seed, "appearance": appearance, "arap": arap,
                            "collisions_enabled": collisions, "source": inputs.source, "notes": inputs.notes,
                            "lpips": fit.lpips_report, "resumed_from_step": resumed_from, "train_views": train,
                            "object_pose_choice": choice.summary() if choice else "no held-out views: refined poses kept"})
    files = files_dir(run)
    with run.write_stage(EXPORT_STAGE, config_hash=config_hash) as group:
        exported = write_export_group(group, fit, mesh, files, run)
    exported["preview_png"] = str(write_preview(fit, inputs, held_out or train, files / "hopg_preview.png"))
    clock.mark("write")
    metrics.update(clock.metrics())
    run.set_metrics({f"hopg.{k}": v for k, v in metrics.items()})
    ckpt.unlink(missing_ok=True)
    return {"capture_id": capture.capture_id, "run_id": run.run_id, "source": inputs.source,
            "resumed_from_step": resumed_from, **metrics, **exported, "notes": "; ".join(inputs.notes) or "-"}


class _PhaseClock:
    """Wall seconds of the job's phases (``seconds_<phase>`` metrics): where a job's minutes go
    besides its steps (the tet proxies, the collision phase, evaluation, the mesh)."""

    def __init__(self) -> None:
        self.last = time.perf_counter()
        self.seconds: dict[str, float] = {}

    def mark(self, phase: str) -> None:
        now = time.perf_counter()
        self.seconds[phase] = self.seconds.get(phase, 0.0) + now - self.last
        self.last = now

    def metrics(self) -> dict[str, float]:
        return {f"seconds_{k}": v for k, v in self.seconds.items()}


# ---- evaluation ------------------------------------------------------------------------------------
def _t(a, device) -> torch.Tensor:
    return torch.as_tensor(np.asarray(a), dtype=torch.float32, device=device)


@torch.no_grad()
def evaluate_fit(fit: SceneFit, inputs: HopgInputs, capture: Capture, held_out: list[int],
                 train: list[int], heldout_images: torch.Tensor | None = None) -> tuple[dict[str, float], np.ndarray]:
    """Held-out PSNR/SSIM, penetration, jitter and (with gt/) pose, hand and albedo errors.

    ``heldout_images``: the fit's clamped display renders of the held-out views [F, Vh, H, W, 3]
    where the caller has them (the pose choice renders them), else rendered here.
    Returns (metrics, held-out renders [F, Vh, H, W, 3] uint8)."""
    metrics: dict[str, float] = {}
    F, dev = fit.n_frames, fit.device
    renders = np.zeros((F, len(held_out), fit.height, fit.width, 3), np.uint8)
    if held_out:
        images = heldout_renders(fit, held_out)[0] if heldout_images is None else heldout_images
        renders[:] = (images * 255 + 0.5).byte().cpu().numpy()
        pred, target = images.flatten(0, 1), fit.target[:, held_out].flatten(0, 1)
        metrics["heldout_psnr_db"] = psnr(pred, target)
        metrics["heldout_ssim"] = float(ssim(pred, target))
        if capture.has_ground_truth and capture.height == fit.height:  # where the held-out error lies
            labels = torch.as_tensor(capture.ground_truth_block("masks", 0, F, held_out))
            for region, r in error_by_region(pred.cpu(), target.cpu(), labels).items():
                metrics[f"heldout_psnr_db_{region}"] = r["psnr_db"]
                metrics[f"heldout_error_share_{region}"] = r["error_share"]
    poses = fit.obj.poses().double().cpu().numpy()
    metrics["object_jitter_mm"] = float(1000 * np.linalg.norm(np.diff(poses[:, :3, 3], 2, axis=0), axis=1).mean()) if F > 2 else 0.0
    if fit.hands is not None:
        reference = fit.reference
        if reference is None and inputs.object_mesh is not None:  # collisions off: still measured
            reference = ReferenceSurface(*inputs.object_mesh, label="object")
        metrics.update(hand_metrics(fit, reference))
    if capture.has_ground_truth:
        metrics.update(ground_truth_metrics(fit, inputs, capture, held_out))
    return metrics, renders


@torch.no_grad()
def hand_metrics(fit: SceneFit, reference: ReferenceSurface | None) -> dict[str, float]:
    """Max penetration into the object (mm, over frames and hands; needs the closed object mesh),
    hand vertex jitter (mm, over frames that show the hand) and the canonical hand volume kept (%
    of the rest volume of the hand's shape; mean and min over present frames and hands; the
    surface-vs-tet ARAP ablation's measure)."""
    out: dict[str, float] = {}
    posed = fit.hands.posed()
    verts = {s: o.vertices.double().cpu().numpy() for s, o in posed.items()}
    if reference is not None:
        poses = fit.obj.poses().double().cpu().numpy()
        depth = 0.0
        for side, v in verts.items():
            for f in np.nonzero(fit.hand_present[side])[0]:
                canonical = (v[f] - poses[f, :3, 3]) @ poses[f, :3, :3]
                depth = max(depth, reference.query(canonical).max_depth)
        out["max_penetration_mm"] = 1000 * depth
    jitter = []
    for side, v in verts.items():  # second differences over triples of frames that all show the hand
        valid = shown_triples(fit.hand_present[side])
        if valid.any():
            jitter.append(np.linalg.norm(np.diff(v, 2, axis=0)[valid], axis=-1).mean())
    out["hand_jitter_mm"] = float(1000 * np.mean(jitter)) if jitter else 0.0
    kept = [k.double().cpu().numpy()[fit.hand_present[s]] for s, k in fit.hands.volume_kept(posed=posed).items()]
    kept = np.concatenate(kept)
    if kept.size:
        out["hand_volume_kept_pct_mean"] = float(100 * kept.mean())
        out["hand_volume_kept_pct_min"] = float(100 * kept.min())
    return out


def _hand_vertices(side: str, pose: np.ndarray, transl: np.ndarray, betas: np.ndarray) -> np.ndarray:
    """Posed vertices [F, V, 3] of the built-in hand (the synthetic captures' hand) for F frames."""
    hand = hand_model(side, dtype=torch.float64)
    F = len(pose)
    out = hand(torch.as_tensor(betas, dtype=torch.float64).expand(F, -1), torch.as_tensor(pose, dtype=torch.float64),
               torch.as_tensor(transl, dtype=torch.float64))
    return out.vertices.numpy()


@torch.no_grad()
def ground_truth_metrics(fit: SceneFit, inputs: HopgInputs, capture: Capture, held_out: list[int]) -> dict[str, float]:
    """Object pose errors before/after, hand MPVPE before/after, albedo PSNR (held-out views)."""
    from models.hopg.evaluate import near_symmetry_axis, pose_errors, rotation_error_about_axis, surface_displacement_mm
    from tasks.gt_predictions import align_to_first_frame
    from tasks.hopg_inputs import gt_hands

    gt = capture.group["gt"]
    gt_poses = np.asarray(gt["object_to_world"][:], np.float64)
    surface = trimesh.Trimesh(np.asarray(gt["object_mesh/vertices"][:], np.float64),
                              np.asarray(gt["object_mesh/faces"][:]), process=False)
    points = trimesh.sample.sample_surface(surface, 4000, seed=0)[0]
    axis = near_symmetry_axis(surface.vertices, surface.faces, points)  # GT object frame, like the mesh
    if inputs.source == "track":  # tracking's canonical frame is the first frame's (R_0 = I)
        points = points @ gt_poses[0, :3, :3].T
        axis = None if axis is None else gt_poses[0, :3, :3] @ axis
        gt_poses = align_to_first_frame(gt_poses)
    out: dict[str, float] = {}
    for label, poses in (("before", inputs.object_poses), ("after", fit.obj.poses().double().cpu().numpy())):
        rot, trans = pose_errors(poses, gt_poses)
        out[f"object_rotation_err_deg_{label}"] = float(np.median(rot))
        out[f"object_translation_err_mm_{label}"] = float(np.median(trans))
        out[f"object_surface_displacement_mm_{label}"] = float(np.median(surface_displacement_mm(poses, gt_poses, points)))
        if axis is not None:  # a body of revolution (nearly): its turn about the axis apart from the rest
            twist, swing = rotation_error_about_axis(poses, gt_poses, axis)
            out[f"object_rotation_err_deg_{label}_about_symmetry_axis"] = float(np.median(twist))
            out[f"object_rotation_err_deg_{label}_off_symmetry_axis"] = float(np.median(swing))
    if fit.hands is not None:
        truth, present = gt_hands(capture)
        refined = fit.hands.vertices()
        before, after = [], []
        for side in fit.hands.sides:
            if side not in truth:
                continue
            shown = present[side] & fit.hand_present[side]
            gt_v = _hand_vertices(side, *truth[side])[shown]
            init = inputs.hands[side]
            init_v = _hand_vertices(side, init.pose, init.transl, init.betas)[shown]
            before.append(np.linalg.norm(init_v - gt_v, axis=-1).mean(-1))
            after.append(np.linalg.norm(refined[side].double().cpu().numpy()[shown] - gt_v, axis=-1).mean(-1))
        if before:
            out["hand_mpvpe_mm_before"] = float(1000 * np.mean(np.concatenate(before)))
            out["hand_mpvpe_mm_after"] = float(1000 * np.mean(np.concatenate(after)))
    if held_out and "albedo" in gt and capture.height == fit.height:
        from models.hopg.evaluate import _scale_aligned

        preds, targets, masks = [], [], []
        albedo = capture.ground_truth_block("albedo", 0, fit.n_frames, held_out) / 255.0
        labels = capture.ground_truth_block("masks", 0, fit.n_frames, held_out)
        for f in range(fit.n_frames):
            preds.append(render_reflectance(fit.obj, f, fit.w2c[held_out], fit.K[held_out], fit.width, fit.height,
                                            fit.config.backend, antialias=fit.config.antialias).color)
        pred = torch.stack(preds).cpu()
        target = torch.as_tensor(albedo, dtype=torch.float32)
        mask = torch.as_tensor(labels == OBJECT_LABEL)
        out["object_albedo_psnr_db"] = psnr(_scale_aligned(pred, target, mask).clamp(0, 1), target, mask)
    return out


@torch.no_grad()
def object_mesh_from_fit(fit: SceneFit, inputs: HopgInputs, prof: HopgProfile) -> ObjectMesh:
    """TSDF fusion (tasks.tsdf) of the fitted object's rendered depth in every view, every
    ``tsdf_frame_stride``-th frame, masked by the object's rendered alpha."""
    frames = np.arange(0, fit.n_frames, prof.tsdf_frame_stride)
    depth = np.zeros((fit.n_frames, len(inputs.K), fit.height, fit.width), np.float32)
    mask = np.zeros_like(depth)
    views = list(range(len(inputs.K)))
    for f in frames:
        r = render_frame(fit.obj, None, int(f), fit.w2c[views], fit.K[views], fit.width, fit.height, fit.config.backend,
                         antialias=fit.config.antialias)
        alpha = r.output.alpha.cpu().numpy()
        depth[f] = np.where(alpha > 0.5, r.output.median_depth.cpu().numpy(), 0.0)
        mask[f] = alpha
    cams = DepthCameras(K=inputs.K, dist=np.zeros((len(inputs.K), 5)), world_to_cam=inputs.world_to_cam,
                        width=fit.width, height=fit.height)
    source = ArrayObservations(cams, mask, depth)
    poses = fit.obj.poses().double().cpu().numpy()
    return integrate_tsdf(source, poses, TsdfConfig(voxel_m=prof.tsdf_voxel_m, frame_stride=prof.tsdf_frame_stride,
                                                    weight_threshold=2.0), frames=frames)


@torch.no_grad()
def surface_accuracy(fit: SceneFit, mesh: ObjectMesh, capture: Capture, stride: int, samples: int = 2000) -> dict[str, float]:
    """The paper's Surface Accuracy: one-way distance from the predicted object and hand surfaces
    (posed per frame) to the GT combined mesh of that frame; median over frames and samples, mm."""
    hands = {s: (v.double().cpu().numpy(), fit.hands.faces(s).cpu().numpy(), fit.hand_present[s])
             for s, v in fit.hands.vertices().items()} if fit.hands else {}
    _, d = surface_distances(trimesh.Trimesh(mesh.vertices, mesh.faces, process=False),
                             fit.obj.poses().double().cpu().numpy(), hands, capture, stride, samples)
    return {"surface_accuracy_mm_median": float(1000 * np.median(d)), "surface_accuracy_mm_mean": float(1000 * d.mean())}


def surface_distances(obj: trimesh.Trimesh, poses: np.ndarray, hands: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]],
                      capture: Capture, stride: int, samples: int = 2000) -> tuple[np.ndarray, np.ndarray]:
    """Distances (m) of surface samples to ``capture``'s GT combined mesh (object + present hands)
    of every ``stride``-th frame: (object samples, object and hand samples).

    obj: the predicted object mesh in its canonical frame, posed by ``poses`` [F, 4, 4]; hands:
    side -> (vertices [F, V, 3], faces, present [F])."""
    from tasks.hopg_inputs import gt_hands

    gt = capture.group["gt"]
    gt_poses = np.asarray(gt["object_to_world"][:], np.float64)
    gt_obj = trimesh.Trimesh(np.asarray(gt["object_mesh/vertices"][:]), np.asarray(gt["object_mesh/faces"][:]), process=False)
    truth, present = gt_hands(capture)
    gt_hand_v = {s: _hand_vertices(s, *truth[s]) for s in truth}
    gt_hand_faces = {s: hand_model(s).faces.numpy() for s in truth}
    rng = np.random.default_rng(0)
    object_d, all_d = [], []
    for f in range(0, len(poses), stride):
        parts_gt = [gt_obj.copy().apply_transform(gt_poses[f])]
        parts_gt += [trimesh.Trimesh(gt_hand_v[s][f], gt_hand_faces[s], process=False)
                     for s in gt_hand_v if present[s][f]]
        combined = trimesh.util.concatenate(parts_gt)
        pts = [trimesh.sample.sample_surface(obj.copy().apply_transform(poses[f]), samples, seed=int(rng.integers(1 << 31)))[0]]
        for v, faces, shown in hands.values():
            if shown[f]:
                pts.append(trimesh.sample.sample_surface(trimesh.Trimesh(v[f], faces, process=False), samples // 2,
                                                         seed=int(rng.integers(1 << 31)))[0])
        d = surface_accuracy_m(np.concatenate(pts), combined)
        object_d.append(d[:samples])
        all_d.append(d)
    return np.concatenate(object_d), np.concatenate(all_d)


# ---- outputs ---------------------------------------------------------------------------------------
def write_preview(fit: SceneFit, inputs: HopgInputs, views: list[int], path: Path) -> Path:
    """A picture for operators: GT | render | albedo | specular | normals of the middle frame in a
    held-out view and, with hands, the initial and refined hand meshes over the image."""
    from models.hopg.figures import hand_overlay_panels, save_panels, scene_panels

    frame, view = fit.n_frames // 2, views[len(views) // 2]
    rows = [scene_panels(fit, frame, view)]
    if fit.hands is not None:
        rows.append(hand_overlay_panels(fit, inputs.hands, frame, view))
    tmp = save_panels(rows, path.with_name(f".tmp-{path.name}"))
    return tmp.replace(path)


def write_hopg_group(group, fit: SceneFit, inputs: HopgInputs, renders: np.ndarray, held_out: list[int],
                     metrics: dict[str, float]) -> None:
    """The ``hopg/`` layout (see the module docstring)."""
    group.create_array("object_to_world", data=fit.obj.poses().detach().double().cpu().numpy())
    group.create_array("object_to_world_initial", data=inputs.object_poses)
    fields = group.create_group("fields")
    for name, module in fit.modules().items():
        g = fields.create_group(name)
        for key, value in module.state_dict().items():
            g.create_array(key, data=value.detach().cpu().numpy())
    if fit.hands is not None:
        hands = group.create_group("hands")
        verts = fit.hands.vertices()
        for side, params in fit.hands.parameters_per_frame().items():
            h = hands.create_group(side)
            h.create_array("pose", data=params.pose)
            h.create_array("transl", data=params.transl)
            h.create_array("betas", data=params.betas)
            h.create_array("present", data=fit.hand_present[side])
            h.create_array("vertices", data=verts[side].detach().float().cpu().numpy())
            h.create_array("faces", data=fit.hands.faces(side).cpu().numpy())
    r = group.create_array("heldout_renders", data=renders, chunks=(1,) + renders.shape[1:])
    r.attrs["views"] = held_out
    group.create_array("losses", data=np.asarray(fit.losses, np.float64))
    group.attrs.update({"metrics": metrics, "collision_phases": fit.collisions})


def write_export_group(group, fit: SceneFit, mesh: ObjectMesh, files: Path, run: AssetRun) -> dict[str, str]:
    """``export/``: object mesh, hand meshes per frame, and PLY files beside the run."""
    obj = group.create_group("object_mesh")
    for name in ("vertices", "faces", "vertex_normals"):
        obj.create_array(name, data=getattr(mesh, name))
    obj.attrs.update({"frame": "canonical", "source": "hopg rendered depth", **mesh.meta})
    out: dict[str, str] = {}
    files.mkdir(parents=True, exist_ok=True)
    if len(mesh.vertices):
        tmp = write_ply(mesh, files / ".tmp-hopg_object_mesh.ply")
        out["object_mesh_ply"] = str(tmp.replace(files / "hopg_object_mesh.ply"))
    else:
        obj.attrs["empty_reason"] = mesh.meta.get("empty_reason", "no vertices")
    gauss = files / "hopg_object_gaussians.ply"
    save_object_field(files / ".tmp-hopg_object_gaussians.ply", fit.obj)
    (files / ".tmp-hopg_object_gaussians.ply").replace(gauss)
    out["object_gaussians_ply"] = str(gauss)
    if fit.hands is not None:
        hands = group.create_group("hand_meshes")
        for side, v in fit.hands.vertices().items():
            h = hands.create_group(side)
            h.create_array("vertices", data=v.detach().float().cpu().numpy())
            h.create_array("faces", data=fit.hands.faces(side).cpu().numpy())
    group.attrs["files"] = {k: str(Path(p).relative_to(run.path.parent)) for k, p in out.items()}
    return out


__all__ = ["HOPG_STAGE", "HopgProfile", "PROFILES", "profile_named", "run_hopg", "build_fit", "evaluate_fit",
           "object_mesh_from_fit", "surface_accuracy", "surface_distances"]
