"""Camera rigs for synthetic captures: a 360-degree ring of cameras looking at the workspace."""

from __future__ import annotations

import numpy as np

from storage.cameras import CameraRig


def look_at(center: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> np.ndarray:
    """world_to_cam [4, 4] of an OpenCV camera at ``center`` looking at ``target`` (z forward, y down)."""
    z = target - center
    z = z / np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:  # looking along up: pick any perpendicular
        x = np.cross(z, np.array([1.0, 0.0, 0.0]))
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ center
    return T


def ring_rig(n_views: int = 21, radius: float = 0.6, heights: tuple[float, float] = (-0.15, 0.35),
             size: tuple[int, int] = (128, 128), fov_deg: float = 40.0,
             target: tuple[float, float, float] = (0.0, 0.0, 0.0), fps: float = 30.0) -> CameraRig:
    """``n_views`` cameras evenly around a circle of ``radius`` (metres) about the z axis.

    Heights alternate across ``heights`` so the rig also sees from above and below, as a
    360-degree capture dome does. ``size`` is (width, height) in pixels.
    """
    width, height = size
    f = 0.5 * width / np.tan(np.radians(fov_deg) / 2)
    K = np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])
    lo, hi = heights
    names, poses = [], []
    for i in range(n_views):
        angle = 2 * np.pi * i / n_views
        z = lo + (hi - lo) * ((i * 0.618034) % 1.0)  # golden-ratio spread of heights
        center = np.array([radius * np.cos(angle), radius * np.sin(angle), z])
        names.append(f"cam{i:02d}")
        poses.append(look_at(center, np.asarray(target, dtype=np.float64)))
    return CameraRig(names, np.tile(K, (n_views, 1, 1)), np.zeros((n_views, 5)), np.stack(poses),
                     [width] * n_views, [height] * n_views, fps=fps)
