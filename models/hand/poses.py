"""Named hand poses as MANO (16, 3) axis-angle arrays.

Poses are written as anatomical angles (flexion, spread, thumb swing/roll) and
converted to axis-angle using joint axes derived from a model's rest joints,
so the same preset works for any MANO-layout model whose rest pose is a flat
hand (the built-in hand, MANO with a flat hand mean). Left-hand presets are
the mirror images of the right-hand ones: (x, -y, -z) per joint, for a
mirror through x = 0.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

PRESET_NAMES = ("flat", "relaxed", "fist", "power_grasp", "pinch")

# Per finger (MCP flexion, PIP flexion, DIP flexion, MCP spread towards the
# thumb), degrees. Thumb: (CMC flexion, CMC abduction, CMC roll, MCP flexion,
# IP flexion), degrees; CMC flexion swings the thumb across the palm, CMC
# abduction lifts it away from the palm plane, roll turns it about its own axis.
_PRESETS: dict[str, dict] = {
    "flat": dict(
        index=(0, 0, 0, 0), middle=(0, 0, 0, 0), ring=(0, 0, 0, 0), pinky=(0, 0, 0, 0), thumb=(0, 0, 0, 0, 0),
    ),
    "relaxed": dict(
        index=(15, 22, 10, 0), middle=(20, 28, 12, 0), ring=(24, 32, 14, 0), pinky=(28, 36, 16, 0),
        thumb=(12, 8, 0, 10, 12),
    ),
    "fist": dict(
        index=(78, 95, 50, 0), middle=(80, 95, 50, 0), ring=(80, 95, 50, 0), pinky=(78, 95, 50, 0),
        thumb=(35, 20, 20, 25, 30),
    ),
    "power_grasp": dict(
        index=(45, 60, 30, 0), middle=(50, 62, 32, 0), ring=(52, 64, 32, 0), pinky=(55, 66, 34, 0),
        thumb=(40, 30, 0, 15, 15),
    ),
    "pinch": dict(
        index=(53, 43, 25, 0), middle=(40, 50, 25, 0), ring=(45, 55, 28, 0), pinky=(50, 60, 30, 0),
        thumb=(25, 14, 12, 6, 16),
    ),
}
_CHAINS = {"index": 1, "middle": 4, "pinky": 7, "ring": 10}
_THUMB_PRONATION_DEG = 60.0  # rest thumb nail turned from dorsal towards radial


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _rot(axis: np.ndarray, deg: float) -> Rotation:
    return Rotation.from_rotvec(np.deg2rad(deg) * _unit(axis))


def _right_hand_frames(joints: np.ndarray):
    """Unit palm normal (pointing out of the palm) and radial direction of a right hand."""
    palmar = _unit(np.cross(joints[1] - joints[0], joints[7] - joints[0]))
    radial = joints[1] - joints[7]
    radial = _unit(radial - radial @ palmar * palmar)
    return palmar, radial


def pose_from_angles(spec: dict, joints: np.ndarray, side: str = "right") -> np.ndarray:
    """Axis-angle pose (16, 3) from anatomical angles (see ``_PRESETS``).

    joints: (16, 3) rest joints of the model for ``side`` (any units); the
    rest pose must be a flat hand with the MANO joint order.
    """
    J = np.asarray(joints, float).copy()
    if side == "left":
        J[:, 0] *= -1.0  # work on the mirrored (right) hand, mirror the result back
    elif side != "right":
        raise ValueError(f"side must be 'right' or 'left', got {side!r}")
    palmar, radial = _right_hand_frames(J)
    pose = np.zeros((16, 3))
    for name, root in _CHAINS.items():
        mcp, pip, dip, spread = spec[name]
        chain = [root, root + 1, root + 2]
        for k, (j, flex) in enumerate(zip(chain, (mcp, pip, dip))):
            child = J[j + 1] if k < 2 else J[j] + (J[j] - J[j - 1])
            bone = _unit(child - J[j])
            flex_axis = np.cross(bone, palmar)  # positive angle curls towards the palm
            R = _rot(flex_axis, flex)
            if k == 0 and spread:
                R = _rot(-palmar, spread) * R  # spread after flexing, about the palm normal
            pose[j] = R.as_rotvec()
    cmc_flex, cmc_abd, cmc_roll, mcp_flex, ip_flex = spec["thumb"]
    pr = np.deg2rad(_THUMB_PRONATION_DEG)
    nail_rest = np.cos(pr) * (-palmar) + np.sin(pr) * radial
    for j, bone_end in ((13, J[14]), (14, J[15]), (15, J[15] + (J[15] - J[14]))):
        bone = _unit(bone_end - J[j])
        nail = _unit(nail_rest - nail_rest @ bone * bone)
        lateral = np.cross(nail, bone)  # positive rotation curls towards the thumb pad
        if j == 13:
            R = _rot(nail, cmc_abd) * _rot(lateral, cmc_flex) * _rot(bone, cmc_roll)
        else:
            R = _rot(lateral, mcp_flex if j == 14 else ip_flex)
        pose[j] = R.as_rotvec()
    if side == "left":
        pose[:, 1:] *= -1.0
    return pose


def pose_preset(name: str, joints: np.ndarray, side: str = "right") -> np.ndarray:
    """Named preset ("flat", "relaxed", "fist", "power_grasp", "pinch") as (16, 3).

    Joint 0 (global orientation) is zero. joints: (16, 3) rest joints of the
    model the pose is meant for.
    """
    if name not in _PRESETS:
        raise KeyError(f"unknown pose preset {name!r}; choose from {PRESET_NAMES}")
    return pose_from_angles(_PRESETS[name], joints, side)


def interpolate_pose(a: np.ndarray, b: np.ndarray, t: float | np.ndarray) -> np.ndarray:
    """Per-joint spherical interpolation between two (J, 3) poses, vectorised.

    t: a scalar, or an array broadcastable to (..., J) giving one fraction per joint (e.g. a
    curl per finger for a batch of candidate grasps). Returns (..., J, 3); (J, 3) for scalar t.
    """
    ra = Rotation.from_rotvec(np.asarray(a, float))
    rel = (ra.inv() * Rotation.from_rotvec(np.asarray(b, float))).as_rotvec()  # (J, 3)
    t = np.asarray(t, float)
    if t.ndim and t.shape[-1] != len(rel):
        raise ValueError(f"t has shape {t.shape}; expected a scalar or (..., {len(rel)})")
    frac = t if t.ndim else np.full(len(rel), float(t))
    lead = frac.shape[:-1]
    step = Rotation.from_rotvec((frac[..., None] * rel).reshape(-1, 3))
    base = Rotation.from_rotvec(np.tile(np.asarray(a, float), (int(np.prod(lead)), 1)))
    return (base * step).as_rotvec().reshape(lead + rel.shape)
