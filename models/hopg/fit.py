"""Fit the rigid HOPG fields (object + background) to a capture's frames.

Inputs are plain arrays (no stores): images, cameras, given/tracked object poses and a
canonical coloured point cloud with normals. Each step renders a temporal batch of frames
(5 by default) in a random subset of the training views and minimises
``L1 + 0.2 D-SSIM (+ 2 LPIPS) + 1 L_normal + 10 L_smooth`` with per-parameter Adam rates.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from .fields import BackgroundField, ObjectField
from .losses import LossWeights, dssim_loss, l1_loss, lpips_status, normal_depth_consistency, pose_smoothness
from .optim import TemporalBatches, build_optimizer, sample_views
from .render import Backend
from .scene import camera_centres, render_rigid_frame


@dataclass
class RigidFitConfig:
    """Settings of :func:`fit_rigid_scene`."""

    steps: int = 300
    """Optimisation steps (one temporal batch each)."""
    batch_frames: int = 5
    """Frames per temporal batch (paper: 5)."""
    views_per_frame: int = 4
    """Training views rendered per frame and step (all if larger than the training set)."""
    appearance: str = "decomposed"
    """"decomposed" (HOPG) or "baseline" (3DGS SH colour)."""
    sh_degree: int | None = None
    """Transfer/light degree (decomposed, default 2) or colour degree (baseline, default 3)."""
    weights: LossWeights = field(default_factory=LossWeights)
    """Loss weights."""
    learning_rates: dict[str, float] = field(default_factory=dict)
    """Overrides of ``optim.default_learning_rates``."""
    lr_final_factor: float = 0.1
    """Every learning rate decays exponentially to this fraction at the last step."""
    optimise_poses: bool = True
    """Refine the per-frame poses (se(3) deltas)."""
    pose_warmup_steps: int = 0
    """Steps at the start with the poses held (appearance settles before poses move)."""
    normal_from_step: int = 0
    """First step with the normal-depth consistency term."""
    prune_every: int = 100
    """Prune transparent object splats every this many steps (0: never)."""
    prune_opacity: float = 0.05
    """Opacity below which a splat is pruned."""
    background_splats: int = 2000
    """Splats on the background sphere (0: no background field)."""
    background_radius: float = 10.0
    """Radius of the background sphere, metres."""
    background_learn_scales: bool = False
    """Optimise the background splat sizes (then it is rendered with the object every step,
    ~10x slower at 128 px); fixed sizes make it a precomputed backdrop."""
    lpips_weights: str | None = None
    """Local LPIPS weights file; LPIPS is off (and reported so) without it."""
    backend: Backend = "auto"
    """Renderer backend."""
    seed: int = 0
    """Seed of the batch and view sampling."""


@dataclass
class RigidFitResult:
    """What :func:`fit_rigid_scene` returns."""

    object_field: ObjectField
    background: BackgroundField | None
    poses: np.ndarray
    """Refined object_to_world per frame. [F, 4, 4] float64"""
    losses: list[float]
    """Total loss per step."""
    step_seconds: list[float]
    """Wall time per step."""
    pruned: int
    """Object splats removed by pruning."""
    lpips: str
    """Whether LPIPS was used, and why not if not."""


def fit_rigid_scene(images: np.ndarray | Tensor, K: np.ndarray | Tensor, world_to_cam: np.ndarray | Tensor,
                    initial_poses: np.ndarray | Tensor, points: np.ndarray | Tensor, normals: np.ndarray | Tensor,
                    colours: np.ndarray | Tensor, train_views: list[int], config: RigidFitConfig | None = None,
                    device: torch.device | str | None = None) -> RigidFitResult:
    """Optimise object and background fields (and the object poses) on the training views.

    Args:
        images: Captured frames, uint8 display RGB. [F, V, H, W, 3]
        K: Intrinsics (pinhole, no distortion). [V, 3, 3]
        world_to_cam: OpenCV extrinsics. [V, 4, 4]
        initial_poses: Given/tracked object_to_world. [F, 4, 4]
        points, normals: Canonical point cloud and its normals. [N, 3]
        colours: Linear point colours in [0, 1]. [N, 3]
        train_views: View indices used for fitting.
        config: Settings (defaults: :class:`RigidFitConfig`).
        device: Where to optimise (default: the images' device, else CPU).
    """
    cfg = config or RigidFitConfig()
    device = torch.device(device) if device is not None else (images.device if isinstance(images, Tensor) else torch.device("cpu"))
    f32 = lambda a: torch.as_tensor(np.asarray(a) if not isinstance(a, Tensor) else a).to(device, torch.float32)  # noqa: E731
    target = torch.as_tensor(images).to(device)
    target = target.float() / 255.0 if target.dtype == torch.uint8 else target.float()
    F_, V, H, W = target.shape[:4]
    w2c, Ks = f32(world_to_cam), f32(K)
    with torch.random.fork_rng(devices=[]):  # initial weights (specular MLP) from the seed alone
        torch.manual_seed(cfg.seed)
        obj = ObjectField(f32(points), f32(normals), f32(colours).clamp(0.02, 0.98),
                          torch.as_tensor(np.asarray(initial_poses) if not isinstance(initial_poses, Tensor)
                                          else initial_poses, dtype=torch.float64).to(device),
                          appearance=cfg.appearance, sh_degree=cfg.sh_degree)
    background = None
    if cfg.background_splats > 0:
        centre = camera_centres(w2c).mean(0)
        background = BackgroundField(centre, cfg.background_radius, cfg.background_splats,
                                     learn_scales=cfg.background_learn_scales)
    lpips_loss, lpips_report = lpips_status(cfg.lpips_weights)
    frozen = () if cfg.optimise_poses else ("pose_rotation", "pose_translation")

    def make_optimizer() -> torch.optim.Adam:
        modules = {"object": obj, **({"background": background} if background is not None else {})}
        return build_optimizer(modules, cfg.learning_rates, frozen)

    opt = make_optimizer()
    base_lrs = {g["name"]: g["lr"] for g in opt.param_groups}
    batches = TemporalBatches(F_, cfg.batch_frames, cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed + 1)
    losses, times, pruned = [], [], 0
    for step in range(cfg.steps):
        t0 = time.perf_counter()
        decay = cfg.lr_final_factor ** (step / max(cfg.steps - 1, 1))
        for g in opt.param_groups:
            g["lr"] = base_lrs[g["name"]] * decay
        opt.zero_grad(set_to_none=True)
        frames = batches.sample()
        total = 0.0
        for f in frames:
            views = sample_views(train_views, cfg.views_per_frame, gen)
            rendered = render_rigid_frame(obj, background, f, w2c[views], Ks[views], W, H, cfg.backend)
            loss = photometric_loss(rendered.image, target[f, views], cfg.weights, lpips_loss)
            if cfg.weights.normal > 0 and step >= cfg.normal_from_step:
                out = rendered.output
                loss = loss + cfg.weights.normal * normal_depth_consistency(out.normals, out.pgsr_depth, out.alpha, Ks[views])
            (loss / len(frames)).backward()
            total += float(loss.detach()) / len(frames)
        if cfg.weights.smooth > 0 and cfg.optimise_poses and len(frames) >= 3:
            smooth = cfg.weights.smooth * pose_smoothness(obj.poses(torch.tensor(frames, device=device)))
            smooth.backward()
            total += float(smooth.detach())
        if step < cfg.pose_warmup_steps:
            for p in (obj.pose_rotation, obj.pose_translation):
                p.grad = None  # Adam skips parameters without gradients
        opt.step()
        if cfg.prune_every and (step + 1) % cfg.prune_every == 0 and step + 1 < cfg.steps:
            removed = obj.prune(cfg.prune_opacity)
            if removed:
                pruned += removed
                opt = make_optimizer()
        losses.append(total)
        times.append(time.perf_counter() - t0)
    with torch.no_grad():
        poses = obj.poses().double().cpu().numpy()
    return RigidFitResult(obj, background, poses, losses, times, pruned, lpips_report)


def photometric_loss(pred: Tensor, target: Tensor, weights: LossWeights, lpips_loss=None) -> Tensor:
    """``w_l1 L1 + w_dssim D-SSIM (+ w_lpips LPIPS when available)`` of [V, H, W, 3] images."""
    loss = weights.l1 * l1_loss(pred, target) + weights.dssim * dssim_loss(pred, target)
    if lpips_loss is not None and weights.lpips > 0:
        loss = loss + weights.lpips * lpips_loss(pred, target)
    return loss
