"""Surfel geometry shared by the CPU backends: projection, ray-splat intersection, bounds.

A surfel (2DGS, Huang et al. 2024) is the plane patch
``P(u, v) = mu + s_u u t_u + s_v v t_v`` with Gaussian weight
``exp(-(u^2 + v^2) / 2)``. With ``H = [s_u t_u, s_v t_v, mu]`` in camera
coordinates and ``T = K H``, a pixel ``q = (x, y, 1)`` sees the splat point
``p ~ T^-1 q``. 2DGS writes this as the cross product of the two homogeneous
planes ``h_u = x T_2 - T_0`` and ``h_v = y T_2 - T_1``; expanding it gives
``adj(T) q``, so the tile backend precomputes the adjugate (no division by the
determinant, which vanishes for edge-on splats) and evaluates one 3x3 product
per pixel.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from ..rigid import quat_to_matrix
from .types import ALPHA_MAX, ALPHA_MIN, RenderInputs

#: Bounding boxes are padded by this many pixels so rounding never drops a pixel
#: that the dense reference would still light up (alpha right at 1/255).
_BBOX_PAD_PX: float = 0.01


@dataclass
class ProjectedSplats:
    """Per-view camera-space quantities of every splat (V views, N splats).

    Attributes:
        T: Splat-to-screen homogeneous map K [s_u t_u, s_v t_v, mu]. [V, N, 3, 3]
        adj: Adjugate of T; (x, y, 1) -> homogeneous (u, v, 1). [V, N, 3, 3]
        depth_row: Third row of [s_u t_u, s_v t_v, mu]; z = depth_row . (u, v, 1). [V, N, 3]
        means2d: Projected centre in pixels. [V, N, 2]
        depths: Centre depth (camera z). [V, N]
        normals: Unit normals in the camera frame, flipped to face the camera. [V, N, 3]
        plane_dist: Camera-to-plane distance |n . mu|. [V, N]
        ray_normal: K^-T n, so that n . K^-1 (x, y, 1) = ray_normal . (x, y, 1). [V, N, 3]
        bbox: Pixel-space box (x_min, x_max, y_min, y_max) outside which alpha is
            below 1/255; not differentiable. [V, N, 4]
        valid: Splat passes the near/far and opacity culls and its box meets the
            image. [V, N]
    """

    T: Tensor
    adj: Tensor
    depth_row: Tensor
    means2d: Tensor
    depths: Tensor
    normals: Tensor
    plane_dist: Tensor
    ray_normal: Tensor
    bbox: Tensor
    valid: Tensor


def project_splats(inp: RenderInputs) -> ProjectedSplats:
    """Move every splat into every camera and build its ray-splat intersection map."""
    R = inp.world_to_cam[:, :3, :3]
    t = inp.world_to_cam[:, :3, 3]
    mu_c = torch.einsum("vij,nj->vni", R, inp.means) + t[:, None, :]
    rot_c = torch.einsum("vij,njk->vnik", R, quat_to_matrix(inp.quats))
    t_u = rot_c[..., 0] * inp.scales[None, :, 0:1]
    t_v = rot_c[..., 1] * inp.scales[None, :, 1:2]
    normals = rot_c[..., 2]
    H = torch.stack([t_u, t_v, mu_c], dim=-1)
    T = inp.K[:, None] @ H
    r0, r1, r2 = T[..., 0, :], T[..., 1, :], T[..., 2, :]
    adj = torch.stack(
        [torch.linalg.cross(r1, r2), torch.linalg.cross(r2, r0), torch.linalg.cross(r0, r1)],
        dim=-1,
    )
    depths = mu_c[..., 2]
    safe_z = torch.where(depths > inp.near, depths, torch.ones_like(depths))
    proj = torch.einsum("vij,vnj->vni", inp.K, mu_c)
    means2d = proj[..., :2] / safe_z[..., None]
    facing = (normals * mu_c).sum(-1, keepdim=True)
    normals = torch.where(facing > 0, -normals, normals)
    plane_dist = (normals * mu_c).sum(-1).abs()
    ray_normal = torch.einsum("vji,vnj->vni", torch.linalg.inv(inp.K), normals)
    with torch.no_grad():
        bbox = splat_bbox(T.detach(), means2d.detach(), inp.opacities.detach(), inp.lowpass_var)
        x_lo = torch.ceil(bbox[..., 0]).clamp(min=0)
        x_hi = torch.floor(bbox[..., 1]).clamp(max=inp.width - 1)
        y_lo = torch.ceil(bbox[..., 2]).clamp(min=0)
        y_hi = torch.floor(bbox[..., 3]).clamp(max=inp.height - 1)
        valid = (
            (depths > inp.near)
            & (depths < inp.far)
            & (inp.opacities >= ALPHA_MIN)
            & (x_lo <= x_hi)
            & (y_lo <= y_hi)
        )
    return ProjectedSplats(
        T=T,
        adj=adj,
        depth_row=H[..., 2, :],
        means2d=means2d,
        depths=depths,
        normals=normals,
        plane_dist=plane_dist,
        ray_normal=ray_normal,
        bbox=bbox,
        valid=valid,
    )


def splat_bbox(T: Tensor, means2d: Tensor, opacities: Tensor, lowpass_var: float) -> Tensor:
    """Screen box of the pixels where a splat's alpha can reach 1/255.

    The surfel is cut at the radius ``k`` (in sigmas) where opacity * G = 1/255,
    i.e. k^2 = 2 ln(255 o) (k <= 3.33 for o <= 1, the "3-sigma" extent). The
    image of the circle u^2 + v^2 = k^2 is a conic; its box comes from the dual
    conic T diag(k^2, k^2, -1) T^T (tangent lines x = c solve a quadratic). It is
    joined with the square where the 2DGS low-pass Gaussian still reaches 1/255,
    so no pixel outside the box can contribute. Circles that reach behind the
    camera (dual conic entry Q_22 >= 0) get an unbounded box.

    Args:
        T: Splat-to-screen homogeneous maps. [V, N, 3, 3]
        means2d: Projected centres. [V, N, 2]
        opacities: [V, N]
    Returns:
        (x_min, x_max, y_min, y_max) in pixels. [V, N, 4]
    """
    k2 = 2.0 * torch.log((opacities * 255.0).clamp_min(1.0))
    r0, r1, r2 = T[..., 0, :], T[..., 1, :], T[..., 2, :]
    diag = torch.stack([k2, k2, -torch.ones_like(k2)], dim=-1)

    def q(a: Tensor, b: Tensor) -> Tensor:
        return (a * diag * b).sum(-1)

    q00, q11, q22 = q(r0, r0), q(r1, r1), q(r2, r2)
    q02, q12 = q(r0, r2), q(r1, r2)
    bounded = q22 < -1e-12 * (r2 * r2).sum(-1).clamp_min(1e-30)
    q22s = torch.where(bounded, q22, -torch.ones_like(q22))
    cx, cy = q02 / q22s, q12 / q22s
    hx = (q02 * q02 - q00 * q22s).clamp_min(0).sqrt() / q22s.abs()
    hy = (q12 * q12 - q11 * q22s).clamp_min(0).sqrt() / q22s.abs()
    big = torch.full_like(cx, float("inf"))
    x0 = torch.where(bounded, cx - hx, -big)
    x1 = torch.where(bounded, cx + hx, big)
    y0 = torch.where(bounded, cy - hy, -big)
    y1 = torch.where(bounded, cy + hy, big)
    r_lp = (lowpass_var * k2).sqrt()
    mx, my = means2d[..., 0], means2d[..., 1]
    pad = _BBOX_PAD_PX
    return torch.stack(
        [
            torch.minimum(x0, mx - r_lp) - pad,
            torch.maximum(x1, mx + r_lp) + pad,
            torch.minimum(y0, my - r_lp) - pad,
            torch.maximum(y1, my + r_lp) + pad,
        ],
        dim=-1,
    )


def surfel_alpha(
    ph_x: Tensor,
    ph_y: Tensor,
    ph_z: Tensor,
    rho2d: Tensor,
    opacity: Tensor,
    depth_row: tuple[Tensor, Tensor, Tensor],
    near: float,
    steep: Tensor | None = None,
    mask: Tensor | None = None,
    alpha_min: float = ALPHA_MIN,
) -> tuple[Tensor, Tensor]:
    """Alpha and depth of pixel-splat pairs from the homogeneous intersection.

    ``(ph_x, ph_y, ph_z)`` is the homogeneous splat-frame point hit by the pixel
    ray, so (u, v) = (ph_x, ph_y) / ph_z. The 2DGS low-pass rule takes the larger
    of the surfel Gaussian and a screen Gaussian (variance 1/2 px^2 in 2DGS) around the
    projected centre, i.e. the smaller of the exponents u^2 + v^2 and ``rho2d``
    (= |pixel - centre|^2 / the low-pass variance). The branch is chosen without dividing,
    so edge-on splats (ph_z -> 0) fall back to the screen Gaussian without
    inf/NaN in values or gradients. Pairs on the screen branch take the centre
    depth, since their ray-plane hit is ill-conditioned; so do grazing pairs
    (``steep`` False: |cos(ray, normal)| < GRAZING_COS). Pairs with alpha <
    ``alpha_min``, depth <= near or ``mask`` False get alpha 0 (and depth 1, a
    harmless placeholder: their weight is 0).

    All tensor arguments broadcast to one pair shape S.
    Returns:
        alpha in [0, 0.99] and depth z (camera z), both [S].
    """
    with torch.no_grad():
        use3d = ((ph_x * ph_x + ph_y * ph_y) <= rho2d * ph_z * ph_z) & (ph_z != 0)
        if steep is not None:
            use3d &= steep
    inv_z = 1.0 / torch.where(use3d, ph_z, 1.0)
    u = ph_x * inv_z
    v = ph_y * inv_z
    rho = torch.where(use3d, u * u + v * v, rho2d)
    alpha = opacity * torch.exp(rho * -0.5)
    e0, e1, e2 = depth_row
    z = torch.where(use3d, e0 * u + e1 * v + e2, e2)
    with torch.no_grad():
        keep = (alpha >= alpha_min) & (z > near)
        if mask is not None:
            keep &= mask
    alpha = torch.where(keep, alpha.clamp(max=ALPHA_MAX), 0.0)
    z = torch.where(keep, z, 1.0)
    return alpha, z


def lowpass_compensation(inp: RenderInputs) -> Tensor:
    """Per-(view, splat) opacity factor that keeps sub-pixel surfels from dilating. [V, N]

    The 2DGS low-pass gives every splat at least a sigma = 0.7 px footprint at full opacity, so a
    surfel smaller than a pixel, or one seen edge-on at a silhouette, covers more of the image
    than its surface does: at 96-128 px the rendered object alpha was ~1.3x the true silhouette
    area, and the fit paid for that margin by moving the object away from the cameras
    (RESULTS.md, 2026-12-19 22:40). In the spirit of Mip-Splatting's compensation of its 2D
    filter, the opacity is scaled by ``min(1, sqrt(det S) / s)``: S the surfel's screen
    covariance (affine projection at its centre, px^2) and s = ``inp.lowpass_var``. A surfel whose
    footprint falls back to the low-pass disk then keeps the alpha mass of its own footprint
    (o 2 pi sqrt(det S)); one at least as large as the disk, which 2DGS's max() leaves
    undilated, is untouched (Mip-Splatting's sqrt(det S / det(S + sI)) is made for a
    convolution and would dim a 2-px splat by 5 %). Edge-on surfels (det S = 0) vanish.

    Mass is kept, but not shape: a surfel near a silhouette, thin across it, still spreads its
    mass over the whole disk, half of it outwards, so the compensation leaves a margin of about
    the disk's radius. A smaller disk (``lowpass_var``) narrows it; see ``types.ANTIALIAS_LOWPASS_VAR``.
    """
    R, t = inp.world_to_cam[:, :3, :3], inp.world_to_cam[:, :3, 3]
    mu = torch.einsum("vij,nj->vni", R, inp.means) + t[:, None]  # [V, N, 3]
    z = mu[..., 2].clamp_min(inp.near)
    rot = quat_to_matrix(inp.quats)  # [N, 3, 3]
    fx, fy = inp.K[:, 0, 0, None], inp.K[:, 1, 1, None]

    def screen(axis: Tensor) -> Tensor:  # Jacobian of the projection times a world tangent vector [N, 3]
        a = torch.einsum("vij,nj->vni", R, axis)
        return torch.stack([fx * (a[..., 0] - mu[..., 0] / z * a[..., 2]) / z,
                            fy * (a[..., 1] - mu[..., 1] / z * a[..., 2]) / z], dim=-1)

    a = screen(rot[:, :, 0] * inp.scales[:, :1])
    b = screen(rot[:, :, 1] * inp.scales[:, 1:])
    root_det = (a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]).abs()  # sqrt(det S) without a sqrt at 0
    return (root_det / inp.lowpass_var).clamp(max=1.0)
