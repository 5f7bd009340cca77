"""The export stage: a run's 4D assets as files that other tools open, plus previews for a dashboard.

``export_run`` reads the HOPG job's ``hopg/`` and ``export/`` (never rewriting them) and writes,
into ``assets/<cid>/<run_id>.files/export/``:

* ``object_mesh.{ply,obj,glb}``: the TSDF object mesh in the canonical object frame (metres);
* ``hands/<side>/<side>_<frame:06d>.ply``: one posed hand mesh per hand and frame, world frame,
  frames where the hand is absent skipped (plain PLY sequences load in any viewer or DCC tool);
* ``poses.parquet``: one row per frame: ``frame``, ``object_to_world`` and
  ``object_to_world_initial`` (16 float64, row-major 4x4, metres);
* ``hands.parquet``: one row per frame and side: ``frame``, ``side``, ``present``, ``pose`` (48:
  16x3 axis-angle, MANO order), ``transl`` (3), ``betas`` (10);
* ``preview.mp4`` (H.264, tasks.landing's libx264 writer): for each held-out view the captured
  image beside the HOPG render, frame by frame, then a turntable of the object mesh;
* ``thumb_input.png``, ``thumb_render.png``, ``thumb_mesh.png`` (~160 px) for the dashboard;
* ``index.json``: every file above with its size.

The folder is written under a temporary name and renamed into place, so a killed export never
leaves a half-written ``export/`` folder. The Gaussian PLY the HOPG job wrote is pointed to, not
copied. Paths are returned relative to the run's parent folder (as ``export/`` attrs ``files``).
"""

from __future__ import annotations

import json
import logging
import math
import os
import shutil
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import trimesh
import zarr

from storage.asset_store import AssetRun
from storage.capture_store import Capture
from storage.cameras import CameraRig
from tasks.landing import open_video_sink
from tasks.quality import HOPG_STAGE, hand_sides, input_frames
from tasks.synth.render import OBJECT, Lighting, Renderer, SceneMesh
from tasks.synth.rig import look_at
from tasks.track import files_dir
from tasks.tracking_types import EXPORT_STAGE

log = logging.getLogger(__name__)

EXPORT_FOLDER = "export"
FILES_STATE = "export_files"  # stage-state key of this step (export/ is the HOPG job's stage)
MESH_ALBEDO = 0.6
TURNTABLE_RAYS = 400_000  # rays per renderer call (~100 MB of working arrays)


class ExportError(Exception):
    """A run that cannot be exported; the message names the run and the missing stage."""


@dataclass(frozen=True)
class ExportOptions:
    """turntable_frames: mesh views in the video; min_video_height: panels are upscaled (nearest) to
    at least this height; thumb_size: longest side of the thumbnails; fov_deg: turntable camera."""

    turntable_frames: int = 36
    min_video_height: int = 240
    thumb_size: int = 160
    fov_deg: float = 30.0
    elevation_deg: float = 20.0


@dataclass
class ExportResult:
    """files: name -> absolute path; skipped: output name -> why it was not written."""

    files: dict[str, Path] = field(default_factory=dict)
    skipped: dict[str, str] = field(default_factory=dict)


# ---- inputs ---------------------------------------------------------------------------------------
def _where(run: AssetRun) -> str:
    return f"capture {run.capture_id!r} run {run.run_id!r}"


def read_inputs(run: AssetRun) -> tuple[zarr.Group, zarr.Group]:
    """The committed ``hopg/`` and the ``export/`` its job wrote, or an ExportError saying which is missing."""
    errors = dict(run.attrs.get("stage_errors", {}))
    for stage in (HOPG_STAGE, EXPORT_STAGE):
        if not run.has_stage(stage):
            state = run.stage_states.get(stage, "never run")
            error = f"; error: {errors[stage]}" if state == "failed" and stage in errors else ""
            raise ExportError(f"{_where(run)}: stage {stage}/ has no committed output (state: {state}{error}); "
                              "run the HOPG job (`hostpg hopg`) first")
    hopg, export = run.read_stage(HOPG_STAGE), run.read_stage(EXPORT_STAGE)
    if export.attrs.get("config_hash") != hopg.attrs.get("config_hash"):
        raise ExportError(f"{_where(run)}: stage export/ was not written by this run's HOPG job (config hash "
                          f"{export.attrs.get('config_hash')} != hopg/ {hopg.attrs.get('config_hash')}); rerun hopg")
    return hopg, export


def object_mesh(export: zarr.Group) -> trimesh.Trimesh | None:
    """The canonical-frame object mesh, or None when the TSDF left it empty."""
    g = export["object_mesh"]
    vertices = np.asarray(g["vertices"][:], np.float64)
    if len(vertices) == 0:
        return None
    normals = np.asarray(g["vertex_normals"][:], np.float64) if "vertex_normals" in g else None
    return trimesh.Trimesh(vertices, np.asarray(g["faces"][:], np.int64), vertex_normals=normals, process=False)


# ---- meshes and tables ----------------------------------------------------------------------------
def write_object_mesh(mesh: trimesh.Trimesh, folder: Path) -> dict[str, Path]:
    out = {}
    for ext in ("ply", "obj", "glb"):
        path = folder / f"object_mesh.{ext}"
        mesh.export(str(path), file_type=ext)
        out[f"object_mesh_{ext}"] = path
    return out


def write_hand_meshes(hopg: zarr.Group, export: zarr.Group, folder: Path) -> dict[str, Path]:
    """One PLY per hand and frame where the hand is present (export/hand_meshes, world frame)."""
    out = {}
    for side in hand_sides(export, "hand_meshes"):
        h = export[f"hand_meshes/{side}"]
        vertices, faces = np.asarray(h["vertices"][:], np.float64), np.asarray(h["faces"][:], np.int64)
        present = (np.asarray(hopg[f"hands/{side}/present"][:], bool) if f"hands/{side}" in hopg
                   else np.ones(len(vertices), bool))
        side_dir = folder / "hands" / side
        side_dir.mkdir(parents=True, exist_ok=True)
        for f in np.flatnonzero(present):
            path = side_dir / f"{side}_{f:06d}.ply"
            trimesh.Trimesh(vertices[f], faces, process=False).export(str(path), file_type="ply")
            out[f"hand_{side}_{f:06d}"] = path
    return out


def _matrix_column(values: np.ndarray, width: int) -> pa.FixedSizeListArray:
    flat = pa.array(np.ascontiguousarray(values, np.float64).reshape(-1))
    return pa.FixedSizeListArray.from_arrays(flat, width)


def write_poses(hopg: zarr.Group, path: Path, run: AssetRun) -> Path:
    poses = np.asarray(hopg["object_to_world"][:], np.float64)
    initial = np.asarray(hopg["object_to_world_initial"][:], np.float64)
    table = pa.table({"frame": pa.array(np.arange(len(poses), dtype=np.int32)),
                      "object_to_world": _matrix_column(poses, 16),
                      "object_to_world_initial": _matrix_column(initial, 16)})
    meta = {"capture_id": run.capture_id, "run_id": run.run_id, "layout": "4x4 row-major, metres, canonical -> world"}
    pq.write_table(table.replace_schema_metadata({k: str(v) for k, v in meta.items()}), path)
    return path


def write_hands(hopg: zarr.Group, path: Path) -> Path:
    """Rows ordered by frame, then side; every frame of every fitted hand (``present`` says which count)."""
    rows: dict[str, list[np.ndarray]] = {k: [] for k in ("frame", "side", "present", "pose", "transl", "betas")}
    for side in hand_sides(hopg):
        h = hopg[f"hands/{side}"]
        pose = np.asarray(h["pose"][:], np.float64)
        F = len(pose)
        rows["frame"].append(np.arange(F, dtype=np.int32))
        rows["side"].append(np.full(F, side, dtype=object))
        rows["present"].append(np.asarray(h["present"][:], bool))
        rows["pose"].append(pose.reshape(F, 48))
        rows["transl"].append(np.asarray(h["transl"][:], np.float64).reshape(F, 3))
        rows["betas"].append(np.broadcast_to(np.asarray(h["betas"][:], np.float64).reshape(-1, 10)[-1], (F, 10)))
    if rows["frame"]:
        cols = {k: np.concatenate(v) for k, v in rows.items()}
        order = np.lexsort((cols["side"].astype(str), cols["frame"]))
        cols = {k: v[order] for k, v in cols.items()}
    else:
        cols = {"frame": np.zeros(0, np.int32), "side": np.zeros(0, object), "present": np.zeros(0, bool),
                "pose": np.zeros((0, 48)), "transl": np.zeros((0, 3)), "betas": np.zeros((0, 10))}
    table = pa.table({"frame": pa.array(cols["frame"], pa.int32()), "side": pa.array(cols["side"].tolist(), pa.string()),
                      "present": pa.array(cols["present"], pa.bool_()), "pose": _matrix_column(cols["pose"], 48),
                      "transl": _matrix_column(cols["transl"], 3), "betas": _matrix_column(cols["betas"], 10)})
    pq.write_table(table.replace_schema_metadata({"pose": "16x3 axis-angle (global orient + 15 joints, MANO order)",
                                                  "transl": "metres, world"}), path)
    return path


# ---- pictures -------------------------------------------------------------------------------------
def render_turntable(mesh: trimesh.Trimesh, n_views: int, width: int, height: int,
                     options: ExportOptions = ExportOptions()) -> np.ndarray:
    """[n_views, height, width, 3] uint8: the mesh (grey, lit) seen from cameras circling its centre
    about the canonical z axis, far enough that its bounding sphere fills ~85% of the height."""
    centre = mesh.bounds.mean(axis=0)
    radius = max(float(np.linalg.norm(mesh.vertices - centre, axis=1).max()), 1e-6)
    half_fov = math.radians(options.fov_deg) / 2
    distance = radius / math.sin(half_fov) / 0.85
    f = 0.5 * height / math.tan(half_fov)
    K = np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])
    elevation = math.radians(options.elevation_deg)
    poses = []
    for i in range(n_views):
        a = 2 * math.pi * i / n_views
        eye = centre + distance * np.array([math.cos(elevation) * math.cos(a), math.cos(elevation) * math.sin(a),
                                            math.sin(elevation)])
        poses.append(look_at(eye, centre))
    lighting = Lighting.random(np.random.default_rng(0))
    scene = [SceneMesh(np.asarray(mesh.vertices), np.asarray(mesh.faces), OBJECT,
                       vertex_albedo=np.full((len(mesh.vertices), 3), MESH_ALBEDO))]
    out = np.empty((n_views, height, width, 3), np.uint8)
    batch = max(1, TURNTABLE_RAYS // (width * height))  # bounded memory: the renderer holds all rays
    for start in range(0, n_views, batch):
        idx = list(range(start, min(n_views, start + batch)))
        rig = CameraRig([f"turntable{i:03d}" for i in idx], np.tile(K, (len(idx), 1, 1)), np.zeros((len(idx), 5)),
                        np.stack([poses[i] for i in idx]), [width] * len(idx), [height] * len(idx))
        out[idx] = Renderer(rig, lighting).render(scene).rgb
    return out


def _label(image: np.ndarray, text: str) -> np.ndarray:
    if image.shape[0] >= 120:
        cv2.putText(image, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return image


def _even(image: np.ndarray) -> np.ndarray:
    """Pad to even height and width (what H.264 players expect)."""
    h, w = image.shape[:2]
    return np.pad(image, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge") if h % 2 or w % 2 else image


def _upscale(image: np.ndarray, factor: int) -> np.ndarray:
    return image if factor == 1 else cv2.resize(image, None, fx=factor, fy=factor, interpolation=cv2.INTER_NEAREST)


def write_preview_video(hopg: zarr.Group, capture: Capture, mesh: trimesh.Trimesh | None, path: Path,
                        options: ExportOptions) -> tuple[Path, int]:
    """The preview MP4 (module docstring); returns (path, frame count)."""
    renders = hopg["heldout_renders"]
    views = [int(v) for v in renders.attrs.get("views", [])]
    F, _, h, w, _ = renders.shape
    factor = max(1, math.ceil(options.min_video_height / h))
    width, height = 2 * w * factor + (2 * w * factor) % 2, h * factor + (h * factor) % 2
    sink = open_video_sink(path, capture.fps, width, height)
    count = 0
    try:
        for j, view in enumerate(views):
            for f in range(F):
                image = input_frames(capture, [view], f, 1, (w, h))[0, 0]
                left = _label(_upscale(image, factor), f"input view {view} frame {f}")
                right = _label(_upscale(np.asarray(renders[f, j]), factor), "HOPG render")
                sink.write(_even(np.concatenate([left, right], axis=1)))
                count += 1
        if mesh is not None and options.turntable_frames > 0:
            for image in render_turntable(mesh, options.turntable_frames, width, height, options):
                sink.write(_label(np.ascontiguousarray(image), "object mesh"))
                count += 1
    finally:
        sink.close()
    return path, count


def _thumbnail(image: np.ndarray, size: int) -> np.ndarray:
    h, w = image.shape[:2]
    scale = size / max(h, w)
    interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
    return cv2.resize(image, (max(1, round(w * scale)), max(1, round(h * scale))), interpolation=interp)


def _write_png(image: np.ndarray, path: Path) -> Path:
    if not cv2.imwrite(str(path), cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2BGR)):
        raise ExportError(f"{path}: OpenCV could not write the PNG")
    return path


def write_thumbnails(hopg: zarr.Group, capture: Capture, mesh: trimesh.Trimesh | None, folder: Path,
                     options: ExportOptions, result: ExportResult) -> None:
    """Input view and HOPG render of the middle frame of the first held-out view, and the mesh."""
    renders = hopg["heldout_renders"]
    views = [int(v) for v in renders.attrs.get("views", [])]
    F = int(renders.shape[0])
    frame = F // 2
    if views:
        h, w = renders.shape[2:4]
        image = input_frames(capture, views[:1], frame, 1, (w, h))[0, 0]
        render = np.asarray(renders[frame, 0])
        result.files["thumb_render"] = _write_png(_thumbnail(render, options.thumb_size), folder / "thumb_render.png")
    else:
        image = capture.chunk(frame, 1, [0])[0, 0]
        result.skipped["thumb_render"] = "the HOPG job held out no views"
    result.files["thumb_input"] = _write_png(_thumbnail(image, options.thumb_size), folder / "thumb_input.png")
    if mesh is None:
        result.skipped["thumb_mesh"] = "empty object mesh"
        return
    picture = render_turntable(mesh, 1, options.thumb_size, options.thumb_size, options)[0]
    result.files["thumb_mesh"] = _write_png(picture, folder / "thumb_mesh.png")


# ---- the stage ------------------------------------------------------------------------------------
def _commit_folder(tmp: Path, final: Path) -> None:
    """Rename ``tmp`` to ``final``, replacing an older export only once the new one is complete."""
    old = None
    if final.exists():
        old = final.with_name(f".old-{final.name}-{uuid.uuid4().hex[:10]}")
        os.replace(final, old)
    os.replace(tmp, final)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def _write_all(run: AssetRun, capture: Capture, folder: Path, options: ExportOptions) -> ExportResult:
    hopg, export = read_inputs(run)
    result = ExportResult()
    mesh = object_mesh(export)
    if mesh is None:
        reason = export["object_mesh"].attrs.get("empty_reason", "no vertices")
        result.skipped["object_mesh"] = f"empty object mesh: {reason}"
        log.warning("export %s: no object mesh files (%s)", _where(run), reason)
    else:
        result.files.update(write_object_mesh(mesh, folder))
    result.files.update(write_hand_meshes(hopg, export, folder))
    result.files["poses_parquet"] = write_poses(hopg, folder / "poses.parquet", run)
    result.files["hands_parquet"] = write_hands(hopg, folder / "hands.parquet")
    video, frames = write_preview_video(hopg, capture, mesh, folder / "preview.mp4", options)
    result.files["preview_mp4"] = video
    write_thumbnails(hopg, capture, mesh, folder, options, result)
    index = {"capture_id": run.capture_id, "run_id": run.run_id, "preview_frames": frames, "skipped": result.skipped,
             "files": {name: {"path": str(p.relative_to(folder)), "bytes": p.stat().st_size}
                       for name, p in result.files.items()}}
    result.files["index_json"] = folder / "index.json"
    result.files["index_json"].write_text(json.dumps(index, indent=1))
    return result


def export_files(run: AssetRun, capture: Capture, options: ExportOptions = ExportOptions()) -> ExportResult:
    """Write the export folder atomically; returns absolute final paths (and what was skipped)."""
    if run.capture_id != capture.capture_id:
        raise ExportError(f"{_where(run)}: capture {capture.capture_id!r} is not this run's capture")
    read_inputs(run)  # fail before creating any folder
    files = files_dir(run)
    files.mkdir(parents=True, exist_ok=True)
    final = files / EXPORT_FOLDER
    tmp = files / f".tmp-{EXPORT_FOLDER}-{uuid.uuid4().hex[:10]}"
    tmp.mkdir()
    try:
        result = _write_all(run, capture, tmp, options)
        _commit_folder(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    result.files = {name: final / p.relative_to(tmp) for name, p in result.files.items()}
    gaussians = dict(run.read_stage(EXPORT_STAGE).attrs.get("files", {})).get("object_gaussians_ply")
    if gaussians and (run.path.parent / gaussians).is_file():
        result.files["object_gaussians_ply"] = run.path.parent / gaussians
    else:
        result.skipped["object_gaussians_ply"] = "the HOPG job's Gaussian PLY is missing"
    return result


def export_run(run: AssetRun, capture: Capture, options: ExportOptions = ExportOptions()) -> dict[str, str]:
    """Export a run's assets (module docstring); name -> path relative to the run's parent folder."""
    result = export_files(run, capture, options)
    return {name: str(p.relative_to(run.path.parent)) for name, p in result.files.items()}


def compact_index(paths: dict[str, str]) -> dict[str, str]:
    """The run-attrs index: every file except per-frame hand meshes, which are listed by folder
    (``hand_meshes_<side>``) so a long sequence does not bloat the run's attributes."""
    out = {k: v for k, v in paths.items() if not k.startswith("hand_")}
    for name, path in paths.items():
        if name.startswith("hand_"):
            side = name.split("_")[1]
            out.setdefault(f"hand_meshes_{side}", str(Path(path).parent))
    return out


def export_stage(run: AssetRun, capture: Capture, options: ExportOptions = ExportOptions()) -> dict[str, Any]:
    """Export, then record the index as run attrs ``exports`` (the HOPG job's ``export/`` stage is
    left as it is: its arrays are this step's inputs). State and timing go under ``export_files``."""
    run.set_stage_state(FILES_STATE, "running")
    started = time.perf_counter()
    try:
        result = export_files(run, capture, options)
    except Exception as exc:
        run.set_stage_state(FILES_STATE, "failed", reason=f"{type(exc).__name__}: {exc}")
        raise
    paths = {name: str(p.relative_to(run.path.parent)) for name, p in result.files.items()}
    index = compact_index(paths)
    run.group.attrs.update({"exports": index, "exports_skipped": dict(result.skipped)})
    run.set_stage_state(FILES_STATE, "succeeded")
    timings = dict(run.group.attrs.get("stage_timings", {}))
    timings[FILES_STATE] = time.perf_counter() - started
    run.group.attrs["stage_timings"] = timings
    return {"capture_id": run.capture_id, "run_id": run.run_id, "files": len(paths),
            "hand_meshes": sum(1 for k in paths if k.startswith("hand_")), "exports": index,
            "skipped": dict(result.skipped)}


__all__ = ["ExportError", "ExportOptions", "ExportResult", "export_run", "export_files", "export_stage",
           "render_turntable", "read_inputs"]
