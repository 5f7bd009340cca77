"""Autograd gradients vs finite differences, and stability for edge-on splats."""

from __future__ import annotations

import math

import pytest
import torch

from models.hopg.render import render

MAPS = ("color", "alpha", "depth", "median_depth", "pgsr_depth", "normals", "distortion", "label_alpha")


def _small_case() -> tuple[list[torch.Tensor], tuple]:
    """3 overlapping, moderately tilted splats seen by one 8x8 camera (float64)."""
    means = torch.tensor([[0.02, -0.01, 1.0], [-0.03, 0.02, 1.1], [0.01, 0.03, 1.25]], dtype=torch.float64)
    quats = torch.tensor(
        [[0.95, 0.2, -0.1, 0.2], [0.9, -0.15, 0.25, -0.3], [0.97, 0.1, 0.1, 0.6]], dtype=torch.float64
    )
    scales = torch.tensor([[0.05, 0.03], [0.04, 0.06], [0.07, 0.05]], dtype=torch.float64)
    opacities = torch.tensor([0.7, 0.6, 0.8], dtype=torch.float64)
    colors = torch.tensor([[0.9, 0.1, 0.2], [0.1, 0.8, 0.3], [0.2, 0.3, 0.9]], dtype=torch.float64)
    labels = torch.tensor([1, 2, 3])
    w2c = torch.eye(4, dtype=torch.float64)[None]
    K = torch.tensor([[30.0, 0.0, 3.6], [0.0, 28.0, 3.4], [0.0, 0.0, 1.0]], dtype=torch.float64)[None]
    return [means, quats, scales, opacities, colors], (labels, w2c, K, 8, 8)


@pytest.mark.parametrize("backend", ["tile", "dense"])
def test_gradcheck_against_finite_differences(backend: str) -> None:
    params, rest = _small_case()
    params = [p.clone().requires_grad_(True) for p in params]
    out0 = render(*params, *rest, backend=backend)
    assert (out0.alpha > 0).float().mean() > 0.5  # the splats really cover the 8x8 image
    # Every map is reduced to 6 fixed random projections: gradcheck then compares
    # all 39 input columns of a 48-row Jacobian against central differences, at a
    # fraction of the cost of one backward pass per pixel.
    gen = torch.Generator().manual_seed(1)
    proj = {k: torch.randn(6, getattr(out0, k).numel(), generator=gen, dtype=torch.float64) for k in MAPS}

    def fn(*p: torch.Tensor) -> tuple[torch.Tensor, ...]:
        out = render(*p, *rest, background=0.25, near=0.2, far=5.0, backend=backend, tile_size=4)
        return tuple(proj[k] @ getattr(out, k).reshape(-1) for k in MAPS)

    assert torch.autograd.gradcheck(fn, params, eps=1e-6, atol=1e-5, rtol=1e-3)
    # Every parameter really receives gradient signal.
    grads = torch.autograd.grad(sum(o.sum() for o in fn(*params)), params)
    for g in grads:
        assert g.abs().sum() > 0


def _edge_on_case(tilt: float) -> tuple[list[torch.Tensor], tuple]:
    """A splat whose plane (nearly) contains the camera centre, in front of a normal one."""
    # Rotate 90 deg (+tilt) about y: the normal points along camera x, the plane x = 0.02
    # contains the optical centre's viewing direction -> seen exactly edge-on for tilt 0.
    a = (math.pi / 2 + tilt) / 2
    quats = torch.tensor([[math.cos(a), 0.0, math.sin(a), 0.0], [1.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    means = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 1.5]], dtype=torch.float64)
    scales = torch.tensor([[0.2, 0.2], [0.3, 0.3]], dtype=torch.float64)
    opacities = torch.tensor([0.9, 0.8], dtype=torch.float64)
    colors = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    w2c = torch.eye(4, dtype=torch.float64)[None]
    K = torch.tensor([[20.0, 0.0, 8.0], [0.0, 20.0, 8.0], [0.0, 0.0, 1.0]], dtype=torch.float64)[None]
    return [means, quats, scales, opacities, colors], (torch.tensor([3, 0]), w2c, K, 17, 17)


@pytest.mark.parametrize("tilt", [0.0, 1e-9, 1e-4])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("backend", ["tile", "dense"])
def test_edge_on_splat_is_finite(tilt: float, dtype: torch.dtype, backend: str) -> None:
    params, rest = _edge_on_case(tilt)
    params = [p.to(dtype).requires_grad_(True) for p in params]
    labels, w2c, K, w, h = rest
    out = render(*params, labels, w2c.to(dtype), K.to(dtype), w, h, backend=backend)
    for name in MAPS:
        assert torch.isfinite(getattr(out, name)).all(), name
    # Edge-on, the splat is a line; the low-pass filter keeps it visible but bounded.
    assert out.label_alpha[0, :, :, 3].max() > 0.3
    assert out.label_alpha[0, :, :, 3].sum() < 0.9 * 17 * 3
    assert out.depth.max() < 2.0
    loss = sum(getattr(out, k).sum() for k in MAPS)
    grads = torch.autograd.grad(loss, params)
    for g in grads:
        assert torch.isfinite(g).all()
        assert g.abs().max() < 1e6
