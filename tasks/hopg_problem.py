"""A rigid HOPG fitting problem made from a synthetic capture, for tests and benchmarks.

GT canonical surface sampled to points (no colour prior) and GT poses perturbed by 3 deg / 5 mm:
the starting point the issue's object-only acceptance figures are defined from.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import trimesh

from models.hopg.rigid import so3_exp
from storage.capture_store import CaptureStore
from tasks.synth.capture import SynthConfig, write_synthetic_capture

HELD_OUT = [0, 5, 10, 15]


@dataclass
class Problem:
    images: np.ndarray  # [F, V, H, W, 3] uint8
    K: np.ndarray
    world_to_cam: np.ndarray
    gt_poses: np.ndarray
    init_poses: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    colours: np.ndarray
    albedo: np.ndarray  # [F, V, H, W, 3] linear in [0, 1]
    object_mask: np.ndarray  # [F, V, H, W] bool
    roughness: float  # the object's GT material, for the reports
    specular: float


def build_problem(root: Path, size: int, frames: int, n_points: int, seed: int = 17,
                  max_rotation_speed_deg: float = 600.0) -> Problem:
    """Synthetic capture (box, checker, no hands; seed 17 = strong specular) + perturbed poses.

    The fast rotation (600 deg/s peak at 30 fps, ~20 deg per frame) shows each face under
    several light directions within one 5-frame batch.
    """
    cap = write_synthetic_capture(CaptureStore(root), SynthConfig(views=21, frames=frames, size=size, hands=0,
                                  object="box", texture="checker", seed=seed,
                                  max_rotation_speed_deg=max_rotation_speed_deg), "cap", overwrite=True)
    gt = cap.group["gt"]
    poses = np.asarray(gt["object_to_world"][:])
    mesh = trimesh.Trimesh(np.asarray(gt["object_mesh/vertices"][:]), np.asarray(gt["object_mesh/faces"][:]))
    points, face = trimesh.sample.sample_surface_even(mesh, n_points, seed=0)
    normals = mesh.face_normals[face]
    rng = np.random.default_rng(seed)
    init = poses.copy()
    for f in range(frames):
        axis, direction = rng.normal(size=3), rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        direction /= np.linalg.norm(direction)
        init[f, :3, :3] = poses[f, :3, :3] @ so3_exp(torch.tensor(axis * np.radians(3.0))).numpy()
        init[f, :3, 3] += 0.005 * direction
    images = cap.chunk(0, frames)
    cams = cap.cameras
    colours = np.full((n_points, 3), 0.5)  # no colour prior: both models learn colour from the images
    return Problem(images, cams.K, cams.world_to_cam, poses, init, points, normals, colours,
                   cap.ground_truth_block("albedo", 0, frames) / 255.0,
                   cap.ground_truth_block("masks", 0, frames) == 3, float(gt.attrs["object_roughness"]),
                   float(gt.attrs["object_specular"]))
