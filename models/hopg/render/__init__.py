"""Differentiable 2D Gaussian (surfel) splatting renderer for HOPG.

One entry point, :func:`render`, with interchangeable backends:

* ``"tile"``  — pure PyTorch, CPU friendly, tile-binned (the default off-GPU);
* ``"compiled"`` — the tile backend's rasteriser as numba loops (``compiled.py``), forward and
  backward; same outputs, several times faster on CPU (the default off-GPU where numba imports);
* ``"dense"`` — every splat at every pixel; reference for tests/benchmarks only;
* ``"gsplat"`` — gsplat's CUDA ``rasterization_2dgs`` (needs CUDA + gsplat);
* ``"auto"``  — gsplat when usable for the inputs' device, else compiled on CPU (tile without numba).
"""

from __future__ import annotations

import functools
import logging
from dataclasses import replace
from typing import Literal

import torch
from torch import Tensor

from .compiled import numba_available, render_compiled
from .dense import render_dense
from .geometry import lowpass_compensation
from .gsplat_backend import GsplatUnavailableError, gsplat_available, render_gsplat
from .tile import render_tile
from .types import ANTIALIAS_LOWPASS_VAR, LOWPASS_VAR, NUM_LABELS, RenderInputs, RenderOutput, prepare_inputs

_LOG = logging.getLogger(__name__)


@functools.cache
def _log_once(message: str) -> None:
    _LOG.warning(message)


Backend = Literal["auto", "tile", "compiled", "dense", "gsplat"]

__all__ = [
    "Backend",
    "GsplatUnavailableError",
    "RenderInputs",
    "RenderOutput",
    "gsplat_available",
    "normals_to_world",
    "render",
    "resolve_backend",
]


def render(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    colors: Tensor,
    labels: Tensor | None,
    world_to_cam: Tensor,
    K: Tensor,
    width: int,
    height: int,
    background: Tensor | float | None = None,
    near: float = 0.01,
    far: float = 100.0,
    backend: Backend = "auto",
    num_labels: int = NUM_LABELS,
    tile_size: int | None = None,
    max_pairs: int | None = None,
    checkpoint_batches: bool | None = None,
    backdrop: Tensor | None = None,
    antialias: bool = False,
    lowpass_var: float | None = None,
) -> RenderOutput:
    """Render V views of N surfels; differentiable w.r.t. all float inputs.

    Args:
        means: Splat centres, world frame, metres. [N, 3]
        quats: Rotations as quaternions (w, x, y, z); normalised here. The rotated
            x/y axes are the tangent axes, z the normal. [N, 4]
        scales: Standard deviations along the two tangent axes, metres. [N, 2]
        opacities: Opacities in [0, 1]. [N] or [V, N]
        colors: Features to blend (RGB or any C channels); per view if the
            appearance is view dependent. [N, C] or [V, N, C]
        labels: Segmentation label per splat (0 background, 1 left hand,
            2 right hand, 3 object); None means all background. [N] int64
        world_to_cam: OpenCV world-to-camera transforms (R|t). [V, 4, 4]
        K: Intrinsics in pixels. [V, 3, 3]
        width, height: Image size in pixels.
        background: Background feature, scalar, [C] or [V, C]; default 0.
        near, far: Splats whose centre depth is outside (near, far) are culled and
            pixels whose hit depth is <= near skipped; also the 2DGS distortion range.
        backend: "tile", "compiled", "dense", "gsplat" or "auto" (see module docstring).
        num_labels: Channels of ``label_alpha``.
        tile_size: Tile edge for the tile and compiled (default 4) / gsplat (default 16) backends.
        max_pairs: Pixel x splat pairs per vectorised batch (tile/dense memory knob).
        checkpoint_batches: Tile backend only: recompute batches in backward to
            save memory; None decides from the call's size (see ``render_tile``).
        backdrop: Raw sums of splats behind all of these (e.g. a static background from
            ``tile.static_backdrop``), composited under them: [V, H, W, C + 3 + L + 6].
            Tile, compiled and dense backends only.
        antialias: Scale each splat's opacity per view by ``geometry.lowpass_compensation``,
            so sub-pixel and edge-on surfels do not dilate silhouettes (after Mip-Splatting's
            compensation of the 2DGS low-pass), on the narrower disk ``ANTIALIAS_LOWPASS_VAR``.
        lowpass_var: Variance (px^2) of the screen-space low-pass that every footprint is
            at least (None: ``ANTIALIAS_LOWPASS_VAR`` with ``antialias``, else 2DGS's
            ``LOWPASS_VAR`` = 0.5). gsplat's CUDA kernel has its own 0.5, which it keeps
            (logged once), so its antialiased renders differ from tile's near silhouettes.

    Returns:
        :class:`RenderOutput` with [V, H, W(, ...)] maps: color, alpha, depth,
        median_depth, pgsr_depth, normals (camera frame), distortion,
        label_alpha; and ``visible`` [V, N].
    """
    inp = prepare_inputs(
        means, quats, scales, opacities, colors, labels, world_to_cam, K, width, height,
        background, near, far, num_labels, backdrop,
    )
    chosen = resolve_backend(backend, means.device)
    if lowpass_var is None and antialias:
        lowpass_var = ANTIALIAS_LOWPASS_VAR
    if lowpass_var is not None and lowpass_var <= 0:
        raise ValueError(f"lowpass_var must be positive, got {lowpass_var}")
    if lowpass_var is not None and chosen == "gsplat" and lowpass_var != LOWPASS_VAR:
        _log_once(f"gsplat's 2DGS kernel has a fixed low-pass of {LOWPASS_VAR} px^2; lowpass_var={lowpass_var} "
                  "applies to the tile and dense backends only")
        lowpass_var = None
    if lowpass_var is not None:
        inp = replace(inp, lowpass_var=float(lowpass_var))
    if antialias:
        inp = replace(inp, opacities=inp.opacities * lowpass_compensation(inp))
    if chosen == "gsplat" and backdrop is not None:
        raise ValueError("the gsplat backend takes no backdrop: render the background splats with the others")
    if chosen == "gsplat":
        return render_gsplat(inp, tile_size=tile_size or 16)
    if chosen == "compiled":
        return render_compiled(inp, tile_size=tile_size or 4)
    if chosen == "dense":
        return render_dense(inp, **({"max_pairs": max_pairs} if max_pairs else {}))
    return render_tile(
        inp,
        tile_size=tile_size or 4,
        checkpoint_batches=checkpoint_batches,
        **({"max_pairs": max_pairs} if max_pairs else {}),
    )


def resolve_backend(backend: Backend, device: torch.device) -> str:
    """Map "auto" to a concrete backend; fail loudly if gsplat is asked for but unusable."""
    if backend == "auto":
        if gsplat_available(device):
            return "gsplat"
        return "compiled" if device.type == "cpu" and numba_available() else "tile"
    if backend == "gsplat" and not gsplat_available(device):
        raise GsplatUnavailableError(
            "backend='gsplat' requested but gsplat/CUDA is not usable for tensors on "
            f"{device} (cuda_available={torch.cuda.is_available()}); use backend='tile'"
        )
    if backend == "compiled" and not numba_available():
        raise ValueError("backend='compiled' needs numba (pip install numba); use backend='tile'")
    if backend not in ("tile", "compiled", "dense", "gsplat"):
        raise ValueError(f"unknown backend {backend!r}; expected auto, tile, compiled, dense or gsplat")
    return backend


def normals_to_world(normals: Tensor, world_to_cam: Tensor) -> Tensor:
    """Rotate rendered camera-frame normals [V, H, W, 3] into the world frame."""
    return torch.einsum("vji,vhwj->vhwi", world_to_cam[:, :3, :3], normals)
