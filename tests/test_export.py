"""Export of a real (tiny) HOPG run: mesh files, Parquet tables, preview video and thumbnails round
trip through the tools users open them with; a failed export leaves the previous one intact."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
import trimesh
import zarr

from storage.asset_store import AssetStore
from storage.capture_store import CaptureStore
from storage.settings import QualityThresholds
from tasks import export as export_module
from tasks.export import (FILES_STATE, ExportError, ExportOptions, export_run, export_stage, write_hand_meshes)
from tasks.hopg import HopgProfile, run_hopg
from tasks.hopg_inputs import GtNoise
from tasks.quality import QUALITY_STAGE, assess_run, quality_stage
from tasks.synth.capture import SynthConfig, write_synthetic_capture

PROFILE = HopgProfile("export-test", steps=2, views_per_frame=2, max_size=None, held_out_views=2, pose_warmup_steps=1,
                      prune_every=0, background_splats=200, checkpoint_every=100, tsdf_voxel_m=0.004,
                      tsdf_frame_stride=2, backend="tile")
OPTIONS = ExportOptions(turntable_frames=6, min_video_height=96, thumb_size=160)
F, SIZE = 4, 32


@pytest.fixture(scope="module")
def job(tmp_path_factory, pytestconfig):
    """One HOPG run (hands on, collisions off) of a 6-view x 4-frame 32 px capture, then its export."""
    root = tmp_path_factory.mktemp("export")
    captures, assets = CaptureStore(root / "captures"), AssetStore(root / "assets")
    capture = write_synthetic_capture(captures, SynthConfig(views=6, frames=F, size=SIZE, hands=1, seed=4, object="box"),
                                      "cap")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        summary = run_hopg(capture, assets, profile=PROFILE, from_gt_noise=GtNoise(points=300, seed=1),
                           collisions=False, cache_dir=pytestconfig.cache.mkdir("hopg_tetproxy"))
    finally:
        torch.set_num_threads(threads)
    run = assets.open_run("cap", summary["run_id"])
    paths = export_run(run, capture, OPTIONS)
    return run, capture, paths


def _abs(run, rel: str) -> Path:
    return run.path.parent / rel


def test_object_mesh_round_trips_as_ply_obj_and_glb(job) -> None:
    run, _, paths = job
    g = run.read_stage("export")["object_mesh"]
    vertices, faces = g["vertices"][:], g["faces"][:]
    assert len(vertices) > 0
    for ext in ("ply", "obj", "glb"):
        path = _abs(run, paths[f"object_mesh_{ext}"])
        assert path.parent.name == "export" and path.suffix == f".{ext}"
        mesh = trimesh.load(path, force="mesh", process=False)
        assert len(mesh.vertices) == len(vertices) and len(mesh.faces) == len(faces), ext
        np.testing.assert_allclose(mesh.vertices, vertices, atol=1e-6, err_msg=ext)


def test_hand_meshes_one_ply_per_present_frame(job, tmp_path) -> None:
    run, _, paths = job
    ref = run.read_stage("export")["hand_meshes/right"]
    present = run.read_stage("hopg")["hands/right/present"][:]
    hands = sorted(k for k in paths if k.startswith("hand_right_"))
    assert hands == [f"hand_right_{f:06d}" for f in np.flatnonzero(present)]
    for name in hands:
        f = int(name.rsplit("_", 1)[1])
        mesh = trimesh.load(_abs(run, paths[name]), process=False)
        np.testing.assert_allclose(mesh.vertices, ref["vertices"][f], atol=1e-6)
        np.testing.assert_array_equal(mesh.faces, ref["faces"][:])
    # frames where a hand is absent get no file
    g = zarr.open_group(str(tmp_path / "g.zarr"), mode="w")
    g.create_array("hands/left/present", data=np.array([True, False, True]))
    g.create_array("hand_meshes/left/vertices", data=np.zeros((3, 3, 3), np.float32) + np.eye(3, dtype=np.float32))
    g.create_array("hand_meshes/left/faces", data=np.array([[0, 1, 2]]))
    written = write_hand_meshes(g, g, tmp_path)
    assert sorted(written) == ["hand_left_000000", "hand_left_000002"]


def test_parquet_tables_equal_the_hopg_arrays(job) -> None:
    run, _, paths = job
    hopg = run.read_stage("hopg")
    poses = pq.read_table(_abs(run, paths["poses_parquet"]))
    assert poses.column("frame").to_pylist() == list(range(F))
    np.testing.assert_array_equal(np.array(poses.column("object_to_world").to_pylist()).reshape(-1, 4, 4),
                                  hopg["object_to_world"][:])
    np.testing.assert_array_equal(np.array(poses.column("object_to_world_initial").to_pylist()).reshape(-1, 4, 4),
                                  hopg["object_to_world_initial"][:])
    assert poses.schema.metadata[b"run_id"].decode() == run.run_id
    hands = pq.read_table(_abs(run, paths["hands_parquet"])).to_pydict()
    assert hands["side"] == ["right"] * F and hands["frame"] == list(range(F))
    np.testing.assert_array_equal(np.array(hands["pose"]).reshape(F, 16, 3), hopg["hands/right/pose"][:])
    np.testing.assert_array_equal(np.array(hands["transl"]), hopg["hands/right/transl"][:])
    np.testing.assert_array_equal(np.array(hands["betas"]), np.tile(hopg["hands/right/betas"][:], (F, 1)))
    assert hands["present"] == hopg["hands/right/present"][:].tolist()


def test_preview_video_shows_input_beside_render_then_turntable(job) -> None:
    run, capture, paths = job
    renders = run.read_stage("hopg")["heldout_renders"]
    views = renders.attrs["views"]
    factor = -(-OPTIONS.min_video_height // SIZE)
    video = cv2.VideoCapture(str(_abs(run, paths["preview_mp4"])))
    assert video.isOpened()
    frames = []
    while True:
        ok, frame = video.read()
        if not ok:
            break
        frames.append(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))
    video.release()
    assert len(frames) == F * len(views) + OPTIONS.turntable_frames
    assert frames[0].shape == (SIZE * factor, 2 * SIZE * factor, 3)
    # frame 1 of the first held-out view: the render on the right half (below the label band)
    h = SIZE * factor
    right = frames[1][h // 4:, h:].astype(np.float64)
    expected = cv2.resize(renders[1, 0], None, fx=factor, fy=factor, interpolation=cv2.INTER_NEAREST)[h // 4:]
    assert np.abs(right - expected).mean() < 6.0
    left = frames[1][h // 4:, :h].astype(np.float64)
    captured = cv2.resize(capture.frame(views[0], 1), None, fx=factor, fy=factor, interpolation=cv2.INTER_NEAREST)
    assert np.abs(left - captured[h // 4:]).mean() < 6.0
    turntable = np.stack(frames[-OPTIONS.turntable_frames:]).astype(np.float64)
    assert np.abs(np.diff(turntable, axis=0)).mean() > 0.5  # the view turns


def test_thumbnails_are_pngs_for_the_dashboard(job) -> None:
    run, _, paths = job
    for name in ("thumb_input", "thumb_render", "thumb_mesh"):
        path = _abs(run, paths[name])
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
        image = cv2.imread(str(path))
        assert image is not None and max(image.shape[:2]) == OPTIONS.thumb_size, name
        assert image.std() > 2.0, name  # not a blank picture
    index = json.loads(_abs(run, paths["index_json"]).read_text())
    assert set(index["files"]) == set(paths) - {"object_gaussians_ply", "index_json"}


def test_export_stage_records_the_index_and_keeps_export_stage(job) -> None:
    run, capture, _ = job
    before = dict(run.read_stage("export").attrs)
    summary = export_stage(run, capture, OPTIONS)
    exports = run.attrs["exports"]
    assert summary["exports"] == exports and summary["hand_meshes"] == F
    assert exports["hand_meshes_right"].endswith("export/hands/right")
    assert not any(k.startswith("hand_right_") for k in exports)
    for name, rel in exports.items():
        assert _abs(run, rel).exists(), name
    assert exports["object_gaussians_ply"] == before["files"]["object_gaussians_ply"]
    assert run.stage_states[FILES_STATE] == "succeeded" and FILES_STATE in run.attrs["stage_timings"]
    assert dict(run.read_stage("export").attrs) == before  # the HOPG job's stage is untouched


def test_a_failed_export_leaves_the_previous_one(job, monkeypatch) -> None:
    run, capture, paths = job
    mp4 = _abs(run, paths["preview_mp4"])
    stamp = mp4.stat().st_mtime_ns

    def broken(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(export_module, "write_thumbnails", broken)
    with pytest.raises(RuntimeError, match="disk full"):
        export_stage(run, capture, OPTIONS)
    assert mp4.stat().st_mtime_ns == stamp
    assert not list(mp4.parent.parent.glob(".tmp-export-*"))
    assert run.stage_states[FILES_STATE] == "failed"
    assert run.attrs["stage_errors"][FILES_STATE] == "RuntimeError: disk full"


def test_missing_stages_raise_export_error_naming_run_and_stage(job) -> None:
    run, capture, _ = job
    assets = AssetStore(run.path.parent.parent)
    empty = assets.create_run("cap")
    with pytest.raises(ExportError, match=rf"capture 'cap' run '{empty.run_id}': stage hopg/ has no committed "
                                          r"output \(state: never run\)"):
        export_run(empty, capture)
    empty.set_stage_state("hopg", "failed", reason="RuntimeError: out of memory")
    with pytest.raises(ExportError, match=r"state: failed; error: RuntimeError: out of memory"):
        export_stage(empty, capture)
    assert empty.stage_states[FILES_STATE] == "failed"
    assert not (run.path.parent / f"{empty.run_id}.files").exists()


def test_quality_stage_on_the_real_run(job) -> None:
    run, capture, _ = job
    report = assess_run(run, capture, QualityThresholds())
    names = {c.name for c in report.checks}
    assert {"heldout_psnr_db", "max_penetration_mm", "object_jitter_mm", "hand_jitter_mm",
            "object_rotation_err_deg", "finite.hopg/fields/object"} <= names
    assert all(c.passed for c in report.checks if c.name.startswith(("stage.", "finite.")))
    psnr = run.read_stage("hopg").attrs["metrics"]["heldout_psnr_db"]
    assert report.metrics["quality.heldout_psnr_db"] == pytest.approx(psnr, abs=0.05)  # recomputed from the renders
    lenient = QualityThresholds(min_heldout_psnr_db=psnr - 1, max_object_jitter_mm=1e3, max_object_jitter_deg=1e3,
                                max_hand_jitter_mm=1e3, max_hand_mpvpe_mm=1e3, max_surface_accuracy_mm=1e3,
                                max_penetration_mm=1e3, min_albedo_psnr_db=0, max_object_rotation_err_deg=1e3,
                                max_object_translation_err_mm=1e3, min_object_mesh_vertices=1)
    summary = quality_stage(run, capture, lenient)
    assert summary["success"] and run.attrs["success"] is True and run.has_stage(QUALITY_STAGE)
    strict = quality_stage(run, capture, QualityThresholds(min_heldout_psnr_db=psnr + 1))
    assert not strict["success"] and "held-out PSNR" in run.attrs["failure_reason"]
