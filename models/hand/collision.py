"""Collision detection, the penetration loss and the offline collision phase (HOPG supplementary B.2).

For query points p_q (hand vertices) against a closed reference surface:

1. containment: M_q = 1 when p_q lies inside the reference (ray parity over 3
   rays, open3d RaycastingScene / Embree, CPU);
2. correspondence: p_ref = the nearest reference surface point, n = the unit
   *outward* normal of the reference triangle it lies on;
3. loss: L = sum_q M_q ((p_q - p_ref) . n)^2.

Sign convention: n points out of the reference, so a penetrating point has
(p_q - p_ref) . n < 0 and its magnitude is the penetration depth when p_ref
lies inside a triangle; the gradient moves p_q out along n. The paper's text
projects on the query vertex normal; the reference normal is used here because
it measures depth directly and needs no normals on the query side (self
collision queries a convex hull). Steps 1-2 are recomputed from detached
positions at every call and are not differentiated; L is differentiable in p_q.

Pairs covered: hand-object (:func:`collision_loss` with the object mesh),
hand-hand (:func:`hand_hand_loss`, each hand against the other's closed mesh)
and self-collision (:func:`self_collision_loss`): the vertices of a segment are
tested against the convex hull of every segment it is not adjacent to
(``non_adjacent_part_pairs``). Finger segments are near-convex, and in every
pose preset of the built-in hand no vertex lies in the hull of a non-adjacent
segment, so the hull is a sound closed proxy that is cheap to rebuild each step.

:func:`resolve_collisions` is the offline phase: Adam on pose deltas only.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import open3d as o3d
import torch
import trimesh
from torch import Tensor

from .model import non_adjacent_part_pairs


# ---------------------------------------------------------------------------
# reference surfaces and queries
# ---------------------------------------------------------------------------
@dataclass
class SurfaceQuery:
    """Per query point: inside [Q] bool, nearest [Q, 3] surface point, normal [Q, 3] (outward, unit),
    depth [Q] metres (distance to the surface for inside points, 0 outside)."""

    inside: np.ndarray
    nearest: np.ndarray
    normal: np.ndarray
    depth: np.ndarray

    @property
    def max_depth(self) -> float:
        return float(self.depth.max()) if self.depth.size else 0.0


def _numpy(x: np.ndarray | Tensor, dtype) -> np.ndarray:
    if isinstance(x, Tensor):
        x = x.detach().cpu().numpy()
    return np.ascontiguousarray(x, dtype=dtype)


def _closed(faces: np.ndarray) -> bool:
    edges = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return bool((counts == 2).all())


class ReferenceSurface:
    """A closed triangle mesh prepared for containment and nearest-point queries.

    vertices [V, 3], faces [F, 3]. Faces are re-wound when the mesh is oriented
    inward (negative signed volume), so normals always point out. Raises
    ValueError naming ``label`` when the mesh is not closed (containment by ray
    parity is undefined for open meshes).
    """

    def __init__(self, vertices: np.ndarray | Tensor, faces: np.ndarray | Tensor, label: str = "reference",
                 check_closed: bool = True) -> None:
        v, f = _numpy(vertices, np.float64), _numpy(faces, np.int64)
        if f.ndim != 2 or f.shape[0] == 0:
            raise ValueError(f"{label}: no faces")
        if check_closed and not _closed(f):
            raise ValueError(f"{label}: mesh is not closed (some edges are not shared by exactly two faces)")
        a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
        if np.einsum("ij,ij->", a, np.cross(b, c)) < 0:  # 6 x signed volume
            f = f[:, [0, 2, 1]]
            b, c = c, b
        n = np.cross(b - a, c - a)
        self.label = label
        self.vertices, self.faces = v, f
        self.face_normals = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32)))

    @classmethod
    def of(cls, mesh: "ReferenceSurface | trimesh.Trimesh | tuple", label: str = "reference") -> "ReferenceSurface":
        """Accept a ReferenceSurface, a trimesh.Trimesh or a (vertices, faces) pair."""
        if isinstance(mesh, ReferenceSurface):
            return mesh
        if isinstance(mesh, trimesh.Trimesh):
            return cls(mesh.vertices, mesh.faces, label)
        vertices, faces = mesh
        return cls(vertices, faces, label)

    def query(self, points: np.ndarray | Tensor) -> SurfaceQuery:
        """Containment, nearest surface point and its normal for points [Q, 3] (no gradient)."""
        p = _numpy(points, np.float64).reshape(-1, 3)
        if p.shape[0] == 0:
            z = np.zeros((0, 3))
            return SurfaceQuery(np.zeros(0, bool), z, z, np.zeros(0))
        q = o3d.core.Tensor(p.astype(np.float32))
        threads = torch.get_num_threads()  # stay within the caller's CPU budget
        inside = self.scene.compute_occupancy(q, nthreads=threads, nsamples=3).numpy().astype(bool)
        closest = self.scene.compute_closest_points(q, nthreads=threads)
        nearest = closest["points"].numpy().astype(np.float64)
        normal = self.face_normals[closest["primitive_ids"].numpy().astype(np.int64)]
        depth = np.where(inside, np.linalg.norm(p - nearest, axis=1), 0.0)
        return SurfaceQuery(inside=inside, nearest=nearest, normal=normal, depth=depth)


# ---------------------------------------------------------------------------
# losses
# ---------------------------------------------------------------------------
def penetration_loss(points: Tensor, query: SurfaceQuery) -> Tensor:
    """sum_q M_q ((p_q - p_ref) . n)^2 in m^2. points: [Q, 3] (differentiable); query from the same points."""
    mask = torch.as_tensor(query.inside, device=points.device)
    if not bool(mask.any()):
        return points.sum() * 0.0
    p = points[mask]
    ref = torch.as_tensor(query.nearest[query.inside], dtype=points.dtype, device=points.device)
    n = torch.as_tensor(query.normal[query.inside], dtype=points.dtype, device=points.device)
    return (((p - ref) * n).sum(-1) ** 2).sum()


def collision_loss(points: Tensor, reference: ReferenceSurface) -> tuple[Tensor, SurfaceQuery]:
    """Penetration loss of points [Q, 3] against a reference surface, with the query used."""
    query = reference.query(points)
    return penetration_loss(points, query), query


def hand_hand_loss(vertices_a: Tensor, faces_a: Tensor, vertices_b: Tensor, faces_b: Tensor
                   ) -> tuple[Tensor, float]:
    """Both hands' vertices against the other's closed mesh. [V, 3] each -> (loss, max depth m)."""
    loss_a, qa = collision_loss(vertices_a, ReferenceSurface(vertices_b, faces_b, "hand b"))
    loss_b, qb = collision_loss(vertices_b, ReferenceSurface(vertices_a, faces_a, "hand a"))
    return loss_a + loss_b, max(qa.max_depth, qb.max_depth)


def self_collision_loss(vertices: Tensor, part_labels: Tensor, pairs: list[tuple[int, int]] | None = None,
                        parents: list[int] | None = None) -> tuple[Tensor, float]:
    """Vertices of each segment against the convex hull of every non-adjacent segment.

    vertices [V, 3]; part_labels [V]; pairs default to
    ``non_adjacent_part_pairs(parents)``. Returns (loss m^2, max depth m).
    """
    if pairs is None:
        if parents is None:
            raise ValueError("self_collision_loss needs the segment pairs or the joint parents")
        pairs = non_adjacent_part_pairs(parents)
    labels = part_labels.cpu().numpy()
    v_np = vertices.detach().cpu().double().numpy()
    loss = vertices.sum() * 0.0
    worst = 0.0
    for s in sorted({x for pair in pairs for x in pair}):
        partners = [b for a, b in pairs if a == s] + [a for a, b in pairs if b == s]
        members = labels == s
        if members.sum() < 4 or not partners:
            continue
        hull = trimesh.convex.convex_hull(v_np[members])
        ref = ReferenceSurface(hull.vertices, hull.faces, f"hull of segment {s}")
        idx = torch.as_tensor(np.nonzero(np.isin(labels, partners))[0], device=vertices.device)
        part_loss, q = collision_loss(vertices[idx], ref)
        loss = loss + part_loss
        worst = max(worst, q.max_depth)
    return loss, worst


# ---------------------------------------------------------------------------
# offline collision phase
# ---------------------------------------------------------------------------
@dataclass
class CollisionReport:
    """Outcome of :func:`resolve_collisions` (lengths in millimetres)."""

    max_penetration_before_mm: float
    max_penetration_after_mm: float
    penetrating_vertices_before: int
    penetrating_vertices_after: int
    self_penetration_before_mm: float
    self_penetration_after_mm: float
    mean_displacement_mm: float
    max_displacement_mm: float
    iterations: int
    seconds: float


def _pull_back(evaluate, rows: np.ndarray, d_pose: Tensor, d_tr: Tensor, verts: Tensor, steps: int
               ) -> tuple[Tensor, Tensor, Tensor]:
    """Shorten each freed frame's deltas to the smallest fraction of them (bisection, ``steps``
    halvings) that still leaves the hand free, with its vertices there.

    Why: a frame stops at its first free iterate, which Adam's momentum carries past the surface;
    along the line back to the start the hand stays free down to about where it left the object."""
    lo, hi = np.zeros(len(rows)), np.ones(len(rows))  # the start penetrates, the deltas are free
    with torch.no_grad():
        for _ in range(steps):
            mid = torch.as_tensor((lo + hi) / 2, dtype=d_pose.dtype)
            _, _, depth, _, self_depth = evaluate(rows, d_pose * mid[:, None, None], d_tr * mid[:, None])
            free = np.maximum(depth, self_depth) == 0
            hi, lo = np.where(free, mid.numpy(), hi), np.where(free, lo, mid.numpy())
        scale = torch.as_tensor(hi, dtype=d_pose.dtype)
        d_pose, d_tr = d_pose * scale[:, None, None], d_tr * scale[:, None]
        changed = hi < 1
        if changed.any():
            verts = verts.clone()
            verts[torch.as_tensor(changed)] = evaluate(rows[changed], d_pose[changed], d_tr[changed])[0]
    return d_pose, d_tr, verts


def resolve_collisions(hand_model, betas: Tensor, pose: Tensor, transl: Tensor, reference_mesh,
                       iterations: int = 100, lr: float = 5e-3, prior_weight: float = 1e-2,
                       displacement_weight: float = 1.0, self_collision: bool = False,
                       translation_scale: float = 0.1, object_to_world: Tensor | np.ndarray | None = None,
                       pullback_steps: int = 6) -> tuple[Tensor, Tensor, CollisionReport]:
    """Push a hand out of a reference mesh by optimising pose deltas only (Adam), for one frame or B.

    hand_model: a :class:`~models.hand.model.HandModel` (or anything called the same way with
    ``.faces``, ``.part_labels``, ``.parents``, e.g. the volumetric hand); betas [10] or [1, 10];
    pose [16, 3] / [1, 48] (one frame) or [B, 16, 3]; transl [3] or [B, 3]; reference_mesh: closed
    object mesh (trimesh, (vertices, faces) or :class:`ReferenceSurface`), or None for
    self-collision only. ``object_to_world`` [B, 4, 4]: the reference is in the object's frame and
    frame b's hand is tested against it moved by ``object_to_world[b]`` (one reference for a whole
    sequence); None: the reference is in the hand's (world) frame.

    Unknowns per frame: deltas of the global rotation (3), the 15 local joint rotations (45) and
    the translation (3, in units of ``translation_scale`` metres so one learning rate suits
    radians and metres: 5e-3 moves ~0.5 mm per step at a hand's length). Objective, summed over
    frames (each frame is its own problem: Adam is elementwise), learning rate decayed linearly
    to 10%::

        penetration loss (mm^2)
        + prior_weight * ||deltas||^2                       (small L2 prior)
        + displacement_weight * mean_v ||v - v_start||^2    (mm^2)

    The displacement term is what keeps the fix local: Adam's steps are about ``lr`` for every
    parameter whatever its gradient, so without it the global rotation and translation (which
    move all vertices) travel as far as the finger joint that actually needs to move. Frames
    without any penetration at the start are left untouched; a frame leaves the loop (and is no
    longer evaluated) once it is free, and its deltas are then shortened by ``pullback_steps``
    bisections to the smallest fraction that keeps it free (``_pull_back``). Per frame, the iterate
    with the smallest penetration (ties: the smallest prior) is returned, so the result is never
    worse than the start. Returns (pose, transl, report) in the shapes given; the report
    aggregates over frames (max depths, mean displacement).
    """
    t0 = time.perf_counter()
    if reference_mesh is None and not self_collision:
        raise ValueError("resolve_collisions: nothing to resolve (no reference mesh and self_collision=False)")
    reference = None if reference_mesh is None else ReferenceSurface.of(reference_mesh, "object")
    dt = pose.dtype
    p0 = pose.detach().reshape(-1, 16, 3)
    B = p0.shape[0]
    t_0 = transl.detach().reshape(B, 3)
    b = betas.detach().reshape(1, -1).expand(B, -1)
    if object_to_world is not None:
        T = torch.as_tensor(np.asarray(object_to_world) if not isinstance(object_to_world, Tensor) else object_to_world)
        T = T.to(dt).reshape(B, 4, 4)
    labels, parents = hand_model.part_labels, list(hand_model.parents)
    pairs = non_adjacent_part_pairs(parents)
    d_pose = torch.zeros_like(p0, requires_grad=True)
    d_tr = torch.zeros_like(t_0, requires_grad=True)
    opt = torch.optim.Adam([d_pose, d_tr], lr=lr)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda k: 1.0 - 0.9 * k / max(iterations, 1))

    def evaluate(rows: np.ndarray, dp: Tensor | None = None, dtr: Tensor | None = None
                 ) -> tuple[Tensor, Tensor, np.ndarray, np.ndarray, np.ndarray]:
        """Vertices, loss (mm^2) and max depth, penetrating count and self depth of frames ``rows``
        at their deltas (default: the optimiser's)."""
        r = torch.as_tensor(rows)
        dp = d_pose[r] if dp is None else dp
        dtr = d_tr[r] if dtr is None else dtr
        verts = hand_model(b[r], p0[r] + dp, t_0[r] + dtr * translation_scale).vertices  # [R, V, 3]
        loss = verts.sum() * 0.0
        n = len(rows)
        depth, count, self_depth = np.zeros(n), np.zeros(n, np.int64), np.zeros(n)
        if reference is not None:
            local = verts if object_to_world is None else (verts - T[r][:, None, :3, 3]) @ T[r][:, :3, :3]
            query = reference.query(local.reshape(-1, 3))
            loss = loss + penetration_loss(local.reshape(-1, 3), query)
            depth = query.depth.reshape(n, -1).max(1)
            count = query.inside.reshape(n, -1).sum(1)
        if self_collision:
            for i, f in enumerate(rows):
                if check_self[f]:
                    l_self, self_depth[i] = self_collision_loss(verts[i], labels, pairs)
                    loss = loss + l_self
        return verts, loss * 1e6, depth, count, self_depth  # m^2 -> mm^2

    def prior_of(rows: np.ndarray, verts: Tensor) -> Tensor:
        """Per frame of ``rows``: the L2 prior on the deltas + the mean squared displacement (mm^2)."""
        r = torch.as_tensor(rows)
        moved = ((verts - start[0][r]) * 1e3).pow(2).sum(-1).mean(-1)
        return prior_weight * ((d_pose[r] ** 2).sum((1, 2)) + (d_tr[r] ** 2).sum(1)) + displacement_weight * moved

    check_self = np.ones(B, bool)
    rows = np.arange(B)
    verts, pen, depth, count, self_depth = evaluate(rows)
    start = (verts.detach().clone(), depth.copy(), count.copy(), self_depth.copy())
    check_self = self_depth > 0  # only frames that start self-penetrating are tested again
    active_np = (depth > 0) | (self_depth > 0)
    active = torch.as_tensor(active_np)
    best_score = np.stack([np.maximum(depth, self_depth), np.zeros(B)], 1)
    best_pose, best_tr = d_pose.detach().clone(), d_tr.detach().clone()
    best_verts, best_depth, best_count, best_self = verts.detach().clone(), depth.copy(), count.copy(), self_depth.copy()
    ran = 0
    for k in range(iterations):
        # Only frames still penetrating are evaluated: a free frame keeps its best iterate, and
        # frames are independent problems (Adam is elementwise), so the rest's iterates are the same.
        todo = active_np[rows] & (np.maximum(best_depth[rows], best_self[rows]) > 0)
        if not todo.any():
            break
        prior = prior_of(rows, verts)
        opt.zero_grad()
        (pen + prior[torch.as_tensor(todo)].sum()).backward()
        with torch.no_grad():  # frames without penetration keep their start
            d_pose.grad[~active] = 0
            d_tr.grad[~active] = 0
        opt.step()
        sched.step()
        ran = k + 1
        with torch.no_grad():
            d_pose[~active] = 0
            d_tr[~active] = 0
        rows = rows[todo]
        verts, pen, depth, count, self_depth = evaluate(rows)
        prior_now = prior_of(rows, verts.detach()).detach()
        score = np.stack([np.maximum(depth, self_depth), prior_now.cpu().double().numpy()], 1)
        better = (score[:, 0] < best_score[rows, 0]) | ((score[:, 0] == best_score[rows, 0])
                                                       & (score[:, 1] < best_score[rows, 1]))
        if better.any():
            up = rows[better]
            m = torch.as_tensor(up)
            best_score[up] = score[better]
            best_pose[m], best_tr[m], best_verts[m] = d_pose.detach()[m], d_tr.detach()[m], verts.detach()[better]
            best_depth[up], best_count[up], best_self[up] = depth[better], count[better], self_depth[better]
    freed = np.nonzero(active_np & (np.maximum(best_depth, best_self) == 0))[0]
    if len(freed) and pullback_steps > 0:
        best_pose[freed], best_tr[freed], best_verts[freed] = _pull_back(
            evaluate, freed, best_pose[freed], best_tr[freed], best_verts[freed], pullback_steps)
    disp = (best_verts - start[0]).norm(dim=-1)
    report = CollisionReport(
        max_penetration_before_mm=float(start[1].max()) * 1e3, max_penetration_after_mm=float(best_depth.max()) * 1e3,
        penetrating_vertices_before=int(start[2].sum()), penetrating_vertices_after=int(best_count.sum()),
        self_penetration_before_mm=float(start[3].max()) * 1e3, self_penetration_after_mm=float(best_self.max()) * 1e3,
        mean_displacement_mm=float(disp.mean()) * 1e3, max_displacement_mm=float(disp.max()) * 1e3,
        iterations=ran, seconds=time.perf_counter() - t0)
    new_pose = (p0 + best_pose).to(dt)
    new_tr = (t_0 + best_tr * translation_scale).to(transl.dtype)
    return new_pose.reshape(pose.shape), new_tr.reshape(transl.shape), report


__all__ = [
    "SurfaceQuery", "ReferenceSurface", "penetration_loss", "collision_loss", "hand_hand_loss",
    "self_collision_loss", "CollisionReport", "resolve_collisions",
]
