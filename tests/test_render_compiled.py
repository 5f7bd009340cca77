"""The compiled backend must reproduce the tile backend and the dense reference, maps and gradients."""

from __future__ import annotations

import pytest
import torch

from models.hopg.render import render, resolve_backend
from models.hopg.render.compiled import numba_available
from models.hopg.render.scenes import random_scene


def test_numba_is_installed_as_the_project_requires() -> None:
    """numba is a declared dependency: the compiled backend is the CPU default, so its absence is a
    broken install, not a reason to skip these tests."""
    assert numba_available()


MAPS = ("color", "alpha", "depth", "median_depth", "pgsr_depth", "normals", "distortion", "label_alpha")


def _maps_and_grads(scene, backend: str, dtype: torch.dtype, **kw):
    params = [p.clone().requires_grad_(True) for p in scene.params()]
    bg = torch.tensor([0.2, 0.5, 0.9], dtype=dtype)
    out = render(*params, *scene.args()[5:], background=bg, backend=backend, **kw)
    gen = torch.Generator().manual_seed(0)  # every map enters the loss with its own random weights
    loss = sum((getattr(out, k) * torch.rand(getattr(out, k).shape, generator=gen, dtype=dtype)).sum() for k in MAPS)
    return out, torch.autograd.grad(loss, params)


@pytest.mark.parametrize("seed,tile_size,antialias", [(0, 8, False), (1, 4, True), (2, 5, True)])
def test_compiled_equals_tile_and_dense_float64_in_every_map_and_gradient(seed: int, tile_size: int,
                                                                           antialias: bool) -> None:
    # 43x37 is not a multiple of the tile sizes; large splats cross many tile borders.
    scene = random_scene(200, num_views=2, width=43, height=37, seed=seed, dtype=torch.float64)
    runs = {b: _maps_and_grads(scene, b, torch.float64, tile_size=tile_size, antialias=antialias)
            for b in ("compiled", "tile", "dense")}
    out, grads = runs["compiled"]
    assert out.alpha.max() > 0.9 and (out.alpha > 0).float().mean() > 0.3
    for ref in ("tile", "dense"):
        ref_out, ref_grads = runs[ref]
        assert torch.equal(out.visible, ref_out.visible)
        for name in MAPS:
            assert (getattr(out, name) - getattr(ref_out, name)).abs().max() <= 1e-5, (ref, name)
        for g, g_ref in zip(grads, ref_grads):
            assert torch.isfinite(g).all()
            assert (g - g_ref).abs().max() <= 1e-5 * max(1.0, float(g_ref.abs().max())), ref
            assert g_ref.abs().max() > 0


def test_compiled_equals_tile_float32_with_a_backdrop() -> None:
    """The job's case: float32, per-view colours, a static backdrop under the splats."""
    scene = random_scene(300, num_views=2, width=40, height=32, seed=3, dtype=torch.float32)
    backdrop = torch.rand(2, 32, 40, 3 + 3 + 4 + 1 + 5, generator=torch.Generator().manual_seed(1)) * 0.1
    outs = {b: _maps_and_grads(scene, b, torch.float32, backdrop=backdrop, antialias=True) for b in ("compiled", "tile")}
    (a, ga), (b, gb) = outs["compiled"], outs["tile"]
    for name in MAPS:  # float32: relative to the map's scale (depths are metres, up to ~5)
        hit = b.alpha > 0.05 if name == "depth" else slice(None)  # depth divides by alpha
        ref = getattr(b, name)[hit]
        assert (getattr(a, name)[hit] - ref).abs().max() <= 1e-5 * max(1.0, float(ref.abs().max())), name
    for x, y in zip(ga, gb):
        assert (x - y).abs().max() <= 1e-4 * max(1.0, float(y.abs().max()))


def test_auto_picks_the_compiled_backend_on_cpu() -> None:
    assert resolve_backend("auto", torch.device("cpu")) == "compiled"
