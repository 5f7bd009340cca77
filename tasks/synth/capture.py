"""Synthetic captures: a scene (rig, object, motion, hands, light), rendered into the capture store.

Ground truth goes to the capture's ``gt/`` group: object_to_world per frame, hand parameters per
frame (MANO layout; hand axis ordered [left, right]), class masks, depth and albedo images per
view and frame, and the object mesh in its canonical frame. Same config and seed, same capture,
bit for bit.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np
import torch

from models.hand import HandModel, hand_model
from storage.capture_store import Capture, CaptureStore
from storage.chunk_io import ImageArrayWriter, create_image_array
from tasks.synth.grasp import (GraspPlanner, HandTrack, UnionSDF, hand_track, posed_vertices,
                               skin_albedo, surface_point_along)
from tasks.synth.motion import object_trajectory
from tasks.synth.objects import PROCEDURAL, SynthObject, make_object
from tasks.synth.render import (CREASE_ANGLE_DEG, LEFT_HAND, OBJECT, RIGHT_HAND, FrameRender, Lighting, Renderer,
                                SceneMesh)
from tasks.synth.rig import ring_rig

HAND_ORDER = ("left", "right")


@dataclass
class SynthConfig:
    """Everything that decides a synthetic capture (with the seed, it decides it exactly)."""

    views: int = 21
    frames: int = 30
    size: int = 128
    seed: int = 0
    object: str = "random"  # a library name, a mesh file path, or "random"
    texture: str | None = None  # checker | stripes | noise | plain; None = chosen by seed
    texture_image: str | None = None
    hands: int = 2
    fps: float = 30.0
    radius_m: float = 0.6
    heights_m: tuple[float, float] = (-0.15, 0.35)  # camera heights spread over this range
    fov_deg: float = 30.0
    distortion_k1: float = 0.0
    noise_sigma: float = 1.0  # grey levels
    supersample: int = 3  # s x s rays per pixel, averaged in linear light (odd; 1: one ray per pixel centre)
    max_rotation_speed_deg: float = 150.0
    mano_dir: str | None = None  # folder with MANO_RIGHT.pkl / MANO_LEFT.pkl; None = built-in hand

    def to_attrs(self) -> dict:
        return dataclasses.asdict(self)


@dataclass
class SynthScene:
    config: SynthConfig
    rig: object
    obj: SynthObject
    object_poses: np.ndarray  # [F, 4, 4]
    lighting: Lighting
    hands: dict[str, tuple[HandModel, HandTrack]] = field(default_factory=dict)


def _hand_model(side: str, mano_dir: str | None) -> HandModel:
    if mano_dir:
        return hand_model(side, source=Path(mano_dir) / f"MANO_{side.upper()}.pkl")
    return hand_model(side)


def _presence(rng: np.random.Generator, n_frames: int, enters: bool) -> np.ndarray:
    """The second hand enters and leaves when the sequence is long enough to show it."""
    present = np.ones(n_frames, bool)
    if enters and n_frames >= 24:
        a = int(rng.integers(0, n_frames // 4))
        b = int(rng.integers(3 * n_frames // 4, n_frames))
        present[:a] = False
        present[b:] = False
    return present


def build_scene(config: SynthConfig) -> SynthScene:
    rng = np.random.default_rng(config.seed)
    rig = ring_rig(config.views, radius=config.radius_m, heights=tuple(config.heights_m),
                   size=(config.size, config.size),
                   fov_deg=config.fov_deg, fps=config.fps)
    if config.distortion_k1:
        rig.dist[:, 0] = config.distortion_k1 * rng.uniform(0.5, 1.0, len(rig))
    name = str(rng.choice(PROCEDURAL)) if config.object == "random" else config.object
    obj = make_object(name, seed=config.seed, texture=config.texture,
                      texture_image=Path(config.texture_image) if config.texture_image else None)
    poses = object_trajectory(config.frames, config.fps, config.seed + 1, config.max_rotation_speed_deg)
    scene = SynthScene(config, rig, obj, poses, Lighting.random(rng))
    if config.hands not in (0, 1, 2):
        raise ValueError(f"hands must be 0, 1 or 2, got {config.hands}")
    sdf = UnionSDF(obj.parts)
    approach = rng.normal(size=3)
    approach /= np.linalg.norm(approach)
    sides = ["right", "left"][: config.hands]
    for k, side in enumerate(sides):
        hand = _hand_model(side, config.mano_dir)
        betas = rng.normal(scale=0.8, size=10)
        planner = GraspPlanner(hand, betas, sdf)
        direction = approach if k == 0 else -approach  # the second hand takes the other side
        grasp = planner.plan(direction, float(rng.uniform(0, 2 * np.pi)), surface_point_along(obj.parts, direction))
        present = _presence(rng, config.frames, enters=k == 1)
        track = hand_track(planner, grasp, poses, side, present, skin_albedo(hand, rng))
        scene.hands[side] = (hand, track)
    return scene


def scene_meshes(scene: SynthScene, frame: int, hand_vertices: dict[str, np.ndarray]) -> list[SceneMesh]:
    pose = scene.object_poses[frame]
    mesh = scene.obj.mesh
    R, t = pose[:3, :3], pose[:3, 3]
    texture = scene.obj.texture.albedo
    meshes = [SceneMesh(np.asarray(mesh.vertices) @ R.T + t, np.asarray(mesh.faces), OBJECT,
                        albedo_fn=lambda p: texture((p - t) @ R), roughness=scene.obj.roughness,
                        specular=scene.obj.specular, crease_deg=CREASE_ANGLE_DEG)]
    for side, (hand, track) in scene.hands.items():
        if track.present[frame]:
            meshes.append(SceneMesh(hand_vertices[side][frame], hand.faces.numpy(),
                                    LEFT_HAND if side == "left" else RIGHT_HAND,
                                    vertex_albedo=track.albedo, roughness=0.55, specular=0.08))
    return meshes


def render_frames(scene: SynthScene) -> Iterator[FrameRender]:
    renderer = Renderer(scene.rig, scene.lighting, scene.config.noise_sigma, scene.config.seed + 2,
                        scene.config.supersample)
    hand_vertices = {side: posed_vertices(hand, track) for side, (hand, track) in scene.hands.items()}
    for f in range(scene.config.frames):
        yield renderer.render(scene_meshes(scene, f, hand_vertices))


def _hand_arrays(scene: SynthScene) -> dict[str, np.ndarray]:
    F = scene.config.frames
    out = {"betas": np.zeros((2, 10)), "pose": np.zeros((F, 2, 16, 3)), "trans": np.zeros((F, 2, 3)),
           "present": np.zeros((F, 2), bool), "grasping": np.zeros((F, 2), bool)}
    for h, side in enumerate(HAND_ORDER):
        if side in scene.hands:
            track = scene.hands[side][1]
            out["betas"][h] = track.betas
            out["pose"][:, h] = track.pose
            out["trans"][:, h] = track.trans
            out["present"][:, h] = track.present
            out["grasping"][:, h] = track.grasping
    return out


def write_synthetic_capture(store: CaptureStore, config: SynthConfig, capture_id: str,
                            landing: Path | None = None, overwrite: bool = False,
                            progress: bool = False) -> Capture:
    """Render ``config`` into ``store`` (with gt/), and also as a landing folder if asked."""
    torch.set_num_threads(max(1, torch.get_num_threads()))
    scene = build_scene(config)
    rig, F, S, V = scene.rig, config.frames, config.size, config.views
    attrs = {"synthetic": config.to_attrs(), "object_name": scene.obj.name,
             "object_texture": scene.obj.texture.name, "object_symmetric": scene.obj.symmetric}
    with store.create(capture_id, rig, F, S, S, config.fps, source=f"synthetic seed={config.seed}",
                      overwrite=overwrite, extra_attrs=attrs) as writer:
        gt = writer.ground_truth_group()
        gt.attrs.update({"hand_order": list(HAND_ORDER), "albedo_space": "linear",
                         "object_roughness": scene.obj.roughness, "object_specular": scene.obj.specular,
                         "light_radiance_sh": scene.lighting.radiance_sh.tolist(),
                         "light_sun_direction": scene.lighting.sun_direction.tolist(),
                         "classes": {"background": 0, "left_hand": 1, "right_hand": 2, "object": 3}})
        gt.create_array("object_to_world", data=scene.object_poses)
        mesh = gt.create_group("object_mesh")
        mesh.create_array("vertices", data=np.asarray(scene.obj.mesh.vertices, np.float64))
        mesh.create_array("faces", data=np.asarray(scene.obj.mesh.faces, np.int64))
        hands = gt.create_group("hands")
        for key, value in _hand_arrays(scene).items():
            hands.create_array(key, data=value)
        image_writers = {
            "masks": ImageArrayWriter(create_image_array(gt, "masks", V, F, (S, S), "uint8")),
            "depth": ImageArrayWriter(create_image_array(gt, "depth", V, F, (S, S), "float32")),
            "albedo": ImageArrayWriter(create_image_array(gt, "albedo", V, F, (S, S, 3), "uint8")),
        }

        def rendered() -> Iterator[np.ndarray]:
            frames = render_frames(scene)
            if progress:
                from rich.progress import track

                frames = track(frames, total=F, description=f"synth {capture_id}", transient=True)
            for f, frame in enumerate(frames):
                writer.write_frame(f, frame.rgb)
                image_writers["masks"].write_frame(f, frame.mask)
                image_writers["depth"].write_frame(f, frame.depth)
                image_writers["albedo"].write_frame(f, frame.albedo)
                yield frame.rgb

        if landing is not None:
            from tasks.landing import write_landing

            write_landing(landing, rig, rendered(), fps=config.fps, media="video")
        else:
            for _ in rendered():
                pass
        return writer.commit()
