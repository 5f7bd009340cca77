"""Integrated Directional Encoding: closed form, limits and a Monte Carlo check of the vMF mean."""

from __future__ import annotations

import math

import torch

from models.hopg.ide import ide_bands, ide_dim, integrated_directional_encoding
from models.hopg.sh import band_slice, fibonacci_sphere, sh_basis


def test_zero_roughness_gives_plain_sh_of_the_direction() -> None:
    d = fibonacci_sphere(30, torch.float32)
    ide = integrated_directional_encoding(d, torch.zeros(30), levels=3)
    basis = sh_basis(d, 4)
    expected = torch.cat([basis[:, band_slice(l)] for l in ide_bands(3)], dim=-1)
    assert ide.shape == (30, ide_dim(3)) == (30, 3 + 5 + 9)
    torch.testing.assert_close(ide, expected.float())


def test_attenuation_per_degree_is_exp_minus_l_l_plus_1_over_2_kappa() -> None:
    d = fibonacci_sphere(10, torch.float64)
    rho = torch.linspace(0.01, 1.0, 10, dtype=torch.float64)  # rho = 1 / kappa
    ide = integrated_directional_encoding(d, rho, levels=4)
    basis = sh_basis(d, 8)
    start = 0
    for l in ide_bands(4):
        part = ide[:, start:start + 2 * l + 1]
        start += 2 * l + 1
        expected = torch.exp(-l * (l + 1) / 2 * rho)[:, None] * basis[:, band_slice(l)]
        torch.testing.assert_close(part, expected)


def test_ide_approximates_the_vmf_expectation_of_sh_for_small_roughness() -> None:
    g = torch.Generator().manual_seed(0)
    kappa, n = 40.0, 400_000
    mu = torch.nn.functional.normalize(torch.tensor([[0.3, -0.5, 0.8]], dtype=torch.float64), dim=-1)
    # vMF samples around +z (w = cos theta by inversion), then rotated onto mu.
    u = torch.rand(n, generator=g, dtype=torch.float64)
    w = 1 + torch.log(u + (1 - u) * math.exp(-2 * kappa)) / kappa
    phi = 2 * math.pi * torch.rand(n, generator=g, dtype=torch.float64)
    s = torch.sqrt((1 - w * w).clamp_min(0))
    local = torch.stack([s * torch.cos(phi), s * torch.sin(phi), w], dim=-1)
    from models.hopg.rigid import frame_from_normals

    samples = local @ frame_from_normals(mu)[0].T
    mc = sh_basis(samples, 4).mean(0)
    mc = torch.cat([mc[band_slice(l)] for l in ide_bands(3)])
    ide = integrated_directional_encoding(mu, torch.tensor([1 / kappa], dtype=torch.float64), levels=3)[0]
    torch.testing.assert_close(ide, mc, atol=0.01, rtol=0)
