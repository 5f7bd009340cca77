"""Front-to-back alpha compositing of depth-sorted pixel-splat pairs.

Both CPU backends reduce to the same problem: for a batch of pixels, a
depth-sorted list of K candidate splats with per-pair alpha and depth. The
result is a packed tensor of raw sums (features, then RAW_EXTRA scalars) so
tiles can be assembled into an image before the divisions in :func:`finalize`.
:func:`composite` is plain autograd (used by the dense reference);
:func:`composite_fused` computes the same with a closed-form backward (used by
the tile backend), so the two backends also cross-check the gradient code.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .types import HIT_EPS, PGSR_EPS, RenderInputs, RenderOutput

#: Number of scalar channels appended after the per-splat features in raw sums:
#: opacity (1 - T), sum w z, sum w |n.r|, median depth, distortion.
RAW_EXTRA: int = 5


def composite(
    alpha: Tensor,
    z: Tensor,
    ndotr: Tensor,
    feats: Tensor,
    near: float,
    far: float,
) -> Tensor:
    """Composite K sorted splats per pixel.

    Args:
        alpha: Pair alphas in [0, 0.99], splats sorted front to back. [..., P, K]
        z: Pair depths (positive wherever alpha > 0). [..., P, K]
        ndotr: |n_i . r| of each pair (PGSR denominator term). [..., P, K]
        feats: Per-splat features to blend (colour, normal, one-hot label, plane
            distance); broadcastable batch dims. [..., K, F]
        near, far: Define the 2DGS distortion depth mapping m(z).
    Returns:
        Raw sums [..., P, F + RAW_EXTRA]: sum w f, then 1 - T_final, sum w z,
        sum w |n.r|, median depth, distortion.
    """
    log_t = torch.log1p(-alpha)
    cum = log_t.cumsum(-1)
    trans = torch.exp(cum - log_t)  # transmittance in front of each splat
    w = alpha * trans
    feat = torch.matmul(w, feats)
    opacity = 1.0 - torch.exp(cum[..., -1])
    depth_sum = (w * z).sum(-1)
    ndotr_sum = (w * ndotr).sum(-1)
    median = _median_depth(alpha, trans, z)
    distortion = _distortion(w, z, median.detach(), near, far)
    return torch.cat(
        [feat, torch.stack([opacity, depth_sum, ndotr_sum, median, distortion], dim=-1)],
        dim=-1,
    )


class _FusedComposite(torch.autograd.Function):
    """``composite`` for [B, P, K] pairs with a hand-written backward.

    Autograd's backward of the compositing chain (log1p, cumsum, exp, products)
    costs ~3x its forward and stores every intermediate; the closed form below
    needs one reverse prefix sum and two batched matmuls. With T_k the
    transmittance in front of pair k and c_k = dL/dw_k,

        dL/dalpha_k = T_k c_k - (sum_{j>k} w_j c_j - g_opacity T_N) / (1 - alpha_k).

    The tile-vs-dense gradient test checks it against autograd of ``composite``.
    """

    @staticmethod
    def forward(ctx, alpha: Tensor, z: Tensor, ndotr: Tensor, feats: Tensor, near: float, far: float):
        log_t = torch.log1p(-alpha)
        cum = log_t.cumsum(-1)
        trans = torch.exp(cum - log_t)
        w = alpha * trans
        t_final = torch.exp(cum[..., -1])
        last = _last_before_half(alpha, trans)
        median = _pick(z, last)
        a, b = far / (far - near), far * near / (far - near)
        m = (a - b / z) - (a - b / median.clamp_min(near))[..., None]
        wm = w * m
        wsum, m1, m2 = w.sum(-1), wm.sum(-1), (wm * m).sum(-1)
        distortion = (wsum * m2 - m1 * m1).clamp_min(0.0)
        out = torch.cat(
            [
                torch.bmm(w, feats),
                torch.stack(
                    [1.0 - t_final, (w * z).sum(-1), (w * ndotr).sum(-1), median, distortion], dim=-1
                ),
            ],
            dim=-1,
        )
        ctx.save_for_backward(alpha, z, ndotr, feats, trans, w, m, wsum, m1, m2, t_final, last)
        ctx.b = b
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad: Tensor):
        alpha, z, ndotr, feats, trans, w, m, wsum, m1, m2, t_final, last = ctx.saved_tensors
        nf = feats.shape[-1]
        g_feat = grad[..., :nf]
        g_op, g_depth, g_ndotr, g_med, g_dist = (g[..., None] for g in grad[..., nf:].unbind(-1))
        # c_k = dL/dw_k for every output that is a weighted sum over the list.
        c = torch.bmm(g_feat, feats.transpose(1, 2))
        c += g_depth * z + g_ndotr * ndotr
        c += g_dist * (m * (m * wsum[..., None] - 2.0 * m1[..., None]) + m2[..., None])
        wc = w * c
        behind = wc.sum(-1, keepdim=True) - wc.cumsum(-1)
        g_alpha = c * trans - (behind - g_op * t_final[..., None]) / (1.0 - alpha)
        g_z = w * (g_depth + (2.0 * ctx.b) * g_dist * (wsum[..., None] * m - m1[..., None]) / (z * z))
        idx = (last - 1).clamp_min(0)
        g_z.scatter_add_(-1, idx, g_med * (last > 0))
        g_ndotr_pair = w * g_ndotr
        g_feats = torch.bmm(w.transpose(1, 2), g_feat)
        return g_alpha, g_z, g_ndotr_pair, g_feats, None, None


def composite_fused(
    alpha: Tensor, z: Tensor, ndotr: Tensor, feats: Tensor, near: float, far: float
) -> Tensor:
    """Same result as :func:`composite` for alpha/z/ndotr [B, P, K], feats [B, K, F]."""
    return _FusedComposite.apply(alpha, z, ndotr, feats, near, far)


def _last_before_half(alpha: Tensor, trans: Tensor) -> Tensor:
    """1 + index of the last contributing pair with transmittance > 0.5 (0: none). [..., 1]"""
    k = alpha.shape[-1]
    with torch.no_grad():
        sel = (alpha > 0) & (trans > 0.5)
        order = torch.arange(1, k + 1, device=alpha.device, dtype=torch.int32)
        return (sel.to(torch.int32) * order).amax(-1, keepdim=True).long()


def _pick(z: Tensor, last: Tensor) -> Tensor:
    """z at ``last`` - 1 per pixel, 0 where ``last`` is 0."""
    picked = z.gather(-1, (last - 1).clamp_min(0)).squeeze(-1)
    return torch.where(last.squeeze(-1) > 0, picked, 0.0)


def _median_depth(alpha: Tensor, trans: Tensor, z: Tensor) -> Tensor:
    """Depth of the last contributing splat met while transmittance > 0.5 (2DGS)."""
    if alpha.shape[-1] == 0:
        return z.new_zeros(z.shape[:-1])
    return _pick(z, _last_before_half(alpha, trans))


def _distortion(w: Tensor, z: Tensor, centre_z: Tensor, near: float, far: float) -> Tensor:
    """2DGS distortion sum_{i>j} w_i w_j (m_i - m_j)^2, m = far/(far-near) (1 - near/z).

    The pair sum equals (sum w)(sum w m^2) - (sum w m)^2 (half the full double
    sum; the diagonal vanishes), which needs no prefix sums. It is invariant to
    shifting m, so m is taken relative to m(centre_z) (the detached median depth)
    to avoid cancellation in float32; the gradient w.r.t. the shift is exactly 0.
    """
    a, b = far / (far - near), far * near / (far - near)
    centre = (a - b / centre_z.clamp_min(near))[..., None]
    m = (a - b / z) - centre
    wm = w * m
    m1 = wm.sum(-1)
    m2 = (wm * m).sum(-1)
    return (w.sum(-1) * m2 - m1 * m1).clamp_min(0.0)


def splat_features(inp: RenderInputs, normals: Tensor, plane_dist: Tensor) -> Tensor:
    """Per-view per-splat features blended by ``composite``.

    Layout: colour (C), camera-frame normal (3), one-hot label (L), plane distance (1).
    Returns [V, N, C + 3 + L + 1].
    """
    onehot = torch.nn.functional.one_hot(inp.labels, inp.num_labels).to(inp.means.dtype)
    v, n = inp.num_views, inp.num_splats
    return torch.cat(
        [
            inp.colors,
            normals,
            onehot[None].expand(v, n, inp.num_labels),
            plane_dist[..., None],
        ],
        dim=-1,
    )


def under(raw: Tensor, backdrop: Tensor) -> Tensor:
    """Raw sums of a front layer with a backdrop behind it, [..., F + RAW_EXTRA] each.

    Every blended sum and the opacity are linear: front + T_front * back. The median depth is
    the front's unless more than half the light passes the front (then the backdrop's, taken
    at its own 0.5 crossing rather than at 0.5 / T_front). Distortion adds T_front^2 times the
    backdrop's, leaving out front-back pairs; no HOPG loss uses it with a backdrop.
    """
    through = 1.0 - raw[..., -RAW_EXTRA]
    linear = raw + through[..., None] * backdrop
    median = torch.where((through > 0.5) & (backdrop[..., -2] > 0), backdrop[..., -2], raw[..., -2])
    distortion = raw[..., -1] + through * through * backdrop[..., -1]
    return torch.cat([linear[..., :-2], median[..., None], distortion[..., None]], dim=-1)


def finalize(raw: Tensor, inp: RenderInputs, visible: Tensor) -> RenderOutput:
    """Turn raw sums [V, H, W, F + RAW_EXTRA] into the public output maps."""
    if inp.backdrop is not None:
        raw = under(raw, inp.backdrop)
    c, nl = inp.num_channels, inp.num_labels
    color_sum = raw[..., :c]
    normals = raw[..., c : c + 3]
    label_alpha = raw[..., c + 3 : c + 3 + nl]
    plane_sum = raw[..., c + 3 + nl]
    opacity, depth_sum, ndotr_sum, median, distortion = raw[..., -RAW_EXTRA:].unbind(-1)
    alpha = label_alpha.sum(-1)
    hit = opacity > HIT_EPS
    safe = torch.where(hit, opacity, torch.ones_like(opacity))
    depth = torch.where(hit, depth_sum / safe, torch.zeros_like(depth_sum))
    pgsr = torch.where(hit, plane_sum / (ndotr_sum + PGSR_EPS), torch.zeros_like(plane_sum))
    color = color_sum + (1.0 - opacity)[..., None] * inp.background[:, None, None, :]
    return RenderOutput(
        color=color,
        alpha=alpha,
        depth=depth,
        median_depth=median,
        pgsr_depth=pgsr,
        normals=normals,
        distortion=distortion,
        label_alpha=label_alpha,
        visible=visible,
    )
