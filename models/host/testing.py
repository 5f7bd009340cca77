"""Small configs and synthetic inputs for HOST's tests and benchmarks (no data files needed)."""

from __future__ import annotations

import math
from typing import Any

import torch

from .config import HOSTConfig, host_config


MICRO_OVERRIDES: dict[str, Any] = dict(
    image_size=32, patch_size=8, width=64, heads=2, depth=4, dpt_taps=(0, 1, 2, 3), dpt_features=16,
    dpt_out_channels=(8, 16, 32, 32), pose_dim=64, pose_trunk_heads=4, pose_trunk_depth=1)
"""Overrides of the tiny preset that make :func:`micro_config` (usable in TrainConfig.overrides)."""


def micro_config(**overrides: Any) -> HOSTConfig:
    """The tiny preset shrunk to a fraction of a second per step on a CPU: 32 px, patch 8, C = 64, 4 blocks."""
    return host_config("tiny", **{**MICRO_OVERRIDES, **overrides})


def ring_cameras(views: int, size: int, radius: float = 0.6, fov_deg: float = 40.0,
                 generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Cameras on a horizontal ring looking at the origin: K [V, 3, 3], world_to_cam [V, 4, 4].

    World z is up; cameras are OpenCV (x right, y down, z forward). A generator jitters heights.
    """
    f = 0.5 * size / math.tan(math.radians(fov_deg) / 2)
    K = torch.tensor([[f, 0.0, (size - 1) / 2], [0.0, f, (size - 1) / 2], [0.0, 0.0, 1.0]]).expand(views, 3, 3)
    w2c = []
    for v in range(views):
        a = 2 * math.pi * v / views
        h = 0.0 if generator is None else float(torch.rand((), generator=generator)) * 0.2 - 0.1
        c = torch.tensor([radius * math.cos(a), radius * math.sin(a), h])
        z = -c / c.norm()
        x = torch.linalg.cross(z, torch.tensor([0.0, 0.0, 1.0]))
        x = x / x.norm()
        y = torch.linalg.cross(z, x)
        R = torch.stack([x, y, z])  # rows: camera axes in world
        T = torch.eye(4)
        T[:3, :3], T[:3, 3] = R, -R @ c
        w2c.append(T)
    return K.clone(), torch.stack(w2c)


def random_chunk(batch: int, frames: int, views: int, size: int, seed: int = 0) -> dict[str, torch.Tensor]:
    """Random images [B, F, V, 3, S, S] in [0, 1] with ring cameras and frame ids 0..F-1."""
    g = torch.Generator().manual_seed(seed)
    K, w2c = ring_cameras(views, size, generator=g)
    return {
        "images": torch.rand(batch, frames, views, 3, size, size, generator=g),
        "K": K.expand(batch, views, 3, 3).clone(),
        "world_to_cam": w2c.expand(batch, views, 4, 4).clone(),
        "frame_ids": torch.arange(frames).expand(batch, frames).clone(),
    }


__all__ = ["micro_config", "ring_cameras", "random_chunk"]
