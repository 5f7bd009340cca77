"""Object motion from the point maps themselves: consecutive frames registered, as PGO's window rotations.

HOST's object pose head is trained for the relative rotation within a window, but on objects it
has not seen it sits at the identity baseline (benchmarks/host_eval.py: 9.7 deg median against the
identity's 9.7), so PGO chained no motion and ICP had to find every frame's turn alone. The
rig's measured depth (tasks/host_stereo.py) knows better: the object's points of frame f + 1,
registered onto those of frame f (robust point-to-plane ICP in world coordinates, from the identity:
a hand-held object moves a few millimetres between frames at 30 fps), give the world-frame motion
M_f = R_{f+1} R_f^T directly. Chained over a window they replace HOST's R_{s->s+k} wherever every
link registered well (fitness, RMSE, a Hessian without an unconstrained direction); a window with a
weak link keeps HOST's rotations, so a symmetric object's spin is still what HOST says.
Translations stay HOST's (they are absolute; ICP refines them against the fused model).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from tasks.fusion import voxel_average
from tasks.icp import (IcpConfig, _cloud, _register, _step, camera_rays, degenerate_directions,
                       point_to_plane_hessian, unproject)
from tasks.tracking_types import ObservationSource, WindowPredictions


@dataclass(frozen=True)
class RegistrationConfig:
    min_points: int = 150
    """Frames with fewer object points are not registered (too little to fix six degrees of freedom)."""
    min_fitness: float = 0.7
    max_rmse_m: float = 0.004
    max_step_deg: float = 30.0
    """A registration turning more than this within a window is taken for an error."""
    degeneracy_threshold: float = 0.02
    """Hessian eigenvalue ratio below which a direction counts as unconstrained (with the ICP's
    isolation test): a registration along such a direction (a symmetric object's spin) is not used."""
    host_weight: float = 0.05
    """Weight left to HOST's rotation of a window frame that did not register, in a window where others did."""


@dataclass
class RegistrationReport:
    """registered [W, F]: window entries whose rotation comes from registration; link_fitness,
    link_rmse [N-1]: consecutive-frame registrations (NaN where a frame had too few points)."""

    registered: np.ndarray
    link_fitness: np.ndarray
    link_rmse: np.ndarray

    def summary(self) -> dict[str, float]:
        return {"registered_share": float(self.registered[:, 1:].mean()) if self.registered.shape[1] > 1 else 0.0,
                "link_fitness_median": float(np.nanmedian(self.link_fitness)) if np.isfinite(self.link_fitness).any()
                else float("nan")}


def _frame_cloud(source: ObservationSource, f: int, rays: np.ndarray, icp: IcpConfig,
                 config: RegistrationConfig) -> o3d.geometry.PointCloud | None:
    frame = unproject(source.frame(f), source.cameras, rays, icp)
    if len(frame.points) < config.min_points:
        return None
    points, normals = voxel_average(frame.points, icp.source_voxel_m, frame.normals)
    cloud = _cloud(points)
    cloud.normals = o3d.utility.Vector3dVector(normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12))
    return cloud


def _motion(moving: o3d.geometry.PointCloud, fixed: o3d.geometry.PointCloud, init_motion: np.ndarray,
            icp: IcpConfig, config: RegistrationConfig) -> tuple[np.ndarray, bool, float, float]:
    """World-frame motion fixed -> moving (moving = M fixed), whether it registered well, fitness, RMSE."""
    reg = _register(moving, fixed, np.linalg.inv(init_motion), icp)  # maps moving's points onto fixed's
    motion = np.linalg.inv(np.asarray(reg.transformation))
    corr = np.asarray(reg.correspondence_set)
    angle, _ = _step(motion, np.eye(4))
    well = (reg.fitness >= config.min_fitness and reg.inlier_rmse <= config.max_rmse_m
            and angle <= config.max_step_deg and len(corr) >= 6)
    if well:
        H, _, _ = point_to_plane_hessian(np.asarray(fixed.points)[corr[:, 1]], np.asarray(fixed.normals)[corr[:, 1]])
        lam = np.linalg.eigvalsh(H)
        well = not degenerate_directions(lam / max(lam[-1], 1e-18), config.degeneracy_threshold,
                                         icp.isolation_threshold).any()
    return motion, well, reg.fitness, reg.inlier_rmse


def register_windows(windows: WindowPredictions, source: ObservationSource, icp: IcpConfig = IcpConfig(),
                     config: RegistrationConfig = RegistrationConfig()) -> tuple[WindowPredictions, RegistrationReport]:
    """Each window's frames registered onto its first (from the chained consecutive motions), as
    its rotations R_{s->s+k}; entries that do not register keep HOST's at ``host_weight``."""
    N, W, F = source.n_frames, windows.n_windows, windows.window_size
    rays = camera_rays(source.cameras)
    clouds = [_frame_cloud(source, f, rays, icp, config) for f in range(N)]
    link = np.tile(np.eye(4), (max(N - 1, 1), 1, 1))
    have_link = np.zeros(max(N - 1, 1), bool)
    link_fitness, link_rmse = np.full(max(N - 1, 1), np.nan), np.full(max(N - 1, 1), np.nan)
    for f in range(1, N):
        if clouds[f] is not None and clouds[f - 1] is not None:
            link[f - 1], _, link_fitness[f - 1], link_rmse[f - 1] = _motion(clouds[f], clouds[f - 1], np.eye(4), icp, config)
            have_link[f - 1] = link_fitness[f - 1] >= config.min_fitness
    rotations = windows.rotations.copy()
    conf = np.ones((W, F)) if windows.rotation_conf is None else windows.rotation_conf.copy()
    registered = np.zeros((W, F), bool)
    for w, s in enumerate(windows.window_starts):
        if clouds[s] is None:
            continue
        chain = np.eye(4)
        for k in range(1, F):
            f = s + k
            if not have_link[f - 1]:
                break  # no starting guess past a gap
            chain = link[f - 1] @ chain
            motion, well, _, _ = _motion(clouds[f], clouds[s], chain, icp, config)
            if well:
                rotations[w, k], registered[w, k] = motion[:3, :3], True
                chain = motion
        if registered[w].any():
            registered[w, 0] = True
            conf[w] = np.where(registered[w], conf[w], config.host_weight * conf[w])
    out = WindowPredictions(windows.window_starts, rotations, windows.translations, windows.n_frames,
                            conf, windows.translation_conf)
    return out, RegistrationReport(registered, link_fitness[:N - 1], link_rmse[:N - 1])


__all__ = ["RegistrationConfig", "RegistrationReport", "register_windows"]
