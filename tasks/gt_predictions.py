"""Stand-in HOST predictions made from a synthetic capture's ground truth, with settable noise,
and the ground-truth comparisons (rotation, translation, surface accuracy) tracking reports.

The noise model covers what makes the real back-end's job hard: per-prediction rotation noise,
a constant rotation bias per frame of window offset (drift that relative edges cannot see,
because every window agrees on it), translation noise, whole windows replaced by random
rotations (outliers), depth noise and missing depth pixels.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from storage.capture_store import Capture
from tasks.tracking_types import (ArrayObservations, DepthCameras, FrameObservation, TrackingInputError,
                                  WindowPredictions)

OBJECT_CLASS = 3


@dataclass(frozen=True)
class NoiseModel:
    """How GT-derived predictions are corrupted (0 everywhere = exact ground truth).

    rotation_noise_deg: RMS angle of isotropic random rotations E left-multiplying R_{w->f}, f > w;
    rotation_noise_per: "window" = one E per window, shared by its frames (a window misjudges its
    motion as a whole: the pairs inside it stay consistent), "prediction" = an independent E for
    every R_{w->f} (harder: consecutive pairs get the noise of two predictions);
    rotation_drift_deg_per_frame: a constant bias rotation (fixed random axis) of this angle per
    frame of offset f - w, applied to R_{w->f}; translation_noise_m: per-axis std of every t_f;
    outlier_fraction: share of windows whose rotations are replaced by uniform random rotations;
    depth_noise_m: per-pixel std of depth; depth_missing_fraction: share of object pixels with
    depth 0; depth_downscale: integer factor of the dense maps' resolution below the images;
    seed: all of the above are deterministic given it.
    """

    rotation_noise_deg: float = 2.0
    rotation_noise_per: str = "window"
    rotation_drift_deg_per_frame: float = 0.1
    translation_noise_m: float = 0.005
    outlier_fraction: float = 0.1
    depth_noise_m: float = 0.002
    depth_missing_fraction: float = 0.05
    depth_downscale: int = 1
    hand_joint_rotation_deg: float = 10.0
    hand_rotation_deg: float = 3.0
    hand_translation_m: float = 0.005
    seed: int = 0

    def to_attrs(self) -> dict:
        return asdict(self)

    @classmethod
    def exact(cls) -> "NoiseModel":
        return cls(rotation_noise_deg=0.0, rotation_drift_deg_per_frame=0.0, translation_noise_m=0.0,
                   outlier_fraction=0.0, depth_noise_m=0.0, depth_missing_fraction=0.0)


def random_rotation_vectors(rng: np.random.Generator, shape: tuple[int, ...], angle_deg: float) -> np.ndarray:
    """Rotation vectors [*shape, 3] of exactly ``angle_deg`` about uniformly random axes."""
    axis = rng.normal(size=shape + (3,))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    return axis * np.radians(angle_deg)


def compose_axis_angle(a: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """Axis-angle of R(a) @ R(delta), elementwise over [..., 3]."""
    R = Rotation.from_rotvec(a.reshape(-1, 3)) * Rotation.from_rotvec(delta.reshape(-1, 3))
    return R.as_rotvec().reshape(a.shape)


def perturb_hand(pose: np.ndarray, trans: np.ndarray, rng: np.random.Generator, joint_deg: float,
                 rotation_deg: float, translation_m: float) -> tuple[np.ndarray, np.ndarray]:
    """MANO-layout pose [F, 16, 3] and translation [F, 3] perturbed per frame (see NoiseModel)."""
    F = len(pose)
    pose = pose.copy()
    pose[:, 1:] = compose_axis_angle(pose[:, 1:], random_rotation_vectors(rng, (F, 15), joint_deg))
    pose[:, 0] = compose_axis_angle(pose[:, 0], random_rotation_vectors(rng, (F,), rotation_deg))
    d = rng.normal(size=(F, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return pose, trans + translation_m * d


def gt_hand_predictions(capture: Capture, noise: NoiseModel) -> dict[str, np.ndarray]:
    """Stand-in HOST hand outputs in host/'s layout (hand_betas [N, 2, 10], hand_pose [N, 2, 16, 3],
    hand_trans [N, 2, 3], hand_visible [N, 2]) from a synthetic capture's GT plus ``noise``.

    A hand counts as seen in every view of the frames it is present in."""
    g = capture.group["gt"]["hands"]
    betas, pose, trans, present = (np.asarray(g[k][:], np.float64) for k in ("betas", "pose", "trans", "present"))
    rng = np.random.default_rng(noise.seed + 7919)  # its own stream: the window noise stays as it was
    N = len(pose)
    out = {"hand_betas": np.repeat(betas[None], N, axis=0), "hand_pose": pose.copy(), "hand_trans": trans.copy(),
           "hand_visible": present.astype(np.float64)}
    for h in range(pose.shape[1]):
        out["hand_pose"][:, h], out["hand_trans"][:, h] = perturb_hand(
            pose[:, h], trans[:, h], rng, noise.hand_joint_rotation_deg, noise.hand_rotation_deg,
            noise.hand_translation_m)
    return {k: v.astype(np.float32) for k, v in out.items()}


def _random_rotations(rng: np.random.Generator, n: int, rms_deg: float) -> np.ndarray:
    """[n, 3, 3] isotropic random rotations whose angle has RMS ``rms_deg``."""
    vec = rng.normal(scale=np.radians(rms_deg) / np.sqrt(3.0), size=(n, 3))
    return Rotation.from_rotvec(vec).as_matrix()


def window_predictions_from_gt(object_to_world: np.ndarray, noise: NoiseModel, window_size: int = 5,
                               stride: int = 1) -> tuple[WindowPredictions, np.ndarray]:
    """Windows of ``window_size`` frames every ``stride`` frames from GT poses [N, 4, 4].

    Returns the predictions and [W] bool marking the windows made outliers (for evaluation only).
    """
    poses = np.asarray(object_to_world, np.float64)
    N, F = len(poses), int(window_size)
    if N < F:
        raise TrackingInputError(f"{N} frames are fewer than one window of {F}")
    starts = list(range(0, N - F + 1, stride))
    if starts[-1] != N - F:
        starts.append(N - F)  # the last frames must be in some window
    starts = np.asarray(starts)
    rng = np.random.default_rng(noise.seed)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    R, t = poses[:, :3, :3], poses[:, :3, 3]
    W = len(starts)
    rotations = np.zeros((W, F, 3, 3))
    translations = np.zeros((W, F, 3))
    # Outliers draw from their own stream: the same seed with and without them gives the same
    # noise on every other window, so their effect can be measured alone.
    out_rng = np.random.default_rng([noise.seed, 2])
    n_out = int(round(noise.outlier_fraction * W))
    outlier = np.zeros(W, bool)
    outlier[out_rng.permutation(W)[:n_out]] = True
    for i, w in enumerate(starts):
        frames = np.arange(w, w + F)
        rel = R[frames] @ R[w].T
        bias = Rotation.from_rotvec(np.outer(np.arange(F) * np.radians(noise.rotation_drift_deg_per_frame), axis))
        rel = bias.as_matrix() @ rel
        if noise.rotation_noise_per == "window":
            rel[1:] = _random_rotations(rng, 1, noise.rotation_noise_deg) @ rel[1:]
        elif noise.rotation_noise_per == "prediction":
            rel[1:] = _random_rotations(rng, F - 1, noise.rotation_noise_deg) @ rel[1:]
        else:
            raise ValueError(f"rotation_noise_per must be 'window' or 'prediction', got {noise.rotation_noise_per!r}")
        if outlier[i]:
            rel[1:] = Rotation.random(F - 1, random_state=out_rng.integers(1 << 31)).as_matrix()
        rotations[i] = rel
        translations[i] = t[frames] + rng.normal(scale=noise.translation_noise_m, size=(F, 3))
    return WindowPredictions(starts, rotations, translations, N), outlier


class GroundTruthObservations:
    """Dense observations from a synthetic capture's GT masks and depth, corrupted by ``noise``.

    Frames are made on demand (a frame's noise depends only on the seed and the frame index),
    block-averaged to 1 / depth_downscale resolution with K scaled accordingly.
    """

    def __init__(self, capture: Capture, noise: NoiseModel, with_colours: bool = True) -> None:
        if not capture.has_ground_truth:
            raise TrackingInputError(f"{capture.capture_id}: GT-noise predictions need a synthetic capture "
                                     "with gt/ (this one has none)")
        self.capture, self.noise, self.with_colours = capture, noise, with_colours
        s = int(noise.depth_downscale)
        if s < 1 or capture.height % s or capture.width % s:
            raise TrackingInputError(f"{capture.capture_id}: depth_downscale {s} does not divide "
                                     f"{capture.height}x{capture.width}")
        self.scale = s
        rig = capture.cameras
        self.cameras = DepthCameras.from_rig(rig.K, rig.dist, rig.world_to_cam, (capture.height, capture.width),
                                             (capture.height // s, capture.width // s))
        self.n_frames = capture.n_frames

    def _downscale(self, a: np.ndarray) -> np.ndarray:
        """[V, H, W, ...] -> [V, H/s, W/s, ...] block means."""
        s = self.scale
        if s == 1:
            return a
        V, H, W = a.shape[:3]
        return a.reshape(V, H // s, s, W // s, s, *a.shape[3:]).mean(axis=(2, 4))

    def frame(self, f: int) -> FrameObservation:
        cap = self.capture
        obj = cap.ground_truth_block("masks", f, 1)[0] == OBJECT_CLASS  # [V, H, W]
        depth = cap.ground_truth_block("depth", f, 1)[0].astype(np.float64) * obj
        prob = self._downscale(obj.astype(np.float64))
        depth = self._downscale(depth) / np.maximum(prob, 1e-9) * (prob > 0)
        rng = np.random.default_rng([self.noise.seed, 1, f])
        depth = depth + rng.normal(scale=self.noise.depth_noise_m, size=depth.shape) * (depth > 0)
        depth[rng.random(depth.shape) < self.noise.depth_missing_fraction] = 0.0
        colours = None
        if self.with_colours:
            colours = np.round(self._downscale(cap.chunk(f, 1)[0].astype(np.float64))).astype(np.uint8)
        return FrameObservation(prob.astype(np.float32), np.clip(depth, 0, None).astype(np.float32), colours)

    def to_arrays(self) -> ArrayObservations:
        """All frames in memory (for writing host/): [N, V, h, w] arrays."""
        frames = [self.frame(f) for f in range(self.n_frames)]
        return ArrayObservations(self.cameras, np.stack([o.mask_prob for o in frames]),
                                 np.stack([o.depth for o in frames]),
                                 np.stack([o.colours for o in frames]) if self.with_colours else None)


# ---- ground-truth comparisons -----------------------------------------------------------------


def align_to_first_frame(gt_object_to_world: np.ndarray) -> np.ndarray:
    """GT poses [N, 4, 4] re-expressed in the tracker's canonical frame (R_0 = I, same origin):
    object_to_world_gt[f] @ [R_gt0^T | 0]."""
    gt = np.asarray(gt_object_to_world, np.float64)
    change = np.eye(4)
    change[:3, :3] = gt[0, :3, :3].T
    return gt @ change


def rotation_errors_deg(est: np.ndarray, gt_aligned: np.ndarray) -> np.ndarray:
    """Geodesic angle [N] between est and GT rotations [N, 4, 4] (or [N, 3, 3]), degrees."""
    rel = np.einsum("nji,njk->nik", est[:, :3, :3], gt_aligned[:, :3, :3])
    cos = np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)
    return np.degrees(np.arccos(cos))


def translation_errors_m(est: np.ndarray, gt_aligned: np.ndarray) -> np.ndarray:
    """Euclidean distance [N] between est and GT canonical origins in world, metres."""
    return np.linalg.norm(est[:, :3, 3] - gt_aligned[:, :3, 3], axis=1)


def canonical_gt_mesh(capture: Capture) -> trimesh.Trimesh:
    """The GT object mesh in the tracker's canonical frame (rotated by R_gt0, same origin)."""
    gt = capture.group["gt"]
    R0 = gt["object_to_world"][0][:3, :3]
    return trimesh.Trimesh(gt["object_mesh/vertices"][:] @ R0.T, gt["object_mesh/faces"][:], process=False)


def surface_accuracy_m(points: np.ndarray, mesh: trimesh.Trimesh) -> np.ndarray:
    """One-way distance [P] of each point to the mesh surface, metres."""
    _, dist, _ = trimesh.proximity.closest_point(mesh, np.asarray(points, np.float64))
    return np.asarray(dist)


def fit_canonical_rotation(est: np.ndarray, gt_aligned: np.ndarray) -> np.ndarray:
    """The constant canonical rotation C [3, 3] minimising sum_f ||R_est_f - R_gt_f C||_F.

    The canonical orientation of an unknown object is a convention (here: the first frame), so a
    trajectory is only defined up to such a C; fitting it (as trajectory benchmarks align before
    measuring) scores the motion rather than how the first frame happened to be estimated."""
    M = np.einsum("nji,njk->ik", gt_aligned[:, :3, :3], est[:, :3, :3])
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def trajectory_errors(est: np.ndarray, gt_object_to_world: np.ndarray, align: str = "first",
                      frames: np.ndarray | slice | None = None) -> dict[str, np.ndarray]:
    """Per-frame rotation (deg) and translation (m) errors of est [N, 4, 4] against GT, on ``frames``.

    align: "first" = canonical frame of the first frame (the gauge, R_0 = I); "fit" = additionally
    the best constant canonical rotation over the evaluated frames (fit_canonical_rotation)."""
    gt = align_to_first_frame(gt_object_to_world)
    sel = slice(None) if frames is None else frames
    est, gt = np.asarray(est)[sel], gt[sel]
    if align == "fit":
        gt = gt.copy()
        gt[:, :3, :3] = gt[:, :3, :3] @ fit_canonical_rotation(est, gt)
    elif align != "first":
        raise ValueError(f"align must be 'first' or 'fit', got {align!r}")
    return {"rotation_deg": rotation_errors_deg(est, gt), "translation_m": translation_errors_m(est, gt)}
