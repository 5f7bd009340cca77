"""Fit the HOPG scene (object, optional hands, background) to a capture's frames.

Inputs are plain arrays (no stores): images, cameras, given/tracked object poses, a canonical
coloured point cloud with normals and, optionally, a :class:`~models.hopg.hands.HandField` built
from HOST's hand parameters. Each step renders a temporal batch of frames (5 by default) in a
random subset of the training views and minimises (supplementary B.2)::

    L1 + 0.2 D-SSIM (+ 2 LPIPS) + 1 L_normal + 10 (L_smooth,object + L_smooth,hands)
       + 5000 L_arap + 20000 L_laplacian (+ w_collision L_collision, online)
       + 0.1 L_background-smoothness (ours: the sphere's colours, see BackgroundField.smoothness)

with per-parameter Adam rates. The normal-depth term shapes the canonical splats but does not
move the object poses or the hands (``FitConfig.normal_moves_object_poses``,
``normal_moves_hands``). Every ``collision_every`` steps (and once at the end) an offline
phase moves only the hand poses out of the object (``resolve_collisions``), as in the paper.

:class:`SceneFit` holds the whole optimisation state, so a job can checkpoint it
(:meth:`SceneFit.save`, tensors only, loaded with ``weights_only=True``) and resume bit for bit.
"""

from __future__ import annotations

import os
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch import Tensor, nn

from models.hand.collision import CollisionReport, ReferenceSurface, collision_loss, resolve_collisions

from .fields import BackgroundField, ObjectField
from .hands import HandField, hand_learning_rates
from .losses import (LossWeights, dssim_loss, l1_loss, lpips_status, normal_depth_consistency, pose_smoothness,
                     pyramid_l1)
from .optim import TemporalBatches, build_optimizer, sample_views
from .render import Backend, resolve_backend
from .scene import camera_centres, render_frame
from .sun import SunLight, rig_up


STATE_VERSION = 4
"""Version of :meth:`SceneFit.state_dict`'s layout (2: the epoch batch sampler's position; 3: the
background's normalised blend, whose splat sizes and meaning of colours differ; 4: the narrower
antialiased low-pass, ``render.types.ANTIALIAS_LOWPASS_VAR``, so older fits are not resumed)."""


#: The pose parameter kinds (object and hand pose deltas): held in the warm-up, ramped after it.
POSE_RATES = ("pose_rotation", "pose_translation", "hand_pose", "hand_transl")


@dataclass
class FitConfig:
    """Settings of :class:`SceneFit` / :func:`fit_scene`."""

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
    """Overrides of ``optim.default_learning_rates`` and ``hands.hand_learning_rates``."""
    lr_final_factor: float = 0.1
    """Every learning rate decays exponentially to this fraction at the last step."""
    optimise_poses: bool = True
    """Refine the per-frame object poses (se(3) deltas)."""
    pose_warmup_steps: int = 0
    """Steps at the start with object and hand poses held (appearance settles before poses move)."""
    pose_decay_after_warmup: bool = False
    """Decay the pose rates over the steps after the warm-up rather than from step 0, so a long
    warm-up does not spend the poses' large early rates while they are held."""
    pose_ramp_steps: int = 0
    """Steps over which the pose rates (object and hands) rise linearly from 0 once poses move.
    Adam's first steps are about lr whatever the gradient's size, so without a ramp poses that
    start at ground truth jump by about one rate per coordinate on their first visits."""
    coarse_to_fine_steps: int = 0
    """Steps from the start with the coarse-to-fine L1 (``coarse_pools``, weight
    ``weights.coarse`` per level) added to the photometric loss; 0: never."""
    coarse_pools: tuple[int, ...] = (4, 8, 16)
    """Block sizes (pixels) of the coarse-to-fine levels."""
    normal_from_step: int = 0
    """First step with the normal-depth consistency term."""
    normal_every: int = 1
    """The normal-depth term on every n-th step only, at n times its weight (same mean pull).
    Kept off the poses and hands it costs its own backward pass through the renderer, a third of
    a cpu-profile job step (RESULTS.md 2026-12-18 19:25)."""
    normal_moves_object_poses: bool = False
    """Let the normal-depth term's gradient reach the object poses. Off: the term shapes the
    canonical splats only. Its pose gradient is biased: at GT poses with the appearance settled
    it was 4x the photometric one and pointed the same way in 93 % of frames (with hands), and
    the benchmark box fit ends at 0.67 deg with it against 0.45 deg without (300 steps).
    Costs a second backward pass through the renderer per frame."""
    normal_moves_hands: bool = False
    """Let the normal-depth term's gradient reach the hand meshes (poses and pose MLP). Off: hand
    splats take their normals from the mesh, so the term had nothing to shape there but the hand
    geometry, and in the cpu-profile job it cost hand accuracy: MPVPE 6.75 mm with it, 6.47 mm
    without (RESULTS.md, 2026-12-18 09:23 / 09:25), and with it larger hand rates only drifted."""
    prune_every: int = 100
    """Prune transparent object splats every this many steps (0: never)."""
    prune_opacity: float = 0.05
    """Opacity below which a splat is pruned."""
    densify_every: int = 0
    """Split the object splats with the largest mean gradient every this many steps (0: never),
    until ``densify_until`` of the run: 3DGS's densification, for detail the initial cloud lacks."""
    densify_fraction: float = 0.05
    """Share of the object splats split at each densification."""
    densify_until: float = 0.5
    """Fraction of the run after which no splat is split (the new ones then settle)."""
    background_splats: int = 2000
    """Splats on the background sphere (0: no background field)."""
    background_radius: float = 10.0
    """Radius of the background sphere, metres."""
    background_learn_scales: bool = False
    """Optimise the background splat sizes (then it is rendered with the object every step,
    ~10x slower at 128 px); fixed sizes make it a precomputed backdrop."""
    collision_every: int = 0
    """Offline collision phase every this many steps (paper: 15,000; 0: only after the last step)."""
    collision_iterations: int = 100
    """Adam iterations of one offline phase per hand and frame (paper: 1,000)."""
    collision_self: bool = True
    """Also resolve self-collision between non-adjacent finger segments in the offline phase."""
    lpips_weights: str | None = None
    """Local LPIPS weights file; LPIPS is off (and reported so) without it."""
    backend: Backend = "auto"
    """Renderer backend."""
    antialias: bool = True
    """Render with the low-pass compensation (``render.geometry.lowpass_compensation``). Without
    it, sub-pixel surfels dilate the silhouettes and the poses drift away from the cameras (which
    makes the object smaller on screen). With it, the benchmark rigid fit reaches 0.32 deg /
    0.74 mm against 0.345 / 1.01, and the cpu-profile job's object reaches 1.43 deg / 1.43 mm
    against 1.51 / 2.35 (RESULTS.md, 2026-12-19 22:52 and 23:13)."""
    sun_light: bool = False
    """Add a learnable key light with ray-cast shadows (``sun.SunLight``, decomposed appearance
    only), started from the rig's up direction: hard cast shadows the SH transfer cannot hold
    otherwise pull the object's pose."""
    sun_strength: float = 0.5
    """The key light's initial strength (irradiance / pi)."""
    sun_direction: tuple[float, float, float] | None = None
    """The key light's initial direction (towards it, world frame) where known, e.g. from the
    studio's survey; None: the rig's up (``sun.rig_up``)."""
    seed: int = 0
    """Seed of the batch and view sampling and of the fields' initial weights."""

    def __post_init__(self) -> None:
        if self.normal_every < 1:
            raise ValueError(f"FitConfig.normal_every must be >= 1 (every n-th step), got {self.normal_every}")
        if self.sun_light and self.appearance != "decomposed":
            raise ValueError("FitConfig.sun_light needs the decomposed appearance (the key light multiplies its "
                             f"albedo), got appearance={self.appearance!r}")

    def to_attrs(self) -> dict:
        return asdict(self)


@dataclass
class FitResult:
    """What :func:`fit_scene` returns."""

    object_field: ObjectField
    background: BackgroundField | None
    hands: HandField | None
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
    collisions: list[dict] = field(default_factory=list)
    """One summary per offline collision phase."""


def _as_tensor(a, device, dtype=torch.float32) -> Tensor:
    return torch.as_tensor(np.asarray(a) if not isinstance(a, Tensor) else a).to(device, dtype)


class SceneFit:
    """The optimisation state of one HOPG fit: fields, optimiser, samplers, step, history.

    Args:
        images: Captured frames, uint8 display RGB (or floats in [0, 1]). [F, V, H, W, 3]
        K: Intrinsics (pinhole, no distortion). [V, 3, 3]
        world_to_cam: OpenCV extrinsics. [V, 4, 4]
        initial_poses: Given/tracked object_to_world. [F, 4, 4]
        points, normals: Canonical point cloud and its normals. [N, 3]
        colours: Linear point colours in [0, 1]. [N, 3]
        train_views: View indices used for fitting.
        config: Settings (defaults: :class:`FitConfig`).
        hands: Hand field (initial hand parameters); None for an object-only scene.
        hand_present: Which hands each frame shows, {side: [F] bool}; default: all, always.
        object_mesh: Closed canonical object surface (vertices [M, 3], faces [T, 3]) for the
            collision terms; None disables them.
        device: Where to optimise (default: the images' device, else CPU).
    """

    def __init__(self, images: np.ndarray | Tensor, K, world_to_cam, initial_poses, points, normals, colours,
                 train_views: list[int], config: FitConfig | None = None, hands: HandField | None = None,
                 hand_present: dict[str, np.ndarray] | None = None,
                 object_mesh: tuple[np.ndarray, np.ndarray] | None = None,
                 device: torch.device | str | None = None) -> None:
        cfg = self.config = config or FitConfig()
        self.device = torch.device(device) if device is not None else (
            images.device if isinstance(images, Tensor) else torch.device("cpu"))
        target = torch.as_tensor(images).to(self.device)
        self.target = target.float() / 255.0 if target.dtype == torch.uint8 else target.float()
        self.n_frames, _, self.height, self.width = self.target.shape[:4]
        self.w2c, self.K = _as_tensor(world_to_cam, self.device), _as_tensor(K, self.device)
        self.train_views = list(train_views)
        with torch.random.fork_rng(devices=[]):  # initial weights (specular MLP) from the seed alone
            torch.manual_seed(cfg.seed)
            self.obj = ObjectField(_as_tensor(points, self.device), _as_tensor(normals, self.device),
                                   _as_tensor(colours, self.device).clamp(0.02, 0.98),
                                   _as_tensor(initial_poses, self.device, torch.float64),
                                   appearance=cfg.appearance, sh_degree=cfg.sh_degree)
        self.hands = hands
        if hands is not None and hands.num_frames != self.n_frames:
            raise ValueError(f"hand field covers {hands.num_frames} frames, the images {self.n_frames}")
        sides = hands.sides if hands is not None else ()
        self.hand_present = {s: np.ones(self.n_frames, bool) if hand_present is None or s not in hand_present
                             else np.asarray(hand_present[s], bool) for s in sides}
        self.reference = None if object_mesh is None or hands is None else ReferenceSurface(*object_mesh, label="object")
        self.background = None
        if cfg.background_splats > 0:
            # The normalised blend exists only as a backdrop, which the gsplat backend does not take.
            backdrop = not cfg.background_learn_scales and resolve_backend(cfg.backend, self.device) != "gsplat"
            self.background = BackgroundField(camera_centres(self.w2c).mean(0), cfg.background_radius,
                                              cfg.background_splats, learn_scales=cfg.background_learn_scales,
                                              blend="normalised" if backdrop else "composited")
        self.sun = None
        if cfg.sun_light:
            start = rig_up(self.w2c) if cfg.sun_direction is None else torch.tensor(cfg.sun_direction, device=self.device)
            self.sun = SunLight(start, cfg.sun_strength)
        self.lpips_loss, self.lpips_report = lpips_status(cfg.lpips_weights)
        self.opt = self._make_optimizer()
        self.base_lrs = {g["name"]: g["lr"] for g in self.opt.param_groups}
        self.batches = TemporalBatches(self.n_frames, cfg.batch_frames, cfg.seed)
        self.view_gen = torch.Generator().manual_seed(cfg.seed + 1)
        self.step_index = 0
        self.losses: list[float] = []
        self.step_seconds: list[float] = []
        self.pruned = 0
        self.densified = 0
        self.mean_grad = torch.zeros(self.obj.num_gaussians, device=self.device)
        self.collisions: list[dict] = []

    # ---- setup -----------------------------------------------------------------------------
    def modules(self) -> dict[str, nn.Module]:
        mods: dict[str, nn.Module] = {"object": self.obj}
        if self.background is not None:
            mods["background"] = self.background
        if self.hands is not None:
            mods["hands"] = self.hands
        if self.sun is not None:
            mods["sun"] = self.sun
        return mods

    def _make_optimizer(self) -> torch.optim.Adam:
        frozen = () if self.config.optimise_poses else ("pose_rotation", "pose_translation")
        return build_optimizer(self.modules(), {**hand_learning_rates(), **self.config.learning_rates}, frozen)

    def sides_in(self, frame: int) -> tuple[str, ...]:
        """The hands present in ``frame``."""
        return tuple(s for s, present in self.hand_present.items() if present[frame])

    # ---- one step --------------------------------------------------------------------------
    def step(self) -> float:
        """One optimisation step on the next temporal batch; returns its total loss."""
        cfg, w = self.config, self.config.weights
        t0 = time.perf_counter()
        decay = self._decay_from(0)
        pose_factor = self._pose_ramp() * (self._decay_from(cfg.pose_warmup_steps) if cfg.pose_decay_after_warmup
                                           else decay)
        for g in self.opt.param_groups:
            g["lr"] = self.base_lrs[g["name"]] * (pose_factor if g["name"] in POSE_RATES else decay)
        self.opt.zero_grad(set_to_none=True)
        frames = self.batches.sample()
        total = 0.0
        posed, leaves = None, {}
        if self.hands is not None:
            # The batch's hand meshes are computed once. Each frame's render back-propagates only to
            # a detached copy of its vertices; the sum of those gradients goes through the hand
            # model (MLP, LBS) in one backward pass with the batch terms, not once per frame.
            posed = self.hands.posed(frames)
            leaves = {s: out.vertices.detach().requires_grad_(True) for s, out in posed.items()}
        for i, f in enumerate(frames):
            views = sample_views(self.train_views, cfg.views_per_frame, self.view_gen)
            frame_posed = None if posed is None else {s: replace(out, vertices=leaves[s][i:i + 1])
                                                      for s, out in posed.items()}
            rendered = render_frame(self.obj, self.background, f, self.w2c[views], self.K[views], self.width,
                                    self.height, cfg.backend, hands=self.hands, hand_sides=self.sides_in(f),
                                    posed=frame_posed, antialias=cfg.antialias, sun=self.sun)
            loss = photometric_loss(rendered.image, self.target[f, views], w, self.lpips_loss, self._coarse_pools())
            if self._normal_this_step():
                out = rendered.output
                normal = w.normal * cfg.normal_every * normal_depth_consistency(out.normals, out.pgsr_depth, out.alpha,
                                                                                self.K[views])
                kept = self._normal_free_tensors(leaves)
                if kept:
                    self._backward_keeping_grads(normal / len(frames), kept)
                    total += float(normal.detach()) / len(frames)
                else:
                    loss = loss + normal
            (loss / len(frames)).backward()
            total += float(loss.detach()) / len(frames)
        if posed is not None:
            reg = self.hands.regularisers(posed=posed)
            batch_loss = w.arap * reg["arap"] + w.laplacian * reg["laplacian"]
            if w.smooth > 0 and len(frames) >= 3:
                present = {s: self.hand_present[s][frames] for s in posed}
                batch_loss = batch_loss + w.smooth * self.hands.temporal_smoothness(posed=posed, present=present)
            if w.collision > 0 and self.reference is not None:
                batch_loss = batch_loss + w.collision * self._online_collision(frames, posed)
            sides = [s for s in posed if leaves[s].grad is not None]
            torch.autograd.backward([batch_loss] + [posed[s].vertices for s in sides],
                                    [torch.ones_like(batch_loss)] + [leaves[s].grad for s in sides])
            total += float(batch_loss.detach())
        if w.smooth > 0 and cfg.optimise_poses and len(frames) >= 3:
            smooth = w.smooth * pose_smoothness(self.obj.poses(torch.tensor(frames, device=self.device)),
                                                self.obj.means.detach())
            smooth.backward()
            total += float(smooth.detach())
        if w.background_smooth > 0 and self.background is not None:
            bg_smooth = w.background_smooth * self.background.smoothness()
            bg_smooth.backward()
            total += float(bg_smooth.detach())
        if self.step_index < cfg.pose_warmup_steps:
            for g in self.opt.param_groups:
                if g["name"] in POSE_RATES:
                    for p in g["params"]:
                        p.grad = None  # Adam skips parameters without gradients
        if cfg.densify_every and self.obj.means.grad is not None:
            self.mean_grad += self.obj.means.grad.detach().norm(dim=-1).to(self.mean_grad.dtype)
        self.opt.step()
        self.step_index += 1
        if cfg.prune_every and self.step_index % cfg.prune_every == 0 and self.step_index < cfg.steps:
            removed = self.obj.prune(cfg.prune_opacity)
            if removed:
                self.pruned += removed
                self._fields_changed()
        if (cfg.densify_every and self.step_index % cfg.densify_every == 0
                and self.step_index <= cfg.densify_until * cfg.steps):
            self.densify()
        if (cfg.collision_every and self.step_index % cfg.collision_every == 0 and self.step_index < cfg.steps):
            self.resolve_collisions()
        self.losses.append(total)
        self.step_seconds.append(time.perf_counter() - t0)
        return total

    def densify(self) -> int:
        """Split the ``densify_fraction`` of object splats with the largest summed mean-gradient
        norm since the last change of the fields; returns how many were added."""
        k = int(self.config.densify_fraction * self.obj.num_gaussians)
        if k == 0 or not bool((self.mean_grad > 0).any()):
            return 0
        gen = torch.Generator().manual_seed(self.config.seed * 100003 + self.step_index)
        added = self.obj.split(self.mean_grad.topk(k).indices, generator=gen)
        self.densified += added
        self._fields_changed()
        return added

    def _fields_changed(self) -> None:
        """After pruning or densifying: a new optimiser (the parameters were replaced) and fresh
        gradient sums."""
        self.opt = self._make_optimizer()
        self.mean_grad = torch.zeros(self.obj.num_gaussians, device=self.device)

    def _coarse_pools(self) -> tuple[int, ...]:
        """The coarse-to-fine levels of this step (none once ``coarse_to_fine_steps`` are done)."""
        return tuple(self.config.coarse_pools) if self.step_index < self.config.coarse_to_fine_steps else ()

    def _pose_ramp(self) -> float:
        """Factor on the pose rates this step: 0 -> 1 over ``pose_ramp_steps`` after the warm-up."""
        cfg = self.config
        if cfg.pose_ramp_steps <= 0:
            return 1.0
        return min(1.0, max(0.0, (self.step_index - cfg.pose_warmup_steps + 1) / cfg.pose_ramp_steps))

    def _decay_from(self, start: int) -> float:
        """Factor on a rate that decays exponentially from 1 at step ``start`` to
        ``lr_final_factor`` at the last step (1 before ``start``)."""
        cfg = self.config
        return cfg.lr_final_factor ** (max(self.step_index - start, 0) / max(cfg.steps - start - 1, 1))

    def _object_poses_move(self) -> bool:
        return self.config.optimise_poses and self.step_index >= self.config.pose_warmup_steps

    def _normal_this_step(self) -> bool:
        """Whether this step has the normal-depth term (``normal_from_step``, ``normal_every``)."""
        cfg = self.config
        start = cfg.normal_from_step
        return (cfg.weights.normal > 0 and self.step_index >= start
                and (self.step_index - start) % cfg.normal_every == 0)

    def _normal_free_tensors(self, leaves: dict[str, Tensor]) -> list[Tensor]:
        """The tensors the normal-depth term must not move: the object poses (once they move)
        and the batch's hand vertices (whose gradient goes on to the hand poses and MLP)."""
        kept: list[Tensor] = []
        if not self.config.normal_moves_object_poses and self._object_poses_move():
            kept += [self.obj.pose_rotation, self.obj.pose_translation]
        if not self.config.normal_moves_hands:
            kept += list(leaves.values())
        return kept

    @staticmethod
    def _backward_keeping_grads(loss: Tensor, tensors: list[Tensor]) -> None:
        """Back-propagate ``loss`` into everything but ``tensors``, whose gradients are left as
        they were (a second pass through the renderer: the graph is kept for the photometric
        loss's backward)."""
        kept = [None if t.grad is None else t.grad.clone() for t in tensors]
        loss.backward(retain_graph=True)
        for t, g in zip(tensors, kept):
            t.grad = g

    def _online_collision(self, frames: list[int], posed) -> Tensor:
        """Collision loss of the batch's hand vertices against the (detached) posed object, m^2."""
        terms = []
        poses = self.obj.poses(torch.tensor(frames, device=self.device)).detach()
        for i, f in enumerate(frames):
            R, t = poses[i, :3, :3], poses[i, :3, 3]
            for side in self.sides_in(f):
                canonical = (posed[side].vertices[i] - t) @ R  # world -> object frame
                loss, _ = collision_loss(canonical, self.reference)
                terms.append(loss)
        return torch.stack(terms).sum() if terms else torch.zeros((), device=self.device)

    def run(self, steps: int | None = None, on_step: Callable[["SceneFit"], None] | None = None) -> None:
        """Step until ``steps`` (default: the config's) have been taken, calling ``on_step`` after each."""
        end = self.config.steps if steps is None else min(steps, self.config.steps)
        while self.step_index < end:
            self.step()
            if on_step is not None:
                on_step(self)

    # ---- offline collision phase -----------------------------------------------------------
    def resolve_collisions(self) -> dict:
        """The offline phase: per frame and hand, Adam on that hand's pose deltas only, out of the
        object (and out of itself); the fields' hand deltas are updated in place."""
        if self.hands is None or (self.reference is None and not self.config.collision_self):
            return {}
        t0 = time.perf_counter()
        reports: list[CollisionReport] = []
        poses = self.obj.poses().detach().to(torch.float64)
        for side in self.hands.sides:
            h = self.hands.hands[side]
            frames = torch.as_tensor(np.nonzero(self.hand_present[side])[0], device=self.device)
            if len(frames) == 0:
                continue
            with torch.no_grad():
                pose0, transl0 = h.pose(frames).detach(), h.transl(frames).detach()
            pose, transl, report = resolve_collisions(
                h.volumetric, h.volumetric.betas, pose0, transl0, self.reference,
                iterations=self.config.collision_iterations, self_collision=self.config.collision_self,
                object_to_world=poses[frames].to(pose0.dtype))
            with torch.no_grad():
                h.hand_pose[frames] += (pose - pose0).to(h.hand_pose.dtype)
                h.hand_transl[frames] += (transl - transl0).to(h.hand_transl.dtype)
            reports.append(report)
        summary = {"step": self.step_index, "seconds": time.perf_counter() - t0,
                   "iterations": max((r.iterations for r in reports), default=0),
                   "max_penetration_before_mm": max((r.max_penetration_before_mm for r in reports), default=0.0),
                   "max_penetration_after_mm": max((r.max_penetration_after_mm for r in reports), default=0.0),
                   "self_penetration_after_mm": max((r.self_penetration_after_mm for r in reports), default=0.0),
                   "mean_displacement_mm": float(np.mean([r.mean_displacement_mm for r in reports])) if reports else 0.0}
        self.collisions.append(summary)
        return summary

    # ---- checkpoints -----------------------------------------------------------------------
    def state_dict(self) -> dict:
        """Everything needed to continue exactly: fields, optimiser, samplers, history (tensors)."""
        return {"version": STATE_VERSION, "modules": {k: m.state_dict() for k, m in self.modules().items()},
                "optimizer": self.opt.state_dict(), "base_lrs": dict(self.base_lrs),
                "batches_position": self.batches.position, "view_rng": self.view_gen.get_state(),
                "step": self.step_index, "losses": torch.tensor(self.losses, dtype=torch.float64),
                "step_seconds": torch.tensor(self.step_seconds, dtype=torch.float64), "pruned": self.pruned,
                "densified": self.densified, "mean_grad": self.mean_grad.clone(),
                "collisions": [{k: float(v) for k, v in c.items()} for c in self.collisions]}

    def load_fields(self, fields: dict[str, dict[str, Tensor]]) -> None:
        """Load fitted fields ({module name: state dict}, e.g. read back from ``hopg/fields``),
        resizing pruned or densified parameters to their saved shapes."""
        for name, module in self.modules().items():
            if name not in fields:
                raise KeyError(f"no saved state for the {name!r} field (saved: {sorted(fields)})")
            _match_shapes(module, fields[name])
            module.load_state_dict(fields[name])

    def load_state_dict(self, state: dict) -> None:
        if state.get("version") != STATE_VERSION:
            raise ValueError(f"checkpoint layout version {state.get('version', 1)}, this code writes {STATE_VERSION}: "
                             "it cannot be resumed exactly (delete it to start the fit again)")
        self.load_fields(state["modules"])
        self.opt = self._make_optimizer()
        self.opt.load_state_dict(state["optimizer"])
        self.base_lrs = dict(state["base_lrs"])
        self.batches.position = int(state["batches_position"])
        self.view_gen.set_state(state["view_rng"])
        self.step_index = int(state["step"])
        self.losses = state["losses"].tolist()
        self.step_seconds = state["step_seconds"].tolist()
        self.pruned = int(state["pruned"])
        self.densified = int(state.get("densified", 0))
        self.mean_grad = state.get("mean_grad", torch.zeros(self.obj.num_gaussians)).to(self.device)
        self.collisions = [dict(c) for c in state["collisions"]]

    def save(self, path: str | Path) -> Path:
        """Write a checkpoint atomically (temporary file, then rename)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".tmp-{path.name}")
        torch.save(self.state_dict(), tmp)
        os.replace(tmp, path)
        return path

    def load(self, path: str | Path) -> None:
        """Resume from :meth:`save`'s file (tensors and plain containers only: ``weights_only``)."""
        self.load_state_dict(torch.load(path, map_location=self.device, weights_only=True))

    # ---- results ---------------------------------------------------------------------------
    def result(self) -> FitResult:
        with torch.no_grad():
            poses = self.obj.poses().double().cpu().numpy()
        return FitResult(self.obj, self.background, self.hands, poses, self.losses, self.step_seconds, self.pruned,
                         self.lpips_report, self.collisions)


def _match_shapes(module: nn.Module, state: dict[str, Tensor]) -> None:
    """Resize parameters/buffers whose saved shape differs (pruned splats) before loading."""
    for name, value in state.items():
        owner_name, _, leaf = name.rpartition(".")
        owner = module.get_submodule(owner_name) if owner_name else module
        current = getattr(owner, leaf, None)
        if isinstance(current, Tensor) and current.shape != value.shape:
            if isinstance(current, nn.Parameter):
                setattr(owner, leaf, nn.Parameter(torch.empty_like(value, device=current.device)))
            else:
                owner.register_buffer(leaf, torch.empty_like(value, device=current.device))


def fit_scene(images: np.ndarray | Tensor, K, world_to_cam, initial_poses, points, normals, colours,
              train_views: list[int], config: FitConfig | None = None, hands: HandField | None = None,
              hand_present: dict[str, np.ndarray] | None = None,
              object_mesh: tuple[np.ndarray, np.ndarray] | None = None,
              device: torch.device | str | None = None) -> FitResult:
    """Run a whole fit (see :class:`SceneFit` for the arguments); with hands, the last offline
    collision phase runs after the last step."""
    fit = SceneFit(images, K, world_to_cam, initial_poses, points, normals, colours, train_views, config, hands,
                   hand_present, object_mesh, device)
    fit.run()
    if hands is not None:
        fit.resolve_collisions()
    return fit.result()


def photometric_loss(pred: Tensor, target: Tensor, weights: LossWeights, lpips_loss=None,
                     coarse_pools: tuple[int, ...] = ()) -> Tensor:
    """``w_l1 L1 + w_dssim D-SSIM (+ w_lpips LPIPS when available) (+ w_coarse pyramid L1 over
    coarse_pools)`` of [V, H, W, 3] images."""
    loss = weights.l1 * l1_loss(pred, target) + weights.dssim * dssim_loss(pred, target)
    if coarse_pools and weights.coarse > 0:
        loss = loss + weights.coarse * pyramid_l1(pred, target, coarse_pools)
    if lpips_loss is not None and weights.lpips > 0:
        loss = loss + weights.lpips * lpips_loss(pred, target)
    return loss


__all__ = ["STATE_VERSION", "FitConfig", "FitResult", "SceneFit", "fit_scene", "photometric_loss"]
