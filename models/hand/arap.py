"""Tet-ARAP and Laplacian regularisers for the volumetric hand (HOPG, supplementary B.2).

Both act on the canonical tetrahedral mesh: ``rest`` is rho_c, ``deformed`` is
rho'_c = rho_c + MLP(rho_c, pose) (see :mod:`models.hand.volumetric`).

Tet-ARAP (the paper's edge form, one rotation per tetrahedron)::

    E_arap = w * sum_t sum_{(i,j) in edges(t)} || (p'_i - p'_j) - R_t (p_i - p_j) ||^2

with R_t the rotation (det +1) that best maps the six rest edges of tet t onto
the deformed ones (orthogonal Procrustes by SVD; a reflection is corrected by
flipping the singular vector of the smallest singular value) and the single
weight w = 1 / sum_t sum_edges ||p_i - p_j||^2. The normalisation makes the
energy dimensionless (the fraction of squared rest edge length a rotation
cannot explain), so ``ARAP_WEIGHT`` means the same for any hand size and tet
resolution.

R_t is computed without gradient on purpose: E is a minimum over R, so by the
envelope theorem its gradient equals the gradient with R held at the
minimiser. This is exact and avoids the SVD backward pass, which is infinite
at the rest state (three equal singular values).

Laplacian smoothness acts on the tet-vertex *offsets* d = rho'_c - rho_c with
uniform (graph) weights over the tet edges::

    E_lap = mean_i || d_i - mean_{j in N(i)} d_j ||^2      (metres^2)

Offsets rather than positions: the Laplacian of positions would penalise the
hand's own curvature (fingertips, knuckles) and shrink it; the Laplacian of
offsets is zero for no deformation and for any constant shift and only damps
high-frequency deformation. Uniform rather than cotangent weights: the tets are
quality-optimised by fTetWild, so edge lengths are similar, and tet cotangent
weights can be negative, which would make the energy indefinite.
"""

from __future__ import annotations

import torch
from torch import Tensor

# Paper values (HOPG supplementary, loss weights).
ARAP_WEIGHT = 5000.0
LAPLACIAN_WEIGHT = 20000.0

# The six edges of a tetrahedron as local vertex index pairs.
TET_EDGES = torch.tensor([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]], dtype=torch.int64)


def tet_edge_vectors(vertices: Tensor, tets: Tensor) -> Tensor:
    """Edge vectors p_j - p_i of every tet. vertices: [..., N, 3]; tets: [T, 4] -> [..., T, 6, 3]."""
    e = TET_EDGES.to(tets.device)
    corners = vertices[..., tets, :]  # [..., T, 4, 3]
    return corners[..., e[:, 1], :] - corners[..., e[:, 0], :]


def best_rotations(cross_covariance: Tensor) -> Tensor:
    """Rotations R (det +1) maximising tr(R^T S) for S = sum deformed ⊗ rest. [..., 3, 3] -> [..., 3, 3].

    Reflection correction: when U V^T would be a reflection, the column of U of the
    smallest singular value is flipped, which gives the closest proper rotation.
    """
    U, _, Vh = torch.linalg.svd(cross_covariance)
    d = torch.sign(torch.linalg.det(U @ Vh))
    d = torch.where(d == 0, torch.ones_like(d), d)
    U = torch.cat([U[..., :2], U[..., 2:] * d[..., None, None]], dim=-1)
    return U @ Vh


def tet_arap_energy(deformed: Tensor, rest: Tensor, tets: Tensor) -> Tensor:
    """Normalised edge-form Tet-ARAP energy (module docstring).

    deformed: [..., N, 3]; rest: [N, 3]; tets: [T, 4] int64. Returns [...] (>= 0;
    zero exactly for rigid motions of ``rest``).
    """
    e_rest = tet_edge_vectors(rest, tets)  # [T, 6, 3]
    e_def = tet_edge_vectors(deformed, tets)  # [..., T, 6, 3]
    with torch.no_grad():
        S = e_def.transpose(-1, -2) @ e_rest.to(e_def.dtype)  # sum_k e'_k e_k^T, [..., T, 3, 3]
        R = best_rotations(S)
    residual = e_def - e_rest @ R.transpose(-1, -2)  # e'_k - R e_k
    norm = (e_rest * e_rest).sum()
    return (residual * residual).sum(dim=(-1, -2, -3)) / norm


def tet_mesh_edges(tets: Tensor) -> Tensor:
    """Unique undirected edges [E, 2] (i < j) of a tet mesh [T, 4]."""
    e = TET_EDGES.to(tets.device)
    pairs = torch.stack([tets[:, e[:, 0]], tets[:, e[:, 1]]], dim=-1).reshape(-1, 2)
    pairs = torch.sort(pairs, dim=1).values
    return torch.unique(pairs, dim=0)


def uniform_laplacian(values: Tensor, edges: Tensor) -> Tensor:
    """Graph Laplacian x_i - mean_{j in N(i)} x_j. values: [..., N, C]; edges: [E, 2] -> [..., N, C].

    Vertices without neighbours get zero.
    """
    n = values.shape[-2]
    i, j = edges[:, 0], edges[:, 1]
    summed = torch.zeros_like(values)
    summed = summed.index_add(-2, i, values[..., j, :]).index_add(-2, j, values[..., i, :])
    degree = torch.zeros(n, dtype=values.dtype, device=values.device)
    degree = degree.index_add(0, i, torch.ones_like(i, dtype=values.dtype))
    degree = degree.index_add(0, j, torch.ones_like(j, dtype=values.dtype))
    mean = summed / degree.clamp(min=1.0)[:, None]
    return torch.where(degree[:, None] > 0, values - mean, torch.zeros_like(values))


def laplacian_energy(offsets: Tensor, edges: Tensor) -> Tensor:
    """Uniform Laplacian smoothness of tet offsets (metres^2). offsets: [..., N, 3]; edges: [E, 2] -> [...]."""
    lap = uniform_laplacian(offsets, edges)
    return (lap * lap).sum(-1).mean(-1)


__all__ = [
    "ARAP_WEIGHT", "LAPLACIAN_WEIGHT", "TET_EDGES", "tet_edge_vectors", "best_rotations", "tet_arap_energy",
    "tet_mesh_edges", "uniform_laplacian", "laplacian_energy",
]
