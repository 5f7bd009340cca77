"""Dense reference backend: every (non-culled) splat at every pixel.

Exists only to check the tile backend and for benchmarks. It uses the literal
2DGS formulation (cross product of the two homogeneous pixel planes) rather
than the tile backend's adjugate form, and no screen-space binning at all, so
agreement between the two checks both the binning and the intersection algebra.
Pixel chunks are gradient-checkpointed, which bounds memory at any size (and
costs one extra forward in backward).
"""

from __future__ import annotations

import torch
from torch import Tensor
from torch.utils.checkpoint import checkpoint

from .composite import RAW_EXTRA, composite, finalize, splat_features
from .geometry import project_splats, surfel_alpha
from .types import GRAZING_COS, RenderInputs, RenderOutput


def render_dense(inp: RenderInputs, max_pairs: int = 1 << 21) -> RenderOutput:
    """Render all views; ``max_pairs`` bounds pixels x splats evaluated at once."""
    proj = project_splats(inp)
    feats = splat_features(inp, proj.normals, proj.plane_dist)
    h, w = inp.height, inp.width
    dtype, device = inp.means.dtype, inp.means.device
    ys, xs = torch.meshgrid(
        torch.arange(h, device=device, dtype=dtype),
        torch.arange(w, device=device, dtype=dtype),
        indexing="ij",
    )
    xs, ys = xs.reshape(-1), ys.reshape(-1)
    pix = torch.stack([xs, ys, torch.ones_like(xs)], dim=-1)
    ray_norms = torch.einsum("vij,pj->vpi", torch.linalg.inv(inp.K.detach()), pix).norm(dim=-1)
    views = []
    for v in range(inp.num_views):
        ids = torch.nonzero(proj.valid[v]).squeeze(-1)
        ids = ids[torch.argsort(proj.depths[v, ids].detach(), stable=True)]
        if ids.numel() == 0:
            views.append(feats.new_zeros(h * w, feats.shape[-1] + RAW_EXTRA))
            continue
        args = (
            proj.T[v, ids],
            proj.means2d[v, ids],
            inp.opacities[v, ids],
            proj.depth_row[v, ids],
            proj.ray_normal[v, ids],
            feats[v, ids],
        )
        chunk = max(1, max_pairs // ids.numel())
        parts = []
        for p0 in range(0, h * w, chunk):
            x, y = xs[p0 : p0 + chunk, None], ys[p0 : p0 + chunk, None]
            rn = ray_norms[v, p0 : p0 + chunk, None]
            if torch.is_grad_enabled() and any(a.requires_grad for a in args):
                parts.append(
                    checkpoint(
                        _dense_chunk, x, y, rn, *args, near=inp.near, far=inp.far, lowpass_var=inp.lowpass_var,
                        use_reentrant=False,
                    )
                )
            else:
                parts.append(_dense_chunk(x, y, rn, *args, near=inp.near, far=inp.far, lowpass_var=inp.lowpass_var))
        views.append(torch.cat(parts, dim=0))
    raw = torch.stack(views).reshape(inp.num_views, h, w, -1)
    return finalize(raw, inp, proj.valid)


def _dense_chunk(
    x: Tensor,
    y: Tensor,
    ray_norm: Tensor,
    T: Tensor,
    means2d: Tensor,
    opacities: Tensor,
    depth_row: Tensor,
    ray_normal: Tensor,
    feats: Tensor,
    near: float,
    far: float,
    lowpass_var: float,
) -> Tensor:
    """Raw sums for P pixels (x, y, |K^-1 (x, y, 1)|: [P, 1]) against all K sorted splats."""
    ndotr = (ray_normal[None, :, 0] * x + ray_normal[None, :, 1] * y + ray_normal[None, :, 2]).abs()
    h_u = x[..., None] * T[None, :, 2, :] - T[None, :, 0, :]  # [P, K, 3]
    h_v = y[..., None] * T[None, :, 2, :] - T[None, :, 1, :]
    ph = torch.linalg.cross(h_u, h_v)
    dx = x - means2d[None, :, 0]
    dy = y - means2d[None, :, 1]
    alpha, z = surfel_alpha(
        ph[..., 0],
        ph[..., 1],
        ph[..., 2],
        (dx * dx + dy * dy) / lowpass_var,
        opacities[None, :],
        (depth_row[None, :, 0], depth_row[None, :, 1], depth_row[None, :, 2]),
        near,
        steep=ndotr.detach() >= GRAZING_COS * ray_norm,
    )
    return composite(alpha, z, ndotr, feats, near, far)
