"""Real SH basis, SH rotation per band, and diffuse shading of a rotated object."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from models.hopg.appearance import DecomposedAppearance
from models.hopg.rigid import frame_from_normals, quat_to_matrix, so3_exp
from models.hopg.sh import cosine_lobe_coeffs, fibonacci_sphere, rotate_sh, sh_basis, sh_eval, sh_rotation_matrices
from tasks.synth.render import IRRADIANCE_BAND
from tasks.synth.render import sh_basis as synth_sh_basis


def _random_rotations(n: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return quat_to_matrix(torch.randn(n, 4, generator=g, dtype=torch.float64))


def test_basis_matches_synthetic_world_convention_to_degree_2() -> None:
    d = fibonacci_sphere(50)
    np.testing.assert_allclose(sh_basis(d, 2).numpy(), synth_sh_basis(d.numpy()), atol=1e-5)


def test_basis_is_orthonormal_on_the_sphere_up_to_degree_6() -> None:
    d = fibonacci_sphere(20000)
    Y = sh_basis(d, 6)
    gram = Y.T @ Y * (4 * math.pi / len(d))
    np.testing.assert_allclose(gram.numpy(), np.eye(49), atol=2e-3)


@pytest.mark.parametrize("degree", [1, 2, 3, 4])
def test_rotated_coefficients_at_v_equal_original_at_rotated_back_v_every_band(degree: int) -> None:
    R = _random_rotations(8, seed=degree)
    g = torch.Generator().manual_seed(10 + degree)
    coeffs = torch.randn(8, (degree + 1) ** 2, 3, generator=g, dtype=torch.float64)
    v = torch.nn.functional.normalize(torch.randn(8, 3, generator=g, dtype=torch.float64), dim=-1)
    rotated = rotate_sh(coeffs, R)
    expected = sh_eval(coeffs, (R.transpose(-1, -2) @ v[..., None])[..., 0])
    torch.testing.assert_close(sh_eval(rotated, v), expected, atol=1e-10, rtol=1e-10)
    # Band by band too: a rotation never mixes bands and each D_l is orthogonal.
    for l, D in enumerate(sh_rotation_matrices(R, degree)):
        eye = torch.eye(2 * l + 1, dtype=torch.float64).expand_as(D)
        torch.testing.assert_close(D @ D.transpose(-1, -2), eye, atol=1e-10, rtol=0)


def test_rotation_composes_like_the_rotations() -> None:
    A, B = _random_rotations(4, 1), _random_rotations(4, 2)
    c = torch.randn(4, 9, 1, dtype=torch.float64)
    torch.testing.assert_close(rotate_sh(rotate_sh(c, B), A), rotate_sh(c, A @ B), atol=1e-10, rtol=0)


def test_cosine_lobe_transfer_gives_irradiance_over_pi_of_the_synthetic_world() -> None:
    normals = fibonacci_sphere(40)
    L = torch.randn(9, 3, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    transfer = rotate_sh(cosine_lobe_coeffs(2, torch.float64)[None, :, None].expand(40, 9, 1), frame_from_normals(normals))
    ours = transfer[..., 0] @ L
    theirs = synth_sh_basis(normals.numpy()) @ (L.numpy() * IRRADIANCE_BAND[:, None]) / np.pi
    np.testing.assert_allclose(ours.numpy(), theirs, atol=1e-5)


def test_diffuse_of_rotated_object_under_fixed_light_matches_rotated_normals() -> None:
    n = 64
    normals = fibonacci_sphere(n)
    local = frame_from_normals(normals)
    g = torch.Generator().manual_seed(4)
    env = torch.randn(9, 3, generator=g, dtype=torch.float64)
    app = DecomposedAppearance(torch.rand(n, 3, generator=g, dtype=torch.float64) * 0.8 + 0.1, environment=env)
    R_obj = so3_exp(torch.tensor([0.3, -1.1, 0.7], dtype=torch.float64))
    with torch.no_grad():
        colour = app.diffuse(R_obj @ local)
        world_normals = normals @ R_obj.T
        expected = app.albedo() * (synth_sh_basis(world_normals.numpy()) @ (env.numpy() * IRRADIANCE_BAND[:, None]) / np.pi)
    np.testing.assert_allclose(colour.numpy(), expected.numpy(), atol=1e-5)
    # ... and it differs from the unrotated shading (the test would be vacuous otherwise).
    assert (app.diffuse(local) - colour).abs().max() > 0.05


def test_band_basis_is_the_full_basis_restricted_to_those_bands_and_differentiable() -> None:
    from models.hopg.sh import band_slice, sh_band_basis

    d = torch.nn.functional.normalize(torch.randn(30, 3, generator=torch.Generator().manual_seed(4), dtype=torch.float64), dim=-1)
    full = sh_basis(d, 4)
    torch.testing.assert_close(sh_band_basis(d, (1, 2, 4)), torch.cat([full[:, band_slice(l)] for l in (1, 2, 4)], -1))
    # Y_3^0 in closed form: k (5 z^3 - 3 z) with k = sqrt(7 / (16 pi))
    torch.testing.assert_close(sh_basis(d, 3)[:, 12],
                               math.sqrt(7 / (16 * math.pi)) * (5 * d[:, 2] ** 3 - 3 * d[:, 2]))
    assert torch.autograd.gradcheck(lambda v: sh_band_basis(v, (0, 2, 3)), d[:4].clone().requires_grad_(True))
