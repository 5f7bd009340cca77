"""Compiled CPU backend: the tile backend's rasteriser as numba loops, forward and backward.

Why: the tile backend evaluates every pixel of a tile against its whole padded splat list as
dense tensors, and autograd keeps every intermediate; on 2 cores that is about half of a HOPG
step (RESULTS.md, HOPG step profile). Here projection, features and binning are the tile
backend's own torch code (``tile.project_splats``, ``tile._pack_params``, ``tile.bin_splats``),
so their gradients stay autograd's, and only the per-pixel loop is compiled:

* forward: per (view, tile), in parallel, front to back over the tile's depth-sorted list, each
  entry over the tile's pixels: the ray-splat alpha and depth (``geometry.surfel_alpha``'s rule)
  and the raw sums of ``composite.composite`` (features, opacity, depth, |n.r|, median depth,
  distortion); every (entry, pixel) pair's alpha, depth and |n.r| is kept for the backward;
* backward: the forward's walk again from those pairs, then back to front entry by entry with
  the closed form of ``composite._FusedComposite.backward`` and the chain rule through
  ``surfel_alpha``, each entry's gradient summed over the tile's pixels and written once into
  its own row (no two tiles write the same row), summed per splat in torch.

Entry-major rather than pixel-major: an entry's parameters are read once per tile and its
gradient stays in registers (forward 1.3x, backward 1.2x faster than pixel by pixel on one core).

The tile backend stays the readable reference; ``tests/test_render_compiled.py`` checks this one
against it and the dense reference in every map and gradient.
"""

from __future__ import annotations

import math
import os

import numpy as np
import torch
from torch import Tensor

from .composite import RAW_EXTRA, finalize, splat_features
from .geometry import project_splats
from .tile import TileBins, _pack_params, bin_splats
from .types import ALPHA_MAX, ALPHA_MIN, GRAZING_COS, RenderInputs, RenderOutput

#: A pixel's walk stops once its transmittance falls below this (3DGS stops at 1e-4): what lies
#: behind adds at most T_STOP times its value to any map, far below the 1e-5 the tests allow.
T_STOP: float = 1e-7

try:  # optional at import time: the backend is only chosen where numba imports
    import numba
    from numba import njit, prange
except ImportError:  # pragma: no cover - numba is a declared dependency
    numba = None
else:
    if "NUMBA_THREADING_LAYER" not in os.environ:
        # numba's own thread pool: the default probes TBB first and warns on every machine with an
        # older TBB (one comes with other packages here); kernels are called from one thread only.
        numba.config.THREADING_LAYER = "workqueue"


def numba_available() -> bool:
    """Whether the compiled backend can run here."""
    return numba is not None


if numba is not None:

    @njit(inline="always", fastmath=False)
    def _pair(lin, prm, rho_cut, r, x, y, steep_min, near):
        """Alpha, depth, |n.r| of pixel (x, y) and splat row r, and what the backward needs:
        (alpha, z, ndotr, use3d, gauss, u, v, ph_z, s, dx, dy, clamped), alpha before the clamp
        being opacity * gauss; ``clamped``: no gradient reaches the pair's alpha."""
        ph_x = x * lin[r, 0, 0] + y * lin[r, 1, 0] + lin[r, 2, 0]
        ph_y = x * lin[r, 0, 1] + y * lin[r, 1, 1] + lin[r, 2, 1]
        ph_z = x * lin[r, 0, 2] + y * lin[r, 1, 2] + lin[r, 2, 2]
        s = x * lin[r, 0, 3] + y * lin[r, 1, 3] + lin[r, 2, 3]
        dx = x * lin[r, 0, 4] + y * lin[r, 1, 4] + lin[r, 2, 4]
        dy = x * lin[r, 0, 5] + y * lin[r, 1, 5] + lin[r, 2, 5]
        ndotr = abs(s)
        rho2d = dx * dx + dy * dy
        num3d = ph_x * ph_x + ph_y * ph_y
        den3d = ph_z * ph_z
        use3d = num3d <= rho2d * den3d and ph_z != 0.0 and ndotr >= steep_min
        # Most pairs of a tile's list miss its pixel: rejected (surely below ALPHA_MIN, rho_cut
        # has a margin) before any division or exp.
        if (num3d > rho_cut[r] * den3d) if use3d else (rho2d > rho_cut[r]):
            return 0.0, 1.0, ndotr, use3d, 0.0, 0.0, 0.0, ph_z, s, dx, dy, True
        u = 0.0
        v = 0.0
        if use3d:
            u = ph_x / ph_z
            v = ph_y / ph_z
            rho = u * u + v * v
            z = prm[r, 0] * u + prm[r, 1] * v + prm[r, 2]
        else:
            rho = rho2d
            z = prm[r, 2]
        gauss = math.exp(-0.5 * rho)
        alpha_raw = prm[r, 3] * gauss
        if alpha_raw >= ALPHA_MIN and z > near:
            clamped = alpha_raw > ALPHA_MAX
            alpha = ALPHA_MAX if clamped else alpha_raw
        else:
            alpha, z, clamped = 0.0, 1.0, True  # no gradient reaches a dropped pair
        return alpha, z, ndotr, use3d, gauss, u, v, ph_z, s, dx, dy, clamped

    @njit(inline="always")
    def _pixel_xy(t, p, n_tiles, tiles_x, ts):
        lt = t % n_tiles
        return (lt % tiles_x) * ts + p % ts, (lt // tiles_x) * ts + p // ts

    @njit(inline="always")
    def _steep_min(kinv, view, x, y):
        a = kinv[view, 0, 0] * x + kinv[view, 0, 1] * y + kinv[view, 0, 2]
        b = kinv[view, 1, 0] * x + kinv[view, 1, 1] * y + kinv[view, 1, 2]
        c = kinv[view, 2, 0] * x + kinv[view, 2, 1] * y + kinv[view, 2, 2]
        return GRAZING_COS * math.sqrt(a * a + b * b + c * c)

    @njit(inline="always")
    def _tile_pixels(t, n_tiles, tiles_x, ts, width, height, kinv):
        """Pixel coordinates (xs, ys) of tile row t, its grazing limit and whether it lies in the image."""
        npix = ts * ts
        xs = np.empty(npix)
        ys = np.empty(npix)
        sms = np.empty(npix)
        inside = np.empty(npix, np.bool_)
        view = t // n_tiles
        for p in range(npix):
            x, y = _pixel_xy(t, p, n_tiles, tiles_x, ts)
            xs[p] = x
            ys[p] = y
            inside[p] = x < width and y < height
            if inside[p]:
                sms[p] = _steep_min(kinv, view, x, y)
        return xs, ys, sms, inside

    @njit(parallel=True, cache=True)
    def _forward(lin, prm, rho_cut, feats, splat_ids, offsets, counts, tiles_x, tiles_y, ts, width, height, kinv, near, far,
                 out, pair_alpha, pair_z, pair_ndotr):
        """Entry by entry of a tile's depth-sorted list, each over the tile's pixels (the entry's
        parameters stay in cache; a pixel leaves once its transmittance is below T_STOP)."""
        nf = feats.shape[1]
        n_tiles = tiles_x * tiles_y
        npix = ts * ts
        a_m, b_m = far / (far - near), far * near / (far - near)
        for t in prange(out.shape[0]):
            k_n = counts[t]
            if k_n == 0:
                continue
            o = offsets[t]
            xs, ys, sms, inside = _tile_pixels(t, n_tiles, tiles_x, ts, width, height, kinv)
            alive = inside.copy()
            n_alive = int(inside.sum())
            trans = np.ones(npix)
            acc = np.zeros((npix, nf))
            depth_sum = np.zeros(npix)
            ndotr_sum = np.zeros(npix)
            last = np.zeros(npix, np.int64)
            w_buf = np.zeros((k_n, npix))
            z_buf = np.ones((k_n, npix))
            for k in range(k_n):
                if n_alive == 0:
                    break  # what lies behind adds at most T_STOP times its value
                r = splat_ids[o + k]
                q0 = (o + k) * npix
                for p in range(npix):
                    if not alive[p]:
                        continue
                    alpha, z, ndotr, _, _, _, _, _, _, _, _, _ = _pair(lin, prm, rho_cut, r, xs[p], ys[p], sms[p], near)
                    pair_ndotr[q0 + p] = ndotr
                    if alpha == 0.0:
                        continue
                    w = alpha * trans[p]
                    w_buf[k, p] = w
                    z_buf[k, p] = z
                    pair_alpha[q0 + p] = alpha
                    pair_z[q0 + p] = z
                    if trans[p] > 0.5:
                        last[p] = k + 1
                    for c in range(nf):
                        acc[p, c] += w * feats[r, c]
                    depth_sum[p] += w * z
                    ndotr_sum[p] += w * ndotr
                    trans[p] *= 1.0 - alpha
                    if trans[p] < T_STOP:
                        alive[p] = False
                        n_alive -= 1
            for p in range(npix):
                if not inside[p]:
                    continue  # tiles overhang the image; those pixels are cropped
                median = z_buf[last[p] - 1, p] if last[p] > 0 else 0.0
                centre = a_m - b_m / max(median, near)
                wsum = 0.0
                m1 = 0.0
                m2 = 0.0
                for k in range(k_n):
                    m = (a_m - b_m / z_buf[k, p]) - centre
                    wsum += w_buf[k, p]
                    m1 += w_buf[k, p] * m
                    m2 += w_buf[k, p] * m * m
                for c in range(nf):
                    out[t, p, c] = acc[p, c]
                out[t, p, nf] = 1.0 - trans[p]
                out[t, p, nf + 1] = depth_sum[p]
                out[t, p, nf + 2] = ndotr_sum[p]
                out[t, p, nf + 3] = median
                out[t, p, nf + 4] = max(wsum * m2 - m1 * m1, 0.0)

    @njit(parallel=True, cache=True)
    def _backward(lin, prm, rho_cut, feats, splat_ids, offsets, counts, tiles_x, tiles_y, ts, width, height, kinv, near, far,
                  pair_alpha, pair_z, pair_ndotr, grad, g_lin, g_prm, g_feats):
        """The forward's walk again from its stored pairs, then entry by entry back to front, each
        entry's gradient summed over the tile's pixels in registers and written once."""
        nf = feats.shape[1]
        n_tiles = tiles_x * tiles_y
        npix = ts * ts
        a_m, b_m = far / (far - near), far * near / (far - near)
        for t in prange(grad.shape[0]):
            k_n = counts[t]
            if k_n == 0:
                continue
            o = offsets[t]
            xs, ys, sms, inside = _tile_pixels(t, n_tiles, tiles_x, ts, width, height, kinv)
            alive = inside.copy()
            a_buf = np.zeros((k_n, npix))
            t_buf = np.zeros((k_n, npix))
            z_buf = np.ones((k_n, npix))
            trans = np.ones(npix)
            last = np.zeros(npix, np.int64)
            for k in range(k_n):
                q0 = (o + k) * npix
                for p in range(npix):
                    if not alive[p]:
                        continue
                    alpha = pair_alpha[q0 + p]
                    a_buf[k, p] = alpha
                    t_buf[k, p] = trans[p]
                    z_buf[k, p] = pair_z[q0 + p]
                    if alpha > 0.0:
                        if trans[p] > 0.5:
                            last[p] = k + 1
                        trans[p] *= 1.0 - alpha
                        if trans[p] < T_STOP:
                            alive[p] = False
            centre = np.zeros(npix)
            wsum = np.zeros(npix)
            m1 = np.zeros(npix)
            m2 = np.zeros(npix)
            for p in range(npix):
                if inside[p]:
                    median = z_buf[last[p] - 1, p] if last[p] > 0 else 0.0
                    centre[p] = a_m - b_m / max(median, near)
            for k in range(k_n):
                for p in range(npix):
                    if inside[p]:
                        w = a_buf[k, p] * t_buf[k, p]
                        m = (a_m - b_m / z_buf[k, p]) - centre[p]
                        wsum[p] += w
                        m1[p] += w * m
                        m2[p] += w * m * m
            behind = np.zeros(npix)
            g_f = np.empty(nf)
            g_l = np.empty((3, 6))
            g_p = np.empty(4)
            for k in range(k_n - 1, -1, -1):
                r = splat_ids[o + k]
                e = o + k
                q0 = e * npix
                g_f[:] = 0.0
                g_l[:] = 0.0
                g_p[:] = 0.0
                for p in range(npix):
                    alpha = a_buf[k, p]
                    if alpha == 0.0:
                        continue  # w = 0: no output depends on this pair
                    x = xs[p]
                    y = ys[p]
                    w = alpha * t_buf[k, p]
                    z = z_buf[k, p]
                    m = (a_m - b_m / z) - centre[p]
                    g_depth = grad[t, p, nf + 1]
                    g_nd = grad[t, p, nf + 2]
                    g_dist = grad[t, p, nf + 4]
                    c_k = g_depth * z + g_nd * pair_ndotr[q0 + p] + g_dist * (m * (m * wsum[p] - 2.0 * m1[p]) + m2[p])
                    for c in range(nf):
                        c_k += grad[t, p, c] * feats[r, c]
                        g_f[c] += w * grad[t, p, c]
                    g_alpha = c_k * t_buf[k, p] - (behind[p] - grad[t, p, nf] * trans[p]) / (1.0 - alpha)
                    behind[p] += w * c_k
                    g_z = w * (g_depth + 2.0 * b_m * g_dist * (wsum[p] * m - m1[p]) / (z * z))
                    if k == last[p] - 1:
                        g_z += grad[t, p, nf + 3]
                    g_s_abs = w * g_nd
                    _, _, _, use3d, gauss, u, v, ph_z, s, dx, dy, clamped = _pair(lin, prm, rho_cut, r, x, y, sms[p], near)
                    g_raw = 0.0 if clamped else g_alpha
                    g_p[3] += g_raw * gauss
                    g_rho = -0.5 * g_raw * prm[r, 3] * gauss
                    g_out0 = 0.0
                    g_out1 = 0.0
                    g_out2 = 0.0
                    g_out4 = 0.0
                    g_out5 = 0.0
                    if use3d:
                        g_p[0] += g_z * u
                        g_p[1] += g_z * v
                        g_p[2] += g_z
                        g_u = 2.0 * u * g_rho + prm[r, 0] * g_z
                        g_v = 2.0 * v * g_rho + prm[r, 1] * g_z
                        g_out0 = g_u / ph_z
                        g_out1 = g_v / ph_z
                        g_out2 = -(g_u * u + g_v * v) / ph_z
                    else:
                        g_p[2] += g_z
                        g_out4 = 2.0 * dx * g_rho
                        g_out5 = 2.0 * dy * g_rho
                    g_out3 = g_s_abs if s > 0.0 else (-g_s_abs if s < 0.0 else 0.0)
                    for i in range(3):
                        q = x if i == 0 else (y if i == 1 else 1.0)
                        g_l[i, 0] += q * g_out0
                        g_l[i, 1] += q * g_out1
                        g_l[i, 2] += q * g_out2
                        g_l[i, 3] += q * g_out3
                        g_l[i, 4] += q * g_out4
                        g_l[i, 5] += q * g_out5
                for c in range(nf):
                    g_feats[e, c] = g_f[c]
                for i in range(3):
                    for j in range(6):
                        g_lin[e, i, j] = g_l[i, j]
                for j in range(4):
                    g_prm[e, j] = g_p[j]


def _np(t: Tensor) -> np.ndarray:
    return t.detach().contiguous().cpu().numpy()


class _CompiledRaster(torch.autograd.Function):
    """Raw sums [V * n_tiles, P, F + RAW_EXTRA] of the binned lists; gradients to lin, prm, feats."""

    @staticmethod
    def forward(ctx, lin: Tensor, prm: Tensor, feats: Tensor, bins: TileBins, tile_size: int, width: int, height: int,
                kinv: Tensor, near: float, far: float) -> Tensor:
        n_rows = bins.counts.shape[0]
        out = np.zeros((n_rows, tile_size * tile_size, feats.shape[1] + RAW_EXTRA), dtype=_np(lin).dtype)
        # Every (entry, pixel) pair's alpha, depth and |n.r| as the forward walk found them, so the
        # backward does not walk every list a second time (float64: the backward's own precision).
        n_pairs = bins.splat_ids.shape[0] * tile_size * tile_size
        pairs = (np.zeros(n_pairs), np.ones(n_pairs), np.zeros(n_pairs))
        prm_np = _np(prm)
        # rho beyond which opacity * exp(-rho / 2) < ALPHA_MIN for sure (1e-4 of margin)
        rho_cut = 2.0 * np.log(np.maximum(prm_np[:, 3].astype(np.float64), 1e-30) / ALPHA_MIN) + 1e-4
        args = (_np(lin), prm_np, rho_cut, _np(feats), _np(bins.splat_ids), _np(bins.offsets), _np(bins.counts),
                bins.tiles_x, bins.tiles_y, tile_size, width, height, _np(kinv).astype(np.float64), float(near), float(far))
        _with_threads(_forward, *args, out, *pairs)
        ctx.args = args
        ctx.pairs = pairs
        ctx.splat_ids = bins.splat_ids
        ctx.shapes = (lin.shape, prm.shape, feats.shape)
        return torch.from_numpy(out).to(lin.device)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad: Tensor):
        lin_np = ctx.args[0]
        m = ctx.splat_ids.shape[0]
        dt = lin_np.dtype
        g_lin = np.zeros((m, 3, 6), dt)
        g_prm = np.zeros((m, 4), dt)
        g_feats = np.zeros((m, ctx.args[3].shape[1]), dt)
        _with_threads(_backward, *ctx.args, *ctx.pairs, _np(grad).astype(dt, copy=False), g_lin, g_prm, g_feats)
        ids = ctx.splat_ids
        out = []
        for g, shape in zip((g_lin, g_prm, g_feats), ctx.shapes):
            out.append(torch.zeros(shape, dtype=grad.dtype, device=grad.device).index_add_(0, ids, torch.from_numpy(g)))
        return (*out, None, None, None, None, None, None, None)


def _with_threads(kernel, *args) -> None:
    """Run a kernel with as many numba threads as torch uses (a shared machine sets 1)."""
    threads = max(1, min(torch.get_num_threads(), numba.config.NUMBA_NUM_THREADS))
    before = numba.get_num_threads()
    numba.set_num_threads(threads)
    try:
        kernel(*args)
    finally:
        numba.set_num_threads(before)


def render_compiled(inp: RenderInputs, tile_size: int = 4) -> RenderOutput:
    """Render all views with the compiled rasteriser (same binning and outputs as ``render_tile``)."""
    if numba is None:
        raise RuntimeError("the compiled backend needs numba (pip install numba); use backend='tile'")
    proj = project_splats(inp)
    v, n = inp.num_views, inp.num_splats
    feats = splat_features(inp, proj.normals, proj.plane_dist).reshape(v * n, -1)
    lin, prm = _pack_params(proj, inp.opacities, inp.lowpass_var)
    kinv = torch.linalg.inv(inp.K.detach())
    bins = bin_splats(proj, tile_size, inp.width, inp.height)
    grid = _CompiledRaster.apply(lin, prm, feats, bins, tile_size, inp.width, inp.height, kinv, inp.near, inp.far)
    ts, depth_dim = tile_size, grid.shape[-1]
    img = (grid.reshape(v, bins.tiles_y, bins.tiles_x, ts, ts, depth_dim).permute(0, 1, 3, 2, 4, 5)
           .reshape(v, bins.tiles_y * ts, bins.tiles_x * ts, depth_dim)[:, : inp.height, : inp.width])
    return finalize(img, inp, proj.valid)


__all__ = ["numba_available", "render_compiled"]
