"""The gsplat backend's glue code, run on CPU against a stand-in for gsplat.

gsplat itself needs CUDA, so ``rasterization_2dgs`` is replaced by a fake that
follows its documented contract (pixel centres at +0.5, [N, 3] scales, extra
channels + expected depth in the colour output, [V, H, W, 1] maps, meta radii)
and renders with the tile backend. This checks the channel bookkeeping,
principal-point shift and PGSR/label post-processing, not gsplat's kernels.
"""

from __future__ import annotations

import sys
import types
from dataclasses import replace

import pytest
import torch

from models.hopg.render import gsplat_backend, render
from models.hopg.render.geometry import lowpass_compensation
from models.hopg.render.scenes import sphere_scene
from models.hopg.render.types import LOWPASS_VAR


def _fake_rasterization_2dgs(
    means, quats, scales, opacities, colors, viewmats, Ks, width, height, near_plane=0.01,
    far_plane=1e10, packed=False, tile_size=16, backgrounds=None, render_mode="RGB",
    distloss=False, depth_mode="expected", **_: object,
):
    assert scales.shape[-1] == 3 and torch.all(scales[:, 2] == 1.0)
    assert render_mode == "RGB+ED" and distloss and not packed
    assert colors.ndim == 3 and backgrounds.shape == (viewmats.shape[0], colors.shape[-1])
    K = Ks.clone()
    K[:, 0, 2] -= 0.5  # gsplat samples pixel j at j + 0.5
    K[:, 1, 2] -= 0.5
    out = render(
        means, quats, scales[:, :2], opacities, colors, None, viewmats, K, width, height,
        background=backgrounds, near=near_plane, far=far_plane, backend="tile",
    )
    radii = out.visible[..., None].expand(*out.visible.shape, 2).int() * 3
    return (
        torch.cat([out.color, out.depth[..., None]], dim=-1),
        out.alpha[..., None],
        out.normals,
        torch.zeros_like(out.normals),
        out.distortion[..., None],
        out.median_depth[..., None],
        {"radii": radii},
    )


@pytest.fixture
def fake_gsplat(monkeypatch: pytest.MonkeyPatch) -> None:
    module = types.ModuleType("gsplat")
    module.rasterization_2dgs = _fake_rasterization_2dgs  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "gsplat", module)
    monkeypatch.setattr(gsplat_backend, "gsplat_available", lambda device=None: True)


def test_gsplat_glue_matches_tile(fake_gsplat: None) -> None:
    scene = sphere_scene(3000, 2, 48, 40, dtype=torch.float32)
    bg = torch.tensor([0.1, 0.2, 0.3])
    inputs = gsplat_backend.prepare_inputs(*scene.args(), background=bg)
    via = gsplat_backend.render_gsplat(inputs)
    ref = render(*scene.args(), background=bg, backend="tile")
    for name in ("color", "alpha", "depth", "median_depth", "normals", "label_alpha", "distortion"):
        assert (getattr(via, name) - getattr(ref, name)).abs().max() < 1e-5, name
    assert torch.equal(via.visible, ref.visible)
    # gsplat path uses |(sum w n) . r| for the PGSR denominator; it equals
    # sum w |n . r| wherever all contributing splats face the ray (ray-plane hits
    # in front), and differs where low-pass pairs of back-facing rays contribute.
    hit = ref.alpha > 0.5
    rel = (via.pgsr_depth - ref.pgsr_depth)[hit].abs() / ref.pgsr_depth[hit]
    assert rel.median() < 1e-5
    assert (rel < 1e-3).float().mean() > 0.9
    assert rel.max() < 0.2


def test_gsplat_glue_renders_per_view_opacities_view_by_view(fake_gsplat: None) -> None:
    scene = sphere_scene(2000, 3, 40, 32, dtype=torch.float32)
    inputs = gsplat_backend.prepare_inputs(*scene.args(), background=0.2)
    # As render(antialias=True) does for gsplat, whose kernel keeps the 2DGS disk (LOWPASS_VAR).
    inputs = replace(inputs, opacities=inputs.opacities * lowpass_compensation(inputs))
    via = gsplat_backend.render_gsplat(inputs)
    ref = render(*scene.args(), background=0.2, backend="tile", antialias=True, lowpass_var=LOWPASS_VAR)
    for name in ("color", "alpha", "depth", "label_alpha"):
        assert (getattr(via, name) - getattr(ref, name)).abs().max() < 1e-5, name
    assert via.alpha.shape[0] == 3
