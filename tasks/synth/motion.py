"""Smooth random 6-DoF object trajectories, with a controllable peak rotation speed."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def smooth_signal(rng: np.random.Generator, n_frames: int, fps: float, dims: int,
                  freq_range: tuple[float, float] = (0.15, 0.8), terms: int = 3) -> np.ndarray:
    """Sum of a few random low-frequency sinusoids per dimension: [n_frames, dims], zero mean."""
    t = np.arange(n_frames) / fps
    out = np.zeros((n_frames, dims))
    for d in range(dims):
        for _ in range(terms):
            f = rng.uniform(*freq_range)
            out[:, d] += rng.uniform(0.5, 1.0) * np.sin(2 * np.pi * f * t + rng.uniform(0, 2 * np.pi))
    return out


def object_trajectory(n_frames: int, fps: float, seed: int, max_rotation_speed_deg: float = 150.0,
                      translation_amplitude_m: float = 0.04,
                      centre: np.ndarray = np.zeros(3)) -> np.ndarray:
    """object_to_world [n_frames, 4, 4]: rotation integrated from a smooth angular velocity.

    The angular velocity is rescaled so its peak magnitude is ``max_rotation_speed_deg`` per
    second (the paper's fast interactions reach ~180 deg/s), so the hardest frames of every
    sequence are as fast as asked.
    """
    rng = np.random.default_rng(seed)
    omega = smooth_signal(rng, n_frames, fps, 3) + rng.normal(scale=0.3, size=3)
    peak = np.max(np.linalg.norm(omega, axis=1))
    omega *= np.radians(max_rotation_speed_deg) / max(peak, 1e-9)
    poses = np.tile(np.eye(4), (n_frames, 1, 1))
    R = Rotation.random(random_state=rng.integers(1 << 31))
    trans = smooth_signal(rng, n_frames, fps, 3, freq_range=(0.1, 0.5), terms=2)
    trans *= translation_amplitude_m / max(np.abs(trans).max(), 1e-9)
    for f in range(n_frames):
        poses[f, :3, :3] = R.as_matrix()
        poses[f, :3, 3] = centre + trans[f]
        R = Rotation.from_rotvec(omega[f] / fps) * R  # world-frame angular velocity
    return poses


def rotation_speed_deg(poses: np.ndarray, fps: float) -> np.ndarray:
    """Per-step rotation speed [n_frames - 1] in degrees per second."""
    rel = Rotation.from_matrix(poses[1:, :3, :3]) * Rotation.from_matrix(poses[:-1, :3, :3]).inv()
    return np.degrees(np.linalg.norm(rel.as_rotvec(), axis=1)) * fps
