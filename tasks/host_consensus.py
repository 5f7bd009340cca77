"""Multi-view consensus of HOST's class maps: per-view guesses in, one 3D-consistent labelling out.

A calibrated rig sees every surface point from many cameras, but HOST labels each view alone, so a
view can miss a finger, call a patch of backdrop "object" or swap left and right. This step fuses
the views in 3D, per frame:

1. Visual hull. A voxel of a grid over the rig's common field of view is occupied when at least
   ``hull_agreement`` of the views whose image it falls in call its pixel foreground (hand or
   object). The foreground union's silhouette is what every view sees whatever the occlusions, so
   this vote needs no depth; a few views may be wrong without carving the hull.
2. Labels. Each occupied voxel takes the mean class distribution (left, right, object) of the views
   that see it on their surface: where the view's predicted depth agrees with the voxel's depth
   within ``visible_tolerance_m``. A hull voxel no view sees that way (the hull's phantom volume
   between the hands and the object) gets no label.
3. Back-projection. Every foreground pixel's ray is marched through the grid; the first occupied
   labelled voxels along it decide how the pixel's hand probability splits between left and right
   (it keeps its own split where they hold no hand), and a ray that meets no occupied voxel becomes
   background. The view's own outline and its hand / object boundary are kept: they are finer
   than the voxels (5 mm on the reference rig, where a thin tool is two voxels across and every
   grasp puts hand voxels against the object), so relabelling hand against object measured worse
   than the views' own labels even from exact masks. Left against right is what one view cannot
   tell and 21 views agree on.

Only the class maps change; HOST's depth stays. Grids are a few hundred thousand voxels, so a frame
of 21 views costs well under a second on a CPU (benchmarks/host.py --eval reports IoU before/after).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from storage.cameras import pixel_rays
from tasks.tracking_types import DepthCameras


@dataclass(frozen=True)
class ConsensusConfig:
    grid: int = 64
    """Voxels per side of the cube over the rig's common field of view."""
    hull_agreement: float = 0.8
    """Share of the views containing a voxel that must call it foreground (the rest may be wrong)."""
    min_views: int = 3
    """A voxel inside fewer views' images is left empty (too weakly observed to vote on)."""
    foreground_threshold: float = 0.5
    """A pixel votes foreground when 1 - P(background) is at least this."""
    visible_tolerance_m: float = 0.015
    """A view sees a voxel on its surface when its predicted depth is within this of the voxel's."""
    hand_decision: float = 0.5
    """The fused left / right verdict replaces a pixel's own only where one side holds this share."""
    label_samples: int = 3
    """Occupied ray samples (half a voxel apart) past a pixel's first hull hit whose labels it takes."""


@dataclass(frozen=True)
class VoxelGrid:
    """An axis-aligned cube: voxel centres origin + (i + 0.5) * voxel along each world axis."""

    origin: np.ndarray  # [3]
    voxel: float
    size: int

    def centres(self) -> np.ndarray:
        idx = (np.arange(self.size) + 0.5) * self.voxel
        g = np.stack(np.meshgrid(idx, idx, idx, indexing="ij"), axis=-1).reshape(-1, 3)
        return g + self.origin


def project_distorted(cam, K, dist):
    """Camera-frame points [..., 3] (z > 0) -> pixels [..., 2] through OpenCV's 5-term distortion
    (k1, k2, p1, p2, k3); the same model as cv2.projectPoints, ~20x faster on a voxel grid. NumPy
    arrays or torch tensors (the stereo sweep projects millions of points); z is clamped at 1e-6."""
    stack = torch.stack if isinstance(cam, torch.Tensor) else np.stack
    k1, k2, p1, p2, k3 = dist[:5]
    z = cam[..., 2].clip(1e-6, None)
    x, y = cam[..., 0] / z, cam[..., 1] / z
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return stack([K[0, 0] * xd + K[0, 1] * yd + K[0, 2], K[1, 1] * yd + K[1, 2]], -1)


def rig_focus(world_to_cam: np.ndarray) -> np.ndarray:
    """The world point nearest (least squares) to every camera's optical axis: where the rig looks."""
    R, t = world_to_cam[:, :3, :3], world_to_cam[:, :3, 3]
    centres = -np.einsum("vji,vj->vi", R, t)
    axes = R[:, 2]  # optical axis (camera z) in world
    A, b = np.zeros((3, 3)), np.zeros(3)
    for c, d in zip(centres, axes):
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ c
    if np.linalg.cond(A) > 1e8:
        raise ValueError("the cameras' optical axes are parallel: the rig has no common focus")
    return np.linalg.solve(A, b)


def rig_grid(cameras: DepthCameras, size: int) -> VoxelGrid:
    """A cube about the rig's focus, as wide as the median camera's field of view there."""
    focus = rig_focus(cameras.world_to_cam)
    R, t = cameras.world_to_cam[:, :3, :3], cameras.world_to_cam[:, :3, 3]
    depth = (np.einsum("vij,j->vi", R, focus) + t)[:, 2]
    half_w = depth * (cameras.width / 2) / cameras.K[:, 0, 0]
    half_h = depth * (cameras.height / 2) / cameras.K[:, 1, 1]
    half = float(np.median(np.maximum(half_w, half_h)))
    return VoxelGrid(focus - half, 2 * half / size, size)


class ViewConsensus:
    """Fuses one capture's per-view class maps frame by frame (cameras and rays computed once)."""

    def __init__(self, cameras: DepthCameras, config: ConsensusConfig = ConsensusConfig()) -> None:
        if cameras.n_views < config.min_views:
            raise ValueError(f"consensus needs at least {config.min_views} views, the rig has {cameras.n_views}")
        self.cameras, self.config = cameras, config
        self.grid = rig_grid(cameras, config.grid)
        centres = self.grid.centres()
        V, h, w = cameras.n_views, cameras.height, cameras.width
        self.pixel = np.full((V, len(centres)), -1, np.int64)  # flat pixel index, -1 = outside
        self.z = np.zeros((V, len(centres)), np.float32)
        for v in range(V):
            R, t = cameras.world_to_cam[v, :3, :3], cameras.world_to_cam[v, :3, 3]
            cam = centres @ R.T + t
            front = cam[:, 2] > 1e-3
            uv = np.rint(project_distorted(cam[front], cameras.K[v], cameras.dist[v])).astype(np.int64)
            inside = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
            sel = np.flatnonzero(front)[inside]
            self.pixel[v, sel] = uv[inside, 1] * w + uv[inside, 0]
            self.z[v] = cam[:, 2]
        # Ray marching: world samples along every pixel's ray, every half voxel across the cube.
        focus_depth = np.array([(cameras.world_to_cam[v, :3, :3] @ (self.grid.origin + self.grid.voxel * self.grid.size / 2)
                                 + cameras.world_to_cam[v, :3, 3])[2] for v in range(V)])
        half_diag = np.sqrt(3) * self.grid.voxel * self.grid.size / 2
        steps = int(np.ceil(2 * half_diag / (self.grid.voxel / 2)))
        self.ray_depths = [np.linspace(d - half_diag, d + half_diag, steps) for d in focus_depth]
        self.rays = [pixel_rays(cameras.K[v], cameras.dist[v], w, h) for v in range(V)]  # [h*w, 3] each

    def fuse(self, probs: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """probs [V, 4, h, w] (bg, left, right, object), depth [V, h, w] metres -> fused probs, same shape."""
        cfg, V = self.config, self.cameras.n_views
        fg_prob = 1.0 - probs[:, 0]
        # Carve with each view's foreground grown by a pixel: a voxel's centre may fall just off a
        # finger two pixels wide that the voxel itself overlaps.
        grown = torch.nn.functional.max_pool2d(torch.from_numpy(np.ascontiguousarray(fg_prob))[:, None], 3, 1, 1)
        grown = grown[:, 0].reshape(V, -1).numpy()
        inside = self.pixel >= 0
        pix = np.where(inside, self.pixel, 0)
        fg = np.take_along_axis(grown, pix, axis=1) >= cfg.foreground_threshold
        n_in = inside.sum(0)
        votes = (fg & inside).sum(0)
        occupied = (n_in >= cfg.min_views) & (votes >= cfg.hull_agreement * np.maximum(n_in, 1))
        occ = np.flatnonzero(occupied)
        labels = np.zeros((self.grid.size ** 3, 3), np.float32)
        if len(occ):
            flat = probs.reshape(V, probs.shape[1], -1)
            d_pred = np.take_along_axis(depth.reshape(V, -1), pix[:, occ], axis=1)
            seen = inside[:, occ] & (np.abs(d_pred - self.z[:, occ]) <= cfg.visible_tolerance_m)
            cls = np.stack([np.take_along_axis(flat[:, c], pix[:, occ], axis=1) for c in (1, 2, 3)], -1)
            summed = (cls * seen[..., None]).sum(0)
            labels[occ] = summed / np.maximum(summed.sum(-1, keepdims=True), 1e-6)
        return self._relabel(probs, occupied, labels)

    def _relabel(self, probs: np.ndarray, occupied: np.ndarray, labels: np.ndarray) -> np.ndarray:
        """Each view's foreground pixels take the fused labels of the first occupied voxels along
        their rays (``label_samples`` of them, half a voxel apart); pixels whose ray misses the hull
        become background. The view keeps its own outline: the hull only removes and relabels."""
        cfg, g, n = self.config, self.grid, self.grid.size
        V, _, h, w = probs.shape
        occ = occupied.reshape(n, n, n)
        out = probs.reshape(V, 4, h * w).copy()
        for v in range(V):
            rows = np.flatnonzero(out[v, 0] < 1.0 - cfg.foreground_threshold)
            if len(rows) == 0:
                continue
            R, t = self.cameras.world_to_cam[v, :3, :3], self.cameras.world_to_cam[v, :3, 3]
            pts = (-R.T @ t) + (self.rays[v][rows] @ R)[:, None, :] * self.ray_depths[v][None, :, None]
            ijk = np.floor((pts - g.origin) / g.voxel).astype(np.int64)
            valid = ((ijk >= 0) & (ijk < n)).all(-1)
            ijk = np.clip(ijk, 0, n - 1)
            hit = valid & occ[ijk[..., 0], ijk[..., 1], ijk[..., 2]]  # [P, S]
            missed = ~hit.any(1)
            flat_idx = (ijk[..., 0] * n + ijk[..., 1]) * n + ijk[..., 2]
            lab = labels[flat_idx]  # [P, S, 3]; zero for voxels no view sees on its surface
            labelled = hit & (lab.sum(-1) > 0)
            take = labelled & (np.cumsum(labelled, axis=1) <= cfg.label_samples)
            fused = (lab * take[..., None]).sum(1)  # [P, 3]
            hands = fused[:, :2].sum(-1, keepdims=True)
            own = out[v, 1:, rows].copy()  # [P, 3]
            own_hands = own[:, :2].sum(-1, keepdims=True)
            ratio = fused[:, :2] / np.maximum(hands, 1e-6)
            decided = (hands > 1e-6) & (ratio.max(-1, keepdims=True) >= cfg.hand_decision)
            split = np.where(decided, own_hands * ratio, own[:, :2])
            own[:, :2] = split
            out[v, 1:, rows] = np.where(missed[:, None], 0.0, own)
            out[v, 0, rows] = np.where(missed, 1.0, out[v, 0, rows])
        return out.reshape(V, 4, h, w)


__all__ = ["ConsensusConfig", "ViewConsensus", "VoxelGrid", "project_distorted", "rig_focus", "rig_grid"]
