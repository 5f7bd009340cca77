"""Volumetric hand proxy (HOPG "Volumetric Hand"): canonical tets, embedding, pose MLP, LBS, anchors.

    rho'_c = rho_c + MLP(rho_c, pose)        deformed canonical tet vertices
    v'_c   = M rho'_c                        embedded surface (fixed barycentric weights)
    v_p    = LBS(v'_c, betas, pose, transl)  posed surface (the hand model's own skinning)

* :func:`canonical_tet_proxy` tetrahedralises the zero-pose skin of one hand
  shape with fTetWild (pytetwild) and embeds every surface vertex in a tet. The
  result is cached in-process (key: side, template fingerprint, betas rounded to
  1e-6, tet options) and optionally as ``.npz`` (plain arrays) in a folder.
* :class:`PoseDeformationMLP` predicts the pose-dependent tet offsets.
* :class:`VolumetricHand` chains the three steps; its call signature matches
  :class:`~models.hand.model.HandModel` so the collision phase can drive either.
* :func:`anchor_layout` / :func:`anchor_frames` place 2D Gaussians on the posed
  surface (faces by fixed barycentrics, vertices by vertex normal) so they move
  with it. Frames are rotation matrices whose columns are (tangent u, tangent v,
  normal), the renderer's surfel convention.

Tets are stored positively oriented: signed volume (b-a) x (c-a) . (d-a) / 6 > 0.
"""

from __future__ import annotations

import hashlib
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import trimesh
from torch import Tensor

from .lbs import axis_angle_to_matrix, forward_kinematics
from .model import HandModel

NUM_POSE_INPUTS = 45  # the 15 local joint rotations; see PoseDeformationMLP


class TetrahedralizationError(RuntimeError):
    """fTetWild failed or returned an unusable mesh for a hand shape."""


# ---------------------------------------------------------------------------
# tet geometry
# ---------------------------------------------------------------------------
def signed_tet_volumes(vertices: Tensor, tets: Tensor) -> Tensor:
    """Signed volumes (m^3). vertices: [..., N, 3]; tets: [T, 4] -> [..., T]; > 0 = positively oriented."""
    a, b, c, d = (vertices[..., tets[:, i], :] for i in range(4))
    return (torch.cross(b - a, c - a, dim=-1) * (d - a)).sum(-1) / 6.0


def inverted_tets(vertices: Tensor, tets: Tensor, min_volume: float = 0.0) -> Tensor:
    """Indices of tets with signed volume <= ``min_volume`` (inverted or flat). vertices: [N, 3]."""
    return torch.nonzero(signed_tet_volumes(vertices, tets) <= min_volume).flatten()


def assert_not_inverted(vertices: Tensor, tets: Tensor, what: str = "tet mesh", min_volume: float = 0.0) -> None:
    """Raise ValueError naming ``what`` and the count when any tet is inverted or flat."""
    bad = inverted_tets(vertices, tets, min_volume)
    if bad.numel():
        vol = signed_tet_volumes(vertices, tets)
        raise ValueError(f"{what}: {bad.numel()} of {tets.shape[0]} tets inverted or flat "
                         f"(smallest signed volume {float(vol.min()):.3e} m^3)")


def _np_volumes(v: np.ndarray, t: np.ndarray) -> np.ndarray:
    a, b, c, d = (v[t[:, i]] for i in range(4))
    return np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a) / 6.0


def boundary_faces(tets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Faces used by exactly one tet, oriented outward, and their owner tet. tets: [T, 4] positive."""
    local = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]])  # outward for a positive tet
    faces = tets[:, local].reshape(-1, 3)
    owner = np.repeat(np.arange(len(tets)), 4)
    _, inverse, counts = np.unique(np.sort(faces, axis=1), axis=0, return_inverse=True, return_counts=True)
    once = counts[inverse.ravel()] == 1
    return faces[once], owner[once]


# ---------------------------------------------------------------------------
# tetrahedralisation and embedding
# ---------------------------------------------------------------------------
@dataclass(frozen=True)
class TetOptions:
    """fTetWild settings. Defaults give ~3k tets for the built-in hand, surface within ~0.2 mm."""

    edge_length_fac: float = 0.08  # target edge length / bounding-box diagonal
    epsilon: float = 1e-3  # envelope: max surface deviation / bounding-box diagonal
    coarsen: bool = True  # fewer, larger tets where the shape allows
    optimize: bool = True

    def key(self) -> str:
        return f"e{self.edge_length_fac:g}_eps{self.epsilon:g}_c{int(self.coarsen)}_o{int(self.optimize)}"


# fTetWild always writes its tracked surface to this file in the working directory.
_FTETWILD_DEBRIS = "__tracked_surface.stl"


def _check_closed_surface(vertices: np.ndarray, faces: np.ndarray, label: str) -> None:
    v, f = np.asarray(vertices), np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or len(f) < 4:
        raise TetrahedralizationError(f"{label}: need a closed triangle mesh, got vertices {v.shape}, faces {f.shape}")
    if not np.isfinite(v).all():
        raise TetrahedralizationError(f"{label}: non-finite vertex coordinates")
    if f.min() < 0 or f.max() >= len(v):
        raise TetrahedralizationError(f"{label}: face indices outside [0, {len(v)})")
    edges = np.sort(f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    if not (counts == 2).all():
        raise TetrahedralizationError(f"{label}: surface is not closed ({int((counts != 2).sum())} edges not shared "
                                      f"by exactly two faces)")


def tetrahedralize_surface(vertices: np.ndarray, faces: np.ndarray, options: TetOptions = TetOptions(),
                           label: str = "surface", num_threads: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Closed surface -> (tet vertices [N, 3] f8, positively oriented tets [T, 4] i8), unused vertices dropped.

    ``num_threads`` None uses torch's thread count, so a process limited to one
    thread (tests, a shared machine) keeps fTetWild to one as well.
    """
    import pytetwild

    _check_closed_surface(vertices, faces, label)  # fTetWild crashes (segfault) on empty input
    threads = torch.get_num_threads() if num_threads is None else num_threads
    debris = Path.cwd() / _FTETWILD_DEBRIS
    debris_existed = debris.exists()
    try:
        tv, tt = pytetwild.tetrahedralize(
            np.ascontiguousarray(vertices, dtype=np.float64), np.ascontiguousarray(faces, dtype=np.int32),
            edge_length_fac=options.edge_length_fac, epsilon=options.epsilon, coarsen=options.coarsen,
            optimize=options.optimize, num_threads=threads, quiet=True)
    except Exception as exc:  # fTetWild raises bare RuntimeErrors
        raise TetrahedralizationError(f"{label}: fTetWild failed: {exc}") from exc
    finally:
        if not debris_existed:
            debris.unlink(missing_ok=True)
    tv, tt = np.asarray(tv, dtype=np.float64), np.asarray(tt, dtype=np.int64)
    if tt.ndim != 2 or tt.shape[0] == 0:
        raise TetrahedralizationError(f"{label}: fTetWild returned no tetrahedra")
    vol = _np_volumes(tv, tt)
    tt = np.where((vol < 0)[:, None], tt[:, [0, 2, 1, 3]], tt)
    used, tt = np.unique(tt, return_inverse=True)
    tt = tt.reshape(-1, 4)
    tv = tv[used]
    vol = np.abs(vol)
    if not (vol > 0).all():
        raise TetrahedralizationError(f"{label}: {(vol <= 0).sum()} flat tetrahedra")
    surface_volume = trimesh.Trimesh(vertices, faces, process=False).volume
    if abs(vol.sum() - surface_volume) > 0.05 * abs(surface_volume):
        raise TetrahedralizationError(f"{label}: tet volume {vol.sum():.3e} m^3 differs from the surface's "
                                      f"{surface_volume:.3e} m^3 by more than 5% (self-intersecting surface?)")
    return tv, tt


def barycentric_embedding(points: np.ndarray, tet_vertices: np.ndarray, tets: np.ndarray,
                          chunk: int = 128) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Embed points in a tet mesh: (tet id [P], barycentric weights [P, 4], inside [P] bool).

    A point inside the mesh gets the exact barycentrics of its containing tet
    (the one with the largest smallest coordinate). A point outside every tet
    (fTetWild's surface lies within its envelope of the input, not on it) is
    projected to the nearest point of the tet mesh's boundary and gets the
    barycentrics of that point in the boundary face's tet, clipped to >= 0 -
    the smallest possible reconstruction error for a point outside.
    """
    a = tet_vertices[tets[:, 0]]
    D = np.stack([tet_vertices[tets[:, i]] - a for i in (1, 2, 3)], axis=-1)  # [T, 3, 3] columns
    Dinv = np.linalg.inv(D)
    tet_id = np.empty(len(points), dtype=np.int64)
    bary = np.empty((len(points), 4))
    for s in range(0, len(points), chunk):
        p = points[s:s + chunk]
        lam = np.einsum("tij,ptj->pti", Dinv, p[:, None, :] - a[None])  # [p, T, 3]
        b = np.concatenate([1.0 - lam.sum(-1, keepdims=True), lam], axis=-1)  # [p, T, 4]
        best = b.min(-1).argmax(-1)
        tet_id[s:s + chunk] = best
        bary[s:s + chunk] = b[np.arange(len(p)), best]
    inside = bary.min(-1) >= -1e-9
    if not inside.all():
        faces, owner = boundary_faces(tets)
        shell = trimesh.Trimesh(tet_vertices, faces, process=False)
        closest, _, tri = trimesh.proximity.closest_point(shell, points[~inside])
        tid = owner[tri]
        lam = np.einsum("pij,pj->pi", Dinv[tid], closest - a[tid])
        b = np.clip(np.concatenate([1.0 - lam.sum(-1, keepdims=True), lam], axis=-1), 0.0, None)
        tet_id[~inside] = tid
        bary[~inside] = b / b.sum(-1, keepdims=True)
    bary[inside] = np.clip(bary[inside], 0.0, None)
    bary[inside] /= bary[inside].sum(-1, keepdims=True)
    return tet_id, bary, inside


# ---------------------------------------------------------------------------
# the canonical proxy (one per hand shape) and its caches
# ---------------------------------------------------------------------------
@dataclass
class TetProxy:
    """Canonical tet mesh of one hand shape with its surface embedding (float64 numpy).

    tet_vertices [N, 3] (rho_c), tets [T, 4] positive, rest_surface [V, 3] (v_c),
    embed_index [V, 4] tet-vertex ids and embed_weights [V, 4] barycentrics with
    v_c ~ sum_k w_k rho_c[idx_k]; embed_inside [V] whether the vertex lay inside
    the tet mesh; embedding_error_max / _mean in metres; build_seconds (0 when
    loaded from disk).
    """

    side: str
    betas: np.ndarray
    tet_vertices: np.ndarray
    tets: np.ndarray
    rest_surface: np.ndarray
    embed_index: np.ndarray
    embed_weights: np.ndarray
    embed_inside: np.ndarray
    embedding_error_max: float
    embedding_error_mean: float
    build_seconds: float = 0.0

    @property
    def num_tets(self) -> int:
        return int(self.tets.shape[0])

    def embed(self, tet_vertices: Tensor) -> Tensor:
        """Apply M: tet vertices [..., N, 3] -> surface [..., V, 3]."""
        idx = torch.as_tensor(self.embed_index, device=tet_vertices.device)
        w = torch.as_tensor(self.embed_weights, dtype=tet_vertices.dtype, device=tet_vertices.device)
        return (tet_vertices[..., idx, :] * w[..., None]).sum(-2)

    def embedding_matrix(self, dtype: torch.dtype = torch.float64) -> Tensor:
        """M as a sparse COO tensor [V, N] (surface = M @ tet_vertices)."""
        V = self.embed_index.shape[0]
        rows = np.repeat(np.arange(V), 4)
        ind = torch.as_tensor(np.stack([rows, self.embed_index.ravel()]))
        val = torch.as_tensor(self.embed_weights.ravel(), dtype=dtype)
        return torch.sparse_coo_tensor(ind, val, (V, self.tet_vertices.shape[0]), check_invariants=True).coalesce()

    _ARRAYS = ("betas", "tet_vertices", "tets", "rest_surface", "embed_index", "embed_weights", "embed_inside")

    def save(self, path: Path, key: str) -> None:
        """Write as .npz (plain arrays, atomic rename)."""
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + f".tmp{os.getpid()}")
        with open(tmp, "wb") as f:
            np.savez(f, key=np.frombuffer(key.encode(), dtype=np.uint8), side=np.frombuffer(self.side.encode(), np.uint8),
                     errors=np.array([self.embedding_error_max, self.embedding_error_mean]),
                     **{k: getattr(self, k) for k in self._ARRAYS})
        os.replace(tmp, path)

    @classmethod
    def load(cls, path: Path, key: str) -> "TetProxy | None":
        """Read a saved proxy; None when missing, unreadable or saved under another key."""
        try:
            with np.load(path, allow_pickle=False) as z:
                if bytes(z["key"]).decode() != key:
                    return None
                arrays = {k: z[k] for k in cls._ARRAYS}
                err = z["errors"]
                side = bytes(z["side"]).decode()
        except (OSError, KeyError, ValueError):
            return None
        return cls(side=side, **arrays, embedding_error_max=float(err[0]), embedding_error_mean=float(err[1]))


_PROXY_CACHE: dict[str, TetProxy] = {}


def clear_proxy_cache() -> None:
    """Forget the in-process proxies (the on-disk cache is untouched)."""
    _PROXY_CACHE.clear()


def _betas_array(betas: Tensor | np.ndarray | None, n: int) -> np.ndarray:
    b = np.zeros(n) if betas is None else np.asarray(torch.as_tensor(betas).detach().cpu(), dtype=np.float64)
    return np.round(b.reshape(-1), 6) + 0.0  # + 0.0 turns -0.0 into 0.0 so equal shapes hash equal


def _proxy_key(hand: HandModel, betas: np.ndarray, options: TetOptions) -> str:
    fingerprint = hashlib.sha1(np.round(hand.v_template.detach().cpu().double().numpy(), 7).tobytes())
    fingerprint.update(hand.faces.cpu().numpy().astype(np.int64).tobytes())
    return f"{hand.side}|{fingerprint.hexdigest()[:16]}|{betas.tobytes().hex()}|{options.key()}"


def canonical_surface(hand: HandModel, betas: np.ndarray) -> np.ndarray:
    """Zero-pose skin of a shape, v_c = template + shapedirs . betas, [V, 3] float64."""
    v = hand.v_template.detach().cpu().double().numpy()
    sd = hand.shapedirs.detach().cpu().double().numpy()[..., :len(betas)]
    return v + np.einsum("vcs,s->vc", sd, betas)


def canonical_tet_proxy(hand: HandModel, betas: Tensor | np.ndarray | None = None, cache_dir: str | Path | None = None,
                        options: TetOptions = TetOptions()) -> TetProxy:
    """The canonical tet proxy of ``hand`` with shape ``betas`` [10] (or [1, 10]), cached.

    Looked up in-process, then in ``cache_dir`` (``tetproxy_<side>_<hash>.npz``),
    else built with fTetWild (a few seconds) and stored in both.
    """
    b = _betas_array(betas, hand.shapedirs.shape[-1])
    key = _proxy_key(hand, b, options)
    path = None
    if cache_dir is not None:
        path = Path(cache_dir) / f"tetproxy_{hand.side}_{hashlib.sha1(key.encode()).hexdigest()[:20]}.npz"
    proxy = _PROXY_CACHE.get(key)
    if proxy is None and path is not None and path.exists():
        proxy = TetProxy.load(path, key)
    if proxy is None:
        proxy = build_tet_proxy(hand, b, options)
    _PROXY_CACHE[key] = proxy
    if path is not None and not path.exists():
        proxy.save(path, key)
    return proxy


def build_tet_proxy(hand: HandModel, betas: np.ndarray, options: TetOptions = TetOptions()) -> TetProxy:
    """Tetrahedralise and embed one hand shape (uncached; see :func:`canonical_tet_proxy`)."""
    t0 = time.perf_counter()
    label = f"{hand.side} hand, betas={np.array2string(betas, precision=3, separator=',')}"
    surface = canonical_surface(hand, betas)
    faces = hand.faces.cpu().numpy()
    tv, tt = tetrahedralize_surface(surface, faces, options, label)
    tet_id, bary, inside = barycentric_embedding(surface, tv, tt)
    index = tt[tet_id]
    err = np.linalg.norm((tv[index] * bary[..., None]).sum(1) - surface, axis=-1)
    return TetProxy(side=hand.side, betas=betas, tet_vertices=tv, tets=tt, rest_surface=surface, embed_index=index,
                    embed_weights=bary, embed_inside=inside, embedding_error_max=float(err.max()),
                    embedding_error_mean=float(err.mean()), build_seconds=time.perf_counter() - t0)


# ---------------------------------------------------------------------------
# pose-conditioned deformation and skinning
# ---------------------------------------------------------------------------
class PoseDeformationMLP(torch.nn.Module):
    """Pose-dependent offsets of canonical tet vertices: MLP(rho_c, pose) -> [.., N, 3] metres.

    Five linear layers (4 hidden of ``width`` 256, ReLU). Input per vertex: its
    canonical coordinates (3, centred and scaled by ``coord_scale`` so they are
    O(1)) and the 15 local joint rotations (45 axis-angle values). The global
    orientation (and translation) is left out on purpose: it is a rigid motion
    that LBS applies afterwards, and conditioning on it would let the flesh
    deformation depend on where the hand points rather than how it is
    articulated. (The paper feeds a 63-D pose; the MANO layout here has 45 local
    values.) The last layer starts at U(-1e-5, 1e-5) so offsets start near zero.
    """

    def __init__(self, width: int = 256, layers: int = 5, coord_center: Tensor | None = None,
                 coord_scale: float = 0.1) -> None:
        super().__init__()
        dims = [3 + NUM_POSE_INPUTS] + [width] * (layers - 1) + [3]
        mods: list[torch.nn.Module] = []
        for i in range(layers):
            mods.append(torch.nn.Linear(dims[i], dims[i + 1]))
            if i < layers - 1:
                mods.append(torch.nn.ReLU())
        self.net = torch.nn.Sequential(*mods)
        last = self.net[-1]
        torch.nn.init.uniform_(last.weight, -1e-5, 1e-5)
        torch.nn.init.uniform_(last.bias, -1e-5, 1e-5)
        self.register_buffer("coord_center", torch.zeros(3) if coord_center is None else coord_center.float().clone())
        self.coord_scale = coord_scale

    def forward(self, coords: Tensor, pose: Tensor) -> Tensor:
        """coords: [N, 3] canonical tet vertices; pose: [B, 16, 3] (or [B, 48]) -> offsets [B, N, 3]."""
        B, N = pose.shape[0], coords.shape[0]
        dt = self.net[0].weight.dtype
        local = pose.reshape(B, -1, 3)[:, 1:].reshape(B, 1, NUM_POSE_INPUTS).to(dt).expand(B, N, NUM_POSE_INPUTS)
        x = ((coords.to(dt) - self.coord_center.to(dt)) / self.coord_scale).expand(B, N, 3)
        return self.net(torch.cat([x, local], dim=-1)).to(coords.dtype)


def skin_canonical(hand: HandModel, canonical: Tensor, betas: Tensor, pose: Tensor, transl: Tensor,
                   pose_blendshapes: bool = True) -> tuple[Tensor, Tensor]:
    """LBS of a given canonical surface in place of the shaped template.

    canonical: [B, V, 3] (the deformed canonical surface v'_c); betas [B, S];
    pose [B, 16, 3]; transl [B, 3]. Joints come from the shape (as in
    :func:`models.hand.lbs.lbs`); pose blend shapes are added when the model has
    them (MANO pickles), so zero offsets reproduce the hand model exactly.
    Returns vertices [B, V, 3] and joints [B, 16, 3].
    """
    B = pose.shape[0]
    pose = pose.reshape(B, -1, 3)
    v_shaped = hand.v_template + torch.einsum("bs,vcs->bvc", betas, hand.shapedirs[..., :betas.shape[1]])
    j_rest = torch.einsum("jv,bvc->bjc", hand.j_regressor, v_shaped)
    rot = axis_angle_to_matrix(pose)
    v = canonical
    if pose_blendshapes and hand.posedirs is not None:
        eye = torch.eye(3, dtype=rot.dtype, device=rot.device)
        v = v + torch.einsum("bp,vcp->bvc", (rot[:, 1:] - eye).reshape(B, -1), hand.posedirs)
    G = forward_kinematics(rot, j_rest, hand.parents)
    A = torch.cat([G[..., :3, :3], G[..., :3, 3:] - G[..., :3, :3] @ j_rest[..., None]], dim=-1)
    T = torch.einsum("vj,bjrc->bvrc", hand.weights, A)
    verts = (T[..., :3] @ v[..., None])[..., 0] + T[..., 3]
    return verts + transl[:, None], G[..., :3, 3] + transl[:, None]


@dataclass
class VolumetricOutput:
    """offsets / tet_vertices [B, N, 3] (rho'_c); canonical_vertices [B, V, 3] (v'_c);
    vertices [B, V, 3] (v_p); joints [B, 16, 3]."""

    offsets: Tensor
    tet_vertices: Tensor
    canonical_vertices: Tensor
    vertices: Tensor
    joints: Tensor


class VolumetricHand(torch.nn.Module):
    """One hand shape as a tet proxy + pose MLP + the hand model's LBS.

    Call like a :class:`HandModel`: ``hand(betas, pose, transl)``; ``betas`` may
    be None and must otherwise equal the proxy's shape (the tets are built for
    it). ``tet_rest`` [N, 3] and ``tets`` [T, 4] feed :mod:`models.hand.arap`.
    """

    def __init__(self, hand: HandModel, proxy: TetProxy, mlp: PoseDeformationMLP | None = None) -> None:
        super().__init__()
        self.hand = hand
        self.side = hand.side
        self.parents = hand.parents
        dt, dev = hand.v_template.dtype, hand.v_template.device
        self.register_buffer("tet_rest", torch.tensor(proxy.tet_vertices, dtype=dt, device=dev))
        self.register_buffer("tets", torch.tensor(proxy.tets, dtype=torch.int64, device=dev))
        self.register_buffer("embed_index", torch.tensor(proxy.embed_index, dtype=torch.int64, device=dev))
        self.register_buffer("embed_weights", torch.tensor(proxy.embed_weights, dtype=dt, device=dev))
        self.register_buffer("betas", torch.tensor(proxy.betas, dtype=dt, device=dev))
        center = torch.tensor(proxy.tet_vertices.mean(0), dtype=torch.float32)
        self.mlp = (mlp if mlp is not None else PoseDeformationMLP(coord_center=center)).to(dev)

    @property
    def faces(self) -> Tensor:
        return self.hand.faces

    @property
    def part_labels(self) -> Tensor:
        return self.hand.part_labels

    def embed(self, tet_vertices: Tensor) -> Tensor:
        """M: [..., N, 3] -> [..., V, 3]."""
        return (tet_vertices[..., self.embed_index, :] * self.embed_weights[..., None]).sum(-2)

    def forward(self, betas: Tensor | None = None, pose: Tensor | None = None,
                transl: Tensor | None = None) -> VolumetricOutput:
        """pose [B, 16, 3] (or [B, 48]), transl [B, 3]; None = zeros. Returns :class:`VolumetricOutput`."""
        dt, dev = self.tet_rest.dtype, self.tet_rest.device
        B = next((t.shape[0] for t in (pose, transl, betas) if t is not None), 1)
        pose = torch.zeros(B, 16, 3, dtype=dt, device=dev) if pose is None else pose.reshape(B, -1, 3)
        transl = torch.zeros(B, 3, dtype=dt, device=dev) if transl is None else transl
        given = None if betas is None else betas.detach().reshape(-1, self.betas.shape[0]).to(dt)
        if given is not None and not torch.allclose(given, self.betas.expand_as(given), atol=1e-6):
            raise ValueError(f"{self.side} volumetric hand: betas differ from the proxy's shape "
                             f"{self.betas.tolist()}; build a proxy for the new shape")
        offsets = self.mlp(self.tet_rest, pose)
        tet = self.tet_rest + offsets
        canonical = self.embed(tet)
        verts, joints = skin_canonical(self.hand, canonical, self.betas.expand(B, -1), pose, transl)
        return VolumetricOutput(offsets=offsets, tet_vertices=tet, canonical_vertices=canonical, vertices=verts,
                                joints=joints)


# ---------------------------------------------------------------------------
# Gaussian anchors on the posed surface
# ---------------------------------------------------------------------------
def vertex_normals(vertices: Tensor, faces: Tensor) -> Tensor:
    """Area-weighted unit vertex normals. vertices: [..., V, 3]; faces: [F, 3] -> [..., V, 3]."""
    a, b, c = (vertices[..., faces[:, i], :] for i in range(3))
    fn = torch.cross(b - a, c - a, dim=-1)  # length = 2 x area
    n = torch.zeros_like(vertices)
    for i in range(3):
        n = n.index_add(-2, faces[:, i], fn)
    return torch.nn.functional.normalize(n, dim=-1, eps=1e-20)


def tangent_frames(normals: Tensor, reference: Tensor) -> Tensor:
    """Frames [..., 3, 3] with columns (u, v, n): u = Gram-Schmidt of ``reference`` against n, v = n x u.

    normals, reference: [..., 3] (broadcast). Where the reference is (nearly)
    parallel to n (|cos| > 0.999) the world axis least aligned with n is used
    instead, so the frame is always orthonormal and right-handed.
    """
    n = torch.nn.functional.normalize(normals, dim=-1, eps=1e-20)
    r = torch.nn.functional.normalize(reference.expand_as(n), dim=-1, eps=1e-20)
    fallback = torch.nn.functional.one_hot(n.abs().argmin(-1), 3).to(n.dtype)
    r = torch.where(((r * n).sum(-1, keepdim=True).abs() > 0.999), fallback, r)
    u = torch.nn.functional.normalize(r - (r * n).sum(-1, keepdim=True) * n, dim=-1)
    v = torch.cross(n, u, dim=-1)
    return torch.stack([u, v, n], dim=-1)


@dataclass
class AnchorLayout:
    """Where Gaussians sit on a mesh, fixed once: face_ids [Gf] with face_bary [Gf, 3], then
    vertex_ids [Gv] with vertex_ref_ids [Gv] (a neighbour whose direction is the tangent reference)."""

    face_ids: Tensor
    face_bary: Tensor
    vertex_ids: Tensor
    vertex_ref_ids: Tensor

    @property
    def num_anchors(self) -> int:
        return int(self.face_ids.shape[0] + self.vertex_ids.shape[0])


def anchor_layout(faces: Tensor, num_vertices: int, per_face: int = 1, with_vertices: bool = True,
                  seed: int = 0) -> AnchorLayout:
    """Hybrid layout: ``per_face`` Gaussians per face (the first at the centroid, the rest at
    seeded uniform barycentrics) plus one per vertex. Deterministic for a seed."""
    F = faces.shape[0]
    rng = np.random.default_rng(seed)
    bary = [np.full((F, 3), 1.0 / 3.0)] + [rng.dirichlet(np.ones(3), size=F) for _ in range(per_face - 1)]
    f_ids = np.tile(np.arange(F), per_face)
    fc = faces.cpu().numpy()
    ref = np.full(num_vertices, -1, dtype=np.int64)  # each vertex's next vertex in some face
    for i in range(3):
        ref[fc[:, i]] = fc[:, (i + 1) % 3]
    v_ids = np.nonzero(ref >= 0)[0] if with_vertices else np.zeros(0, dtype=np.int64)
    dev = faces.device
    return AnchorLayout(face_ids=torch.as_tensor(f_ids, device=dev),
                        face_bary=torch.as_tensor(np.concatenate(bary), device=dev),
                        vertex_ids=torch.as_tensor(v_ids, device=dev),
                        vertex_ref_ids=torch.as_tensor(ref[v_ids], device=dev))


def anchor_frames(vertices: Tensor, faces: Tensor, layout: AnchorLayout) -> tuple[Tensor, Tensor]:
    """Positions [..., G, 3] and frames [..., G, 3, 3] (columns u, v, n) of the layout's Gaussians.

    Face Gaussians: barycentric position, face normal, u along the face's first
    edge. Vertex Gaussians: the vertex, its vertex normal, u from Gram-Schmidt
    of the direction to its reference neighbour. Both are functions of the
    current vertices only, so Gaussians follow any deformation of the mesh
    (rigid motions exactly).
    """
    tri = vertices[..., faces[layout.face_ids], :]  # [..., Gf, 3, 3]
    w = layout.face_bary.to(vertices.dtype)
    f_pos = (tri * w[..., None]).sum(-2)
    e1, e2 = tri[..., 1, :] - tri[..., 0, :], tri[..., 2, :] - tri[..., 0, :]
    f_frames = tangent_frames(torch.cross(e1, e2, dim=-1), e1)
    v_pos = vertices[..., layout.vertex_ids, :]
    normals = vertex_normals(vertices, faces)[..., layout.vertex_ids, :]
    v_frames = tangent_frames(normals, vertices[..., layout.vertex_ref_ids, :] - v_pos)
    return torch.cat([f_pos, v_pos], dim=-2), torch.cat([f_frames, v_frames], dim=-3)


__all__ = [
    "TetOptions", "TetProxy", "TetrahedralizationError", "VolumetricHand", "VolumetricOutput", "PoseDeformationMLP",
    "AnchorLayout", "canonical_tet_proxy", "build_tet_proxy", "clear_proxy_cache", "canonical_surface",
    "tetrahedralize_surface", "barycentric_embedding", "boundary_faces", "signed_tet_volumes", "inverted_tets",
    "assert_not_inverted", "skin_canonical", "vertex_normals", "tangent_frames", "anchor_layout", "anchor_frames",
    "NUM_POSE_INPUTS",
]
