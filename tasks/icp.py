"""Frame-to-model ICP (paper 3.1): removes the rotational drift PGO cannot see, fuses the model.

Per frame: unproject the object-masked depth of every view to world points (lens distortion
honoured through cv2.undistortPoints, normals from the depth grid), voxel-downsample, align to
the growing canonical model with robust point-to-plane ICP (open3d), initialised from the PGO
pose carried by the last accepted correction (P_f P_a^-1 T_a: PGO's motion since the last
aligned frame a, applied to that frame's refined pose), with the translation extrapolated from
the refined track when the two previous frames were aligned. Bad alignments (low fitness, high RMSE,
implausible step) keep that initial pose and are flagged. Directions in which the point-to-plane
Hessian is degenerate (a symmetric, featureless object spinning about its axis) carry no
information: ICP's motion along them is removed (the PGO value is kept) and the frame is flagged,
so an ambiguous rotation is reported instead of silently guessed. Finally the model is re-centred
so its origin agrees with the absolute translation priors (the object's centroid convention).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from typing import Callable

import numpy as np
import open3d as o3d
from scipy.spatial.transform import Rotation

from storage.cameras import pixel_rays
from tasks.fusion import CanonicalModel, FusionConfig, voxel_average
from tasks.tracking_types import (FLAG_DEGENERATE, FLAG_NO_POINTS, FLAG_REJECTED, DepthCameras,
                                  FrameObservation, IcpResult, ObservationSource)


@dataclass(frozen=True)
class IcpConfig:
    """mask_threshold: object probability that counts as object; source_voxel_m: ICP source
    downsampling; max_correspondence_m / robust_k_m: correspondence gate and Tukey width;
    retry_fitness / coarse_factor: below that fitness, ICP is retried coarse-to-fine from a
    gate coarse_factor times wider (an initial offset near the gate, e.g. the noisy translation
    of an end frame that only one window predicts); min_fitness / max_rmse_m / max_step_deg /
    max_step_m: acceptance; degeneracy_threshold:
    Hessian eigenvalue ratio (to the largest) below which a direction is unconstrained;
    isolation_threshold: the weakest direction is also unconstrained when its eigenvalue is below
    this share of the second weakest (one direction far weaker than all others: a symmetry axis);
    min_points: frames with fewer object points are skipped; max_depth_jump_m: neighbours further apart in depth give no
    normal; lone_points: also keep masked pixels without four continuous neighbours (unless a
    neighbour is a depth jump away: a flying pixel), their normal the direction to the camera (the
    model's normals come from MLS on the fused surface, so a point's own normal only orients it):
    HOST's depth after the stereo filter is speckled, and the grid test alone kept 10k of its 45k
    object pixels on the journey capture, leaving the fused cloud a fifth of the object; recentre: re-anchor the model origin to the absolute translations; velocity_translation:
    start ICP at the constant-velocity extrapolation of the last two refined translations (when both
    were accepted) instead of the PGO translation; velocity_rotation: then also try ICP from the
    constant-velocity extrapolation of the whole pose and keep the better registration (fitness,
    then RMSE): when the window rotations carry no motion (HOST's pose head on an unseen object sat
    at the identity baseline), the last two refined poses know it, and a 4 deg/frame turn is too
    far for 10 ICP iterations from the PGO rotation alone (the box journey drifted 12 deg in 16 frames)."""

    mask_threshold: float = 0.5
    source_voxel_m: float = 0.004
    max_correspondence_m: float = 0.008
    robust_k_m: float = 0.004
    max_iterations: int = 10
    retry_fitness: float = 0.95
    coarse_factor: float = 3.0
    min_fitness: float = 0.5
    max_rmse_m: float = 0.004
    max_step_deg: float = 10.0
    max_step_m: float = 0.02
    degeneracy_threshold: float = 0.06
    isolation_threshold: float = 0.3
    min_points: int = 100
    max_depth_jump_m: float = 0.01
    lone_points: bool = True
    recentre: bool = True
    velocity_translation: bool = True
    velocity_rotation: bool = True
    fusion: FusionConfig = field(default_factory=FusionConfig)

    def to_attrs(self) -> dict:
        return asdict(self)


@dataclass
class FramePoints:
    """One frame's object points in world: points, normals [N, 3] (facing the camera), colours [N, 3] in [0, 1]."""

    points: np.ndarray
    normals: np.ndarray
    colours: np.ndarray


def camera_rays(cameras: DepthCameras) -> np.ndarray:
    """Undistorted normalised rays (x, y, 1) of every pixel centre: [V, h, w, 3]."""
    h, w = cameras.height, cameras.width
    return np.stack([pixel_rays(cameras.K[i], cameras.dist[i], w, h) for i in range(cameras.n_views)]
                    ).reshape(cameras.n_views, h, w, 3)


def depth_edges(depth: np.ndarray, valid: np.ndarray, jump: float) -> np.ndarray:
    """[V, h, w] bool: pixels with a valid 4-neighbour more than ``jump`` away in depth (where
    depth maps blend foreground and background: flying pixels)."""
    h, w = depth.shape[1:]
    d = np.pad(depth, ((0, 0), (1, 1), (1, 1)))
    v = np.pad(valid, ((0, 0), (1, 1), (1, 1)))
    edge = np.zeros(depth.shape, bool)
    for dy, dx in ((0, 1), (2, 1), (1, 0), (1, 2)):
        edge |= v[:, dy:dy + h, dx:dx + w] & (np.abs(d[:, dy:dy + h, dx:dx + w] - depth) > jump)
    return edge


def unproject(obs: FrameObservation, cameras: DepthCameras, rays: np.ndarray, config: IcpConfig) -> FramePoints:
    """Object-masked depth of all views -> world points with normals (central differences on the
    depth grid where all four neighbours are valid and continuous; with ``lone_points`` the other
    masked pixels too, facing their camera) and colours. All views at once."""
    depth = obs.depth.astype(np.float64)  # [V, h, w]
    valid = (obs.mask_prob >= config.mask_threshold) & (depth > 0)
    ok = np.zeros_like(valid)
    c = (slice(None), slice(1, -1), slice(1, -1))
    up, down = (slice(None), slice(None, -2), slice(1, -1)), (slice(None), slice(2, None), slice(1, -1))
    left, right = (slice(None), slice(1, -1), slice(None, -2)), (slice(None), slice(1, -1), slice(2, None))
    jump = config.max_depth_jump_m
    ok[c] = (valid[c] & valid[up] & valid[down] & valid[left] & valid[right]
             & (np.abs(depth[down] - depth[up]) < jump) & (np.abs(depth[right] - depth[left]) < jump))
    vs, ys, xs = np.nonzero(ok)
    lone = (np.nonzero(valid & ~ok & ~depth_edges(depth, valid, jump)) if config.lone_points
            else (np.zeros(0, np.int64),) * 3)
    if len(vs) + len(lone[0]) == 0:
        empty = np.zeros((0, 3))
        return FramePoints(empty, empty, empty)
    X = rays * depth[..., None]  # camera frame [V, h, w, 3]
    n = np.cross(X[vs, ys, xs + 1] - X[vs, ys, xs - 1], X[vs, ys + 1, xs] - X[vs, ys - 1, xs])
    vs, ys, xs = (np.concatenate([a, b]) for a, b in zip((vs, ys, xs), lone))
    p = X[vs, ys, xs]
    n = np.concatenate([n, -p[len(n):]])  # lone points face their camera
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    n[np.sum(n * p, axis=1) > 0] *= -1  # face the camera
    R = cameras.world_to_cam[vs, :3, :3]
    t = cameras.world_to_cam[vs, :3, 3]
    points = np.einsum("nji,nj->ni", R, p - t)
    normals = np.einsum("nji,nj->ni", R, n)
    if obs.colours is not None:
        colours = obs.colours[vs, ys, xs].astype(np.float64) / 255.0
    else:
        colours = np.full((len(p), 3), 0.5)
    return FramePoints(points, normals, colours)


def point_to_plane_hessian(points: np.ndarray, normals: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Scaled 6x6 Gauss-Newton Hessian of point-to-plane alignment at canonical points/normals [K, 3].

    Parameters x = [omega * L, tau] (rotation about the centroid c scaled by the cloud's RMS
    radius L, so both halves are metres). Returns (H [6, 6], centroid [3], L).
    """
    c = points.mean(axis=0)
    L = float(np.sqrt(np.mean(np.sum((points - c) ** 2, axis=1)))) or 1.0
    J = np.concatenate([np.cross(points - c, normals) / L, normals], axis=1)
    return J.T @ J / len(J), c, L


def degenerate_directions(ratio: np.ndarray, threshold: float, isolation: float) -> np.ndarray:
    """[6] bool: directions (ascending eigenvalues / largest) too weak to trust."""
    bad = ratio < threshold
    bad[0] |= ratio[0] < isolation * ratio[1]
    return bad


def remove_degenerate_motion(init: np.ndarray, est: np.ndarray, H: np.ndarray, c: np.ndarray, L: float,
                             threshold: float, isolation: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Keep ICP's correction only along well-constrained directions (solution remapping).

    init, est: world->canonical [4, 4]. Returns (remapped est, eigenvalues [6] ascending divided
    by the largest, weak rotation axis [3] in canonical).
    """
    lam, vec = np.linalg.eigh(H)
    ratio = lam / max(lam[-1], 1e-18)
    # The weak rotation axis: the rotation part with the most weight in the eigenvectors tied with the
    # weakest. A tie (a cylinder: spin about and slide along its axis) lets eigh return any basis of
    # it, and the first vector alone may then be a pure translation.
    tied = vec[:3, ratio <= ratio[0] + 1e-9]
    u, sv, _ = np.linalg.svd(tied, full_matrices=False)
    weak = u[:, 0] if sv[0] > 1e-12 else np.zeros(3)  # zero: the weakest direction is a pure translation
    bad = degenerate_directions(ratio, threshold, isolation)
    if not bad.any():
        return est, ratio, weak
    P = est @ np.linalg.inv(init)  # canonical-space motion ICP applied
    omega = Rotation.from_matrix(P[:3, :3]).as_rotvec()
    tau = P[:3, :3] @ c + P[:3, 3] - c
    x = np.concatenate([omega * L, tau])
    D = vec[:, bad]
    x = x - D @ (D.T @ x)
    Rn = Rotation.from_rotvec(x[:3] / L).as_matrix()
    Pn = np.eye(4)
    Pn[:3, :3] = Rn
    Pn[:3, 3] = c + x[3:] - Rn @ c
    return Pn @ init, ratio, weak


def _step(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """Rotation (deg) and translation (m) between two poses."""
    d = a @ np.linalg.inv(b)
    angle = np.degrees(np.linalg.norm(Rotation.from_matrix(d[:3, :3]).as_rotvec()))
    return float(angle), float(np.linalg.norm(d[:3, 3]))


def _cloud(points: np.ndarray) -> o3d.geometry.PointCloud:
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))


def _icp(source: o3d.geometry.PointCloud, target: o3d.geometry.PointCloud, init: np.ndarray, gate: float,
         kernel: float, iterations: int) -> o3d.pipelines.registration.RegistrationResult:
    reg = o3d.pipelines.registration
    estimation = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=kernel))
    return reg.registration_icp(source, target, gate, init, estimation,
                                reg.ICPConvergenceCriteria(1e-6, 1e-6, iterations))


def _register(source: o3d.geometry.PointCloud, target: o3d.geometry.PointCloud, init: np.ndarray,
              config: IcpConfig) -> o3d.pipelines.registration.RegistrationResult:
    """Robust point-to-plane ICP; coarse-to-fine retry when the first try matches too little."""
    gate, kernel = config.max_correspondence_m, config.robust_k_m
    result = _icp(source, target, init, gate, kernel, config.max_iterations)
    if result.fitness >= config.retry_fitness:
        return result
    f = config.coarse_factor
    coarse = _icp(source, target, init, gate * f, kernel * f, config.max_iterations)
    retry = _icp(source, target, np.asarray(coarse.transformation), gate, kernel, config.max_iterations)
    return retry if (retry.fitness, -retry.inlier_rmse) > (result.fitness, -result.inlier_rmse) else result


def icp_refine(source: ObservationSource, init_poses: np.ndarray, config: IcpConfig = IcpConfig(),
               anchor_translations: np.ndarray | None = None,
               on_frame: Callable[[int], None] | None = None) -> IcpResult:
    """Refine object_to_world [N, 4, 4] frame by frame against the fused canonical model.

    anchor_translations: [N, 3] absolute translations the model origin is re-centred to (default:
    those of init_poses). Frame 0 seeds the model at its initial pose (the canonical gauge).
    """
    started = time.perf_counter()
    N = len(init_poses)
    cams = source.cameras
    rays = camera_rays(cams)
    model = CanonicalModel(config.fusion)
    out = np.array(init_poses, dtype=np.float64, copy=True)
    fitness = np.full(N, np.nan)
    rmse = np.full(N, np.nan)
    degeneracy = np.full(N, np.nan)
    spectrum = np.full((N, 6), np.nan)
    weak_axis = np.zeros((N, 3))
    flags = np.zeros(N, np.uint8)
    accepted = np.zeros(N, bool)
    last = -1  # last accepted frame
    first: tuple[np.ndarray, np.ndarray] | None = None  # frame 0's source points and seeding pose
    for f in range(N):
        candidates: list[np.ndarray] = []  # further ICP starting poses (object_to_world)
        if last >= 0:
            out[f] = init_poses[f] @ np.linalg.inv(init_poses[last]) @ out[last]
            if last == f - 1 and f >= 2 and accepted[f - 2]:
                if config.velocity_translation:
                    # Translation priors are per-frame noisy (a few mm, more at the ends); the refined
                    # track is smooth, so its constant-velocity extrapolation starts ICP far closer.
                    out[f, :3, 3] = 2 * out[f - 1, :3, 3] - out[f - 2, :3, 3]
                if config.velocity_rotation:
                    candidates.append(out[f - 1] @ np.linalg.inv(out[f - 2]) @ out[f - 1])
        frame = unproject(source.frame(f), cams, rays, config)
        if len(frame.points) < config.min_points:
            flags[f] |= FLAG_NO_POINTS | FLAG_REJECTED
            if on_frame:
                on_frame(f)
            continue
        to_canon_init = np.linalg.inv(out[f])
        if len(model) == 0:
            to_canon = to_canon_init
        else:
            (sub,) = voxel_average(frame.points, config.source_voxel_m)
            reg = _register(_cloud(sub), model.target(), to_canon_init, config)
            for start in candidates:
                # A better start only helps ICP converge: the motion it cannot observe (the spin of
                # a symmetric object) still comes from PGO, below, through to_canon_init.
                other = _register(_cloud(sub), model.target(), np.linalg.inv(start), config)
                if (other.fitness, -other.inlier_rmse) > (reg.fitness, -reg.inlier_rmse):
                    reg = other
            corr = np.asarray(reg.correspondence_set)
            fitness[f], rmse[f] = reg.fitness, reg.inlier_rmse
            to_canon = np.asarray(reg.transformation)
            if len(corr) >= 6:
                canon = sub[corr[:, 0]] @ to_canon[:3, :3].T + to_canon[:3, 3]
                normals = np.asarray(model.target().normals)[corr[:, 1]]
                H, c, L = point_to_plane_hessian(canon, normals)
                to_canon, spectrum[f], weak_axis[f] = remove_degenerate_motion(
                    to_canon_init, to_canon, H, c, L, config.degeneracy_threshold, config.isolation_threshold)
                degeneracy[f] = spectrum[f, 0]
                if degenerate_directions(spectrum[f], config.degeneracy_threshold, config.isolation_threshold).any():
                    flags[f] |= FLAG_DEGENERATE
            rot, trans = _step(to_canon, to_canon_init)
            if (len(corr) < 6 or reg.fitness < config.min_fitness or reg.inlier_rmse > config.max_rmse_m
                    or rot > config.max_step_deg or trans > config.max_step_m):
                flags[f] |= FLAG_REJECTED
                if on_frame:
                    on_frame(f)
                continue
        out[f] = np.linalg.inv(to_canon)
        accepted[f] = True
        last = f
        R, t = to_canon[:3, :3], to_canon[:3, 3]
        model.fuse(frame.points @ R.T + t, frame.normals @ R.T, frame.colours)
        if f == 0:
            (sub,) = voxel_average(frame.points, config.source_voxel_m)
            first = (sub, to_canon)
            pts, nrm, _, _ = model.arrays()
            H, _, _ = point_to_plane_hessian(pts, nrm)
            lam, vec = np.linalg.eigh(H)
            spectrum[0] = lam / max(lam[-1], 1e-18)
            degeneracy[0] = spectrum[0, 0]
            weak_axis[0] = vec[:3, 0] / max(np.linalg.norm(vec[:3, 0]), 1e-12)
            if degenerate_directions(spectrum[0], config.degeneracy_threshold, config.isolation_threshold).any():
                flags[0] |= FLAG_DEGENERATE
        if on_frame:
            on_frame(f)
    if first is not None and accepted[0]:
        # Frame 0 seeded the model at its PGO pose; now that the model is complete, align it too.
        sub, to_canon_init = first
        reg = _register(_cloud(sub), model.target(), to_canon_init, config)
        rot, trans = _step(np.asarray(reg.transformation), to_canon_init)
        fitness[0], rmse[0] = reg.fitness, reg.inlier_rmse
        if (reg.fitness >= config.min_fitness and reg.inlier_rmse <= config.max_rmse_m
                and rot <= config.max_step_deg and trans <= config.max_step_m
                and not flags[0] & FLAG_DEGENERATE):
            out[0] = np.linalg.inv(np.asarray(reg.transformation))
    cloud = model.finalise()
    offset = np.zeros(3)
    if config.recentre and accepted.any():
        anchor = init_poses[:, :3, 3] if anchor_translations is None else np.asarray(anchor_translations)
        R = out[accepted, :3, :3]
        per_frame = np.einsum("nji,nj->ni", R, anchor[accepted] - out[accepted, :3, 3])  # R^T (t_abs - t)
        offset = np.median(per_frame, axis=0)
        out[:, :3, 3] += np.einsum("nij,j->ni", out[:, :3, :3], offset)
        cloud.points = cloud.points - offset
    return IcpResult(out, fitness, rmse, degeneracy, weak_axis, flags, cloud, offset,
                     time.perf_counter() - started, spectrum)
