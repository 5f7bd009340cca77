"""CPU tile backend: bin splats into screen tiles, composite each tile's sorted list.

Pipeline (all views at once, everything vectorised in torch):

1. project every splat into every view (``geometry.project_splats``) and get its
   screen box (where its alpha can reach 1/255);
2. emit one (tile, splat) pair per tile the box touches, sort pairs by
   (view-tile, centre depth) — the 3DGS/2DGS key;
3. group tiles with similar list lengths into batches of at most ``max_pairs``
   pixel-splat pairs, pad each tile's list to the batch maximum and evaluate a
   [tiles, pixels, splats] block at once; Python only loops over batches;
4. scatter the per-tile raw sums back into images and finalise.

Splats outside a tile's box cannot reach alpha 1/255 at its pixels, so the
result equals the dense reference up to float rounding.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor
from torch.utils.checkpoint import checkpoint

from .composite import RAW_EXTRA, composite, composite_fused, finalize, splat_features
from .geometry import ProjectedSplats, project_splats, surfel_alpha
from .types import GRAZING_COS, RenderInputs, RenderOutput

#: Columns of the per-splat linear map of (x, y, 1), see ``_pack_params``.
_LIN_OUT: int = 6
#: depth_row (3) + opacity.
_PRM_DIM: int = 4
#: Above this many evaluated pixel-splat pairs per call, batches are
#: gradient-checkpointed by default (~120 bytes of autograd state per pair, so
#: ~4 GB; 17 views of 50k splats at 128x128 are ~44M pairs).
AUTO_CHECKPOINT_PAIRS: int = 32_000_000


@dataclass
class TileBins:
    """Depth-sorted splat lists per (view, tile).

    Attributes:
        splat_ids: Flat (view * N + splat) ids, grouped by tile, front to back. [M]
        tiles: Flat (view * n_tiles + tile) id of each entry (sorted). [M]
        offsets: Start of each tile's list in ``splat_ids``. [V * n_tiles]
        counts: Length of each tile's list. [V * n_tiles]
        tiles_x, tiles_y: Tile grid size per view.
    """

    splat_ids: Tensor
    tiles: Tensor
    offsets: Tensor
    counts: Tensor
    tiles_x: int
    tiles_y: int


def render_tile(
    inp: RenderInputs,
    tile_size: int = 4,
    max_pairs: int = 1 << 20,
    checkpoint_batches: bool | None = None,
) -> RenderOutput:
    """Render all views with the tile backend.

    Args:
        inp: Validated inputs.
        tile_size: Tile edge in pixels. Every pixel of a tile evaluates every
            splat of the tile's list, so small tiles waste less work on pixels a
            splat misses; 2-4 is fastest on CPU for few-pixel splats.
        max_pairs: Upper bound on pixels x splats evaluated in one batch (memory).
        checkpoint_batches: Recompute each batch in backward instead of keeping its
            intermediates: ~5x less memory for about one extra forward of compute.
            None (default) turns it on when the call evaluates more than
            AUTO_CHECKPOINT_PAIRS pixel-splat pairs (about 4 GB of saved state).
    """
    proj = project_splats(inp)
    v, n = inp.num_views, inp.num_splats
    feats = splat_features(inp, proj.normals, proj.plane_dist)
    feats = feats.reshape(v * n, feats.shape[-1])
    lin, prm = _pack_params(proj, inp.opacities, inp.lowpass_var)
    kinv = torch.linalg.inv(inp.K.detach())
    bins = bin_splats(proj, tile_size, inp.width, inp.height)
    n_tiles = bins.tiles_x * bins.tiles_y
    npix = tile_size * tile_size
    depth_dim = feats.shape[-1] + RAW_EXTRA

    batches = _plan_batches(bins.counts, npix, max_pairs)
    if checkpoint_batches is None:
        checkpoint_batches = sum(len(t) * k for t, k in batches) * npix > AUTO_CHECKPOINT_PAIRS
    grid = feats.new_zeros(v * n_tiles, npix, depth_dim)
    if batches:
        tile_ids, gather_ids, masks = _batch_indices(bins, batches)
        # One gather per parameter tensor for all batches: a single scatter-add
        # in backward instead of one full-size gradient buffer per batch.
        all_ids = torch.cat([g.reshape(-1) for g in gather_ids])
        sizes = [g.numel() for g in gather_ids]
        all_lin = lin[all_ids].split(sizes)
        all_prm = prm[all_ids].split(sizes)
        all_feats = feats[all_ids].split(sizes)
        outs = []
        for tiles, ids, mask, ln, pr, ft in zip(tile_ids, gather_ids, masks, all_lin, all_prm, all_feats):
            b, k = ids.shape
            args = (*_batch_pairs(tiles, bins, tile_size, kinv, ln, pr, k), ft.reshape(b, k, -1), mask)
            if checkpoint_batches and torch.is_grad_enabled() and ln.requires_grad:
                out = checkpoint(_tile_batch, *args, inp.near, inp.far, use_reentrant=False)
            else:
                out = _tile_batch(*args, inp.near, inp.far)
            outs.append(out)
        grid = grid.index_copy(0, torch.cat(tile_ids), torch.cat(outs))
    ts = tile_size
    img = (
        grid.reshape(v, bins.tiles_y, bins.tiles_x, ts, ts, depth_dim)
        .permute(0, 1, 3, 2, 4, 5)
        .reshape(v, bins.tiles_y * ts, bins.tiles_x * ts, depth_dim)[:, : inp.height, : inp.width]
    )
    return finalize(img, inp, proj.valid)


@torch.no_grad()
def static_backdrop(inp: RenderInputs, tile_size: int = 4, max_pairs: int = 1 << 20, order_independent: bool = False
                    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Splats with fixed geometry as a precomputed backdrop: colour weights and constant raw sums.

    With the tile backend's own alphas and depth order, per (view, pixel): the blending weight
    w = alpha_i T_i of every contributing splat (so the colour is ``sum_i w_i c_i`` for any
    colours c), and the raw sums of everything that does not depend on colour (normals, label,
    plane distance, opacity, depth, |n.r|, median depth, distortion). Passed to :func:`render`
    as ``backdrop`` (colour channels prepended), the splats need not be rendered again.

    ``order_independent``: colour weights ``alpha_i / sum_j alpha_j`` times the pixel's opacity
    instead of ``alpha_i T_i``: a normalised Gaussian blend, for splats at one depth (a background
    sphere), whose front-to-back order changes from view to view without meaning anything.

    Returns:
        pixel: Flat ``view * H * W + y * W + x`` ids of the weights. [M] int64
        splat: Splat ids in [0, N). [M] int64
        weight: Blending weights (> 0). [M]
        constant: Raw sums without the colour channels. [V, H, W, 3 + L + 1 + RAW_EXTRA]
    """
    proj = project_splats(inp)
    v, n, c = inp.num_views, inp.num_splats, inp.num_channels
    feats = splat_features(inp, proj.normals, proj.plane_dist)[..., c:].reshape(v * n, -1)
    lin, prm = _pack_params(proj, inp.opacities, inp.lowpass_var)
    kinv = torch.linalg.inv(inp.K)
    bins = bin_splats(proj, tile_size, inp.width, inp.height)
    n_tiles = bins.tiles_x * bins.tiles_y
    npix = tile_size * tile_size
    batches = _plan_batches(bins.counts, npix, max_pairs)
    grid = feats.new_zeros(v * n_tiles, npix, feats.shape[-1] + RAW_EXTRA)
    out_pix, out_splat, out_w = [], [], []
    for tiles, ids, mask in zip(*_batch_indices(bins, batches)):
        b, k = ids.shape
        flat_ids = ids.reshape(-1)
        pix, steep_min, ln, pr = _batch_pairs(tiles, bins, tile_size, kinv, lin[flat_ids], prm[flat_ids], k)
        alpha, z, ndotr = _eval_pairs(pix, steep_min[:, :, None], ln, pr.reshape(b, 4, 1, k).unbind(1), inp.near,
                                      mask[:, None, :])
        grid[tiles] = composite(alpha, z, ndotr, feats[flat_ids].reshape(b, k, -1), inp.near, inp.far)
        log_t = torch.log1p(-alpha)
        if order_independent:
            opacity = -torch.expm1(log_t.sum(-1, keepdim=True))
            w = alpha * opacity / alpha.sum(-1, keepdim=True).clamp_min(1e-30)
        else:
            w = alpha * torch.exp(log_t.cumsum(-1) - log_t)  # [b, P, k], as composite weighs
        x, y = pix[..., 0].long(), pix[..., 1].long()
        inside = (x < inp.width) & (y < inp.height)  # tiles overhang the image's right/bottom edge
        flat = (tiles // n_tiles)[:, None] * (inp.height * inp.width) + y * inp.width + x  # [b, P]
        bi, pi, ki = ((w > 0) & inside[..., None]).nonzero(as_tuple=True)
        out_pix.append(flat[bi, pi])
        out_splat.append(ids[bi, ki] % n)
        out_w.append(w[bi, pi, ki])
    ts = tile_size
    constant = (grid.reshape(v, bins.tiles_y, bins.tiles_x, ts, ts, -1).permute(0, 1, 3, 2, 4, 5)
                .reshape(v, bins.tiles_y * ts, bins.tiles_x * ts, -1)[:, : inp.height, : inp.width])
    if not out_pix:
        empty = torch.zeros(0, dtype=torch.int64, device=inp.means.device)
        return empty, empty, inp.means.new_zeros(0), constant
    return torch.cat(out_pix), torch.cat(out_splat), torch.cat(out_w), constant


def _tile_batch(
    pix: Tensor,
    steep_min: Tensor,
    lin: Tensor,
    prm: Tensor,
    fts: Tensor,
    mask: Tensor,
    near: float,
    far: float,
) -> Tensor:
    """Raw sums for B tiles of P pixels with (padded) K-splat lists.

    Args:
        pix: Homogeneous pixel coordinates (x, y, 1). [B, P, 3]
        steep_min: GRAZING_COS * |K^-1 (x, y, 1)| per pixel. [B, P]
        lin: Linear maps of (x, y, 1), see ``_pack_params``. [B, 3, 6 K]
        prm: depth_row (3) and opacity per splat. [B, 4, K]
        fts: Splat features. [B, K, F]
        mask: Real (not padding) list entries. [B, K]
    """
    b, _, k = prm.shape
    alpha, z, ndotr = _eval_pairs(
        pix, steep_min[:, :, None], lin, prm.reshape(b, 4, 1, k).unbind(1), near, mask[:, None, :]
    )
    return composite_fused(alpha, z, ndotr, fts, near, far)


def _eval_pairs(
    pix: Tensor,
    steep_min: Tensor,
    lin: Tensor,
    prm: tuple[Tensor, ...],
    near: float,
    mask: Tensor | None,
) -> tuple[Tensor, Tensor, Tensor]:
    """Alpha, depth and |n . r| of pixel-splat pairs.

    One batched matmul evaluates all six quantities that are linear in the
    homogeneous pixel: the splat-frame hit (ph_x, ph_y, ph_z), n . K^-1 q, and
    the scaled offsets to the projected centre whose squares sum to rho2d.
    ``pix`` [B, P, 3] and ``lin`` [B, 3, 6 K] give pairs [B, P, K]; ``prm`` are
    (e0, e1, e2, opacity) broadcastable to that.
    """
    b, p, _ = pix.shape
    out = torch.bmm(pix, lin).reshape(b, p, _LIN_OUT, -1)
    ph_x, ph_y, ph_z, s, dx, dy = out.unbind(2)
    ndotr = s.abs()
    e0, e1, e2, opacity = prm
    alpha, z = surfel_alpha(
        ph_x, ph_y, ph_z, dx * dx + dy * dy, opacity, (e0, e1, e2), near,
        steep=ndotr.detach() >= steep_min, mask=mask,
    )
    return alpha, z, ndotr


def _batch_pairs(tiles: Tensor, bins: TileBins, tile_size: int, kinv: Tensor, lin_rows: Tensor, prm_rows: Tensor,
                 k: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Per-batch inputs of :func:`_eval_pairs` for tiles [B] with padded K-splat lists.

    lin_rows [B * K, 3, 6] and prm_rows [B * K, 4] are the gathered ``_pack_params`` rows. Returns
    pixels [B, P, 3], steep_min [B, P], lin [B, 3, 6 K] and prm [B, 4, K].
    """
    b = tiles.shape[0]
    pix = _tile_pixels(tiles, bins, tile_size, lin_rows.dtype)
    steep_min = GRAZING_COS * _ray_norms(kinv[tiles // (bins.tiles_x * bins.tiles_y)], pix)
    lin = lin_rows.reshape(b, k, 3, _LIN_OUT).permute(0, 2, 3, 1).reshape(b, 3, _LIN_OUT * k)
    return pix, steep_min, lin, prm_rows.reshape(b, k, _PRM_DIM).transpose(1, 2)


def _tile_pixels(tiles: Tensor, bins: TileBins, tile_size: int, dtype: torch.dtype) -> Tensor:
    """Homogeneous pixel coordinates (x, y, 1) [T, P, 3] of flat tile ids [T]."""
    local = torch.arange(tile_size * tile_size, device=tiles.device)
    lt = tiles % (bins.tiles_x * bins.tiles_y)
    x = ((lt % bins.tiles_x) * tile_size)[:, None] + (local % tile_size)[None, :]
    y = ((lt // bins.tiles_x) * tile_size)[:, None] + (local // tile_size)[None, :]
    return torch.stack([x, y, torch.ones_like(x)], dim=-1).to(dtype)


def _ray_norms(kinv: Tensor, pix: Tensor) -> Tensor:
    """|K^-1 q| for homogeneous pixels q [T, P, 3] and per-tile K^-1 [T, 3, 3]."""
    return torch.bmm(pix, kinv.transpose(1, 2)).norm(dim=-1)


def _pack_params(proj: ProjectedSplats, opacities: Tensor, lowpass_var: float) -> tuple[Tensor, Tensor]:
    """Per-(view, splat) parameters (``opacities`` [V, N]), flattened to V * N rows.

    Returns:
        lin: [V * N, 3, 6]; row r multiplies pixel coordinate (x, y, 1)[r] and the
            six columns produce ph_x, ph_y, ph_z (adj(T) q), n . K^-1 q, and the
            offsets (x - mx, y - my) scaled by 1 / sqrt(lowpass_var).
        prm: [V * N, 4]: depth_row (e0, e1, e2) and opacity.
    """
    v, n = proj.depths.shape
    sigma = lowpass_var**-0.5
    one = torch.full_like(proj.depths, sigma)
    zero = torch.zeros_like(proj.depths)
    mx, my = proj.means2d.unbind(-1)
    offsets = torch.stack(
        [
            torch.stack([one, zero, -sigma * mx], dim=-1),
            torch.stack([zero, one, -sigma * my], dim=-1),
        ],
        dim=-1,
    )  # [V, N, 3, 2]
    lin = torch.cat([proj.adj.transpose(-1, -2), proj.ray_normal[..., None], offsets], dim=-1)
    prm = torch.cat([proj.depth_row, opacities[..., None]], dim=-1)
    return lin.reshape(v * n, 3, _LIN_OUT), prm.reshape(v * n, _PRM_DIM)


def bin_splats(proj: ProjectedSplats, tile_size: int, width: int, height: int) -> TileBins:
    """Assign visible splats to the tiles their boxes touch, sorted by depth per tile."""
    v, n = proj.depths.shape
    tiles_x = -(-width // tile_size)
    tiles_y = -(-height // tile_size)
    n_tiles = tiles_x * tiles_y
    device = proj.depths.device
    with torch.no_grad():
        gid = torch.nonzero(proj.valid.reshape(-1)).squeeze(-1)
        box = proj.bbox.reshape(-1, 4)[gid]
        x0 = torch.ceil(box[:, 0]).clamp(min=0).long() // tile_size
        x1 = torch.floor(box[:, 1]).clamp(max=width - 1).long() // tile_size
        y0 = torch.ceil(box[:, 2]).clamp(min=0).long() // tile_size
        y1 = torch.floor(box[:, 3]).clamp(max=height - 1).long() // tile_size
        nx = x1 - x0 + 1
        cnt = nx * (y1 - y0 + 1)
        total = int(cnt.sum())
        rep = torch.repeat_interleave(torch.arange(gid.numel(), device=device), cnt)
        local = torch.arange(total, device=device) - (torch.cumsum(cnt, 0) - cnt)[rep]
        tx = x0[rep] + local % nx[rep]
        ty = y0[rep] + local // nx[rep]
        tile = (gid[rep] // n) * n_tiles + ty * tiles_x + tx
        rank = torch.empty_like(gid)
        rank[torch.argsort(proj.depths.reshape(-1)[gid], stable=True)] = torch.arange(
            gid.numel(), device=device
        )
        order = torch.argsort(tile * max(gid.numel(), 1) + rank[rep])
        tile = tile[order]
        splat_ids = gid[rep[order]]
        counts = torch.bincount(tile, minlength=v * n_tiles)
        offsets = torch.cumsum(counts, 0) - counts
    return TileBins(splat_ids, tile, offsets, counts, tiles_x, tiles_y)


def _plan_batches(counts: Tensor, npix: int, max_pairs: int) -> list[tuple[Tensor, int]]:
    """Group non-empty tiles (longest lists first) into batches of <= max_pairs pairs."""
    order = torch.argsort(counts, descending=True, stable=True)
    sorted_counts = counts[order].tolist()
    n_busy = sum(1 for c in sorted_counts if c > 0)
    batches = []
    i = 0
    while i < n_busy:
        k = sorted_counts[i]
        j = min(n_busy, i + max(1, max_pairs // (npix * k)))
        batches.append((order[i:j], k))
        i = j
    return batches


def _batch_indices(
    bins: TileBins, batches: list[tuple[Tensor, int]]
) -> tuple[list[Tensor], list[Tensor], list[Tensor]]:
    """Padded [B, K] splat ids and validity masks for each batch of tiles."""
    total = bins.splat_ids.numel()
    tile_ids, gather_ids, masks = [], [], []
    for tiles, k in batches:
        ar = torch.arange(k, device=tiles.device)
        mask = ar[None, :] < bins.counts[tiles][:, None]
        idx = (bins.offsets[tiles][:, None] + ar[None, :]).clamp(max=total - 1)
        tile_ids.append(tiles)
        gather_ids.append(bins.splat_ids[idx])
        masks.append(mask)
    return tile_ids, gather_ids, masks
