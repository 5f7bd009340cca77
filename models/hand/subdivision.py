"""Small quad-mesh utilities used to build the procedural hand.

Everything here is plain numpy/scipy and deterministic. The key piece is
:func:`catmull_clark_operator`, which returns one Catmull-Clark step as a sparse
linear map ``new_vertices = S @ cage_vertices``. Because the map is linear, shape
blend shapes defined on the cage carry over exactly to the subdivided mesh.
"""

from __future__ import annotations

from collections import deque

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla


def orient_quads(quads: np.ndarray) -> np.ndarray:
    """Make the winding of a closed quad mesh consistent.

    quads: [F, 4] vertex ids. Faces are flipped by breadth-first propagation so
    that every shared edge is traversed in opposite directions by its two faces
    (the orientable-manifold condition). Raises if the mesh is not orientable or
    an edge is shared by more than two faces.
    """
    quads = quads.copy()
    edge_faces: dict[tuple[int, int], list[int]] = {}
    for f, q in enumerate(quads):
        for k in range(4):
            a, b = int(q[k]), int(q[(k + 1) % 4])
            edge_faces.setdefault((min(a, b), max(a, b)), []).append(f)
    for e, fs in edge_faces.items():
        if len(fs) != 2:
            raise ValueError(f"edge {e} has {len(fs)} faces; cage is not a closed manifold")

    def directed(f: int) -> set[tuple[int, int]]:
        q = quads[f]
        return {(int(q[k]), int(q[(k + 1) % 4])) for k in range(4)}

    seen = np.zeros(len(quads), bool)
    for start in range(len(quads)):
        if seen[start]:
            continue
        seen[start] = True
        todo = deque([start])
        while todo:
            f = todo.popleft()
            for a, b in directed(f):
                (g,) = [x for x in edge_faces[(min(a, b), max(a, b))] if x != f]
                if seen[g]:
                    if (a, b) in directed(g):
                        raise ValueError("cage is not orientable")
                    continue
                if (a, b) in directed(g):  # same direction -> neighbour is flipped
                    quads[g] = quads[g][::-1]
                seen[g] = True
                todo.append(g)
    return quads


def catmull_clark_operator(quads: np.ndarray, n_verts: int) -> tuple[sp.csr_matrix, np.ndarray]:
    """One Catmull-Clark step on a closed quad mesh, as a linear operator.

    quads: [F, 4] consistently oriented. Returns ``(S, new_quads)`` with
    S: [V + E + F, V] sparse and new_quads: [4F, 4]. New vertex order is
    original vertices (moved), then one per edge, then one per face, so cage
    vertex ``i`` keeps index ``i``.
    """
    F = len(quads)
    V = n_verts
    # unique edges, and for every (face, corner) the id of the edge leaving it
    pairs = np.stack([quads, np.roll(quads, -1, axis=1)], axis=-1).reshape(-1, 2)
    keys = np.sort(pairs, axis=1)
    edges, edge_of = np.unique(keys, axis=0, return_inverse=True)
    edge_of = edge_of.reshape(F, 4)
    E = len(edges)

    rows: list[np.ndarray] = []
    cols: list[np.ndarray] = []
    vals: list[np.ndarray] = []

    def add(r, c, v):
        rows.append(np.asarray(r).ravel())
        cols.append(np.asarray(c).ravel())
        vals.append(np.broadcast_to(np.asarray(v, float), np.asarray(r).shape).ravel())

    # face points: centroid of the face (as rows over original vertices)
    face_row = V + E + np.arange(F)
    add(np.repeat(face_row, 4), quads.ravel(), 0.25)
    Fp = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows) - V - E, np.concatenate(cols))), shape=(F, V))

    # edge points: average of the two end points and the two adjacent face points
    edge_faces = np.zeros((E, 2), int)
    count = np.zeros(E, int)
    for f in range(F):
        for k in range(4):
            e = edge_of[f, k]
            edge_faces[e, count[e]] = f
            count[e] += 1
    assert np.all(count == 2), "closed manifold required"
    Ep = (
        sp.csr_matrix((np.full(2 * E, 0.25), (np.repeat(np.arange(E), 2), edges.ravel())), shape=(E, V))
        + 0.25 * (Fp[edge_faces[:, 0]] + Fp[edge_faces[:, 1]])
    )

    # vertex points: (Q + 2R + (n - 3) P) / n with Q mean adjacent face point,
    # R mean adjacent edge midpoint, n valence
    vf = sp.csr_matrix((np.ones(4 * F), (quads.ravel(), np.repeat(np.arange(F), 4))), shape=(V, F))
    ve = sp.csr_matrix((np.ones(2 * E), (edges.ravel(), np.repeat(np.arange(E), 2))), shape=(V, E))
    n = np.asarray(ve.sum(axis=1)).ravel()
    Q = sp.diags(1.0 / n) @ vf @ Fp
    mid = sp.csr_matrix((np.full(2 * E, 0.5), (np.repeat(np.arange(E), 2), edges.ravel())), shape=(E, V))
    R = sp.diags(1.0 / n) @ ve @ mid
    P = sp.diags((n - 3.0) / n)
    Vp = sp.diags(1.0 / n) @ (Q + 2.0 * R) + P
    S = sp.vstack([Vp, Ep, Fp]).tocsr()

    # four child quads per face, keeping the parent's winding
    fp = V + E + np.arange(F)
    new = []
    for k in range(4):
        v = quads[:, k]
        e_out = V + edge_of[:, k]            # edge v -> next
        e_in = V + edge_of[:, (k - 1) % 4]   # edge prev -> v
        new.append(np.stack([v, e_out, fp, e_in], axis=1))
    new_quads = np.stack(new, axis=1).reshape(-1, 4)
    return S, new_quads


def triangulate_quads(quads: np.ndarray, verts: np.ndarray) -> np.ndarray:
    """Split each quad along its shorter diagonal. Returns [2F, 3] int64."""
    a, b, c, d = quads.T
    d_ac = np.linalg.norm(verts[a] - verts[c], axis=1)
    d_bd = np.linalg.norm(verts[b] - verts[d], axis=1)
    use_ac = d_ac <= d_bd
    t1 = np.where(use_ac[:, None], np.stack([a, b, c], 1), np.stack([a, b, d], 1))
    t2 = np.where(use_ac[:, None], np.stack([a, c, d], 1), np.stack([b, c, d], 1))
    return np.concatenate([t1, t2], axis=0).astype(np.int64)


def edge_list(faces: np.ndarray) -> np.ndarray:
    """Unique undirected edges [E, 2] of a polygon mesh given as [F, k] ids."""
    pairs = np.stack([faces, np.roll(faces, -1, axis=1)], axis=-1).reshape(-1, 2)
    return np.unique(np.sort(pairs, axis=1), axis=0)


def harmonic_fill(edges: np.ndarray, n_verts: int, fixed: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Harmonic interpolation on the mesh graph.

    fixed: [V] bool; values: [V, K] (rows of fixed vertices are used). Returns
    [V, K] where free rows solve the graph Laplace equation. Rows of a
    partition of unity stay a partition of unity, and weights cannot leak
    between fingers because only mesh connectivity is used.
    """
    w = np.ones(len(edges))
    rows, cols = np.r_[edges[:, 0], edges[:, 1]], np.r_[edges[:, 1], edges[:, 0]]
    A = sp.coo_matrix((np.r_[w, w], (rows, cols)), shape=(n_verts, n_verts)).tocsr()
    L = (sp.diags(np.asarray(A.sum(axis=1)).ravel()) - A).tocsr()
    free = ~fixed
    out = values.astype(float).copy()
    if free.any():
        L_ff = L[free][:, free].tocsc()
        rhs = -(L[free][:, fixed] @ values[fixed])
        solve = spla.factorized(L_ff)
        out[free] = np.stack([solve(rhs[:, k]) for k in range(values.shape[1])], axis=1)
    return out
