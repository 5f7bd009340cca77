"""Typed contracts of object tracking: what HOST hands over, and what PGO / ICP / fusion return.

Conventions (ARCHITECTURE.md): metres, radians, OpenCV cameras, ``object_to_world`` 4x4 float64.

Rotation convention. ``R_f`` is the rotation of ``object_to_world[f]``. A window starting at frame
``w`` predicts, for each of its frames ``f = w .. w+F-1``, the *world-frame* relative rotation

    R_{w->f} = R_f @ R_w.T          (so R_f = R_{w->f} @ R_w, and R_{w->w} = I)

that carries the object from its orientation at ``w`` to its orientation at ``f``. This is what
a network can observe without a canonical template: it is the window's rotation when the
window's first frame is taken as canonical. The trajectory's canonical orientation is the
first frame's (``R_0 = I``, the paper's gauge).

Translation convention. ``t_f = object_to_world[f, :3, 3]`` is the world position of the
object's *canonical origin*, which is defined to be the object's geometric centre: for a
synthetic object the centre of its canonical bounding box (``tasks/synth/objects.py`` centres
every object there), for HOST the absolute "centroid translation" it regresses. After ICP the
fused model is re-centred so that its origin again agrees with the absolute translations (see
``tasks/icp.py``), so ``t_f`` keeps this meaning in every output.

HOST layout (the ``host/`` subgroup of an asset run; written by HOST inference, read here)::

    host/                      attrs: window_size F, stride, n_frames N, n_views V,
                               depth_height h, depth_width w, rotation_convention
      window_starts   (W,)        i8   first frame of each window
      rotations       (W,F,3,3)   f8   R_{w->w+k}, k = 0..F-1 (k = 0 is the identity)
      translations    (W,F,3)     f8   absolute t_{w+k} in world, metres
      rotation_conf   (W,F)       f4   optional, in [0, 1] (0 = ignore the prediction)
      translation_conf(W,F)       f4   optional, in [0, 1]
      object_mask_prob(N,V,h,w)   f4   object probability per frame and view (windows averaged)
      depth           (N,V,h,w)   f4   metres along camera z, 0 = no prediction
      K               (V,3,3)     f8   intrinsics scaled to (h, w)
      dist            (V,5)       f8   OpenCV distortion (unchanged by scaling)
      world_to_cam    (V,4,4)     f8
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import zarr

HOST_STAGE = "host"
PGO_STAGE = "pgo"
TRACK_STAGE = "track"
EXPORT_STAGE = "export"
ROTATION_CONVENTION = "R_{w->f} = R_f @ R_w.T (world frame, object_to_world rotations)"

# Per-frame flags of the ICP stage (a bit mask, uint8).
FLAG_REJECTED = 1  # ICP fitness/RMSE/step too bad: the PGO-initialised pose was kept
FLAG_DEGENERATE = 2  # point-to-plane Hessian degenerate (symmetric/featureless): ambiguous rotation
FLAG_NO_POINTS = 4  # too few object points in this frame to align at all
FLAG_NAMES = {FLAG_REJECTED: "rejected", FLAG_DEGENERATE: "degenerate", FLAG_NO_POINTS: "no_points"}


class TrackingInputError(ValueError):
    """Inputs of the tracking stage that are missing or malformed; the message names the capture."""


# ---- window predictions -----------------------------------------------------------------------


@dataclass
class WindowPredictions:
    """Per-window object kinematics, as HOST predicts them.

    window_starts: [W] int, first frame of each window; rotations: [W, F, 3, 3] R_{w->w+k};
    translations: [W, F, 3] absolute t_{w+k} in world (metres); rotation_conf, translation_conf:
    [W, F] in [0, 1] or None (= all 1); n_frames: N, the sequence length.
    """

    window_starts: np.ndarray
    rotations: np.ndarray
    translations: np.ndarray
    n_frames: int
    rotation_conf: np.ndarray | None = None
    translation_conf: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.window_starts = np.asarray(self.window_starts, dtype=np.int64).reshape(-1)
        self.rotations = np.asarray(self.rotations, dtype=np.float64)
        self.translations = np.asarray(self.translations, dtype=np.float64)
        W = len(self.window_starts)
        if self.rotations.ndim != 4 or self.rotations.shape[0] != W or self.rotations.shape[2:] != (3, 3):
            raise TrackingInputError(f"rotations must be [W={W}, F, 3, 3], got {self.rotations.shape}")
        F = self.rotations.shape[1]
        if self.translations.shape != (W, F, 3):
            raise TrackingInputError(f"translations must be [{W}, {F}, 3], got {self.translations.shape}")
        for name in ("rotation_conf", "translation_conf"):
            value = getattr(self, name)
            if value is not None:
                value = np.asarray(value, dtype=np.float64)
                if value.shape != (W, F):
                    raise TrackingInputError(f"{name} must be [{W}, {F}], got {value.shape}")
                setattr(self, name, value)
        if W and (self.window_starts.min() < 0 or self.window_starts.max() + F > self.n_frames):
            raise TrackingInputError(f"windows of {F} frames starting at {self.window_starts.min()}.."
                                     f"{self.window_starts.max()} do not fit in {self.n_frames} frames")
        covered = np.zeros(self.n_frames, bool)
        for w in self.window_starts:
            covered[w:w + F] = True
        if not covered.all():
            raise TrackingInputError(f"frames {np.flatnonzero(~covered)[:10].tolist()} are in no window")

    @property
    def window_size(self) -> int:
        return int(self.rotations.shape[1])

    @property
    def n_windows(self) -> int:
        return int(len(self.window_starts))

    def rotation_weights(self) -> np.ndarray:
        """[W, F] confidences (1 where none were given)."""
        return np.ones(self.rotations.shape[:2]) if self.rotation_conf is None else self.rotation_conf

    def translation_weights(self) -> np.ndarray:
        return np.ones(self.rotations.shape[:2]) if self.translation_conf is None else self.translation_conf


# ---- dense per-frame observations --------------------------------------------------------------


@dataclass
class DepthCameras:
    """The rig at depth-map resolution. K: [V, 3, 3] (scaled to h x w); dist: [V, 5]; world_to_cam: [V, 4, 4]."""

    K: np.ndarray
    dist: np.ndarray
    world_to_cam: np.ndarray
    height: int
    width: int

    def __post_init__(self) -> None:
        # Native-endian, contiguous float64 (Zarr may hand out "<f8" views open3d refuses).
        self.K = np.ascontiguousarray(self.K, dtype=np.float64)
        self.dist = np.ascontiguousarray(self.dist, dtype=np.float64)[:, :5]
        self.world_to_cam = np.ascontiguousarray(self.world_to_cam, dtype=np.float64)
        self.height, self.width = int(self.height), int(self.width)

    @classmethod
    def from_rig(cls, K: np.ndarray, dist: np.ndarray, world_to_cam: np.ndarray, image_hw: tuple[int, int],
                 depth_hw: tuple[int, int]) -> "DepthCameras":
        """Scale full-resolution intrinsics to a (h, w) map (pixel centres map as (u + 0.5) s - 0.5)."""
        sy, sx = depth_hw[0] / image_hw[0], depth_hw[1] / image_hw[1]
        K = np.array(K, dtype=np.float64, copy=True)
        K[:, 0, 0] *= sx
        K[:, 0, 1] *= sx
        K[:, 1, 1] *= sy
        K[:, 0, 2] = (K[:, 0, 2] + 0.5) * sx - 0.5
        K[:, 1, 2] = (K[:, 1, 2] + 0.5) * sy - 0.5
        return cls(K, np.asarray(dist, np.float64)[:, :5], np.asarray(world_to_cam, np.float64),
                   int(depth_hw[0]), int(depth_hw[1]))

    @property
    def n_views(self) -> int:
        return int(len(self.K))


@dataclass
class FrameObservation:
    """One frame, all views: mask_prob [V, h, w] f4 in [0, 1]; depth [V, h, w] f4 metres (0 = none);
    colours [V, h, w, 3] u1 RGB or None."""

    mask_prob: np.ndarray
    depth: np.ndarray
    colours: np.ndarray | None = None


class ObservationSource(Protocol):
    """Per-frame dense observations, read one frame at a time (all frames would not fit)."""

    cameras: DepthCameras
    n_frames: int

    def frame(self, f: int) -> FrameObservation: ...


@dataclass
class ArrayObservations:
    """Observations backed by arrays (numpy or Zarr): mask_prob, depth [N, V, h, w]; colours
    [N, V, h, w, 3] or None."""

    cameras: DepthCameras
    mask_prob: Any
    depth: Any
    colours: Any = None

    @property
    def n_frames(self) -> int:
        return int(self.depth.shape[0])

    def frame(self, f: int) -> FrameObservation:
        colours = None if self.colours is None else np.asarray(self.colours[f])
        return FrameObservation(np.asarray(self.mask_prob[f], np.float32), np.asarray(self.depth[f], np.float32),
                                colours)


# ---- results ------------------------------------------------------------------------------------


@dataclass
class PoseGraphResult:
    """PGO output. object_to_world: [N, 4, 4]; window_residual_deg / window_max_residual_deg: [W]
    median / max geodesic residual of each window's edges at the optimum; window_outlier: [W] bool
    (median residual above the outlier threshold, dropped in the second pass); initial_error /
    final_error: graph error of the first / second pass."""

    object_to_world: np.ndarray
    window_residual_deg: np.ndarray
    window_max_residual_deg: np.ndarray
    window_outlier: np.ndarray
    initial_error: float
    final_error: float
    iterations: int
    seconds: float
    unsupported: np.ndarray | None = None  # [N] bool: frames no inlier window links to the rest


@dataclass
class CanonicalCloud:
    """The fused object in its canonical frame: points, normals [P, 3] f8; colours [P, 3] f8 in
    [0, 1]; counts [P] observations per point."""

    points: np.ndarray
    normals: np.ndarray
    colours: np.ndarray
    counts: np.ndarray

    def __len__(self) -> int:
        return int(len(self.points))


@dataclass
class IcpResult:
    """ICP output. object_to_world: [N, 4, 4] refined; fitness, rmse: [N] (NaN where not run);
    degeneracy: [N] smallest / largest eigenvalue of the scaled point-to-plane Hessian;
    weak_axis: [N, 3] canonical direction of the least constrained rotation; flags: [N] u1 bit mask
    (FLAG_*); canonical_offset: [3] the re-centring applied to the model (canonical metres)."""

    object_to_world: np.ndarray
    fitness: np.ndarray
    rmse: np.ndarray
    degeneracy: np.ndarray
    weak_axis: np.ndarray
    flags: np.ndarray
    cloud: CanonicalCloud
    canonical_offset: np.ndarray
    seconds: float
    hessian_spectrum: np.ndarray | None = None  # [N, 6] eigenvalues / largest, ascending

    def flagged(self, flag: int) -> np.ndarray:
        return (self.flags & flag) != 0


@dataclass
class ObjectMesh:
    """A triangle mesh in the canonical frame: vertices [M, 3] f8, faces [K, 3] i8, vertex_normals [M, 3]."""

    vertices: np.ndarray
    faces: np.ndarray
    vertex_normals: np.ndarray
    meta: dict = field(default_factory=dict)


# ---- host/ subgroup I/O ---------------------------------------------------------------------


def create_host_group(group: zarr.Group, cameras: DepthCameras, n_frames: int, window_size: int,
                      stride: int = 1) -> tuple[zarr.Array, zarr.Array]:
    """Attributes, cameras and the empty dense arrays of the ``host/`` layout above.

    Returns (object_mask_prob, depth), each (N, V, h, w) with one frame per chunk, for the
    caller to fill frame by frame (so no writer ever holds all frames).
    """
    N, V, h, w = n_frames, cameras.n_views, cameras.height, cameras.width
    group.attrs.update({"window_size": int(window_size), "stride": int(stride), "n_frames": N,
                        "n_views": V, "depth_height": h, "depth_width": w,
                        "rotation_convention": ROTATION_CONVENTION})
    group.create_array("K", data=cameras.K)
    group.create_array("dist", data=cameras.dist)
    group.create_array("world_to_cam", data=cameras.world_to_cam)
    masks = group.create_array("object_mask_prob", shape=(N, V, h, w), chunks=(1, V, h, w), dtype="float32")
    depth = group.create_array("depth", shape=(N, V, h, w), chunks=(1, V, h, w), dtype="float32")
    return masks, depth


def write_host_windows(group: zarr.Group, windows: WindowPredictions) -> None:
    """The per-window object kinematics of the ``host/`` layout."""
    group.create_array("window_starts", data=windows.window_starts)
    group.create_array("rotations", data=windows.rotations)
    group.create_array("translations", data=windows.translations)
    if windows.rotation_conf is not None:
        group.create_array("rotation_conf", data=windows.rotation_conf.astype(np.float32))
    if windows.translation_conf is not None:
        group.create_array("translation_conf", data=windows.translation_conf.astype(np.float32))


def write_host_predictions(group: zarr.Group, windows: WindowPredictions, observations: ObservationSource,
                           stride: int = 1) -> None:
    """Write the ``host/`` layout above from window predictions and per-frame observations."""
    masks, depth = create_host_group(group, observations.cameras, windows.n_frames, windows.window_size, stride)
    write_host_windows(group, windows)
    for f in range(windows.n_frames):
        obs = observations.frame(f)
        masks[f] = obs.mask_prob
        depth[f] = obs.depth


def read_host_predictions(group: zarr.Group, where: str) -> tuple[WindowPredictions, ArrayObservations]:
    """Read a ``host/`` subgroup (lazily for the dense maps); ``where`` names it in errors."""
    required = ("window_starts", "rotations", "translations", "object_mask_prob", "depth", "K", "dist",
                "world_to_cam")
    missing = [name for name in required if name not in group]
    if missing:
        raise TrackingInputError(f"{where}: host/ lacks {', '.join(missing)}")
    attrs = dict(group.attrs)
    if attrs.get("rotation_convention", ROTATION_CONVENTION) != ROTATION_CONVENTION:
        raise TrackingInputError(f"{where}: rotation convention {attrs['rotation_convention']!r}, "
                                 f"expected {ROTATION_CONVENTION!r}")
    depth = group["depth"]
    N = int(attrs.get("n_frames", depth.shape[0]))
    windows = WindowPredictions(
        group["window_starts"][:], group["rotations"][:], group["translations"][:], N,
        group["rotation_conf"][:] if "rotation_conf" in group else None,
        group["translation_conf"][:] if "translation_conf" in group else None)
    cams = DepthCameras(group["K"][:], group["dist"][:], group["world_to_cam"][:], int(depth.shape[2]),
                        int(depth.shape[3]))
    if depth.shape[:2] != (N, cams.n_views) or group["object_mask_prob"].shape != depth.shape:
        raise TrackingInputError(f"{where}: depth {depth.shape} / mask {group['object_mask_prob'].shape} "
                                 f"do not match {N} frames x {cams.n_views} views")
    return windows, ArrayObservations(cams, group["object_mask_prob"], depth)
