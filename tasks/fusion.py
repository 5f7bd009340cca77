"""Canonical object model: a sparse voxel grid that averages aligned observations.

Every voxel keeps running sums of the canonical points, normals and colours that fell in it, so
fusing a frame is one sort-and-add (no KD-tree, no re-estimation per frame) and noise averages
out as frames accumulate. The final cloud keeps voxels seen often enough, drops statistical
outliers and projects every point onto its local weighted plane (moving least squares), whose normal
becomes the point's normal. The ICP target is the same MLS-smoothed cloud, refreshed every few frames.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from tasks.tracking_types import CanonicalCloud


@dataclass(frozen=True)
class FusionConfig:
    """voxel_m: model voxel edge; min_count: observations a voxel needs to be kept in the output;
    outlier_neighbours / outlier_std_ratio: statistical outlier removal; normal_radius_m: radius of
    the final normal estimation."""

    voxel_m: float = 0.0025
    min_count: int = 3
    outlier_neighbours: int = 16
    outlier_std_ratio: float = 2.0
    normal_radius_m: float = 0.006
    neighbours: int = 16
    refresh_every: int = 10


def voxel_keys(points: np.ndarray, voxel: float) -> np.ndarray:
    """One int64 key per point [N] (21 bits per axis, +-2.6 km at 2.5 mm)."""
    idx = np.floor(points / voxel).astype(np.int64) + (1 << 20)
    return (idx[:, 0] << 42) | (idx[:, 1] << 21) | idx[:, 2]


def voxel_average(points: np.ndarray, voxel: float, *attrs: np.ndarray) -> tuple[np.ndarray, ...]:
    """Mean point (and mean of each attr [N, k]) per occupied voxel: ([M, 3], [M, k]...)."""
    keys = voxel_keys(points, voxel)
    uniq, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
    return tuple(segment_sums(inverse, a, len(uniq)) / counts[:, None] for a in (points, *attrs))


def segment_sums(inverse: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    """Row sums of values [N, k] grouped by inverse [N] into [n, k] (bincount: far faster than add.at)."""
    return np.stack([np.bincount(inverse, weights=values[:, j], minlength=n) for j in range(values.shape[1])], axis=1)


def mls_project(points: np.ndarray, normals: np.ndarray, weights: np.ndarray, k: int,
                radius: float) -> tuple[np.ndarray, np.ndarray]:
    """One step of moving least squares: fit a weighted plane to each point's k nearest neighbours
    (within ``radius``) and project the point onto it. Voxel averaging leaves the surface as thick
    as the depth noise (noisy points spill into neighbouring voxels); this removes that thickness.
    Returns projected points [P, 3] and plane normals [P, 3] oriented like ``normals``."""
    if len(points) <= k:
        return points, normals
    dist, idx = cKDTree(points).query(points, k=k, distance_upper_bound=radius, workers=-1)
    found = np.isfinite(dist)
    idx = np.where(found, idx, np.arange(len(points))[:, None])
    w = np.where(found, weights[idx], 0.0)
    w = w / w.sum(axis=1, keepdims=True)
    nb = points[idx]  # [P, k, 3]
    centroid = np.einsum("pk,pkd->pd", w, nb)
    diff = nb - centroid[:, None]
    cov = np.einsum("pk,pki,pkj->pij", w, diff, diff)
    _, vec = np.linalg.eigh(cov)
    n = vec[:, :, 0]
    n = np.where((np.sum(n * normals, axis=1) < 0)[:, None], -n, n)
    enough = found.sum(axis=1) >= 6
    projected = points - np.sum((points - centroid) * n, axis=1, keepdims=True) * n
    return np.where(enough[:, None], projected, points), np.where(enough[:, None], n, normals)


class CanonicalModel:
    """The growing model. Points [M, 3] canonical, normals [M, 3] (unit), colours [M, 3] in [0, 1]."""

    def __init__(self, config: FusionConfig = FusionConfig()) -> None:
        self.config = config
        self.keys = np.zeros(0, np.int64)
        self.sums = np.zeros((0, 9))  # point xyz, normal xyz, colour rgb
        self.counts = np.zeros(0, np.int64)
        self._cloud: o3d.geometry.PointCloud | None = None
        self._fused_since_refresh = 0
        self._refreshes = 0

    def __len__(self) -> int:
        return int(len(self.keys))

    def fuse(self, points: np.ndarray, normals: np.ndarray, colours: np.ndarray) -> None:
        """Add canonical observations: points, normals [N, 3], colours [N, 3] in [0, 1]."""
        if len(points) == 0:
            return
        keys = np.concatenate([self.keys, voxel_keys(points, self.config.voxel_m)])
        sums = np.concatenate([self.sums, np.concatenate([points, normals, colours], axis=1)])
        counts = np.concatenate([self.counts, np.ones(len(points), np.int64)])
        self.keys, inverse = np.unique(keys, return_inverse=True)
        self.sums = segment_sums(inverse, sums, len(self.keys))
        self.counts = np.bincount(inverse, weights=counts, minlength=len(self.keys)).astype(np.int64)
        self._fused_since_refresh += 1

    def arrays(self, min_count: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(points, normals, colours, counts) of voxels seen at least ``min_count`` times."""
        keep = self.counts >= min_count
        mean = self.sums[keep] / self.counts[keep, None]
        normals = mean[:, 3:6]
        normals = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        return mean[:, :3], normals, mean[:, 6:9], self.counts[keep]

    def target(self) -> o3d.geometry.PointCloud:
        """The model as an open3d cloud with normals (the ICP target), MLS-smoothed; rebuilt after
        after 1, 2, ... up to ``refresh_every`` fused frames (the model changes slowly once it covers the object)."""
        cfg = self.config
        due = min(cfg.refresh_every, 1 + self._refreshes)  # often while the model grows, then rarely
        if self._cloud is None or self._fused_since_refresh >= due:
            self._refreshes += 1
            self._fused_since_refresh = 0
            points, normals, _, counts = self.arrays()
            points, normals = mls_project(points, normals, counts.astype(np.float64), cfg.neighbours,
                                          cfg.normal_radius_m)
            cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
            cloud.normals = o3d.utility.Vector3dVector(normals)
            self._cloud = cloud
        return self._cloud

    def finalise(self) -> CanonicalCloud:
        """Kept voxels, without statistical outliers, normals re-estimated from the fused surface."""
        cfg = self.config
        points, normals, colours, counts = self.arrays(cfg.min_count)
        if len(points) < cfg.outlier_neighbours + 1:
            return CanonicalCloud(points, normals, colours, counts)
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
        _, keep = cloud.remove_statistical_outlier(cfg.outlier_neighbours, cfg.outlier_std_ratio)
        keep = np.asarray(keep, dtype=np.int64)
        points, normals = mls_project(points[keep], normals[keep], counts[keep].astype(np.float64),
                                      cfg.neighbours, cfg.normal_radius_m)
        return CanonicalCloud(points, normals, colours[keep], counts[keep])
