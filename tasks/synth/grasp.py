"""Hands for the synthetic world: grasps that touch the object without entering it.

A grasp is found in the object's frame: the open hand is placed palm-first along an approach
direction, backed off until no vertex is inside the object, then each finger curls from open
towards a fist until it meets the surface (bisection on the curl, with a safety margin). The
hand then follows the object rigidly, so every frame keeps the contact and the margin. Hands
enter and leave along their approach direction, fingers opening as they go.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
import torch
import trimesh
from scipy.spatial.transform import Rotation

from models.hand import HandModel, interpolate_pose

FINGER_JOINTS = {"index": (1, 2, 3), "middle": (4, 5, 6), "pinky": (7, 8, 9), "ring": (10, 11, 12),
                 "thumb": (13, 14, 15)}
CONTACT_MARGIN_M = 0.0006  # hand vertices stay at least this far outside the object
APPROACH_DISTANCE_M = 0.22  # where an entering hand starts, along its approach direction


class UnionSDF:
    """Signed distance to a union of closed meshes (negative inside), via open3d Embree."""

    def __init__(self, parts: list[trimesh.Trimesh]) -> None:
        self.scenes = []
        for part in parts:
            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(o3d.core.Tensor(np.asarray(part.vertices, np.float32)),
                                o3d.core.Tensor(np.asarray(part.faces, np.uint32)))
            self.scenes.append(scene)

    def __call__(self, points: np.ndarray) -> np.ndarray:
        q = o3d.core.Tensor(np.asarray(points, np.float32))
        return np.min([s.compute_signed_distance(q).numpy() for s in self.scenes], axis=0)


@dataclass
class HandTrack:
    """One hand over the sequence: MANO layout, world frame."""

    side: str
    betas: np.ndarray  # [10]
    pose: np.ndarray  # [F, 16, 3] axis-angle, joint 0 = global orientation
    trans: np.ndarray  # [F, 3]
    present: np.ndarray  # [F] bool: in the scene (rendered) or not
    grasping: np.ndarray  # [F] bool: holding the object (not entering or leaving)
    albedo: np.ndarray  # [V, 3] linear RGB per vertex


def posed_vertices(hand: HandModel, track: HandTrack) -> np.ndarray:
    """All frames' vertices [F, V, 3] in one batched forward pass."""
    F = len(track.pose)
    with torch.no_grad():
        out = hand(torch.as_tensor(np.repeat(track.betas[None], F, 0), dtype=torch.float32),
                   torch.as_tensor(track.pose, dtype=torch.float32),
                   torch.as_tensor(track.trans, dtype=torch.float32))
    return out.vertices.numpy().astype(np.float64)


@dataclass
class Grasp:
    """A hand pose relative to the object: local articulation + rigid placement in object frame."""

    articulation: np.ndarray  # [16, 3], joint 0 zero
    rotation: np.ndarray  # [3, 3] hand -> object, about the rest wrist joint
    translation: np.ndarray  # [3] MANO translation in the object frame
    approach: np.ndarray  # [3] unit outward approach direction, object frame
    curl: dict[str, float]


class GraspPlanner:
    """Finds grasps of one hand on one object; every feasibility test is batched over candidates."""

    def __init__(self, hand: HandModel, betas: np.ndarray, sdf: UnionSDF) -> None:
        self.hand, self.betas, self.sdf = hand, betas, sdf
        with torch.no_grad():
            self.rest_joints = hand.rest_joints(torch.as_tensor(betas[None], dtype=torch.float32))[0].numpy().astype(np.float64)
        self.open_pose = hand.pose_preset("relaxed").numpy().astype(np.float64)
        self.closed_pose = hand.pose_preset("fist").numpy().astype(np.float64)
        J = self.rest_joints
        finger = J[4] - J[0]
        self.finger_dir = finger / np.linalg.norm(finger)
        tips = hand.tip_ids.numpy()
        rest_tips, fist_tips = self._forward_batch(np.stack([np.zeros((16, 3)), self.closed_pose]), np.zeros((2, 3)))[:, tips]
        palmar = (fist_tips - rest_tips).mean(axis=0)  # fingers curl towards the palm
        palmar -= palmar @ self.finger_dir * self.finger_dir
        self.palmar = palmar / np.linalg.norm(palmar)
        self.palm_centre = J[[0, 1, 4, 7, 10]].mean(axis=0)

    def _forward_batch(self, pose: np.ndarray, trans: np.ndarray) -> np.ndarray:
        K = len(pose)
        with torch.no_grad():
            out = self.hand(torch.as_tensor(np.repeat(self.betas[None], K, 0), dtype=torch.float32),
                            torch.as_tensor(pose, dtype=torch.float32), torch.as_tensor(trans, dtype=torch.float32))
        return out.vertices.numpy().astype(np.float64)

    def articulations(self, curls: np.ndarray) -> np.ndarray:
        """Poses [K, 16, 3] for per-finger curls [K, 5] (FINGER_JOINTS order; 0 open, 1 fist)."""
        t = np.zeros((len(curls), 16))
        for f, joints in enumerate(FINGER_JOINTS.values()):
            t[:, list(joints)] = curls[:, f:f + 1]
        pose = interpolate_pose(self.open_pose, self.closed_pose, t)
        pose[:, 0] = 0.0
        return pose

    def articulation(self, curl: dict[str, float], opening: float = 0.0) -> np.ndarray:
        """One pose [16, 3]; ``opening`` in [0, 1] scales every curl down (hands entering/leaving)."""
        c = np.array([[curl[f] * (1.0 - opening) for f in FINGER_JOINTS]])
        return self.articulations(c)[0]

    def place(self, rotation: np.ndarray, target: np.ndarray) -> np.ndarray:
        """MANO translation(s) that put the palm centre at ``target`` [..., 3] under ``rotation``."""
        J0 = self.rest_joints[0]
        return target - J0 - rotation @ (self.palm_centre - J0)

    def clearances(self, articulations: np.ndarray, rotation: np.ndarray, translations: np.ndarray) -> np.ndarray:
        """Smallest signed distance of the hand to the object, per candidate [K]."""
        pose = articulations.copy()
        pose[:, 0] = Rotation.from_matrix(rotation).as_rotvec()
        verts = self._forward_batch(pose, translations)
        return self.sdf(verts.reshape(-1, 3)).reshape(len(pose), -1).min(axis=1)

    def _largest_feasible(self, make, lo: float, hi: float, steps: int = 17, refine: int = 9) -> float | None:
        """Largest x in [lo, hi] with all grid points up to it feasible (clearance >= margin)."""
        grid = np.linspace(lo, hi, steps)
        ok = self.clearances(*make(grid)) >= CONTACT_MARGIN_M
        if not ok[0]:
            return None
        last = len(ok) - 1 if ok.all() else int(np.argmin(ok)) - 1
        if last == len(ok) - 1:
            return float(hi)
        fine = np.linspace(grid[last], grid[last + 1], refine)
        ok_fine = self.clearances(*make(fine)) >= CONTACT_MARGIN_M
        return float(fine[len(ok_fine) - 1 if ok_fine.all() else max(int(np.argmin(ok_fine)) - 1, 0)])

    def plan(self, approach: np.ndarray, roll: float, surface_point: np.ndarray) -> Grasp:
        a = approach / np.linalg.norm(approach)
        u = np.cross(a, [0.0, 0.0, 1.0] if abs(a[2]) < 0.9 else [1.0, 0.0, 0.0])
        u /= np.linalg.norm(u)
        u = Rotation.from_rotvec(a * roll).apply(u)  # finger direction, tangent to the surface
        src = np.stack([self.finger_dir, self.palmar, np.cross(self.finger_dir, self.palmar)], 1)
        dst = np.stack([u, -a, np.cross(u, -a)], 1)
        R = dst @ src.T
        open_art = self.articulations(np.zeros((1, 5)))
        # Back off along the approach: the smallest offset at which the open hand is clear.
        offsets = np.linspace(0.0, 0.15, 31)
        ok = self.clearances(np.repeat(open_art, len(offsets), 0), R,
                             self.place(R, surface_point + offsets[:, None] * a)) >= CONTACT_MARGIN_M
        first = int(np.argmax(ok)) if ok.any() else len(offsets) - 1
        if first > 0:
            fine = np.linspace(offsets[first - 1], offsets[first], 9)
            ok_fine = self.clearances(np.repeat(open_art, 9, 0), R, self.place(R, surface_point + fine[:, None] * a)) >= CONTACT_MARGIN_M
            first_offset = fine[int(np.argmax(ok_fine))] if ok_fine.any() else offsets[first]
        else:
            first_offset = offsets[0]
        trans = self.place(R, surface_point + a * first_offset)
        # Close each finger until it meets the surface; a finger that misses stays half closed.
        curl = np.zeros(5)
        for f in (4, 0, 1, 3, 2):  # thumb first, then index, middle, ring, pinky
            def make(values, f=f):
                c = np.repeat(curl[None], len(values), 0)
                c[:, f] = values
                return self.articulations(c), R, np.repeat(trans[None], len(values), 0)
            best = self._largest_feasible(make, 0.0, 1.0)
            curl[f] = 0.0 if best is None else (0.75 if best >= 1.0 else best)
        names = list(FINGER_JOINTS)
        curl_map = {names[i]: float(curl[i]) for i in range(5)}
        return Grasp(self.articulation(curl_map), R, trans, a, curl_map)


def surface_point_along(parts: list[trimesh.Trimesh], direction: np.ndarray) -> np.ndarray:
    """Where a ray from outside towards the object's centre along -direction meets its surface."""
    mesh = trimesh.util.concatenate(parts)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))
    origin = direction * 1.0
    ray = np.concatenate([origin, -direction]).astype(np.float32)[None]
    t = float(scene.cast_rays(o3d.core.Tensor(ray))["t_hit"].numpy()[0])
    if not np.isfinite(t):
        return np.zeros(3)
    return origin - direction * t


PALM_LIGHTENING = (0.35, 0.22, 0.22)
"""How much lighter (per linear RGB channel, relative) palmar skin is than dorsal skin at its most
palm-facing; pinker too. Real palms carry less melanin than the backs of hands (more so in darker
skin): the cue by which one view tells a palm from a back, and so a left hand from a mirrored right."""


def skin_albedo(hand: HandModel, rng: np.random.Generator) -> np.ndarray:
    """Per-vertex linear skin albedo: a random skin tone with soft variation, palms lighter.

    Palm-ness is how much a vertex's rest-pose normal faces the palm (-y in the MANO-layout rest
    frame, for both hands: the left is the right mirrored in x).
    """
    import trimesh

    base = np.array([0.62, 0.40, 0.30]) * rng.uniform(0.55, 1.15) + rng.normal(scale=0.02, size=3)
    v = hand.v_template.numpy().astype(np.float64)
    wave = np.sin(v @ rng.normal(scale=120.0, size=3)) * 0.04
    normals = trimesh.Trimesh(v, hand.faces.numpy(), process=False).vertex_normals
    palm = np.clip(-normals[:, 1], 0.0, 1.0) ** 1.5
    tone = 1.0 + palm[:, None] * np.asarray(PALM_LIGHTENING)[None]
    return np.clip(base[None] * (1.0 + wave[:, None]) * tone, 0.02, 0.95)


def hand_track(planner: GraspPlanner, grasp: Grasp, object_poses: np.ndarray, side: str,
               present: np.ndarray, albedo: np.ndarray, approach_frames: int = 8) -> HandTrack:
    """World-frame MANO parameters per frame for a hand holding ``grasp``.

    Frames within ``approach_frames`` of a presence boundary interpolate from a hand
    APPROACH_DISTANCE_M away with open fingers to the grasp (entering) and back (leaving);
    any such frame that would touch the object backs off further until it is clear.
    """
    F = len(object_poses)
    frames = np.flatnonzero(present)
    first, last = (frames[0], frames[-1]) if len(frames) else (0, -1)
    approach_frames = max(2, min(approach_frames, len(frames) // 4))  # keep half the visit for holding
    f_idx = np.arange(F)
    # 0 = in the grasp, 1 = fully away; entering at the sequence start is not animated
    s_in = np.where(first == 0, 0.0, np.clip(1.0 - (f_idx - first) / approach_frames, 0, 1))
    s_out = np.where(last == F - 1, 0.0, np.clip(1.0 - (last - f_idx) / approach_frames, 0, 1))
    away = np.where(present, np.maximum(s_in, s_out), 1.0)
    curls = np.array([[grasp.curl[f] for f in FINGER_JOINTS]]) * (1.0 - away[:, None])
    arts = planner.articulations(curls)
    extra = APPROACH_DISTANCE_M * away ** 2
    moving = np.flatnonzero(present & (away > 0))
    for _ in range(40):  # keep the margin while moving in or out
        if len(moving) == 0:
            break
        tr = grasp.translation + extra[moving, None] * grasp.approach
        bad = planner.clearances(arts[moving], grasp.rotation, tr) < CONTACT_MARGIN_M
        extra[moving[bad]] += 0.004
        moving = moving[bad]
    J0 = planner.rest_joints[0]
    tr_obj = grasp.translation + extra[:, None] * grasp.approach
    Ro, to = object_poses[:, :3, :3], object_poses[:, :3, 3]
    pose = arts.copy()
    pose[:, 0] = Rotation.from_matrix(Ro @ grasp.rotation).as_rotvec()
    # x_obj = R_h (x - J0) + J0 + tr  ->  x_world = Ro x_obj + to
    trans = np.einsum("fij,fj->fi", Ro, J0 + tr_obj) + to - J0
    return HandTrack(side, planner.betas.copy(), pose, trans, present.copy(), present & (away == 0), albedo)
