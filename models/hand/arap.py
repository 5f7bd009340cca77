"""Tet-ARAP, surface ARAP and Laplacian regularisers for the volumetric hand (HOPG, supplementary B.2).

Tet-ARAP and the Laplacian act on the canonical tetrahedral mesh: ``rest`` is rho_c,
``deformed`` is rho'_c = rho_c + MLP(rho_c, pose) (see :mod:`models.hand.volumetric`);
surface ARAP (the ablation) on the embedded surface M rho'_c against M rho_c.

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

Surface ARAP (Sorkine & Alexa 2007; the ablation against Tet-ARAP) acts on a triangle
surface instead, one rotation R_i per vertex for its one-ring cell::

    E_surf = sum_i sum_{j in N(i)} w_ij || (p'_i - p'_j) - R_i (p_i - p_j) ||^2
             / sum_i sum_{j in N(i)} w_ij || p_i - p_j ||^2

with the rest-mesh cotangent weights w_ij = (cot a_ij + cot b_ij) / 2 of the paper, clamped
at zero. Cotangent rather than uniform: the hand surface is far from uniform (small faces on
the fingers, large ones on the back of the hand), and the cotangent weights make the sum a
discretisation of the continuous stretch energy that does not depend on the tessellation;
summed over a triangle, cot(angle) x (opposite edge)^2 is four times its area, so the
normaliser is (up to the clamp) proportional to the surface area and the energy is an
area-weighted mean like the tet one. Negative cotangent sums (non-Delaunay edges) would make
the energy indefinite, hence the clamp. R_i is again held without gradient (envelope theorem).
A surface energy does not see the inside: a closed surface can shrink or swell at modest
stretch cost, which is what :func:`volume_kept` measures against Tet-ARAP.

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

from typing import NamedTuple

import torch
from torch import Tensor

from .volumetric import signed_tet_volumes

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


def _svd_rotations(cross_covariance: Tensor) -> Tensor:
    """:func:`best_rotations` by SVD, with the reflection correction."""
    U, _, Vh = torch.linalg.svd(cross_covariance)
    d = torch.sign(torch.linalg.det(U @ Vh))
    d = torch.where(d == 0, torch.ones_like(d), d)
    U = torch.cat([U[..., :2], U[..., 2:] * d[..., None, None]], dim=-1)
    return U @ Vh


#: Newton iterations of the polar decomposition (scaled: quadratic from the first; a tet
#: deformed to a condition number of 1e4 is orthogonal to 1e-12 after 9).
POLAR_ITERATIONS = 10

# Cofactor C_ij = X[A] X[B] - X[C] X[D] of a row-major 3 x 3 matrix's 9 entries, entry by entry.
_COF = torch.tensor([[4, 8, 5, 7], [5, 6, 3, 8], [3, 7, 4, 6],
                     [2, 7, 1, 8], [0, 8, 2, 6], [1, 6, 0, 7],
                     [1, 5, 2, 4], [2, 3, 0, 5], [0, 4, 1, 3]]).T.contiguous()


def _cofactor(X: Tensor) -> tuple[Tensor, Tensor]:
    """Cofactor matrix (det X) X^-T and det X of 3 x 3 matrices given entry-major, [9, B] -> [9, B], [B]:
    every product runs over one long row (on [B, 3, 3] the same work is ~10x slower on a CPU)."""
    a, b, c, d = _COF.to(X.device)
    cof = X[a] * X[b] - X[c] * X[d]
    return cof, (X[:3] * cof[:3]).sum(0)


def best_rotations(cross_covariance: Tensor) -> Tensor:
    """Rotations R (det +1) maximising tr(R^T S) for S = sum deformed ⊗ rest. [..., 3, 3] -> [..., 3, 3].

    Where det S > 0 the answer is S's orthogonal polar factor U V^T, found by the scaled Newton
    iteration X <- (g X + (g X)^-T) / 2, g = |det X|^(-1/3) (Higham), in float64 on the entries
    as rows: ~10x faster than a batched SVD on the CPU, where the SVD was 5 % of a HOPG step.
    Elsewhere (a reflected or flat tet) and wherever the iteration has not converged: the SVD,
    whose reflection correction flips the column of U of the smallest singular value (the
    closest proper rotation).
    """
    shape = cross_covariance.shape
    S = cross_covariance.double().reshape(-1, 9).T.contiguous()  # [9, B]
    _, det = _cofactor(S)
    scale = (S * S).sum(0).sqrt().clamp_min(1e-300)
    good = det > 1e-9 * scale ** 3
    X = torch.where(good, S / scale, torch.eye(3, dtype=S.dtype, device=S.device).reshape(9, 1))
    for _ in range(POLAR_ITERATIONS):
        cof, det = _cofactor(X)
        g = det.abs().clamp_min(1e-300) ** (-1.0 / 3.0)
        X, previous = 0.5 * (g * X + cof / (g * det)), X
        if float((X - previous).abs().max()) < 1e-13:  # converged (nearly rigid tets: 3-4 iterations)
            break
    R = X.T.reshape(shape)
    err = (R.transpose(-1, -2) @ R - torch.eye(3, dtype=R.dtype, device=R.device)).abs().flatten(-2).amax(-1)
    redo = ~good.reshape(shape[:-2]) | ~(err < 1e-10)
    if bool(redo.any()):
        R = R.clone()
        R[redo] = _svd_rotations(cross_covariance.double()[redo])
    return R.to(cross_covariance.dtype)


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


class SurfaceCells(NamedTuple):
    """The one-ring cells of a triangle mesh as its unique edges [E, 2] (i < j) and their
    clamped rest cotangent weights [E]; cell i is every edge with an endpoint i."""

    edges: Tensor
    weights: Tensor


def surface_arap_cells(rest: Tensor, faces: Tensor) -> SurfaceCells:
    """Cells of :func:`surface_arap_energy` from the rest surface [V, 3] and faces [F, 3], built once.

    w_ij = (cot a + cot b) / 2 over the (one or two) faces sharing edge ij, clamped at zero.
    """
    corners = rest[faces]  # [F, 3, 3]
    cots = []
    for k in range(3):  # angle at corner k, opposite edge (k+1, k+2)
        u = corners[:, (k + 1) % 3] - corners[:, k]
        v = corners[:, (k + 2) % 3] - corners[:, k]
        cots.append((u * v).sum(-1) / torch.linalg.cross(u, v, dim=-1).norm(dim=-1).clamp_min(1e-30))
    pairs = torch.cat([faces[:, [1, 2]], faces[:, [2, 0]], faces[:, [0, 1]]])
    pairs = torch.sort(pairs, dim=1).values
    edges, inverse = torch.unique(pairs, dim=0, return_inverse=True)
    weights = torch.zeros(edges.shape[0], dtype=rest.dtype, device=rest.device)
    weights = weights.index_add(0, inverse, 0.5 * torch.cat(cots)).clamp_min(0.0)
    return SurfaceCells(edges, weights)


def surface_arap_energy(deformed: Tensor, rest: Tensor, faces_or_cells: Tensor | SurfaceCells) -> Tensor:
    """Normalised cotangent-weighted surface ARAP over one-ring cells (module docstring).

    deformed: [..., V, 3]; rest: [V, 3]; faces [F, 3] int64 or :func:`surface_arap_cells`
    (pass the cells when called repeatedly). Returns [...] (>= 0; zero for rigid motions).
    """
    cells = faces_or_cells if isinstance(faces_or_cells, SurfaceCells) else surface_arap_cells(rest, faces_or_cells)
    i, j = cells.edges[:, 0], cells.edges[:, 1]
    w = cells.weights.to(deformed.dtype)
    e_rest = (rest[j] - rest[i]).to(deformed.dtype)  # [E, 3]
    e_def = deformed[..., j, :] - deformed[..., i, :]  # [..., E, 3]
    with torch.no_grad():
        outer = w[:, None, None] * e_def[..., :, None] * e_rest[:, None, :]  # w e' e^T, [..., E, 3, 3]
        S = torch.zeros(deformed.shape[:-1] + (3, 3), dtype=deformed.dtype, device=deformed.device)
        S = S.index_add(-3, i, outer).index_add(-3, j, outer)  # the sign of e cancels in e' e^T
        R = best_rotations(S)  # [..., V, 3, 3]
    # Edge ij sits in cell i and cell j; (e'_ji - R_j e_ji) = -(e'_ij - R_j e_ij), so one residual per end.
    res_i = e_def - (R[..., i, :, :] @ e_rest[:, :, None])[..., 0]
    res_j = e_def - (R[..., j, :, :] @ e_rest[:, :, None])[..., 0]
    energy = (w * ((res_i * res_i).sum(-1) + (res_j * res_j).sum(-1))).sum(-1)
    return energy / (2.0 * (w * (e_rest * e_rest).sum(-1)).sum())


def volume_kept(deformed: Tensor, rest: Tensor, tets: Tensor) -> Tensor:
    """Enclosed volume of the deformed tet mesh over the rest one. deformed: [..., N, 3]; rest: [N, 3] -> [...].

    Signed volumes summed: by the divergence theorem the sum is the volume enclosed by the
    boundary, so an inverted tet inside subtracts rather than counting twice.
    """
    return signed_tet_volumes(deformed, tets).sum(-1) / signed_tet_volumes(rest, tets).sum(-1)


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
    "SurfaceCells", "surface_arap_cells", "surface_arap_energy", "volume_kept", "tet_mesh_edges",
    "uniform_laplacian", "laplacian_energy",
]
