"""The calibrated camera rig: one typed container every stage shares, and its sanity checks.

Conventions (ARCHITECTURE.md): OpenCV cameras, ``world_to_cam`` 4x4 (R|t), ``K`` 3x3 in
pixels, distortion as OpenCV's 5-vector (k1, k2, p1, p2, k3), metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

ROTATION_TOLERANCE = 1e-6


def pixel_rays(K: np.ndarray, dist: np.ndarray, width: int, height: int) -> np.ndarray:
    """Rays (x, y, 1) in the camera frame through every pixel centre, row-major: [H*W, 3].

    Distortion is undone (OpenCV's iterative undistortPoints), so depth d along a ray gives the
    camera point d * ray and renderers can cast through the true pixel centres.
    """
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    pix = np.stack([u.ravel(), v.ravel()], axis=1)
    rays = np.ones((len(pix), 3))
    if np.any(np.asarray(dist) != 0):
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10)
        rays[:, :2] = cv2.undistortPoints(pix[:, None], K, np.asarray(dist, np.float64), criteria=criteria)[:, 0]
    else:
        Kinv = np.linalg.inv(K)
        rays[:, :2] = pix @ Kinv[:2, :2].T + Kinv[:2, 2]
    return rays


class CalibrationError(ValueError):
    """A calibration that cannot be used; the message names the file and the camera."""


def check_fps(fps: float, source: str) -> float:
    """``fps`` if it is a positive finite frame rate, else CalibrationError naming ``source``.

    A negative, zero or non-finite rate would become a capture whose timeline means nothing."""
    if not math.isfinite(fps) or fps <= 0:
        raise CalibrationError(f"{source}: fps is {fps:g}; a frame rate must be a positive finite number")
    return fps


@dataclass
class CameraRig:
    """V calibrated cameras.

    names: [V] camera names (unique); K: [V, 3, 3]; dist: [V, 5]; world_to_cam: [V, 4, 4];
    width, height: [V] image size in pixels (0 = not in the calibration file; ingest fills
    it from the images).
    """

    names: list[str]
    K: np.ndarray
    dist: np.ndarray
    world_to_cam: np.ndarray
    width: np.ndarray
    height: np.ndarray
    fps: float | None = None
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.K = np.asarray(self.K, dtype=np.float64).reshape(-1, 3, 3)
        self.dist = np.asarray(self.dist, dtype=np.float64).reshape(len(self.K), -1)
        self.world_to_cam = np.asarray(self.world_to_cam, dtype=np.float64).reshape(-1, 4, 4)
        self.width = np.asarray(self.width, dtype=np.int64).reshape(-1)
        self.height = np.asarray(self.height, dtype=np.int64).reshape(-1)
        if self.dist.shape[1] < 5:  # k1 k2 p1 p2 -> k1 k2 p1 p2 k3=0
            self.dist = np.pad(self.dist, ((0, 0), (0, 5 - self.dist.shape[1])))
        n = len(self.names)
        for label, arr in (("K", self.K), ("dist", self.dist), ("world_to_cam", self.world_to_cam),
                           ("width", self.width), ("height", self.height)):
            if len(arr) != n:
                raise CalibrationError(f"{label} has {len(arr)} entries for {n} camera names")

    def __len__(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        return self.names.index(name)

    def subset(self, names: list[str]) -> "CameraRig":
        """The same rig restricted to (and ordered as) ``names``."""
        idx = [self.index(n) for n in names]
        return CameraRig([self.names[i] for i in idx], self.K[idx], self.dist[idx],
                         self.world_to_cam[idx], self.width[idx], self.height[idx], self.fps,
                         dict(self.extra))

    @property
    def centers(self) -> np.ndarray:
        """Camera centres in world: [V, 3] (C = -R^T t)."""
        R = self.world_to_cam[:, :3, :3]
        t = self.world_to_cam[:, :3, 3]
        return -np.einsum("vji,vj->vi", R, t)

    @property
    def viewing_directions(self) -> np.ndarray:
        """Optical axes (camera +z) in world: [V, 3]."""
        return self.world_to_cam[:, 2, :3].copy()

    def validate(self, source: str) -> None:
        """Refuse non-finite or non-rigid extrinsics, bad K, bad distortion, bad sizes, a bad fps."""
        if self.fps is not None:
            check_fps(self.fps, source)
        if len(set(self.names)) != len(self.names):
            dupes = sorted({n for n in self.names if self.names.count(n) > 1})
            raise CalibrationError(f"{source}: duplicate camera names {dupes}")
        for i, name in enumerate(self.names):
            K, T, d = self.K[i], self.world_to_cam[i], self.dist[i]
            where = f"{source}: camera {name!r}"
            if not np.all(np.isfinite(K)):
                raise CalibrationError(f"{where}: K has non-finite entries")
            if K[0, 0] <= 0 or K[1, 1] <= 0:
                raise CalibrationError(
                    f"{where}: K has non-positive focal length (fx={K[0, 0]:g}, fy={K[1, 1]:g})")
            if not np.allclose(K[2], [0.0, 0.0, 1.0]) or K[1, 0] != 0:
                raise CalibrationError(f"{where}: K is not an upper-triangular pinhole matrix: {K.tolist()}")
            if not np.all(np.isfinite(d)):
                raise CalibrationError(f"{where}: distortion has non-finite entries")
            if d.shape[0] > 5 and np.any(d[5:] != 0):
                raise CalibrationError(
                    f"{where}: {d.shape[0]}-term distortion; only OpenCV's 5-term model is supported")
            if not np.all(np.isfinite(T)):
                raise CalibrationError(f"{where}: world_to_cam has non-finite entries")
            if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0]):
                raise CalibrationError(f"{where}: world_to_cam last row is {T[3].tolist()}, not [0, 0, 0, 1]")
            R = T[:3, :3]
            ortho = np.abs(R.T @ R - np.eye(3)).max()
            det = np.linalg.det(R)
            if ortho > ROTATION_TOLERANCE or abs(det - 1.0) > ROTATION_TOLERANCE:
                raise CalibrationError(
                    f"{where}: world_to_cam is not rigid (|R^T R - I| = {ortho:.2e}, det R = {det:.6f})")
            if self.width[i] < 0 or self.height[i] < 0:
                raise CalibrationError(f"{where}: image size {self.width[i]}x{self.height[i]} is negative")
        self.dist = self.dist[:, :5]

    def layout(self) -> dict[str, float | str]:
        """A human summary of the rig geometry: ring radius, heights, coverage, aim.

        Radius, heights and angular gaps are measured about the rig's axis: the vertical line
        (see "up" below) through the point all optical axes pass closest to.
        """
        c = self.centers
        if len(c) < 3:
            return {"kind": f"{len(c)} camera(s)", "baseline_m": float(np.linalg.norm(c[-1] - c[0]))}
        # How far each optical axis misses the point closest to all axes (the rig's focus).
        dirs = self.viewing_directions
        A = np.zeros((3, 3))
        rhs = np.zeros(3)
        for ci, di in zip(c, dirs):
            P = np.eye(3) - np.outer(di, di)
            A += P
            rhs += P @ ci
        focus = np.linalg.lstsq(A, rhs, rcond=None)[0]
        to_focus = focus - c
        to_focus /= np.linalg.norm(to_focus, axis=1, keepdims=True)
        aim_err = np.degrees(np.arccos(np.clip(np.sum(to_focus * dirs, axis=1), -1, 1)))
        # Ring axis: upright cameras have horizontal x axes, so "up" is the direction
        # orthogonal to all of them (sign: the cameras' mean -y); a plane fit through centres
        # at alternating heights would tilt it.
        _, sv, vt = np.linalg.svd(self.world_to_cam[:, 0, :3])
        up = vt[2] if sv[2] < 0.2 * np.sqrt(len(c)) else np.linalg.svd(c - c.mean(axis=0))[2][2]
        up = up if up @ -self.world_to_cam[:, 1, :3].mean(axis=0) >= 0 else -up
        rel = c - focus
        heights = rel @ up
        radial = rel - np.outer(heights, up)
        radius = np.linalg.norm(radial, axis=1)
        a = radial[np.argmax(radius)] / radius.max()
        b = np.cross(up, a)
        angles = np.sort(np.arctan2(radial @ b, radial @ a))
        gaps = np.degrees(np.diff(np.concatenate([angles, angles[:1] + 2 * np.pi])))
        return {
            "kind": "ring" if gaps.max() <= 120.0 else "arc",
            "coverage_deg": float(360.0 - gaps.max()),
            "max_gap_deg": float(gaps.max()),
            "ring_radius_m": float(radius.mean()),
            "ring_radius_spread_m": float(radius.max() - radius.min()),
            "height_spread_m": float(heights.max() - heights.min()),
            "focus_point_m": [float(x) for x in focus],
            "max_aim_error_deg": float(aim_err.max()),
        }
