"""Built-in procedural hand in the MANO layout (no data files).

The hand is modelled the way an artist box-models one: a quad control cage
(palm tube, four 8-sided finger tubes on the knuckle arc, a thumb tube out of the
radial-palmar corner) that is refined by one Catmull-Clark step into a smooth,
closed, manifold skin. The cage is a deterministic function of ten shape
factors, and the subdivision is linear, so the 10 shape blend shapes are exact
central differences of the generator.

Right-hand rest frame (MANO-like, T-pose right hand): fingers point to -x, the
back of the hand faces +y (palm faces -y), the thumb is on the +z side, the
wrist joint is at the origin. The left hand is the mirror image through x = 0.

Skinning weights are harmonic on the mesh graph between vertices rigidly bound
to one segment (away from joints), so they are smooth and never leak from one
finger to the next. The joint regressor is a sparse affine combination of the
vertices around each joint that reproduces the designed joint for the template
and (in least squares) for every shape direction.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .subdivision import catmull_clark_operator, edge_list, harmonic_fill, orient_quads, triangulate_quads

NUM_BETAS = 10
NUM_JOINTS = 16
PARENTS = np.array([-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14], dtype=np.int64)

# Meaning and one-standard-deviation size of each shape component: beta_k = 1
# changes the named quantity by the given relative amount.
SHAPE_COMPONENTS: tuple[tuple[str, float], ...] = (
    ("overall_size", 0.06),
    ("palm_width", 0.05),
    ("finger_length", 0.06),
    ("finger_thickness", 0.08),
    ("palm_length", 0.05),
    ("palm_thickness", 0.08),
    ("thumb_length", 0.07),
    ("thumb_thickness", 0.06),
    ("index_vs_ring_length", 0.03),
    ("little_finger_length", 0.06),
)

# Finger order used by the cage: knuckle-arc slots from the ulnar side.
_SLOTS = ("pinky", "ring", "middle", "index")
_CHAIN_ROOT = {"index": 1, "middle": 4, "pinky": 7, "ring": 10, "thumb": 13}

# Per finger, centimetres, flat hand: MCP joint (distal, radial, dorsal), splay
# angle (deg, + towards the thumb), segment lengths (proximal, middle, distal
# incl. the tip pad) and base width.
_FINGER_DESIGN = {
    "index": dict(mcp=(9.0, 2.7, 0.0), splay=5.0, lengths=(4.0, 2.4, 2.2), width=1.80),
    "middle": dict(mcp=(9.3, 0.6, 0.0), splay=0.5, lengths=(4.4, 2.8, 2.3), width=1.85),
    "ring": dict(mcp=(8.9, -1.5, 0.0), splay=-4.5, lengths=(4.1, 2.7, 2.2), width=1.75),
    "pinky": dict(mcp=(8.1, -3.4, -0.15), splay=-10.0, lengths=(3.3, 2.0, 2.0), width=1.55),
}
# Thumb: CMC joint, then (length, angle from the distal axis towards radial,
# palmar tilt) for metacarpal, proximal and distal segment, widths, and how far
# the nail is turned from dorsal towards radial.
_THUMB_DESIGN = dict(
    cmc=(2.0, 2.3, -0.8),
    segments=((4.4, 40.0, -20.0), (3.2, 25.0, -10.0), (2.8, 15.0, -5.0)),
    widths=(2.8, 2.25, 2.0),
    pronation=60.0,
)
# Palm tube rings (excluding the knuckle arc): distal position, half width,
# thickness, and how much the columns already follow the finger layout.
_PALM_RINGS = (
    (-1.6, 2.75, 3.3, 0.0),
    (0.2, 2.95, 3.2, 0.0),
    (1.7, 3.2, 3.15, 0.1),
    (3.2, 3.5, 3.05, 0.25),
    (4.7, 3.75, 2.95, 0.45),
    (6.2, 3.9, 2.8, 0.7),
    (7.6, 4.0, 2.65, 0.9),
)
_THUMB_RING1 = (0.7, 0.5, 1.0)  # thumb first ring: position along metacarpal, outward offset (cm), size
_PALM_BLEND_RADIUS = (0.017, 0.015)  # palm skin closer than this to an MCP / the CMC is blended (m)
_THENAR_LOFT = (0.45, 0.3)  # thenar loft ring: blend towards the thumb, outward bulge (cm)
_CC_INFLATE = 1.07  # one Catmull-Clark step shrinks convex rings by about this much

# Ring positions (deg) of an 8-sided tube, in the order the knuckle-arc grid
# visits them: dorsal-ulnar corner first, then clockwise seen from the tip.
_TUBE_ANGLES = np.deg2rad([135.0, 90.0, 45.0, 0.0, -45.0, -90.0, -135.0, 180.0])


def _to_world(p_local: np.ndarray) -> np.ndarray:
    """(distal, radial, dorsal) cm -> right-hand rest frame in metres."""
    p = np.asarray(p_local, float)
    return 0.01 * np.stack([-p[..., 0], p[..., 2], p[..., 1]], axis=-1)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


class _Cage:
    """Accumulates cage vertices (local cm), quads and per-vertex chain tags."""

    def __init__(self) -> None:
        self.verts: list[np.ndarray] = []
        self.tags: list[int] = []
        self.quads: list[tuple[int, int, int, int]] = []

    def add(self, p: np.ndarray, tag: int) -> int:
        self.verts.append(np.asarray(p, float))
        self.tags.append(tag)
        return len(self.verts) - 1

    def ring(self, pts: np.ndarray, tag: int) -> list[int]:
        return [self.add(p, tag) for p in pts]

    def tube(self, a: list[int], b: list[int]) -> None:
        n = len(a)
        for i in range(n):
            self.quads.append((a[i], a[(i + 1) % n], b[(i + 1) % n], b[i]))

    def cap(self, ring: list[int], center: int) -> None:
        r = ring
        self.quads += [(r[0], r[1], center, r[7]), (r[1], r[2], r[3], center),
                       (center, r[3], r[4], r[5]), (r[7], center, r[5], r[6])]


def _ellipse_ring(center, lateral, dorsal, w, h, angles=_TUBE_ANGLES) -> np.ndarray:
    w, h = w * _CC_INFLATE, h * _CC_INFLATE
    return np.array([center + 0.5 * w * np.cos(a) * lateral + 0.5 * h * np.sin(a) * dorsal for a in angles])


def _design(z: np.ndarray) -> dict:
    """Apply shape factors z (10,) (z_k = sigma_k * beta_k) to the design tables."""
    f = 1.0 + np.asarray(z, float)
    fingers = {}
    for name, d in _FINGER_DESIGN.items():
        mcp = np.array(d["mcp"], float) * np.array([f[4], f[1], f[5]])
        lengths = np.array(d["lengths"]) * f[2]
        if name == "index":
            lengths = lengths * f[8]
        elif name == "ring":
            lengths = lengths * (2.0 - f[8])
        elif name == "pinky":
            lengths = lengths * f[9]
        # fingers get wider with the palm (keeps the gaps between them) and only
        # half as much wider as they get deeper with "finger_thickness"
        fingers[name] = dict(mcp=mcp, splay=d["splay"], lengths=lengths, width=d["width"] * f[1] * np.sqrt(f[3]),
                             depth=d["width"] * f[3])
    t = _THUMB_DESIGN
    thumb = dict(
        cmc=np.array(t["cmc"]) * np.array([f[4], f[1], f[5]]),
        segments=[(L * f[6], a, b) for (L, a, b) in t["segments"]],
        widths=np.array(t["widths"]) * f[7] * np.sqrt(f[3]),
        pronation=t["pronation"],
    )
    palm = [(d * f[4], hw * f[1], th * f[5], al) for (d, hw, th, al) in _PALM_RINGS]
    return dict(fingers=fingers, thumb=thumb, palm=palm, knuckle_half_height=1.2 * f[5], scale=f[0])


def _build_cage(z: np.ndarray):
    """Control cage for shape factors z. Topology is independent of z.

    Returns verts [N, 3] (world, metres), quads [F, 4], tags [N] (chain root
    joint id, 0 = palm), joints [16, 3] (world, metres), tip ids [5] (thumb,
    index, middle, ring, pinky cap centres).
    """
    D = _design(z)
    cage = _Cage()
    e_d, e_r, e_u = np.eye(3)
    joints = np.zeros((NUM_JOINTS, 3))
    tips: dict[str, int] = {}

    # ---- fingers: base ring on the knuckle arc, tube, cap ---------------------
    base_rings: dict[str, list[int]] = {}
    for name in _SLOTS:
        fd = D["fingers"][name]
        root = _CHAIN_ROOT[name]
        tag = root
        s = np.deg2rad(fd["splay"])
        axis = np.cos(s) * e_d + np.sin(s) * e_r
        lat = np.cos(s) * e_r - np.sin(s) * e_d
        mcp, (L1, L2, L3), W, H = fd["mcp"], fd["lengths"], fd["width"], fd["depth"]
        Lt = L1 + L2 + L3
        joints[root] = mcp
        joints[root + 1] = mcp + L1 * axis
        joints[root + 2] = mcp + (L1 + L2) * axis
        # base ring: a saddle, dorsal knuckle close to the joint, web further out
        base = []
        for a in _TUBE_ANGLES:
            sa = np.sin(a)
            t = 0.2 if sa > 0.5 else (1.0 if sa < -0.5 else 0.9)
            p = mcp + t * axis + 0.5 * 1.05 * W * np.cos(a) * lat * _CC_INFLATE + D["knuckle_half_height"] * sa * e_u
            base.append(cage.add(p, tag))
        base_rings[name] = base
        a_ = 0.3 * W
        stations = [(0.5 * L1, 1.0, 0.9), (L1 - a_, 0.96, 0.86), (L1 + a_, 0.95, 0.85),
                    (L1 + 0.5 * L2, 0.88, 0.79), (L1 + L2 - a_, 0.88, 0.78), (L1 + L2 + a_, 0.86, 0.76),
                    (Lt - 0.5 * 0.84 * W, 0.84, 0.74)]
        prev = base
        for t, fw, fh in stations:
            ring = cage.ring(_ellipse_ring(mcp + t * axis, lat, e_u, fw * W, fh * H), tag)
            cage.tube(prev, ring)
            prev = ring
        tip = cage.add(mcp + (Lt - 0.1) * axis - 0.05 * W * e_u, tag)
        cage.cap(prev, tip)
        tips[name] = tip

    # ---- knuckle arc: 12 columns x (dorsal, mid, palmar) made of finger bases --
    # column c belongs to slot c // 3; base ring positions per (row, c % 3)
    pos = {("d", 0): 0, ("d", 1): 1, ("d", 2): 2, ("m", 2): 3, ("p", 2): 4, ("p", 1): 5, ("p", 0): 6, ("m", 0): 7}

    def arc(row: str, c: int) -> int:
        return base_rings[_SLOTS[c // 3]][pos[(row, c % 3)]]

    for s in range(3):  # webs between neighbouring fingers
        c2, c3 = 3 * s + 2, 3 * s + 3
        cage.quads.append((arc("d", c2), arc("d", c3), arc("m", c3), arc("m", c2)))
        cage.quads.append((arc("m", c2), arc("m", c3), arc("p", c3), arc("p", c2)))

    # the palm tube's last ring: dorsal row, radial side, palmar row (back), ulnar side
    top = ([arc("d", c) for c in range(12)] + [arc("m", 11)]
           + [arc("p", c) for c in range(11, -1, -1)] + [arc("m", 0)])
    top_pts = np.array([cage.verts[i] for i in top])

    # ---- palm tube: rings of 26 (dorsal row, radial side, palmar row, ulnar side)
    thumb_patch = {(13, 2)}  # interior vertex of the 2x2 patch the thumb grows out of
    palm_rings: list[list[int]] = []
    for k, (d, hw, th, alpha) in enumerate(D["palm"]):
        r_uniform = np.linspace(-hw, hw, 12)
        r_top_d = top_pts[:12, 1]
        r_top_p = top_pts[13:25, 1][::-1]
        ids = []
        for j in range(26):
            if j < 12 or 13 <= j <= 24:
                c = j if j < 12 else 24 - j
                dorsal = j < 12
                rt = r_top_d[c] if dorsal else r_top_p[c]
                r = (1 - alpha) * r_uniform[c] + alpha * rt
                x = r / hw
                if dorsal:
                    u = 0.5 * th * (1.0 - 0.28 * x * x)
                else:
                    u = -0.5 * th * (1.0 - 0.12 * x * x)
                    if c <= 2 and 1 <= k <= 4:      # hypothenar pad
                        u -= 0.25
                    if 4 <= c <= 9 and k >= 3:      # palm hollow
                        u += 0.2
                p = np.array([d, r, u])
            else:
                side = 1.0 if j == 12 else -1.0
                p = np.array([d, side * (hw + 0.3 * th), 0.0])
            if (j, k) in thumb_patch:
                ids.append(-1)
            else:
                ids.append(cage.add(p, 0))
        palm_rings.append(ids)
    rings = palm_rings + [top]
    patch_quads = {(12, 1), (13, 1), (12, 2), (13, 2)}  # (loop j, ring k) quads replaced by the thumb
    for k in range(len(rings) - 1):
        a, b = rings[k], rings[k + 1]
        for j in range(26):
            if (j, k) in patch_quads:
                continue
            cage.quads.append((a[j], a[(j + 1) % 26], b[(j + 1) % 26], b[j]))

    # proximal cap: 2 x 11 grid closing ring 0
    r0 = palm_rings[0]
    d0, hw0, th0, _ = D["palm"][0]
    mid = [r0[25]] + [cage.add(np.array([d0 - 0.35, r, 0.0]), 0) for r in np.linspace(-hw0, hw0, 12)[1:11]] + [r0[12]]
    for c in range(11):
        dc, dc1 = r0[c], r0[c + 1]
        pc, pc1 = r0[24 - c], r0[24 - (c + 1)]
        cage.quads.append((dc, dc1, mid[c + 1], mid[c]))
        cage.quads.append((mid[c], mid[c + 1], pc1, pc))

    # ---- thumb: tube out of the radial-palmar corner of the palm ---------------
    td = D["thumb"]
    tag = _CHAIN_ROOT["thumb"]
    cmc = td["cmc"]
    dirs, lens = [], []
    for L, ang, tilt in td["segments"]:
        a, b = np.deg2rad(ang), np.deg2rad(tilt)
        dirs.append(np.cos(b) * (np.cos(a) * e_d + np.sin(a) * e_r) + np.sin(b) * e_u)
        lens.append(L)
    j_mcp = cmc + lens[0] * dirs[0]
    j_ip = j_mcp + lens[1] * dirs[1]
    j_tip = j_ip + lens[2] * dirs[2]
    joints[13], joints[14], joints[15] = cmc, j_mcp, j_ip
    pr = np.deg2rad(td["pronation"])
    nail0 = np.cos(pr) * e_u + np.sin(pr) * e_r

    def frame(axis):
        n = _unit(nail0 - nail0 @ axis * axis)
        return np.cross(n, axis), n  # lateral, nail (axis x lateral = nail)

    patch = [palm_rings[1][12], palm_rings[1][13], palm_rings[1][14], palm_rings[2][14],
             palm_rings[3][14], palm_rings[3][13], palm_rings[3][12], palm_rings[2][12]]
    patch_pts = np.array([cage.verts[i] for i in patch])
    lat0, nail_0 = frame(dirs[0])
    rel = patch_pts - patch_pts.mean(0)
    phi = np.arctan2(rel @ nail_0, rel @ lat0)
    step = np.angle(np.exp(1j * (phi[1] - phi[0])))
    angles = phi[0] + np.sign(step) * np.deg2rad(45.0) * np.arange(8)
    w0, w1, w2 = td["widths"]
    a_ = 0.3 * w1
    stations = [
        (cmc + _THUMB_RING1[0] * lens[0] * dirs[0] + _THUMB_RING1[1] * (e_r - e_u), dirs[0],
         _THUMB_RING1[2] * w0, 0.85 * w0),
        (j_mcp - a_ * dirs[0], dirs[0], w1, 0.85 * w1),
        (j_mcp + a_ * dirs[1], dirs[1], 0.98 * w1, 0.83 * w1),
        (j_mcp + 0.5 * lens[1] * dirs[1], dirs[1], 0.95 * w1, 0.8 * w1),
        (j_ip - a_ * dirs[1], dirs[1], w2, 0.82 * w2),
        (j_ip + a_ * dirs[2], dirs[2], 0.98 * w2, 0.8 * w2),
        (j_tip - 0.45 * w2 * dirs[2], dirs[2], 0.92 * w2, 0.75 * w2),
    ]
    prev = patch
    for i, (c, ax, w, h) in enumerate(stations):
        lat, nail = frame(ax)
        pts = _ellipse_ring(c, lat, nail, w, h, angles)
        if i == 0:
            # loft ring between the palm patch and the first thumb ring: keeps the
            # thenar skin as finely sampled as the rest and bulges it slightly
            loft = (1 - _THENAR_LOFT[0]) * patch_pts + _THENAR_LOFT[0] * pts + _THENAR_LOFT[1] * _unit(e_r - e_u)
            ring = cage.ring(loft, tag)
            cage.tube(prev, ring)
            prev = ring
        ring = cage.ring(pts, tag)
        cage.tube(prev, ring)
        prev = ring
    lat, nail = frame(dirs[2])
    tips["thumb"] = cage.add(j_tip - 0.1 * dirs[2] - 0.05 * w2 * nail, tag)
    cage.cap(prev, tips["thumb"])

    verts = _to_world(np.array(cage.verts)) * D["scale"]
    joints = _to_world(joints) * D["scale"]
    tip_ids = np.array([tips[n] for n in ("thumb", "index", "middle", "ring", "pinky")])
    return verts, np.array(cage.quads, dtype=np.int64), np.array(cage.tags), joints, tip_ids


@dataclass(frozen=True)
class HandTemplate:
    """Arrays of a MANO-layout hand model (numpy, metres).

    v_template: [V, 3]; faces: [F, 3] int64 (outward winding); shapedirs:
    [V, 3, 10]; posedirs: [V, 3, 135] or None; j_regressor: [16, V];
    weights: [V, 16] (rows sum to 1); parents: [16] (-1 for the root);
    tip_ids: [5] vertex ids of the thumb, index, middle, ring, pinky tips;
    side: "right" or "left".
    """

    v_template: np.ndarray
    faces: np.ndarray
    shapedirs: np.ndarray
    posedirs: np.ndarray | None
    j_regressor: np.ndarray
    weights: np.ndarray
    parents: np.ndarray
    tip_ids: np.ndarray
    side: str

    def mirrored(self) -> "HandTemplate":
        """Mirror image through the x = 0 plane (right <-> left)."""
        flip = np.array([-1.0, 1.0, 1.0])
        posedirs = None
        if self.posedirs is not None:
            # pose features are (R - I) of mirrored rotations M R M; the blend
            # shape for feature (a, b) picks up the sign M_aa * M_bb
            m = np.tile(np.outer(flip, flip).ravel(), 15)
            posedirs = self.posedirs * flip[None, :, None] * m[None, None, :]
        return HandTemplate(
            v_template=self.v_template * flip,
            faces=self.faces[:, ::-1].copy(),
            shapedirs=self.shapedirs * flip[None, :, None],
            posedirs=posedirs,
            j_regressor=self.j_regressor,
            weights=self.weights,
            parents=self.parents,
            tip_ids=self.tip_ids,
            side="left" if self.side == "right" else "right",
        )


def _chain_coordinate(points: np.ndarray, chain: np.ndarray) -> np.ndarray:
    """Arc-length coordinate of the closest point on a polyline. chain: [K, 3]."""
    best_d = np.full(len(points), np.inf)
    best_t = np.zeros(len(points))
    start = 0.0
    for i, (a, b) in enumerate(zip(chain[:-1], chain[1:])):
        seg = b - a
        L = np.linalg.norm(seg)
        # the first segment extends backwards so points behind the root joint get t < 0
        s = np.clip((points - a) @ seg / (L * L), -np.inf if i == 0 else 0.0, 1.0)
        d = np.linalg.norm(points - (a + s[:, None] * seg), axis=1)
        better = d < best_d
        best_d[better] = d[better]
        best_t[better] = start + s[better] * L
        start += L
    return best_t


def _skinning_weights(verts, edges, tags, joints, tip_pos, half_width, palm_free_radius) -> np.ndarray:
    """Harmonic LBS weights [V, 16]; segments are rigid away from joints.

    Vertices of a finger/thumb chain whose chain coordinate is more than
    ``half_width[j]`` away from every joint of that chain are bound to one
    segment; palm-tagged vertices are bound to the palm (joint 0); the rest is
    filled harmonically.
    """
    V = len(verts)
    fixed = np.zeros(V, bool)
    values = np.zeros((V, NUM_JOINTS))
    # palm skin close to a knuckle / the thumb base is left free so that the
    # crease on the palmar side blends over a wide band instead of folding
    palm = tags == 0
    for root in (1, 4, 7, 10, 13):
        palm &= np.linalg.norm(verts - joints[root], axis=1) > palm_free_radius[root]
    fixed[palm] = True
    values[palm, 0] = 1.0
    for root in (1, 4, 7, 10, 13):
        ids = np.nonzero(tags == root)[0]
        chain = np.array([joints[root], joints[root + 1], joints[root + 2], tip_pos[root]])
        t = _chain_coordinate(verts[ids], chain)
        t_joint = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(chain, axis=0), axis=1))[:2]]
        seg = np.searchsorted(t_joint, t, side="right") - 1  # -1 .. 2
        near = np.zeros(len(ids), bool)
        for k, tj in enumerate(t_joint):
            near |= np.abs(t - tj) < half_width[root + k]
        ok = ~near & (seg >= 0)
        fixed[ids[ok]] = True
        values[ids[ok], root + seg[ok]] = 1.0
    w = harmonic_fill(edges, V, fixed, values)
    w = np.clip(w, 0.0, None)
    w[w < 1e-6] = 0.0
    return w / w.sum(axis=1, keepdims=True)


def _fit_regressor(verts, shapedirs, joints, jdirs, tags, n_near: int = 48) -> np.ndarray:
    """Sparse affine joint regressor [16, V].

    For joint j, weights over the ``n_near`` closest vertices of its own chain
    (and the palm) reproduce the joint exactly on the template and, in least
    squares, along every shape direction, while staying close to uniform.
    """
    V = len(verts)
    R = np.zeros((NUM_JOINTS, V))
    chain_of = np.array([0, 1, 1, 1, 4, 4, 4, 7, 7, 7, 10, 10, 10, 13, 13, 13])
    for j in range(NUM_JOINTS):
        if j == 0:
            allowed = tags == 0
        elif j in (1, 4, 7, 10, 13):  # knuckles / thumb base sit where palm and chain meet
            allowed = (tags == chain_of[j]) | (tags == 0)
        else:
            allowed = tags == chain_of[j]
        cand = np.nonzero(allowed)[0]
        cand = cand[np.argsort(np.linalg.norm(verts[cand] - joints[j], axis=1))[:n_near]]
        k = len(cand)
        scale = 100.0  # work in cm for conditioning
        Ah = np.vstack([verts[cand].T * scale, np.ones((1, k))])
        bh = np.r_[joints[j] * scale, 1.0]
        As = shapedirs[cand].transpose(1, 2, 0).reshape(-1, k) * scale  # [3*10, k]
        bs = jdirs[j].reshape(-1) * scale
        mu = 100.0  # shape directions matter far more than staying uniform
        w0 = np.full(k, 1.0 / k)
        # KKT system of: min mu |As w - bs|^2 + |w - w0|^2  s.t.  Ah w = bh
        H = 2.0 * (mu * As.T @ As + np.eye(k))
        g = 2.0 * (mu * As.T @ bs + w0)
        K = np.block([[H, Ah.T], [Ah, np.zeros((4, 4))]])
        sol = np.linalg.solve(K, np.r_[g, bh])
        R[j, cand] = sol[:k]
    return R


@lru_cache(maxsize=1)
def procedural_right_hand() -> HandTemplate:
    """Build (once per process) the procedural right hand as a :class:`HandTemplate`."""
    z0 = np.zeros(NUM_BETAS)
    cage_v, quads, tags, joints, tip_ids = _build_cage(z0)
    quads = orient_quads(quads)
    S, fine_quads = catmull_clark_operator(quads, len(cage_v))
    verts = S @ cage_v
    faces = triangulate_quads(fine_quads, verts)
    # outward winding: positive signed volume
    vol = np.einsum("ij,ij->i", verts[faces[:, 0]], np.cross(verts[faces[:, 1]], verts[faces[:, 2]])).sum() / 6.0
    if vol < 0:
        faces = faces[:, ::-1].copy()

    # tags of new vertices: keep a tag only where all parents agree, else palm
    edges_c = edge_list(quads)
    t_edge = np.where(tags[edges_c[:, 0]] == tags[edges_c[:, 1]], tags[edges_c[:, 0]], 0)
    qt = tags[quads]
    t_face = np.where((qt == qt[:, :1]).all(axis=1), qt[:, 0], 0)
    fine_tags = np.concatenate([tags, t_edge, t_face])

    sigmas = np.array([s for _, s in SHAPE_COMPONENTS])
    shapedirs = np.zeros((len(verts), 3, NUM_BETAS))
    jdirs = np.zeros((NUM_JOINTS, 3, NUM_BETAS))
    for k in range(NUM_BETAS):
        dz = np.zeros(NUM_BETAS)
        dz[k] = sigmas[k]
        vp, _, _, jp, _ = _build_cage(dz)
        vm, _, _, jm, _ = _build_cage(-dz)
        shapedirs[:, :, k] = S @ ((vp - vm) / 2.0)
        jdirs[:, :, k] = (jp - jm) / 2.0

    # tip_ids are ordered thumb, index, middle, ring, pinky; chains are keyed by root joint
    tip_pos = {root: verts[tip_ids[k]] for k, root in enumerate((13, 1, 4, 10, 7))}
    # blend half-widths along each chain (m): about half a finger width at the
    # PIP / DIP, wider at the MCP / CMC where the blend also reaches into the palm
    widths = {_CHAIN_ROOT[n]: d["width"] for n, d in _FINGER_DESIGN.items()}
    widths[13] = _THUMB_DESIGN["widths"][1]
    half_width = np.zeros(NUM_JOINTS)
    for root, w in widths.items():
        half_width[root] = 0.011 if root != 13 else 0.012
        half_width[root + 1] = 0.55 * w * 0.01
        half_width[root + 2] = 0.5 * w * 0.01
    edges = edge_list(faces)
    palm_free = np.zeros(NUM_JOINTS)
    palm_free[[1, 4, 7, 10]] = _PALM_BLEND_RADIUS[0]
    palm_free[13] = _PALM_BLEND_RADIUS[1]
    weights = _skinning_weights(verts, edges, fine_tags, joints, tip_pos, half_width, palm_free)
    j_regressor = _fit_regressor(verts, shapedirs, joints, jdirs, fine_tags)
    for a in (verts, faces, shapedirs, j_regressor, weights, tip_ids):
        a.setflags(write=False)  # the template is cached and shared: keep it immutable
    return HandTemplate(
        v_template=verts,
        faces=faces,
        shapedirs=shapedirs,
        posedirs=None,
        j_regressor=j_regressor,
        weights=weights,
        parents=PARENTS.copy(),
        tip_ids=tip_ids,
        side="right",
    )


def procedural_hand(side: str = "right") -> HandTemplate:
    """The built-in hand for ``side`` ("right" or "left"; left is the mirror)."""
    right = procedural_right_hand()
    if side == "right":
        return right
    if side == "left":
        return _procedural_left()
    raise ValueError(f"side must be 'right' or 'left', got {side!r}")


@lru_cache(maxsize=1)
def _procedural_left() -> HandTemplate:
    return procedural_right_hand().mirrored()
