"""Synthetic cameras and splat sets for the renderer's tests, benchmark and figures."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass
class SplatScene:
    """Renderer inputs for one synthetic scene (see ``render`` for shapes)."""

    means: Tensor
    quats: Tensor
    scales: Tensor
    opacities: Tensor
    colors: Tensor
    labels: Tensor
    world_to_cam: Tensor
    K: Tensor
    width: int
    height: int

    def args(self) -> tuple:
        """Positional arguments for ``render`` (means ... height)."""
        return (
            self.means, self.quats, self.scales, self.opacities, self.colors, self.labels,
            self.world_to_cam, self.K, self.width, self.height,
        )

    def params(self) -> list[Tensor]:
        """The differentiable splat tensors, in ``args`` order."""
        return [self.means, self.quats, self.scales, self.opacities, self.colors]


def look_at(eye: Tensor, target: Tensor, up: Tensor | None = None) -> Tensor:
    """OpenCV world-to-camera [4, 4] for a camera at ``eye`` looking at ``target``.

    ``up`` is the world direction that should appear upwards (image -y).
    """
    up = torch.tensor([0.0, 1.0, 0.0], dtype=eye.dtype) if up is None else up
    z = target - eye
    z = z / z.norm()
    x = torch.linalg.cross(z, up)
    if float(x.norm()) < 1e-8:
        x = torch.linalg.cross(z, torch.tensor([1.0, 0.0, 0.0], dtype=eye.dtype))
    x = x / x.norm()
    y = torch.linalg.cross(z, x)
    m = torch.eye(4, dtype=eye.dtype)
    m[:3, :3] = torch.stack([x, y, z])
    m[:3, 3] = -m[:3, :3] @ eye
    return m


def intrinsics(focal: float, width: int, height: int, aspect: float = 1.0) -> Tensor:
    """Pinhole K [3, 3] with the principal point near the image centre."""
    return torch.tensor(
        [[focal, 0.0, (width - 1) / 2.0], [0.0, focal * aspect, (height - 1) / 2.0], [0.0, 0.0, 1.0]],
        dtype=torch.float64,
    )


def orbit_cameras(
    num_views: int, width: int, height: int, radius: float = 2.0, focal: float | None = None
) -> tuple[Tensor, Tensor]:
    """Cameras on a ring around the origin, all looking at it. ([V,4,4], [V,3,3])"""
    focal = focal if focal is not None else 1.1 * max(width, height)
    w2c, ks = [], []
    for v in range(num_views):
        a = 2.0 * math.pi * v / max(num_views, 1) + 0.3
        eye = torch.tensor(
            [radius * math.sin(a), 0.25 * math.sin(3 * a), -radius * math.cos(a)], dtype=torch.float64
        )
        w2c.append(look_at(eye, torch.zeros(3, dtype=torch.float64)))
        ks.append(intrinsics(focal * (1.0 + 0.05 * v), width, height, aspect=1.0 + 0.03 * v))
    return torch.stack(w2c), torch.stack(ks)


def random_scene(
    num_splats: int,
    num_views: int = 2,
    width: int = 40,
    height: int = 32,
    seed: int = 0,
    dtype: torch.dtype = torch.float32,
    extent: float = 0.5,
    scale_range: tuple[float, float] = (0.005, 0.08),
    num_large: int = 3,
) -> SplatScene:
    """Random splats in a box of half-size ``extent``; ``num_large`` big ones cross many tiles."""
    g = torch.Generator().manual_seed(seed)
    means = (torch.rand(num_splats, 3, generator=g, dtype=torch.float64) - 0.5) * 2 * extent
    quats = torch.randn(num_splats, 4, generator=g, dtype=torch.float64)
    lo, hi = scale_range
    scales = lo + (hi - lo) * torch.rand(num_splats, 2, generator=g, dtype=torch.float64)
    scales[: min(num_large, num_splats)] = 0.3 * extent
    opacities = 0.05 + 0.9 * torch.rand(num_splats, generator=g, dtype=torch.float64)
    colors = torch.rand(num_splats, 3, generator=g, dtype=torch.float64)
    labels = torch.randint(0, 4, (num_splats,), generator=g)
    w2c, ks = orbit_cameras(num_views, width, height)
    return SplatScene(
        means.to(dtype), quats.to(dtype), scales.to(dtype), opacities.to(dtype),
        colors.to(dtype), labels, w2c.to(dtype), ks.to(dtype), width, height,
    )


def sphere_scene(
    num_splats: int,
    num_views: int,
    width: int,
    height: int,
    radius: float = 0.15,
    cam_dist: float = 0.5,
    seed: int = 0,
    dtype: torch.dtype = torch.float32,
) -> SplatScene:
    """Splats tangent to a sphere, sized to tile it with moderate overlap.

    A stand-in for a converged hand/object reconstruction: each pixel sees the
    front and back surface through a handful of overlapping splats.
    """
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(num_splats, 3, generator=g, dtype=torch.float64)
    d = d / d.norm(dim=-1, keepdim=True)
    means = radius * d * (1.0 + 0.02 * torch.randn(num_splats, 1, generator=g, dtype=torch.float64))
    # Quaternion rotating +z onto the radial direction, then a random spin about it.
    z = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    axis = torch.linalg.cross(z.expand_as(d), d)
    q = torch.cat([1.0 + d[:, 2:3], axis], dim=-1)
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    spin = torch.rand(num_splats, generator=g, dtype=torch.float64) * math.pi
    qs = torch.stack([torch.cos(spin), torch.zeros_like(spin), torch.zeros_like(spin), torch.sin(spin)], -1)
    quats = _quat_mul(q, qs)
    spacing = math.sqrt(4.0 * math.pi * radius**2 / num_splats)
    scales = 0.6 * spacing * (0.6 + 0.8 * torch.rand(num_splats, 2, generator=g, dtype=torch.float64))
    opacities = 0.5 + 0.45 * torch.rand(num_splats, generator=g, dtype=torch.float64)
    colors = 0.5 + 0.5 * d
    labels = torch.randint(0, 4, (num_splats,), generator=g)
    w2c, ks = orbit_cameras(num_views, width, height, radius=cam_dist)
    return SplatScene(
        means.to(dtype), quats.to(dtype), scales.to(dtype), opacities.to(dtype),
        colors.to(dtype), labels, w2c.to(dtype), ks.to(dtype), width, height,
    )


def _quat_mul(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product of wxyz quaternions. [N, 4] x [N, 4] -> [N, 4]"""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        dim=-1,
    )
