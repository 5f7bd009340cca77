"""Tet-ARAP, surface ARAP, volume kept and Laplacian: rigid invariance, stretch, reflections, exact gradients."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from models.hand.arap import (
    ARAP_WEIGHT,
    LAPLACIAN_WEIGHT,
    best_rotations,
    laplacian_energy,
    surface_arap_cells,
    surface_arap_energy,
    tet_arap_energy,
    tet_mesh_edges,
    volume_kept,
)
from models.hand.lbs import axis_angle_to_matrix

torch.set_num_threads(1)


def _cube_tets(size: float = 0.01) -> tuple[torch.Tensor, torch.Tensor]:
    """A 1 cm cube split into 5 positively oriented tets (8 vertices)."""
    corners = torch.tensor([[x, y, z] for z in (0, 1) for y in (0, 1) for x in (0, 1)], dtype=torch.float64) * size
    tets = torch.tensor([[0, 1, 2, 4], [3, 2, 1, 7], [5, 1, 4, 7], [6, 4, 2, 7], [1, 2, 4, 7]])
    a, b, c, d = (corners[tets[:, i]] for i in range(4))
    vol = torch.einsum("ti,ti->t", torch.cross(b - a, c - a, dim=-1), d - a)
    tets[vol < 0] = tets[vol < 0][:, [0, 2, 1, 3]]
    return corners, tets


def _grid_tets(n: int = 3, size: float = 0.02, jitter: float = 0.15, seed: int = 0):
    """n^3 jittered grid points tetrahedralised as 5 tets per cell (alternating parity keeps faces conforming)."""
    rng = np.random.default_rng(seed)
    idx = np.arange(n ** 3).reshape(n, n, n)
    pts = np.stack(np.meshgrid(*[np.linspace(0, size, n)] * 3, indexing="ij"), -1).reshape(-1, 3)
    pts = pts + rng.uniform(-jitter, jitter, pts.shape) * size / (n - 1)
    even = [[0, 1, 2, 4], [3, 2, 1, 7], [5, 1, 4, 7], [6, 4, 2, 7], [1, 2, 4, 7]]
    odd = [[1, 0, 3, 5], [2, 3, 0, 6], [4, 0, 6, 5], [7, 5, 6, 3], [0, 3, 5, 6]]
    tets = []
    for i in range(n - 1):
        for j in range(n - 1):
            for k in range(n - 1):
                c = [idx[i + dx, j + dy, k + dz] for dz in (0, 1) for dy in (0, 1) for dx in (0, 1)]
                for t in (even if (i + j + k) % 2 == 0 else odd):
                    tets.append([c[m] for m in t])
    v = torch.tensor(pts, dtype=torch.float64)
    t = torch.tensor(tets)
    a, b, c_, d = (v[t[:, m]] for m in range(4))
    vol = torch.einsum("ti,ti->t", torch.cross(b - a, c_ - a, dim=-1), d - a)
    t[vol < 0] = t[vol < 0][:, [0, 2, 1, 3]]
    return v, t


def test_paper_weights_are_exposed():
    assert ARAP_WEIGHT == 5000.0 and LAPLACIAN_WEIGHT == 20000.0


def test_arap_is_zero_under_random_rigid_motions_below_1e_10():
    rest, tets = _grid_tets()
    g = torch.Generator().manual_seed(1)
    for _ in range(10):
        R = axis_angle_to_matrix(torch.randn(3, generator=g, dtype=torch.float64) * 2.0)
        t = torch.randn(3, generator=g, dtype=torch.float64) * 0.3
        moved = rest @ R.T + t
        assert float(tet_arap_energy(moved, rest, tets)) < 1e-10


def test_arap_is_batched_and_positive_under_stretch():
    rest, tets = _grid_tets()
    stretch = rest * torch.tensor([1.2, 1.0, 1.0], dtype=torch.float64)
    batch = torch.stack([rest, stretch, rest * 0.5])
    e = tet_arap_energy(batch, rest, tets)
    assert e.shape == (3,)
    assert float(e[0]) < 1e-12
    assert float(e[1]) > 1e-3 and float(e[2]) > 1e-2
    # energy grows with the stretch
    assert float(tet_arap_energy(rest * torch.tensor([1.4, 1.0, 1.0], dtype=torch.float64), rest, tets)) > float(e[1])


def test_arap_handles_reflections_with_finite_positive_energy_and_gradient():
    rest, tets = _cube_tets()
    mirrored = (rest * torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64)).requires_grad_(True)
    e = tet_arap_energy(mirrored, rest, tets)
    e.backward()
    e = e.detach()
    assert torch.isfinite(e) and float(e) > 1e-3  # a mirror is not a rotation: corrected R has det +1
    assert torch.isfinite(mirrored.grad).all()
    # a single inverted tet (one vertex pushed through its opposite face)
    flipped = rest.clone()
    flipped[0] = torch.tensor([0.012, 0.012, 0.012], dtype=torch.float64)
    e2 = tet_arap_energy(flipped, rest, tets)
    assert torch.isfinite(e2) and float(e2) > 0


def test_best_rotations_are_proper_rotations_even_for_reflections():
    g = torch.Generator().manual_seed(3)
    S = torch.randn(64, 3, 3, generator=g, dtype=torch.float64)
    S[:32] = S[:32] * torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64)
    R = best_rotations(S)
    eye = torch.eye(3, dtype=torch.float64)
    assert torch.allclose(R @ R.transpose(-1, -2), eye.expand_as(R), atol=1e-10)
    assert torch.allclose(torch.linalg.det(R), torch.ones(64, dtype=torch.float64), atol=1e-10)


def test_arap_gradient_matches_finite_differences():
    rest, tets = _cube_tets()
    g = torch.Generator().manual_seed(4)
    deformed = (rest + 0.002 * torch.randn(rest.shape, generator=g, dtype=torch.float64)).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: tet_arap_energy(x, rest, tets), (deformed,), eps=1e-7, atol=1e-6)


def test_tet_mesh_edges_of_cube_are_the_18_unique_edges():
    _, tets = _cube_tets()
    edges = tet_mesh_edges(tets)
    assert edges.shape == (18, 2)  # 12 cube edges + 6 face diagonals
    assert bool((edges[:, 0] < edges[:, 1]).all())


def test_laplacian_zero_for_constant_offsets_and_penalises_noise_more_than_smooth_fields():
    rest, tets = _grid_tets(n=4)
    edges = tet_mesh_edges(tets)
    const = torch.full_like(rest, 0.003)
    assert float(laplacian_energy(const, edges)) < 1e-20
    g = torch.Generator().manual_seed(5)
    noise = 0.001 * torch.randn(rest.shape, generator=g, dtype=torch.float64)
    smooth = 0.05 * (rest - rest.mean(0)) * torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)  # ~1 mm across
    assert float(laplacian_energy(noise, edges)) > 10 * float(laplacian_energy(smooth, edges))
    x = noise.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda o: laplacian_energy(o, edges), (x,), eps=1e-8, atol=1e-8)


def _sphere(subdivisions: int = 2, radius: float = 0.01, jitter: float = 0.2, seed: int = 0):
    """A closed icosphere (1 cm radius) with jittered vertices, so the cotangent weights differ."""
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    rng = np.random.default_rng(seed)
    spacing = radius * 1.1 / 2 ** subdivisions
    v = m.vertices + rng.uniform(-jitter, jitter, m.vertices.shape) * spacing
    return torch.tensor(v, dtype=torch.float64), torch.tensor(m.faces, dtype=torch.int64)


def test_surface_arap_is_zero_under_random_rigid_motions_below_1e_10():
    rest, faces = _sphere()
    cells = surface_arap_cells(rest, faces)
    assert bool((cells.weights >= 0).all()) and cells.edges.shape == (3 * faces.shape[0] // 2, 2)
    g = torch.Generator().manual_seed(1)
    for _ in range(10):
        R = axis_angle_to_matrix(torch.randn(3, generator=g, dtype=torch.float64) * 2.0)
        t = torch.randn(3, generator=g, dtype=torch.float64) * 0.3
        moved = rest @ R.T + t
        assert float(surface_arap_energy(moved, rest, cells)) < 1e-10
        assert float(surface_arap_energy(moved, rest, faces)) < 1e-10  # faces: the cells built on the fly


def test_surface_arap_is_positive_under_non_rigid_deformation_and_normalised_like_tet_arap():
    rest, faces = _sphere()
    stretch = rest * torch.tensor([1.2, 1.0, 1.0], dtype=torch.float64)
    g = torch.Generator().manual_seed(2)
    bumpy = rest + 0.001 * torch.randn(rest.shape, generator=g, dtype=torch.float64)
    e = surface_arap_energy(torch.stack([rest, stretch, bumpy]), rest, faces)
    assert e.shape == (3,) and float(e[0]) < 1e-12 and float(e[1]) > 1e-3 and float(e[2]) > 1e-3
    # uniform scale s: R = I, every edge off by (s - 1) e, so the normalised energy is (s - 1)^2 for both
    vt, tets = _grid_tets()
    for s in (0.8, 1.3):
        assert float(surface_arap_energy(rest * s, rest, faces)) == pytest.approx((s - 1) ** 2, rel=1e-9)
        assert float(tet_arap_energy(vt * s, vt, tets)) == pytest.approx((s - 1) ** 2, rel=1e-9)


def test_surface_arap_gradient_matches_finite_differences():
    rest, faces = _sphere(subdivisions=1)
    cells = surface_arap_cells(rest, faces)
    g = torch.Generator().manual_seed(4)
    deformed = (rest + 0.001 * torch.randn(rest.shape, generator=g, dtype=torch.float64)).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: surface_arap_energy(x, rest, cells), (deformed,), eps=1e-7, atol=1e-6)


def test_volume_kept_is_one_under_rigid_motion_and_s_cubed_under_uniform_scale():
    rest, tets = _grid_tets()
    R = axis_angle_to_matrix(torch.tensor([0.7, -1.2, 0.4], dtype=torch.float64))
    moved = rest @ R.T + torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64)
    kept = volume_kept(torch.stack([moved, rest * 0.9, rest * 1.1]), rest, tets)
    assert kept.shape == (3,)
    assert float(kept[0]) == pytest.approx(1.0, abs=1e-12)
    assert kept[1:].tolist() == pytest.approx([0.9 ** 3, 1.1 ** 3], rel=1e-12)


def test_best_rotations_equal_the_svd_answer_on_random_and_nearly_rigid_tets():
    from models.hand.arap import _svd_rotations

    g = torch.Generator().manual_seed(5)
    S = torch.randn(500, 3, 3, generator=g, dtype=torch.float64)  # about half with det < 0 (SVD path)
    stretch = torch.eye(3, dtype=torch.float64) + 0.05 * torch.randn(500, 3, 3, generator=g, dtype=torch.float64)
    R0 = torch.linalg.qr(torch.randn(500, 3, 3, generator=g, dtype=torch.float64)).Q
    R0 = R0 * torch.sign(torch.linalg.det(R0))[:, None, None]
    near = R0 @ stretch  # a rotated, slightly stretched tet: the Newton path
    for batch in (S, near, near.float()):
        torch.testing.assert_close(best_rotations(batch), _svd_rotations(batch.double()).to(batch.dtype),
                                   atol=1e-9 if batch.dtype == torch.float64 else 1e-6, rtol=0)
