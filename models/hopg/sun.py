"""A directional key light with ray-cast shadows, shared by the object and the hands.

Why: a capture lit by a strong key light shows hard cast shadows (a finger on the object, a torus
on itself) that slide over the surface as the object turns. The decomposed appearance's SH transfer
(degree 2, fixed to the surface) cannot hold a hard shadow that moves over it, so the photometric
loss pays for the shadow by moving the pose. This light adds

    C += a * V * max(n . l, 0) * S

to every splat with an albedo ``a`` (the decomposed appearance's), ``l`` the unit direction towards
the light, ``S`` its strength (irradiance / pi, the shading a surface facing it gains) and ``V`` the
light's visibility from the splat: a ray cast towards the light against the frame's splats, each a
2D Gaussian in its tangent plane (candidates found by open3d's RaycastingScene, the transmittance
through them in torch). ``V`` is recomputed at every render on the current geometry, which enters
it detached; the light's direction gets a gradient through ``V`` (where shadow rays cross the
casters: a shadow edge says where the light is) and through ``n . l``, the strength, normals and
albedo through the shading. The SH environment of each part keeps the soft rest of the light.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import open3d as o3d
import torch
from torch import Tensor, nn

from .fields import BACKGROUND_LABEL, Splats
from .rigid import quat_to_matrix

QUAD_EXTENT = 3.0
"""Half-width of the square in which a splat is tested as an occluder, in its tangent sigmas (its
Gaussian is 1 % of its peak at the square's edge)."""
RAY_OFFSET = 1.5
"""Shadow rays start this many of the splat's largest sigmas off its plane, towards the light, to
clear the squares of its neighbours on a curved surface (their rise is about d^2 / 2R)."""
OCCLUDER_OPACITY = 0.5
"""Splats at least this opaque cast shadows."""


def rig_up(world_to_cam: Tensor) -> Tensor:
    """The rig's up direction: the mean of the cameras' up axes (OpenCV -y) in the world. [3]

    The prior for a key light: studios light from above the ring of cameras."""
    up = -world_to_cam[:, 1, :3].double().mean(0)
    if up.norm() < 1e-9:
        raise ValueError("the cameras' up axes cancel out; give the key light's direction explicitly")
    return (up / up.norm()).to(world_to_cam.dtype)


def surfel_squares(means: np.ndarray, rotations: np.ndarray, scales: np.ndarray,
                   extent: float = QUAD_EXTENT) -> tuple[np.ndarray, np.ndarray]:
    """Each splat as a square of two triangles in its tangent plane, +-extent sigmas wide.

    Args:
        means [N, 3]; rotations [N, 3, 3] (columns: tangents, normal); scales [N, 2] sigmas.

    Returns:
        (vertices [4N, 3] float32, triangles [2N, 3] uint32).
    """
    u = rotations[:, :, 0] * (extent * scales[:, :1])
    v = rotations[:, :, 1] * (extent * scales[:, 1:2])
    corners = np.stack([means - u - v, means + u - v, means + u + v, means - u + v], axis=1)
    base = 4 * np.arange(len(means), dtype=np.uint32)[:, None]
    tris = np.concatenate([base + np.array([0, 1, 2], np.uint32), base + np.array([0, 2, 3], np.uint32)], axis=1)
    return corners.reshape(-1, 3).astype(np.float32), tris.reshape(-1, 3)


def light_visibility(splats: Splats, direction: Tensor) -> Tensor:
    """How much of the light along ``direction`` reaches each splat: 0 facing away from it, else
    the transmittance of its shadow ray through the frame's other splats, prod_j (1 - o_j g_j),
    with g_j the caster's Gaussian at the point where the ray crosses its plane. [N]

    The casters are the opaque non-background splats, found as the squares (``surfel_squares``,
    +-``QUAD_EXTENT`` sigmas) the ray crosses; rays start ``RAY_OFFSET`` sigmas off each facing
    splat's plane. The geometry enters detached; the direction keeps its gradient, through where
    the shadow rays cross the casters, so a shadow's edge tells the fit where the light is."""
    dt, dev = splats.means.dtype, splats.means.device
    with torch.no_grad():
        means = splats.means.detach().double().cpu()
        rot = quat_to_matrix(splats.quats.detach().double()).cpu()
        scales = splats.scales.detach().double().cpu()
        opac = splats.opacities.detach().double().cpu()
        l0 = direction.detach().double().cpu()
        normals = rot[:, :, 2]
        facing = torch.nonzero((normals @ l0) > 0)[:, 0]
        casters = torch.nonzero((opac >= OCCLUDER_OPACITY) & (splats.labels.cpu() != BACKGROUND_LABEL))[:, 0]
        origins = means[facing] + normals[facing] * (RAY_OFFSET * scales[facing].max(dim=1).values[:, None])
        ray, hit = torch.zeros(0, dtype=torch.int64), torch.zeros(0, dtype=torch.int64)
        if len(facing) and len(casters):
            verts, tris = surfel_squares(means[casters].numpy(), rot[casters].numpy(), scales[casters].numpy())
            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(o3d.core.Tensor(verts), o3d.core.Tensor(tris))
            rays = torch.cat([origins, l0.expand_as(origins)], dim=1).float().numpy()
            # Only the rays that meet a square need the list of what they cross (a fraction of
            # them, and the list is the expensive query); the rest see the light.
            met = torch.from_numpy(scene.test_occlusions(o3d.core.Tensor(rays)).numpy()).nonzero()[:, 0]
            found = scene.list_intersections(o3d.core.Tensor(rays[met.numpy()]))
            ray = met[torch.from_numpy(found["ray_ids"].numpy().astype(np.int64))]
            hit = casters[torch.from_numpy(found["primitive_ids"].numpy().astype(np.int64)) // 2]
            # (a ray exactly through a square's diagonal would count it twice: measure zero)
            own = facing[ray] == hit
            ray, hit = ray[~own], hit[~own]
    l = direction.to(torch.float64).cpu()
    l = l / l.norm()
    n_j = normals[hit]
    cos = (n_j @ l)
    cos = torch.where(cos.abs() < 1e-3, torch.full_like(cos, 1e-3) * torch.sign(cos + 1e-12), cos)
    t = ((means[hit] - origins[ray]) * n_j).sum(1) / cos
    x = origins[ray] + t[:, None] * l - means[hit]
    u = (x * rot[hit][:, :, 0]).sum(1) / scales[hit, 0]
    v = (x * rot[hit][:, :, 1]).sum(1) / scales[hit, 1]
    blocked = (opac[hit] * torch.exp(-0.5 * (u * u + v * v))).clamp(max=1 - 1e-6)
    log_t = torch.zeros(len(facing), dtype=torch.float64).index_add(0, ray, torch.log1p(-blocked))
    out = torch.zeros(len(means), dtype=torch.float64).index_put((facing,), log_t.exp())
    return out.to(dtype=dt, device=dev)


class SunLight(nn.Module):
    """The key light: a learnable direction and RGB strength, shadows by ray casting (module doc).

    Args:
        direction: Initial direction towards the light, world frame (e.g. :func:`rig_up`). [3]
        strength: Initial strength S per channel (irradiance / pi).
    """

    def __init__(self, direction: Tensor, strength: float = 0.5) -> None:
        super().__init__()
        d = direction.detach().float()
        self.sun_direction = nn.Parameter(d / d.norm())
        self.sun_log_strength = nn.Parameter(torch.full((3,), float(np.log(strength)), dtype=d.dtype, device=d.device))

    def direction(self) -> Tensor:
        """Unit direction towards the light. [3]"""
        return self.sun_direction / self.sun_direction.norm().clamp_min(1e-12)

    def strength(self) -> Tensor:
        """S per channel, > 0. [3]"""
        return self.sun_log_strength.exp()

    def shade(self, splats: Splats) -> Splats:
        """``splats`` with the light's shadowed diffuse term added to the colours of those with an albedo."""
        if splats.albedo is None:
            return splats
        l = self.direction().to(splats.means.dtype)
        normals = quat_to_matrix(splats.quats)[:, :, 2]
        lit = light_visibility(splats, l) * (normals @ l).clamp_min(0.0)
        term = splats.albedo * lit[:, None] * self.strength().to(splats.means.dtype)
        return replace(splats, colors=splats.colors + term[None])
