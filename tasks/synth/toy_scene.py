"""A small rendered scene: a checkered box tumbling in front of a rig.

It is drawn with exact pinhole projection (OpenCV ``projectPoints``, distortion included),
back-face culling and painter's ordering, so every camera sees the same consistent 3D motion.
It renders in milliseconds, so ingest tests and the ingest benchmark use it as footage; the
synthetic world with hands (tasks/synth/capture.py) is what the demo and accuracy tests use.
"""

from __future__ import annotations

from typing import Iterator

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from storage.cameras import CameraRig

CELLS = 4  # checker cells per box face edge
FACE_COLOURS = np.array([[220, 60, 50], [60, 180, 75], [50, 90, 220], [240, 200, 40],
                         [200, 80, 200], [40, 200, 210]], dtype=np.float64)
# Each face: origin corner and two edge directions of the unit cube [-1, 1]^3.
FACES = [((1, -1, -1), (0, 2, 0), (0, 0, 2)), ((-1, -1, -1), (0, 0, 2), (0, 2, 0)),
         ((-1, 1, -1), (0, 0, 2), (2, 0, 0)), ((-1, -1, -1), (2, 0, 0), (0, 0, 2)),
         ((-1, -1, 1), (2, 0, 0), (0, 2, 0)), ((-1, -1, -1), (0, 2, 0), (2, 0, 0))]


def box_pose(frame: int, fps: float, seed: int = 0) -> np.ndarray:
    """object_to_world [4, 4]: a tumble at ~90 deg/s and a slow 3 cm orbit."""
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    t = frame / fps
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(axis * np.radians(90.0) * t).as_matrix()
    T[:3, 3] = 0.03 * np.array([np.cos(t), np.sin(t), 0.3 * np.sin(2 * t)])
    return T


def _face_cells(half_size: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Quads [6*C*C, 4, 3] in the object frame, their outward normals and colours."""
    quads, normals, colours = [], [], []
    for f, (origin, du, dv) in enumerate(FACES):
        o, du, dv = (np.array(a, dtype=np.float64) for a in (origin, du, dv))
        n = np.cross(du, dv)
        n /= np.linalg.norm(n)
        for i in range(CELLS):
            for j in range(CELLS):
                a = o + du * i / CELLS + dv * j / CELLS
                quad = [a, a + du / CELLS, a + du / CELLS + dv / CELLS, a + dv / CELLS]
                quads.append(np.array(quad) * half_size)
                normals.append(n)
                colours.append(FACE_COLOURS[f] * (1.0 if (i + j) % 2 == 0 else 0.55))
    return np.array(quads), np.array(normals), np.array(colours)


def render_box_frames(rig: CameraRig, n_frames: int, half_size: float = 0.05,
                      seed: int = 0) -> Iterator[np.ndarray]:
    """Yield frames [V, H, W, 3] uint8 RGB of the tumbling box seen by every camera of ``rig``."""
    quads, normals, colours = _face_cells(half_size)
    light = np.array([0.3, -0.4, 0.85])
    light /= np.linalg.norm(light)
    fps = rig.fps or 30.0
    for frame in range(n_frames):
        pose = box_pose(frame, fps, seed)
        world = quads @ pose[:3, :3].T + pose[:3, 3]
        world_n = normals @ pose[:3, :3].T
        shade = 0.35 + 0.65 * np.clip(world_n @ light, 0.0, 1.0)
        images = []
        for v in range(len(rig)):
            W, H = int(rig.width[v]), int(rig.height[v])
            yy = np.linspace(0.0, 1.0, H)[:, None, None]
            image = (np.array([70.0, 80.0, 95.0]) * (1 - yy) + np.array([25.0, 25.0, 30.0]) * yy)
            image = np.ascontiguousarray(np.broadcast_to(image, (H, W, 3)).astype(np.uint8))
            T = rig.world_to_cam[v]
            centre = -T[:3, :3].T @ T[:3, 3]
            cam_pts = world @ T[:3, :3].T + T[:3, 3]
            facing = np.einsum("ij,ij->i", world_n, centre - world.mean(axis=1)) > 0
            order = np.argsort(-cam_pts[:, :, 2].mean(axis=1))
            rvec = cv2.Rodrigues(T[:3, :3])[0]
            px, _ = cv2.projectPoints(world.reshape(-1, 3), rvec, T[:3, 3], rig.K[v], rig.dist[v])
            px = (px.reshape(-1, 4, 2) * 16).round().astype(np.int32)  # 4 bits of sub-pixel
            for q in order:
                if facing[q] and np.all(cam_pts[q, :, 2] > 1e-3):
                    colour = np.clip(colours[q] * shade[q], 0, 255)
                    cv2.fillConvexPoly(image, px[q], colour.tolist(), lineType=cv2.LINE_AA, shift=4)
            images.append(image)
        yield np.stack(images)
