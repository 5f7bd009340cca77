"""The tile backend must reproduce the dense reference (binning/culling is exact)."""

from __future__ import annotations

import pytest
import torch

from models.hopg.render import render
from models.hopg.render.scenes import random_scene

MAPS = ("color", "alpha", "depth", "median_depth", "pgsr_depth", "normals", "distortion", "label_alpha")


@pytest.mark.parametrize("seed,tile_size", [(0, 8), (1, 16), (2, 5)])
def test_tile_equals_dense_float64(seed: int, tile_size: int) -> None:
    # 43x37 is not a multiple of any tile size; large splats cross many tile borders.
    scene = random_scene(250, num_views=3, width=43, height=37, seed=seed, dtype=torch.float64)
    bg = torch.tensor([0.2, 0.5, 0.9], dtype=torch.float64)
    tile = render(*scene.args(), background=bg, backend="tile", tile_size=tile_size, max_pairs=1 << 14)
    dense = render(*scene.args(), background=bg, backend="dense")
    assert torch.equal(tile.visible, dense.visible)
    assert dense.alpha.max() > 0.9 and (dense.alpha > 0).float().mean() > 0.3
    for name in MAPS:
        a, b = getattr(tile, name), getattr(dense, name)
        assert a.shape == b.shape, name
        assert (a - b).abs().max() <= 1e-5, name


def test_tile_equals_dense_float32() -> None:
    scene = random_scene(300, num_views=2, width=40, height=32, seed=3, dtype=torch.float32)
    tile = render(*scene.args(), background=0.5, backend="tile")
    dense = render(*scene.args(), background=0.5, backend="dense")
    for name in ("color", "alpha", "label_alpha", "pgsr_depth", "distortion"):
        assert (getattr(tile, name) - getattr(dense, name)).abs().max() <= 2e-5, name
    # Expected depth divides by alpha, so float32 rounding grows where alpha is tiny.
    hit = dense.alpha > 0.05
    assert (tile.depth - dense.depth)[hit].abs().max() <= 2e-5
    assert (tile.normals - dense.normals).abs().max() <= 3e-5


def test_tile_gradients_equal_dense() -> None:
    scene = random_scene(120, num_views=2, width=24, height=20, seed=4, dtype=torch.float64)
    params = [p.clone().requires_grad_(True) for p in scene.params()]
    weights = None
    grads = {}
    for backend in ("tile", "dense"):
        out = render(*params, *scene.args()[5:], backend=backend, tile_size=8)
        if weights is None:
            gen = torch.Generator().manual_seed(0)
            weights = {k: torch.rand(getattr(out, k).shape, generator=gen, dtype=torch.float64) for k in MAPS}
        loss = sum((getattr(out, k) * weights[k]).sum() for k in MAPS)
        grads[backend] = torch.autograd.grad(loss, params)
    for g_tile, g_dense in zip(grads["tile"], grads["dense"]):
        assert torch.isfinite(g_tile).all()
        assert (g_tile - g_dense).abs().max() <= 1e-8 * max(1.0, float(g_dense.abs().max()))


def test_checkpointed_batches_match() -> None:
    scene = random_scene(100, num_views=2, width=24, height=20, seed=5, dtype=torch.float64)
    results = []
    for ckpt in (False, True):
        params = [p.clone().requires_grad_(True) for p in scene.params()]
        out = render(*params, *scene.args()[5:], backend="tile", checkpoint_batches=ckpt, max_pairs=1 << 12)
        loss = sum(getattr(out, k).sum() for k in MAPS)
        results.append((out, torch.autograd.grad(loss, params)))
    (a, ga), (b, gb) = results
    for name in MAPS:
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    for x, y in zip(ga, gb):
        assert (x - y).abs().max() <= 1e-12


def test_antialiased_tile_equals_dense_with_equal_gradients() -> None:
    """Per-view opacities (the low-pass compensation) take the same path through both backends."""
    scene = random_scene(120, num_views=2, width=24, height=20, seed=6, dtype=torch.float64)
    params = [p.clone().requires_grad_(True) for p in scene.params()]
    outs, grads = {}, {}
    for backend in ("tile", "dense"):
        out = outs[backend] = render(*params, *scene.args()[5:], backend=backend, tile_size=8, antialias=True)
        loss = sum((getattr(out, k) * (1.0 + i)).sum() for i, k in enumerate(MAPS))
        grads[backend] = torch.autograd.grad(loss, params)
    for name in MAPS:
        assert (getattr(outs["tile"], name) - getattr(outs["dense"], name)).abs().max() <= 1e-5, name
    plain = render(*scene.args(), backend="tile")
    assert outs["tile"].alpha.sum() < plain.alpha.sum()  # the compensation did something
    for g_tile, g_dense in zip(grads["tile"], grads["dense"]):
        assert torch.isfinite(g_tile).all()
        assert (g_tile - g_dense).abs().max() <= 1e-8 * max(1.0, float(g_dense.abs().max()))
