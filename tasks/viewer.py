"""One processing run as a Rerun recording (``hostpg view``), to scrub through in 4D.

Rerun (``rerun-sdk``) is the 4D viewer people in this field use. A recording is one ``.rrd``
file that the native viewer (``rerun FILE.rrd``) or the web viewer opens. The frame index is the
``frame`` timeline, and seconds at the capture's fps are the ``time`` timeline. Entities, in
world metres with OpenCV cameras:

    world                                view coordinates (the rig's up axis), class colours
    world/cameras/<name>                 camera_to_world + Pinhole (K, image size), static
    world/cameras/<name>/image           the input image, per frame (JPEG)
    world/cameras/<name>/host/classes    HOST's classes (0 background, 1/2 left/right hand, 3 object)
    world/cameras/<name>/host/depth      HOST's depth (millimetres as uint16: half the bytes of metres)
    world/object                         object_to_world per frame (hopg/, else track/)
    world/object/mesh                    the canonical object mesh (export/), posed by its parent
    world/object/gaussians               the canonical object Gaussians as points, albedo colours
    world/trajectory/<stage>             the object's centre over all frames (pgo, icp, hopg)
    world/hands/<side>                   each hand's mesh, per frame (hopg/)
    quality                              the quality checks and the outcome, as text

The recording only reads the run. Whatever stage a run lacks is left out, and the summary names it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from storage.asset_store import AssetRun
from storage.capture_store import Capture
from tasks.quality import HOPG_STAGE, QUALITY_STAGE
from tasks.tracking_types import EXPORT_STAGE, HOST_STAGE, TRACK_STAGE

CLASSES = ((0, "background", (0, 0, 0)), (1, "left hand", (66, 135, 245)), (2, "right hand", (245, 166, 35)),
           (3, "object", (46, 204, 113)))
VIEW_FILE = "view.rrd"  # in the run's files folder, where the dashboard links it
MAX_IMAGE_SIDE = 640
JPEG_QUALITY = 90


@dataclass
class RecordingSummary:
    """What a recording holds: its file, frames, cameras, and what the run lacked."""

    path: Path
    frames: int
    cameras: list[str]
    entities: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)


def view_coordinates(world_to_cam: np.ndarray) -> str:
    """The Rerun ``ViewCoordinates`` name whose up axis is nearest the rig's up (``rig_up``)."""
    up = rig_up(world_to_cam)
    axis = int(np.argmax(np.abs(up)))
    return f"RIGHT_HAND_{'XYZ'[axis]}_{'UP' if up[axis] > 0 else 'DOWN'}"


def image_scale(width: int, height: int, max_side: int) -> float:
    return min(1.0, max_side / max(width, height))


def _resize(image: np.ndarray, size: tuple[int, int], nearest: bool = False) -> np.ndarray:
    """``image`` at (width, height); HOST's maps are the image anisotropically resized, so this aligns them."""
    if image.shape[1::-1] == size:
        return image
    return cv2.resize(image, size, interpolation=cv2.INTER_NEAREST if nearest else cv2.INTER_AREA)


def _jpeg(rgb: np.ndarray, quality: int) -> bytes:
    ok, data = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok, "OpenCV could not encode a JPEG"
    return data.tobytes()


def _stage(run: AssetRun, name: str, missing: list[str]) -> Any:
    if run.has_stage(name):
        return run.read_stage(name)
    missing.append(f"{name}/")
    return None


def object_poses(hopg: Any, track: Any) -> np.ndarray | None:
    """[F, 4, 4] object_to_world: HOPG's refined poses, else tracking's."""
    for group in (hopg, track):
        if group is not None and "object_to_world" in group:
            return group["object_to_world"][:]
    return None


def gaussian_points(run: AssetRun, export: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The canonical object Gaussians: means [N, 3], display colours [N, 3] in [0, 1], radii [N]. They
    come from the PLY the HOPG job exported (``export/`` names it): its albedo, or the SH baseline's
    view-averaged (DC) colour, both linear."""
    import torch

    from models.hopg.ply import load_gaussian_columns
    from models.hopg.sh import sh_basis

    ply = dict(export.attrs.get("files") or {}).get("object_gaussians_ply") if export is not None else None
    if ply is None or not (run.path.parent / ply).is_file():
        return None
    cols = load_gaussian_columns(run.path.parent / ply)
    means = np.stack([cols["x"], cols["y"], cols["z"]], axis=1)
    if "albedo" in cols:
        linear = cols["albedo"]
    else:
        linear = cols["sh"][:, :3] * sh_basis(torch.tensor([0.0, 0.0, 1.0]), 0)[0].item()
    # gamma: for the eye; radius one sigma, half the splat's visible extent, so the mesh shows between them
    return means, np.clip(linear, 0.0, 1.0) ** (1 / 2.2), 0.5 * cols["scale"].mean(axis=1)


def hand_meshes(hopg: Any) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Per side: vertices [F, Nv, 3] (world), their normals, faces [Nf, 3], present [F] (hopg/)."""
    import torch

    from models.hand.volumetric import vertex_normals

    if hopg is None or "hands" not in hopg:
        return {}
    out = {}
    for side in hopg["hands"].group_keys():
        group = hopg[f"hands/{side}"]
        vertices, faces = group["vertices"][:], group["faces"][:]
        normals = vertex_normals(torch.from_numpy(vertices), torch.from_numpy(faces).long()).numpy()
        present = group["present"][:] if "present" in group else np.ones(len(vertices), bool)
        out[side] = (vertices, normals, faces, present)
    return out


def quality_text(run: AssetRun, quality: Any) -> str:
    """The quality checks as a Markdown table, under the run's outcome."""
    attrs = run.attrs
    outcome = {True: "succeeded", False: f"failed: {attrs.get('failure_reason')}"}.get(attrs.get("success"), "no outcome")
    lines = [f"# {attrs.get('capture_id')} run {attrs.get('run_id')}", "", f"**{outcome}**", ""]
    checks = list(quality.attrs.get("checks", [])) if quality is not None else []
    if not checks:
        return "\n".join(lines + ["No quality checks were committed."])
    lines += ["| check | value | limit | result |", "|---|---|---|---|"]
    for c in checks:
        value = c.get("value")
        shown = f"{value:.4g}" if isinstance(value, (int, float)) and math.isfinite(value) else str(value)
        lines.append(f"| {c.get('name')} | {shown} | {c.get('comparison', '')} {c.get('threshold')} | "
                     f"{'passed' if c.get('passed') else 'FAILED'} |")
    return "\n".join(lines)


def _host_maps(host: Any, frame: int) -> tuple[np.ndarray, np.ndarray] | None:
    """HOST's classes [V, h, w] u1 and depth [V, h, w] f4 of one frame (classes from the object mask
    where a stand-in host/ has no class probabilities)."""
    if host is None:
        return None
    depth = host["depth"][frame]
    if "seg_prob" in host:
        classes = np.argmax(host["seg_prob"][frame], axis=1).astype(np.uint8)
    else:
        classes = np.where(host["object_mask_prob"][frame] > 0.5, 3, 0).astype(np.uint8)
    return classes, depth


def write_recording(capture: Capture, run: AssetRun, out: Path, *, max_image_side: int = MAX_IMAGE_SIDE,
                    jpeg_quality: int = JPEG_QUALITY) -> RecordingSummary:
    """Write ``run`` of ``capture`` as a Rerun recording at ``out`` (see the module docstring)."""
    import rerun as rr

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    summary = RecordingSummary(out, capture.n_frames, list(capture.cameras.names))
    host, track = _stage(run, HOST_STAGE, summary.missing), _stage(run, TRACK_STAGE, summary.missing)
    hopg, export = _stage(run, HOPG_STAGE, summary.missing), _stage(run, EXPORT_STAGE, summary.missing)
    quality = _stage(run, QUALITY_STAGE, summary.missing)
    poses = object_poses(hopg, track)
    if poses is None:
        summary.missing.append("object poses")
    rig = capture.cameras
    rec = rr.RecordingStream("hostpg", recording_id=f"{capture.capture_id}/{run.run_id}")
    rec.save(out, default_blueprint=default_blueprint(rig.names, eye_for(rig.world_to_cam, rig.centers, poses)))
    rec.set_log_time_enabled(False)  # the frame and time timelines only: the same run, the same recording

    def log(path: str, *values: Any, static: bool = False) -> None:
        rec.log(path, *values, static=static)
        if path not in summary.entities:
            summary.entities.append(path)

    scale = image_scale(capture.width, capture.height, max_image_side)
    size = (max(1, round(capture.width * scale)), max(1, round(capture.height * scale)))
    _log_rig(log, rr, capture, size)
    _log_object_assets(log, rr, run, hopg, track, export)
    host_views = [int(v) for v in host.attrs.get("view_ids", range(host["depth"].shape[1]))] if host is not None else []
    if any(v >= capture.n_views for v in host_views):  # not this capture's views: leave HOST's maps out
        summary.missing.append("host/ maps (their views are not the capture's)")
        host, host_views = None, []
    hands = hand_meshes(hopg)
    for f in range(capture.n_frames):
        rec.set_time("frame", sequence=f)
        rec.set_time("time", duration=f / capture.fps)
        _log_images(log, rr, capture, f, size, jpeg_quality)
        _log_host(log, rr, capture.cameras.names, host, host_views, f, size)
        if poses is not None:
            log("world/object", rr.Transform3D(translation=poses[f, :3, 3], mat3x3=poses[f, :3, :3]))
        for side, (vertices, normals, faces, present) in hands.items():
            if not present[f]:
                log(f"world/hands/{side}", rr.Clear(recursive=False))
                continue
            log(f"world/hands/{side}", rr.Mesh3D(vertex_positions=vertices[f], vertex_normals=normals[f],
                                                 triangle_indices=faces, albedo_factor=CLASSES[1 if side == "left" else 2][2]))
    log("quality", rr.TextDocument(quality_text(run, quality), media_type=rr.MediaType.MARKDOWN), static=True)
    rec.flush()
    rec.disconnect()
    return summary


def _log_rig(log, rr, capture: Capture, size: tuple[int, int]) -> None:
    """The world's up axis and class colours, and every camera: pose and pinhole at the logged image size."""
    rig = capture.cameras
    log("world", getattr(rr.ViewCoordinates, view_coordinates(rig.world_to_cam)),
        rr.AnnotationContext([rr.AnnotationInfo(id=i, label=n, color=c) for i, n, c in CLASSES]), static=True)
    radius = float(np.linalg.norm(rig.centers - rig.centers.mean(axis=0), axis=1).mean()) or 1.0
    for v, name in enumerate(rig.names):
        cam_to_world = np.linalg.inv(rig.world_to_cam[v])
        K = rig.K[v].copy()
        K[:2] *= [[size[0] / capture.width], [size[1] / capture.height]]
        log(f"world/cameras/{name}", rr.Transform3D(translation=cam_to_world[:3, 3], mat3x3=cam_to_world[:3, :3]),
            rr.Pinhole(image_from_camera=K, width=size[0], height=size[1], camera_xyz=rr.ViewCoordinates.RDF,
                       image_plane_distance=0.15 * radius), static=True)


def _log_images(log, rr, capture: Capture, frame: int, size: tuple[int, int], quality: int) -> None:
    images = capture.chunk(frame, 1)[0]
    for v, name in enumerate(capture.cameras.names):
        log(f"world/cameras/{name}/image",
            rr.EncodedImage(contents=_jpeg(_resize(images[v], size), quality), media_type="image/jpeg"))


def _log_host(log, rr, names: list[str], host: Any, views: list[int], frame: int, size: tuple[int, int]) -> None:
    """HOST's classes and depth of one frame under each camera it saw, at the logged image size."""
    maps = _host_maps(host, frame)
    if maps is None:
        return
    for i, v in enumerate(views):
        log(f"world/cameras/{names[v]}/host/classes",
            rr.SegmentationImage(_resize(maps[0][i], size, nearest=True), opacity=0.5))
        depth_mm = np.clip(np.round(_resize(maps[1][i], size, nearest=True) * 1000.0), 0, 65535)
        log(f"world/cameras/{names[v]}/host/depth", rr.DepthImage(depth_mm.astype(np.uint16), meter=1000.0))


def rig_up(world_to_cam: np.ndarray) -> np.ndarray:
    """The rig's up direction in world: the cameras' mean -y, unit length."""
    up = -world_to_cam[:, 1, :3].mean(axis=0)
    return up / (np.linalg.norm(up) or 1.0)


def eye_for(world_to_cam: np.ndarray, centres: np.ndarray, poses: np.ndarray | None) -> tuple[list, list, list]:
    """A 3D view's eye (position, look target, up): towards the first camera, at 45 % of its
    distance to the object's mean position and a little above, so object and hands fill the view."""
    up = rig_up(world_to_cam)
    target = poses[:, :3, 3].mean(axis=0) if poses is not None else centres.mean(axis=0)
    away = centres[0] - target
    position = target + 0.45 * away + 0.2 * np.linalg.norm(away) * up
    return position.tolist(), target.tolist(), up.tolist()


def default_blueprint(names: list[str], eye: tuple[list, list, list] | None = None) -> Any:
    """The layout the viewer opens with: the 4D scene (camera frusta, the object's mesh, Gaussians and
    trajectories, the hands) beside two cameras' images under HOST's classes, and the quality checks;
    the frame timeline below. HOST's depth is in the recording but not in this scene (every view's
    pixels as points would hide the object): add ``world/cameras/**`` to the view to see it."""
    import rerun.blueprint as rrb

    shown = list(dict.fromkeys([names[0], names[len(names) // 2]]))
    scene = ["+ world/**", "- world/cameras/**"] + [f"+ world/cameras/{n}" for n in names]
    cameras = [rrb.Spatial2DView(origin=f"world/cameras/{n}", name=f"{n}: image, HOST classes",
                                 contents=["$origin/image", "$origin/host/classes"]) for n in shown]
    return rrb.Blueprint(
        rrb.Horizontal(rrb.Spatial3DView(origin="world", name="4D scene", contents=scene, eye_controls=None if eye is None
                                         else rrb.archetypes.EyeControls3D(position=eye[0], look_target=eye[1],
                                                                           eye_up=eye[2])),
                       rrb.Vertical(*cameras, rrb.TextDocumentView(origin="quality", name="quality checks")),
                       column_shares=[3, 2]),
        rrb.TimePanel(state="expanded", timeline="frame"), collapse_panels=True)


def _log_object_assets(log, rr, run: AssetRun, hopg: Any, track: Any, export: Any) -> None:
    """The static object assets: its canonical mesh and Gaussians (posed by ``world/object``) and
    its trajectories after each stage that has one."""
    mesh = export["object_mesh"] if export is not None and "object_mesh" in export else None
    if mesh is None and track is not None and "mesh" in track:
        mesh = track["mesh"]
    if mesh is not None and mesh["vertices"].shape[0]:
        log("world/object/mesh", rr.Mesh3D(vertex_positions=mesh["vertices"][:], triangle_indices=mesh["faces"][:],
                                           vertex_normals=mesh["vertex_normals"][:], albedo_factor=(200, 200, 210)),
            static=True)
    points = gaussian_points(run, export)
    if points is not None:
        log("world/object/gaussians", rr.Points3D(points[0], colors=points[1], radii=points[2]), static=True)
    paths = {"pgo": (track, "object_to_world_pgo"), "icp": (track, "object_to_world_icp"),
             "hopg": (hopg, "object_to_world")}
    for stage, (group, key) in paths.items():
        if group is not None and key in group:
            log(f"world/trajectory/{stage}", rr.LineStrips3D([group[key][:, :3, 3]]), static=True)


__all__ = ["write_recording", "RecordingSummary", "VIEW_FILE", "view_coordinates", "quality_text"]
