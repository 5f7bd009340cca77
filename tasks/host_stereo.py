"""Multi-view stereo refinement of HOST's depth: the rig's calibration turns 21 guesses into a measurement.

HOST predicts each view's depth from image content alone, ~3 cm off at 0.6 m (AbsRel 0.05), while
tracking's ICP gates are 4-8 mm. The calibrated rig measures depth directly: a surface point at the
right depth looks the same in the neighbouring views. Per frame and reference view this is a
residual plane sweep around HOST's own depth:

1. Hypotheses. Every foreground pixel (HOST's class maps) tries depths d + offset about its current
   depth d (HOST's at first): a coarse sweep of +-8 cm in 8 mm steps, then +-1 cm in 1 mm steps.
2. Photo-consistency. Each hypothesis is projected into the ``neighbours`` views whose optical axes
   are between ``min_angle_deg`` and ``max_angle_deg`` away (a wider angle measures depth more
   finely; a too wide one sees another side of the surface); the cost is the truncated absolute
   colour difference plus that of the colour gradients. A neighbour whose own HOST depth puts a
   surface clearly in front of the point (``occlusion_m``) does not vote, and the cost is the mean
   of the ``best_of`` lowest neighbour costs, so a hand in front of the object in one view is out-voted.
3. Aggregation. Costs are box-filtered over ``window`` x ``window`` pixels of the reference view
   (over foreground pixels only): HOST's error changes slowly across a surface, so neighbouring
   pixels share their offset, and single pixels at 96 px are too noisy alone.
4. Decision. The lowest-cost offset, refined to sub-step by a parabola through its neighbours,
   replaces HOST's depth where the cost curve has a clear minimum: its lowest cost is at most
   ``max_cost_ratio`` times the median cost over all offsets. Elsewhere (textureless patches,
   pixels no neighbour sees) HOST's depth stays.

Only depth changes; class maps are untouched. On the reference rig (21 views at 96 px, f = 179 px)
one pixel of neighbour disparity is 5-8 mm of depth, so bilinear sampling and the sub-step fit
carry the precision below that. benchmarks/host_eval.py reports depth AbsRel with and without.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as Fn

from storage.cameras import pixel_rays
from tasks.host_consensus import project_distorted
from tasks.tracking_types import DepthCameras


@dataclass(frozen=True)
class StereoConfig:
    sweeps: tuple[tuple[float, float], ...] = ((0.08, 0.008), (0.01, 0.001))
    """(half range, step) of each sweep in metres, coarse to fine, each about the previous result:
    HOST's errors reach several centimetres; the fine step is a twentieth of a pixel of disparity."""
    neighbours: int = 4
    """Views each reference view is compared with."""
    min_angle_deg: float = 15.0
    max_angle_deg: float = 60.0
    best_of: int = 2
    """A hypothesis' cost: the mean of this many lowest neighbour costs (occlusions out-voted)."""
    window: int = 5
    """Side of the square (pixels) over which costs are aggregated."""
    truncation: float = 0.15
    """Colour differences (images in [0, 1]) are clipped here so one outlier cannot dominate."""
    gradient_weight: float = 1.0
    occlusion_m: float = 1.0
    """A neighbour whose predicted depth is this much in front of the point sees something else.
    HOST's own depth is too rough for the test (at 2 cm, depth AbsRel after the sweep was 0.034 on
    held-out captures, with no test 0.021): the ``best_of`` vote handles occlusions instead."""
    max_cost_ratio: float = 0.6
    """The refined depth is kept where the lowest cost is at most this share of the median cost."""
    foreground_threshold: float = 0.5
    consistency_m: float = 0.005
    """Two views agree on a pixel when its refined point lies this close to the other's refined depth."""
    min_consistent_views: int = 3
    """A refined pixel is kept for tracking when this many other views agree with it (COLMAP's
    geometric filter); measured on held-out captures this keeps about half the object's pixels at a
    median error of 2-3 mm, against 5-6 mm and a 3 cm tail unfiltered."""


def choose_neighbours(world_to_cam: np.ndarray, count: int, min_angle_deg: float,
                      max_angle_deg: float) -> list[list[int]]:
    """Per view, the ``count`` views whose optical axes are nearest to it within the angle band."""
    axes = world_to_cam[:, :3, :3][:, 2]
    angle = np.degrees(np.arccos(np.clip(axes @ axes.T, -1.0, 1.0)))
    out = []
    for v in range(len(axes)):
        band = [int(n) for n in np.argsort(angle[v]) if n != v and min_angle_deg <= angle[v, n] <= max_angle_deg]
        out.append(band[:count])
    return out


def _features(images: torch.Tensor) -> torch.Tensor:
    """[V, 3, h, w] colours -> [V, 5, h, w]: colours, and the x / y gradients (central differences)
    of their grey level, which see texture under a shading difference that shifts all colours."""
    grey = images.mean(dim=1, keepdim=True)
    padded = Fn.pad(grey, (1, 1, 1, 1), mode="replicate")
    gx = (padded[..., 1:-1, 2:] - padded[..., 1:-1, :-2]) / 2
    gy = (padded[..., 2:, 1:-1] - padded[..., :-2, 1:-1]) / 2
    return torch.cat([images, gx, gy], dim=1)


class StereoRefiner:
    """Refines one capture's HOST depth frame by frame (rays, neighbours and poses computed once)."""

    def __init__(self, cameras: DepthCameras, config: StereoConfig = StereoConfig()) -> None:
        self.cameras, self.config = cameras, config
        self.neighbours = choose_neighbours(cameras.world_to_cam, config.neighbours, config.min_angle_deg,
                                            config.max_angle_deg)
        h, w = cameras.height, cameras.width
        self.rays = torch.stack([torch.from_numpy(pixel_rays(cameras.K[v], cameras.dist[v], w, h)).float()
                                 for v in range(cameras.n_views)])  # [V, h*w, 3]
        self.w2c = torch.from_numpy(cameras.world_to_cam).float()
        self.K = torch.from_numpy(cameras.K).float()
        self.dist = torch.from_numpy(cameras.dist).float()

    def _sample(self, maps: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
        """Bilinear samples of maps [C, h, w] at pixels uv [P, D, 2] -> [P, D, C] (NaN outside)."""
        h, w = maps.shape[-2:]
        grid = torch.stack([(uv[..., 0] + 0.5) / w * 2 - 1, (uv[..., 1] + 0.5) / h * 2 - 1], dim=-1)
        out = Fn.grid_sample(maps[None], grid[None], mode="bilinear", padding_mode="zeros", align_corners=False)
        out = out[0].permute(1, 2, 0)
        inside = (uv[..., 0] >= 0) & (uv[..., 0] <= w - 1) & (uv[..., 1] >= 0) & (uv[..., 1] <= h - 1)
        return out.masked_fill(~inside[..., None], float("nan"))

    @torch.no_grad()
    def refine(self, images: torch.Tensor, depth: np.ndarray, foreground: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """images [V, 3, h, w] in [0, 1], depth [V, h, w] metres, foreground [V, h, w] probability ->
        (refined depth [V, h, w], refined [V, h, w] bool: where a sweep replaced HOST's depth)."""
        feats = _features(images.float().cpu())
        d = torch.from_numpy(np.asarray(depth, np.float32))
        fg = torch.from_numpy(np.asarray(foreground) >= self.config.foreground_threshold) & (d > 0)
        refined = torch.zeros_like(fg)
        for half, step in self.config.sweeps:
            n = int(round(half / step))
            d, moved = self._sweep(feats, d, fg, torch.arange(-n, n + 1, dtype=torch.float32) * step)
            refined |= moved
        return d.numpy(), refined.numpy()

    def _sweep(self, feats: torch.Tensor, d0: torch.Tensor, fg: torch.Tensor,
               offsets: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One sweep of ``offsets`` about depth d0 [V, h, w] at the foreground pixels."""
        cfg = self.config
        V, _, h, w = feats.shape
        out, refined = d0.clone(), torch.zeros_like(fg)
        D = len(offsets)
        maps = torch.cat([feats, d0[:, None]], dim=1)  # what a neighbour is sampled for: features, depth
        for v in range(V):
            idx = torch.nonzero(fg[v].flatten()).flatten()
            if len(idx) == 0 or not self.neighbours[v]:
                continue
            hyp = d0[v].flatten()[idx][:, None] + offsets[None]  # [P, D]
            cam_pts = self.rays[v][idx][:, None, :] * hyp[..., None]  # [P, D, 3] in view v
            R, t = self.w2c[v, :3, :3], self.w2c[v, :3, 3]
            world = (cam_pts - t) @ R  # R^T (x - t)
            ref = feats[v].flatten(1)[:, idx].T[:, None, :]  # [P, 1, C]
            costs = []
            for n in self.neighbours[v]:
                Rn, tn = self.w2c[n, :3, :3], self.w2c[n, :3, 3]
                cam_n = world @ Rn.T + tn
                uv = project_distorted(cam_n, self.K[n], self.dist[n])
                sampled = self._sample(maps[n], uv)  # [P, D, C + 1]
                diff = (sampled[..., :-1] - ref).abs().clamp(max=cfg.truncation)
                cost = diff[..., :3].mean(-1) + cfg.gradient_weight * diff[..., 3:].mean(-1)
                seen = sampled[..., -1]
                occluded = (seen > 0) & (seen < cam_n[..., 2] - cfg.occlusion_m)
                costs.append(cost.masked_fill(occluded | (cam_n[..., 2] <= 0), float("nan")))
            # A neighbour that cannot see a hypothesis (outside its image, occluded) gives it the
            # largest cost a visible one can have, so the lowest ``best_of`` still rank it last.
            worst = cfg.truncation * (1 + cfg.gradient_weight)
            stack = torch.nan_to_num(torch.stack(costs), nan=worst)  # [Nn, P, D]
            k = min(cfg.best_of, len(costs))
            per_pixel = torch.sort(stack, dim=0).values[:k].mean(0)  # [P, D]
            # Aggregate over the window: a [D, h, w] volume of foreground costs, box-filtered.
            vol = torch.zeros(D, h * w)
            has = torch.zeros(D, h * w)
            vol[:, idx] = per_pixel.T
            has[:, idx] = 1.0
            pad = cfg.window // 2
            num = Fn.avg_pool2d(vol.view(D, 1, h, w), cfg.window, 1, pad, count_include_pad=False).view(D, -1)
            den = Fn.avg_pool2d(has.view(D, 1, h, w), cfg.window, 1, pad, count_include_pad=False).view(D, -1)
            a = (num[:, idx] / den[:, idx].clamp_min(1e-6)).T  # [P, D]
            j = a.argmin(dim=1)
            lowest = a.gather(1, j[:, None])[:, 0]
            median = a.median(dim=1).values
            clear = (lowest <= cfg.max_cost_ratio * median) & (j > 0) & (j < D - 1)
            jl, jr = (j - 1).clamp(min=0), (j + 1).clamp(max=D - 1)
            cl, cr = a.gather(1, jl[:, None])[:, 0], a.gather(1, jr[:, None])[:, 0]
            curvature = cl - 2 * lowest + cr
            sub = torch.where(curvature > 1e-9, 0.5 * (cl - cr) / curvature.clamp_min(1e-9), torch.zeros_like(lowest))
            offset = offsets[0] + (j.float() + sub.clamp(-0.5, 0.5)) * (offsets[1] - offsets[0])
            pix = idx[clear]
            out[v].view(-1)[pix] = d0[v].flatten()[pix] + offset[clear]
            refined[v].view(-1)[pix] = True
        return out, refined

    @torch.no_grad()
    def agreeing_views(self, depth: np.ndarray) -> np.ndarray:
        """depth [V, h, w] (0 = none) -> [V, h, w] count of other views whose depth map holds each
        pixel's 3D point within ``consistency_m`` (a point another view should see but does not
        see there is a wrong depth, or an occlusion; several views agreeing is neither)."""
        d = torch.from_numpy(np.asarray(depth, np.float32))
        V, h, w = d.shape
        count = torch.zeros(V, h * w)
        for v in range(V):
            R, t = self.w2c[v, :3, :3], self.w2c[v, :3, 3]
            world = (self.rays[v] * d[v].flatten()[:, None] - t) @ R  # [h*w, 3]
            for n in range(V):
                if n == v:
                    continue
                cam = world @ self.w2c[n, :3, :3].T + self.w2c[n, :3, 3]
                seen = self._sample(d[n][None], project_distorted(cam, self.K[n], self.dist[n])[None])[0, :, 0]
                count[v] += (torch.nan_to_num((seen - cam[:, 2]).abs(), nan=1.0) < self.config.consistency_m).float()
        count[d.flatten(1) <= 0] = 0
        return count.view(V, h, w).numpy()

    def measure(self, images: torch.Tensor, depth: np.ndarray, foreground: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The sweep and the geometric filter: (dense refined depth, filtered depth: 0 where fewer than
        ``min_consistent_views`` agree or the pixel is background), both [V, h, w] metres."""
        dense, _ = self.refine(images, depth, foreground)
        agree = self.agreeing_views(dense)
        keep = (agree >= self.config.min_consistent_views) & (np.asarray(foreground) >= self.config.foreground_threshold)
        return dense, np.where(keep, dense, 0.0).astype(np.float32)


__all__ = ["StereoConfig", "StereoRefiner", "choose_neighbours"]
