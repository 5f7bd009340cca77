"""Inputs of the HOPG job: frames and cameras at the job's resolution, the object's poses and
canonical cloud, the hands' initial parameters, and the collision reference mesh.

Two sources:

* :func:`inputs_from_run`: the production path, the tracking stage's ``track/`` (refined object
  poses, canonical points/normals/colours, TSDF mesh) and HOST's ``host/`` hand parameters of
  the same asset run;
* :func:`inputs_from_gt_noise`: a synthetic capture's ground truth perturbed by a
  :class:`GtNoise` (object 3 deg / 5 mm, hand joints 10 deg, hand translation 5 mm by default),
  the starting point the acceptance figures are defined from. The canonical cloud is the GT
  surface sampled to points, coloured by projecting it into the images with the perturbed poses
  (what tracking's fusion would give).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import cv2
import numpy as np
import trimesh
import zarr
from scipy.spatial import cKDTree

from models.hopg.hands import SIDES, HandParameters
from models.hopg.scene import DISPLAY_GAMMA
from storage.capture_store import Capture
from tasks.fusion import voxel_average
from tasks.gt_predictions import perturb_hand, random_rotation_vectors


class HopgInputError(ValueError):
    """The job's inputs are missing or unusable; the message names the capture/run and the problem."""


@dataclass
class HopgInputs:
    """Everything the fit needs, as arrays (shapes in the field comments)."""

    images: np.ndarray  # [F, V, H, W, 3] uint8 display RGB, undistorted, at the job's size
    K: np.ndarray  # [V, 3, 3] pinhole intrinsics of ``images``
    world_to_cam: np.ndarray  # [V, 4, 4]
    object_poses: np.ndarray  # [F, 4, 4] initial object_to_world
    points: np.ndarray  # [N, 3] canonical
    normals: np.ndarray  # [N, 3]
    colours: np.ndarray  # [N, 3] linear in [0, 1]
    hands: dict[str, HandParameters] = field(default_factory=dict)
    hand_present: dict[str, np.ndarray] = field(default_factory=dict)  # side -> [F] bool
    object_mesh: tuple[np.ndarray, np.ndarray] | None = None  # canonical closed mesh for collisions
    notes: list[str] = field(default_factory=list)  # what was left out and why
    source: str = ""
    source_attrs: dict = field(default_factory=dict)


@dataclass(frozen=True)
class GtNoise:
    """Perturbation of ground truth: per frame, independent random-axis rotations of the given
    angle and translations of the given length (a random direction)."""

    object_rotation_deg: float = 3.0
    object_translation_mm: float = 5.0
    joint_rotation_deg: float = 10.0
    """Each of the 15 finger joints."""
    hand_rotation_deg: float = 3.0
    """The global hand orientation."""
    hand_translation_mm: float = 5.0
    points: int = 3000
    """GT surface samples of the canonical cloud."""
    seed: int = 0

    def to_attrs(self) -> dict:
        return asdict(self)


def load_frames(capture: Capture, max_size: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All frames, undistorted and (if larger than ``max_size``) downscaled with area averaging.

    Returns (images [F, V, H, W, 3] u8, K [V, 3, 3], world_to_cam [V, 4, 4]).
    """
    cams = capture.cameras
    images = capture.chunk(0, capture.n_frames)
    K = np.array(cams.K, np.float64)
    for v in range(capture.n_views):
        if np.any(np.asarray(cams.dist[v]) != 0):
            for f in range(len(images)):
                images[f, v] = cv2.undistort(images[f, v], K[v], np.asarray(cams.dist[v], np.float64))
    H, W = images.shape[2:4]
    if max_size is not None and max(H, W) > max_size:
        scale = max_size / max(H, W)
        h, w = round(H * scale), round(W * scale)
        out = np.empty(images.shape[:2] + (h, w, 3), np.uint8)
        for f in range(images.shape[0]):
            for v in range(images.shape[1]):
                out[f, v] = cv2.resize(images[f, v], (w, h), interpolation=cv2.INTER_AREA)
        sx, sy = w / W, h / H
        K = K.copy()
        K[:, 0, :] *= sx
        K[:, 1, :] *= sy
        K[:, 0, 2] += 0.5 * sx - 0.5  # pixel centres at integers in both images
        K[:, 1, 2] += 0.5 * sy - 0.5
        images = out
    return images, K, np.array(cams.world_to_cam, np.float64)


def project_colours(points: np.ndarray, normals: np.ndarray, poses: np.ndarray, images: np.ndarray, K: np.ndarray,
                    world_to_cam: np.ndarray, views: list[int], depth: np.ndarray | None = None,
                    depth_tolerance_m: float = 0.01) -> np.ndarray:
    """Mean linear colour of each canonical point over the frames and views that see it.

    A point counts in a view when its normal faces the camera and, if ``depth`` [F, V, H, W] is
    given, its depth agrees with the map (occlusion by hands). Unseen points get mid-grey.
    """
    linear = (images.astype(np.float64) / 255.0) ** DISPLAY_GAMMA
    H, W = images.shape[2:4]
    acc, count = np.zeros((len(points), 3)), np.zeros(len(points))
    for f in range(len(poses)):
        world = points @ poses[f, :3, :3].T + poses[f, :3, 3]
        n_world = normals @ poses[f, :3, :3].T
        for v in views:
            R, t = world_to_cam[v, :3, :3], world_to_cam[v, :3, 3]
            centre = -R.T @ t
            cam = world @ R.T + t
            uvw = cam @ K[v].T
            uv = uvw[:, :2] / np.maximum(uvw[:, 2:], 1e-9)
            u, w_ = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
            ok = (((centre - world) * n_world).sum(1) > 0) & (cam[:, 2] > 0) & (u >= 0) & (u < W) & (w_ >= 0) & (w_ < H)
            if depth is not None:
                ok[ok] &= np.abs(depth[f, v, w_[ok], u[ok]] - cam[ok, 2]) < depth_tolerance_m
            acc[ok] += linear[f, v, w_[ok], u[ok]]
            count[ok] += 1
    return np.where(count[:, None] > 0, acc / np.maximum(count, 1)[:, None], 0.5)


def gt_hands(capture: Capture) -> tuple[dict[str, HandParameters], dict[str, np.ndarray]]:
    """Ground-truth hand parameters and presence per side present in any frame."""
    g = capture.group["gt"]["hands"]
    betas, pose, trans, present = (np.asarray(g[k][:]) for k in ("betas", "pose", "trans", "present"))
    hands, shown = {}, {}
    for h, side in enumerate(SIDES):
        if present[:, h].any():
            hands[side] = HandParameters(pose[:, h].astype(np.float64), trans[:, h].astype(np.float64),
                                         betas[h].astype(np.float64))
            shown[side] = present[:, h].astype(bool)
    return hands, shown


def inputs_from_gt_noise(capture: Capture, noise: GtNoise = GtNoise(), max_size: int | None = None,
                         train_views: list[int] | None = None) -> HopgInputs:
    """GT-perturbed inputs of a synthetic capture (module docstring)."""
    if not capture.has_ground_truth or "object_to_world" not in capture.group["gt"]:
        raise HopgInputError(f"capture {capture.capture_id!r}: from-GT inputs need gt/ (a synthetic capture)")
    rng = np.random.default_rng(noise.seed)
    gt = capture.group["gt"]
    poses = np.asarray(gt["object_to_world"][:], np.float64)
    F = len(poses)
    init = poses.copy()
    rot = random_rotation_vectors(rng, (F,), noise.object_rotation_deg)
    direction = rng.normal(size=(F, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    for f in range(F):
        init[f, :3, :3] = poses[f, :3, :3] @ cv2.Rodrigues(rot[f])[0]
        init[f, :3, 3] += noise.object_translation_mm / 1000 * direction[f]
    mesh = trimesh.Trimesh(np.asarray(gt["object_mesh/vertices"][:]), np.asarray(gt["object_mesh/faces"][:]), process=False)
    points, face = trimesh.sample.sample_surface_even(mesh, noise.points, seed=noise.seed)
    normals = mesh.face_normals[face]
    images, K, w2c = load_frames(capture, max_size)
    views = list(range(capture.n_views)) if train_views is None else list(train_views)
    depth = None
    if images.shape[2] == capture.height and "depth" in gt:
        depth = capture.ground_truth_block("depth", 0, F)
    colours = project_colours(points, normals, init, images, K, w2c, views, depth)
    hands, present = gt_hands(capture)
    perturbed = {}
    for side, (pose, trans, betas) in hands.items():
        pose, trans = perturb_hand(pose, trans, rng, noise.joint_rotation_deg, noise.hand_rotation_deg,
                                   noise.hand_translation_mm / 1000)
        perturbed[side] = HandParameters(pose, trans, betas)
    return HopgInputs(images, K, w2c, init, np.asarray(points), np.asarray(normals), colours, perturbed, present,
                      (np.asarray(mesh.vertices), np.asarray(mesh.faces)), [], "gt_noise", {"noise": noise.to_attrs()})


def thin_cloud(points: np.ndarray, normals: np.ndarray, colours: np.ndarray,
               max_points: int | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """At most ``max_points`` voxel averages of a surface cloud (points, unit normals, colours [N, 3]):
    the voxel starts where a surface sample count falls to the target (spacing x sqrt(N / max)) and
    grows by 10 % until it does. Clouds within the limit come back as they are."""
    if max_points is None or len(points) <= max_points:
        return points, normals, colours
    spacing = float(np.median(cKDTree(points).query(points, k=2)[0][:, 1]))
    voxel = max(spacing, 1e-6) * np.sqrt(len(points) / max_points)
    while True:
        thin, thin_normals, thin_colours = voxel_average(points, voxel, normals, colours)
        if len(thin) <= max_points:
            break
        voxel *= 1.1
    thin_normals /= np.maximum(np.linalg.norm(thin_normals, axis=1, keepdims=True), 1e-12)
    return thin, thin_normals, thin_colours


def inputs_from_run(capture: Capture, track: zarr.Group, host: zarr.Group | None, where: str,
                    max_size: int | None = None, min_visible: float = 0.0,
                    max_points: int | None = None) -> HopgInputs:
    """Inputs from the tracking stage's ``track/`` and HOST's ``host/`` (``where`` names them in errors).

    A hand is present in a frame when HOST saw it in more than ``min_visible`` of the views. The
    canonical cloud is thinned to ``max_points`` (``thin_cloud``) when it has more.
    The TSDF mesh is the collision reference when it is closed; otherwise collisions are off and
    ``notes`` says why.
    """
    for name in ("object_to_world", "canonical/points", "canonical/normals", "canonical/colours"):
        if name not in track:
            raise HopgInputError(f"{where}: track/ has no {name!r}")
    poses = np.asarray(track["object_to_world"][:], np.float64)
    if len(poses) != capture.n_frames:
        raise HopgInputError(f"{where}: track/ has {len(poses)} poses, the capture {capture.n_frames} frames")
    points = np.asarray(track["canonical/points"][:], np.float64)
    if len(points) < 10:
        raise HopgInputError(f"{where}: the canonical cloud has {len(points)} points; HOPG needs the object "
                             "(did ICP reject every frame?)")
    if not np.isfinite(poses).all():
        raise HopgInputError(f"{where}: track/object_to_world has non-finite poses")
    images, K, w2c = load_frames(capture, max_size)
    notes: list[str] = []
    mesh = None
    if "mesh" in track and track["mesh/faces"].shape[0]:
        v, f = np.asarray(track["mesh/vertices"][:]), np.asarray(track["mesh/faces"][:])
        if trimesh.Trimesh(v, f, process=False).is_watertight:
            mesh = (v, f)
        else:
            notes.append("collision off: the tracking TSDF mesh is not closed")
    else:
        notes.append("collision off: the tracking stage produced no mesh")
    hands: dict[str, HandParameters] = {}
    present: dict[str, np.ndarray] = {}
    if host is None:
        notes.append("no hands: no host/ outputs")
    else:
        try:
            betas, pose, trans, visible = (np.asarray(host[k][:], np.float64)
                                           for k in ("hand_betas", "hand_pose", "hand_trans", "hand_visible"))
        except KeyError as exc:
            raise HopgInputError(f"{where}: host/ lacks hand outputs ({exc})") from exc
        for h, side in enumerate(SIDES):
            shown = visible[:, h] > min_visible
            if shown.any():
                hands[side] = HandParameters(pose[:, h], trans[:, h], betas[shown, h].mean(0))
                present[side] = shown
    points, normals, colours = thin_cloud(points, np.asarray(track["canonical/normals"][:], np.float64),
                                          np.clip(np.asarray(track["canonical/colours"][:], np.float64), 0, 1), max_points)
    return HopgInputs(images, K, w2c, poses, points, normals, colours ** DISPLAY_GAMMA, hands, present, mesh, notes,
                      "track", {})


__all__ = ["HopgInputs", "HopgInputError", "GtNoise", "load_frames", "project_colours", "gt_hands",
           "inputs_from_gt_noise", "inputs_from_run", "thin_cloud"]
