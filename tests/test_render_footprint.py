"""A single splat's footprint against closed-form expectations."""

from __future__ import annotations

import math

import pytest
import torch

from models.hopg.render import render
from models.hopg.render.types import ALPHA_MIN, ANTIALIAS_LOWPASS_VAR, LOWPASS_VAR

W, H = 41, 33
FX, FY, CX, CY = 60.0, 45.0, 20.3, 15.7


def _camera() -> tuple[torch.Tensor, torch.Tensor]:
    K = torch.tensor([[FX, 0.0, CX], [0.0, FY, CY], [0.0, 0.0, 1.0]], dtype=torch.float64)
    return torch.eye(4, dtype=torch.float64)[None], K[None]


def _facing_splat(theta: float, scales: tuple[float, float], mean: tuple[float, float, float], opacity: float):
    """A splat in the plane z = const, tangent axes rotated by theta about the optical axis."""
    quat = torch.tensor([[math.cos(theta / 2), 0.0, 0.0, math.sin(theta / 2)]], dtype=torch.float64)
    return (
        torch.tensor([mean], dtype=torch.float64),
        quat,
        torch.tensor([scales], dtype=torch.float64),
        torch.tensor([opacity], dtype=torch.float64),
        torch.ones(1, 3, dtype=torch.float64),
        torch.zeros(1, dtype=torch.int64),
    )


def _pixel_grid() -> tuple[torch.Tensor, torch.Tensor]:
    ys, xs = torch.meshgrid(
        torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij"
    )
    return xs, ys


def _analytic_ellipse(theta, scales, mean):
    """Pixel-space centre and covariance of a fronto-parallel splat (exact: affine map)."""
    z = mean[2]
    J = torch.tensor([[FX / z, 0.0], [0.0, FY / z]], dtype=torch.float64)
    R = torch.tensor([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]], dtype=torch.float64)
    S = torch.diag(torch.tensor(scales, dtype=torch.float64) ** 2)
    cov = J @ R @ S @ R.T @ J.T
    centre = torch.tensor([FX * mean[0] / z + CX, FY * mean[1] / z + CY], dtype=torch.float64)
    return centre, cov


def test_facing_splat_matches_analytic_ellipse() -> None:
    theta, scales, mean, opacity = 0.6, (0.2, 0.1), (0.05, -0.03, 2.0), 0.8
    w2c, K = _camera()
    for backend in ("tile", "dense"):
        out = render(*_facing_splat(theta, scales, mean, opacity), w2c, K, W, H, backend=backend)
        alpha = out.alpha[0]
        centre, cov = _analytic_ellipse(theta, scales, mean)
        xs, ys = _pixel_grid()
        d = torch.stack([xs - centre[0], ys - centre[1]], dim=-1)
        maha = torch.einsum("hwi,ij,hwj->hw", d, torch.linalg.inv(cov), d)
        expected = opacity * torch.exp(-0.5 * maha)
        expected = torch.where(expected >= ALPHA_MIN, expected, torch.zeros_like(expected))
        assert (alpha - expected).abs().max() < 1e-9, backend

        # Iso-contour alpha = opacity * exp(-2) is the 2-sigma ellipse (ignore a thin band).
        inside = alpha >= opacity * math.exp(-2.0)
        band = (maha - 4.0).abs() < 1e-6
        assert torch.equal(inside[~band], (maha <= 4.0)[~band])
        assert inside.sum() > 30

        # Moments of the rendered Gaussian recover the analytic centre and covariance.
        g = alpha / opacity
        mass = g.sum()
        mu = torch.stack([(g * xs).sum(), (g * ys).sum()]) / mass
        dd = torch.stack([xs - mu[0], ys - mu[1]], dim=-1)
        cov_r = torch.einsum("hw,hwi,hwj->ij", g, dd, dd) / mass
        assert (mu - centre).abs().max() < 0.02
        assert (cov_r - cov).abs().max() < 0.05 * cov.abs().max()


def test_tiny_splat_uses_screen_space_lowpass() -> None:
    """A sub-pixel splat renders as the 2DGS screen Gaussian exp(-d^2) (sigma = sqrt(2)/2 px)."""
    mean, opacity = (0.031, 0.017, 2.0), 0.9
    w2c, K = _camera()
    out = render(*_facing_splat(0.3, (1e-4, 2e-4), mean, opacity), w2c, K, W, H, backend="tile")
    xs, ys = _pixel_grid()
    cx, cy = FX * mean[0] / mean[2] + CX, FY * mean[1] / mean[2] + CY
    d2 = (xs - cx) ** 2 + (ys - cy) ** 2
    expected = opacity * torch.exp(-d2)
    expected = torch.where(expected >= ALPHA_MIN, expected, torch.zeros_like(expected))
    assert (out.alpha[0] - expected).abs().max() < 1e-9
    assert (out.alpha[0] > 0).sum() >= 9
    # The low-pass branch reports the splat centre depth.
    assert torch.allclose(out.depth[0][out.alpha[0] > 0], torch.tensor(mean[2], dtype=torch.float64))


def test_bbox_keeps_every_contributing_pixel() -> None:
    """Strongly tilted splat: the tile backend's culling box loses nothing vs dense."""
    w2c, K = _camera()
    quat = torch.tensor([[0.8, 0.5, 0.3, 0.1]], dtype=torch.float64)
    args = (
        torch.tensor([[0.1, 0.05, 1.5]], dtype=torch.float64),
        quat,
        torch.tensor([[0.3, 0.05]], dtype=torch.float64),
        torch.tensor([1.0], dtype=torch.float64),
        torch.ones(1, 3, dtype=torch.float64),
        None,
    )
    tile = render(*args, w2c, K, W, H, backend="tile", tile_size=4)
    dense = render(*args, w2c, K, W, H, backend="dense")
    assert (tile.alpha - dense.alpha).abs().max() < 1e-12
    assert (dense.alpha > 0).sum() > 50


def test_antialias_keeps_the_alpha_mass_of_a_tiny_splat() -> None:
    """With ``antialias`` a sub-pixel splat renders as the narrow low-pass disk of variance
    s = ANTIALIAS_LOWPASS_VAR, scaled by sqrt(det S) / s (S its pixel covariance), so its alpha mass
    is its true footprint's, o 2 pi sqrt(det S), not the disk's o 2 pi s; a splat pixels wide
    keeps its alpha exactly."""
    theta, scales, mean, opacity = 0.3, (0.004, 0.006), (0.031, 0.017, 2.0), 0.9  # 0.12 x 0.135 px
    w2c, K = _camera()
    aa = render(*_facing_splat(theta, scales, mean, opacity), w2c, K, W, H, backend="tile", antialias=True)
    centre, cov = _analytic_ellipse(theta, scales, mean)
    s = ANTIALIAS_LOWPASS_VAR
    factor = torch.linalg.det(cov).sqrt() / s
    assert 0.1 < float(factor) < 1.0
    xs, ys = _pixel_grid()
    expected = opacity * factor * torch.exp(-((xs - centre[0]) ** 2 + (ys - centre[1]) ** 2) / (2 * s))
    expected = torch.where(expected >= ALPHA_MIN, expected, torch.zeros_like(expected))
    assert (aa.alpha[0] - expected).abs().max() < 1e-9
    true_mass = opacity * 2 * math.pi * torch.linalg.det(cov).sqrt()
    assert abs(float(opacity * factor * 2 * math.pi * s / true_mass) - 1.0) < 1e-12  # before the 1/255 cut
    plain = render(*_facing_splat(theta, scales, mean, opacity), w2c, K, W, H, backend="tile")
    assert plain.alpha.sum() > 10 * true_mass  # without it the 2DGS low-pass dilates the splat
    # The explicit variance: the 2DGS disk with the compensation gives the same mass on a wider disk.
    wide = render(*_facing_splat(theta, scales, mean, opacity), w2c, K, W, H, backend="tile", antialias=True,
                  lowpass_var=LOWPASS_VAR)
    assert (wide.alpha[0] > ALPHA_MIN).sum() > 2 * (aa.alpha[0] > ALPHA_MIN).sum()
    big = _facing_splat(0.6, (0.2, 0.1), (0.05, -0.03, 2.0), 0.8)
    assert torch.equal(render(*big, w2c, K, W, H, backend="tile", antialias=True).alpha,
                       render(*big, w2c, K, W, H, backend="tile").alpha)
    with pytest.raises(ValueError, match="positive"):
        render(*big, w2c, K, W, H, backend="tile", lowpass_var=0.0)


def test_antialias_fades_an_edge_on_splat_with_finite_gradients() -> None:
    """Seen exactly edge-on a surfel has no area: with ``antialias`` it vanishes, and the
    gradients through the compensation stay finite."""
    w2c, K = _camera()
    edge_on = torch.tensor([[math.cos(math.pi / 4), math.sin(math.pi / 4), 0.0, 0.0]], dtype=torch.float64)  # normal along x
    means, _, scales, opacities, colours, labels = _facing_splat(0.0, (0.2, 0.1), (0.0, 0.0, 2.0), 0.8)
    params = [t.clone().requires_grad_(True) for t in (means, edge_on, scales, opacities)]
    out = render(*params, colours, labels, w2c, K, W, H, backend="tile", antialias=True)
    assert float(out.alpha.max()) < 1e-6
    assert float(render(means, edge_on, scales, opacities, colours, labels, w2c, K, W, H).alpha.max()) > 0.5
    grads = torch.autograd.grad(out.alpha.sum() + 0.0 * sum(p.sum() for p in params), params, allow_unused=True)
    assert all(g is None or torch.isfinite(g).all() for g in grads)
