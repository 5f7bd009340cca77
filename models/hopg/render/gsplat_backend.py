"""gsplat backend: ``gsplat.rasterization_2dgs`` (CUDA) behind the common interface.

Written against gsplat's documented API::

    colors, alphas, normals, surf_normals, distort, median, meta = rasterization_2dgs(
        means [N,3], quats [N,4] (wxyz, unnormalised ok), scales [N,3], opacities [N],
        colors [(V,) N, D], viewmats [V,4,4], Ks [V,3,3], width, height,
        near_plane, far_plane, ..., tile_size, backgrounds [V, D],
        render_mode="RGB+ED", distloss=True, depth_mode=...)

with outputs [V, H, W, X] (X = D + 1 for "RGB+ED", the last channel the expected
depth), alphas/distort/median [V, H, W, 1], normals [V, H, W, 3] in the camera
frame, and ``meta["radii"]`` > 0 for splats that were not culled.

Mapping to :class:`RenderOutput`:

* gsplat samples pixel j at x = j + 0.5; our pixels sit at integer coordinates
  (OpenCV), so the principal point is shifted by +0.5 px before the call.
* 2DGS splats have no third scale; gsplat takes [N, 3] scales, so a unit third
  scale is appended (it only scales gsplat's internal normal, which must stay unit).
* label one-hots and PGSR plane distances ride along as extra colour channels
  with a zero background; the PGSR denominator uses the blended normal,
  |N . r| = sum w_i |n_i . r| because a plane is seen from one side along all
  rays that hit it.

Known differences from the CPU backends (do not expect 1e-5 agreement): gsplat
composites the splat centre depth (not the per-pixel ray-plane hit depth), uses
its own conic bounding box and median rule, and returns the L1 distortion of its
CUDA kernel rather than 2DGS's squared one.
"""

from __future__ import annotations

import importlib.util
from dataclasses import fields, replace

import torch
from torch import Tensor

from ..rigid import quat_to_matrix
from .types import HIT_EPS, PGSR_EPS, RenderInputs, RenderOutput, prepare_inputs


class GsplatUnavailableError(RuntimeError):
    """Raised when the gsplat backend is requested without CUDA tensors and gsplat."""


def gsplat_available(device: torch.device | None = None) -> bool:
    """True when gsplat is importable, CUDA works, and ``device`` (if given) is CUDA."""
    if device is not None and torch.device(device).type != "cuda":
        return False
    return torch.cuda.is_available() and importlib.util.find_spec("gsplat") is not None


def render_gsplat(inp: RenderInputs, tile_size: int = 16) -> RenderOutput:
    """Render with gsplat's CUDA 2DGS rasteriser; inputs must live on a CUDA device."""
    if not gsplat_available(inp.means.device):
        raise GsplatUnavailableError(
            "backend='gsplat' needs the gsplat package, a working CUDA runtime and CUDA "
            f"input tensors (got device={inp.means.device}, "
            f"cuda_available={torch.cuda.is_available()}, "
            f"gsplat_installed={importlib.util.find_spec('gsplat') is not None}); "
            "use backend='tile' on the CPU"
        )
    if inp.num_views > 1 and inp.opacities.stride(0) != 0:
        # rasterization_2dgs takes one opacity per splat; per-view opacities (the low-pass
        # compensation) are rendered one view at a time.
        outs = [render_gsplat(_one_view(inp, i), tile_size) for i in range(inp.num_views)]
        return RenderOutput(**{f.name: torch.cat([getattr(o, f.name) for o in outs]) for f in fields(RenderOutput)})
    from gsplat import rasterization_2dgs

    v, n, c, nl = inp.num_views, inp.num_splats, inp.num_channels, inp.num_labels
    dtype = inp.means.dtype
    R = inp.world_to_cam[:, :3, :3]
    mu_c = torch.einsum("vij,nj->vni", R, inp.means) + inp.world_to_cam[:, None, :3, 3]
    normals = torch.einsum("vij,nj->vni", R, quat_to_matrix(inp.quats)[..., 2])
    plane_dist = (normals * mu_c).sum(-1).abs()
    onehot = torch.nn.functional.one_hot(inp.labels, nl).to(dtype)
    feats = torch.cat(
        [inp.colors, onehot[None].expand(v, n, nl), plane_dist[..., None]], dim=-1
    )
    backgrounds = torch.cat([inp.background, inp.background.new_zeros(v, nl + 1)], dim=-1)
    scales3 = torch.cat([inp.scales, torch.ones_like(inp.scales[:, :1])], dim=-1)
    Ks = inp.K.clone()
    Ks[:, 0, 2] += 0.5
    Ks[:, 1, 2] += 0.5
    f32 = torch.float32  # gsplat's CUDA kernels are float32-only
    colors, alphas, rnormals, _surf, distort, median, meta = rasterization_2dgs(
        means=inp.means.to(f32),
        quats=inp.quats.to(f32),
        scales=scales3.to(f32),
        opacities=inp.opacities[0].to(f32),
        colors=feats.to(f32),
        viewmats=inp.world_to_cam.to(f32),
        Ks=Ks.to(f32),
        width=inp.width,
        height=inp.height,
        near_plane=inp.near,
        far_plane=inp.far,
        packed=False,
        tile_size=tile_size,
        backgrounds=backgrounds.to(f32),
        render_mode="RGB+ED",
        distloss=True,
        depth_mode="median",
    )
    colors, alphas, rnormals, distort, median = (
        t.to(dtype) for t in (colors, alphas, rnormals, distort, median)
    )
    alpha = alphas[..., 0]
    hit = alpha > HIT_EPS
    depth = torch.where(hit, colors[..., -1], torch.zeros_like(alpha))
    rays = _pixel_rays(inp)  # [V, H, W, 3]
    ndotr = (rnormals * rays).sum(-1).abs()
    plane_sum = colors[..., c + nl]
    pgsr = torch.where(hit, plane_sum / (ndotr + PGSR_EPS), torch.zeros_like(alpha))
    radii = meta["radii"]
    visible = (radii > 0).all(-1) if radii.ndim == 3 else radii > 0
    return RenderOutput(
        color=colors[..., :c],
        alpha=alpha,
        depth=depth,
        median_depth=torch.where(hit, median[..., 0], torch.zeros_like(alpha)),
        pgsr_depth=pgsr,
        normals=rnormals,
        distortion=distort[..., 0],
        label_alpha=colors[..., c : c + nl],
        visible=visible.reshape(v, n),
    )


def _one_view(inp: RenderInputs, i: int) -> RenderInputs:
    """The inputs of view ``i`` alone."""
    one = slice(i, i + 1)
    return replace(inp, opacities=inp.opacities[one], colors=inp.colors[one], world_to_cam=inp.world_to_cam[one],
                   K=inp.K[one], background=inp.background[one])


def _pixel_rays(inp: RenderInputs) -> Tensor:
    """Rays K^-1 (x, y, 1) (unit z) at the OpenCV pixel centres. [V, H, W, 3]"""
    dtype, device = inp.means.dtype, inp.means.device
    ys, xs = torch.meshgrid(
        torch.arange(inp.height, device=device, dtype=dtype),
        torch.arange(inp.width, device=device, dtype=dtype),
        indexing="ij",
    )
    pix = torch.stack([xs, ys, torch.ones_like(xs)], dim=-1)
    return torch.einsum("vij,hwj->vhwi", torch.linalg.inv(inp.K), pix)
