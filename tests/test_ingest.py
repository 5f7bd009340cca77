"""Ingest: landing folders of every kind become captures; every bad input is refused clearly."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from storage.capture_store import CaptureStore
from storage.manifest import Manifest
from tasks.ingest import IngestError, ingest_capture

from conftest import make_landing, small_rig
from tasks.landing import write_landing
from tasks.synth.toy_scene import render_box_frames

REPO = Path(__file__).resolve().parents[1]


def stores(root: Path) -> tuple[CaptureStore, Manifest]:
    return CaptureStore(root / "captures"), Manifest(root / "manifest")


@pytest.mark.parametrize("calibration", ["hostpg-json", "easymocap-yaml", "colmap-text"])
def test_png_landing_is_ingested_losslessly_with_its_cameras(tmp_path: Path, calibration: str) -> None:
    folder, rig, frames = make_landing(tmp_path / "land", calibration=calibration)
    store, manifest = stores(tmp_path)
    summary = ingest_capture(folder, store, manifest, capture_id="cap", fps=30.0)
    cap = store.open("cap")
    assert (summary.n_views, summary.n_frames, summary.width, summary.height) == (4, 6, 64, 48)
    np.testing.assert_array_equal(cap.chunk(0, 6), frames)
    assert cap.cameras.names == rig.names
    np.testing.assert_allclose(cap.cameras.world_to_cam, rig.world_to_cam, atol=1e-9)
    np.testing.assert_allclose(cap.cameras.K, rig.K, atol=1e-9)
    row = manifest.get("cap")
    assert row["success"] is True and row["stage_states"] == {"ingest": "succeeded"}
    assert row["n_views"] == 4 and row["content_hash"] == cap.content_hash


@pytest.mark.parametrize("codec, min_psnr", [("h264", 40.0), ("mp4v", 30.0)])
def test_video_landing_round_trips_within_codec_loss(tmp_path: Path, codec: str, min_psnr: float) -> None:
    rig = small_rig(4, (128, 128))
    frames = np.stack(list(render_box_frames(rig, 6)))
    folder = write_landing(tmp_path / "land", rig, iter(frames), fps=30.0, media="video", codec=codec)
    store, _ = stores(tmp_path)
    ingest_capture(folder, store, capture_id="vid")
    got = store.open("vid").chunk(0, 6).astype(np.float64)
    psnr = 10 * np.log10(255.0**2 / np.mean((got - frames) ** 2))
    assert psnr > min_psnr, f"{codec} round trip PSNR {psnr:.1f} dB"
    assert store.open("vid").fps == 30.0


def test_reingesting_unchanged_inputs_resumes_instead_of_rewriting(tmp_path: Path) -> None:
    folder, _, _ = make_landing(tmp_path / "land")
    store, manifest = stores(tmp_path)
    first = ingest_capture(folder, store, manifest, capture_id="cap")
    stamp = (store.path("cap") / "zarr.json").stat().st_mtime_ns
    again = ingest_capture(folder, store, manifest, capture_id="cap")
    assert again == first and (store.path("cap") / "zarr.json").stat().st_mtime_ns == stamp
    (folder / "frames" / "cam00" / "000000.png").write_bytes(
        (folder / "frames" / "cam00" / "000001.png").read_bytes())
    with pytest.raises(IngestError, match="already exists with different content"):
        ingest_capture(folder, store, manifest, capture_id="cap")
    ingest_capture(folder, store, manifest, capture_id="cap", overwrite=True)


def _edit_calibration(folder: Path, edit) -> None:
    path = folder / "calibration.json"
    doc = json.loads(path.read_text())
    edit(doc["cameras"])
    path.write_text(json.dumps(doc))


def _set_fps(fps: float):
    def edit(folder: Path) -> None:
        path = folder / "calibration.json"
        doc = json.loads(path.read_text())
        doc["fps"] = fps  # json writes NaN / Infinity, and Python's json (like many rigs' tools) reads them
        path.write_text(json.dumps(doc))
    return edit


def _garbage_video(folder: Path) -> None:
    (folder / "videos" / "cam01.mp4").write_bytes(os.urandom(4096))


def _truncated_video(folder: Path) -> None:
    # MJPG in AVI keeps its frame count in the header and decodes until the cut.
    path = folder / "videos" / "cam02.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (64, 48))
    rng = np.random.default_rng(0)
    for _ in range(6):  # noise: big frames, so the cut falls in the frame data, not the header
        writer.write(rng.integers(0, 256, (48, 64, 3), dtype=np.uint8))
    writer.release()
    data = path.read_bytes()
    path.write_bytes(data[: len(data) * 3 // 4])
    (folder / "videos" / "cam02.mp4").unlink()


def _drop_frames(folder: Path) -> None:
    for name in ("000004.png", "000005.png"):
        (folder / "frames" / "cam01" / name).unlink()


REFUSALS = [
    ("video", _garbage_video, r"videos/cam01.mp4: unreadable video"),
    ("video", _truncated_video, r"videos/cam02.avi: truncated video: decoding stopped at frame \d of 6"),
    ("frames", lambda f: shutil.rmtree(f / "frames" / "cam02"), r"cameras without video: cam02 \(calibration.json lists them"),
    ("frames", lambda f: shutil.copytree(f / "frames" / "cam00", f / "frames" / "spare"), r"videos without camera: .*frames/spare \(not in calibration.json\)"),
    ("frames", _drop_frames, r"frame counts differ: .*frames/cam01 has 4 frames; the others have 6 \(use --trim to cut all cameras to 4\)"),
    ("frames", lambda f: _edit_calibration(f, lambda c: c[3].update(width=80)), r"frames/cam03: frames are 64x48, calibration.json says 80x48 for camera 'cam03'"),
    ("frames", lambda f: _edit_calibration(f, lambda c: c[1]["world_to_cam"][0].__setitem__(3, float("nan"))), r"camera 'cam01': world_to_cam has non-finite entries"),
    ("frames", lambda f: _edit_calibration(f, lambda c: c[2]["world_to_cam"][1].__setitem__(1, 2.0)), r"camera 'cam02': world_to_cam is not rigid"),
    ("frames", lambda f: _edit_calibration(f, lambda c: c[0]["K"][0].__setitem__(0, 0.0)), r"camera 'cam00': K has non-positive focal length"),
    ("frames", lambda f: (f / "frames" / "cam00" / "000003.png").write_bytes(b"not a png"), r"frames/cam00/000003.png: unreadable image"),
    ("frames", lambda f: (f / "frames" / "cam00" / "000003.png").unlink(), r"frames/cam00: frames missing from the sequence: 3"),
    ("frames", lambda f: (f / "calibration.json").unlink(), r"no calibration found"),
    ("frames", _set_fps(-5), r"calibration.json: fps is -5; a frame rate must be a positive finite number"),
    ("frames", _set_fps(0), r"calibration.json: fps is 0; a frame rate must be a positive"),
    ("frames", _set_fps(float("nan")), r"calibration.json: fps is nan; a frame rate must be a positive"),
    ("frames", _set_fps(float("inf")), r"calibration.json: fps is inf; a frame rate must be a positive"),
]


@pytest.mark.parametrize("media, damage, message", REFUSALS, ids=[r[2][:52] for r in REFUSALS])
def test_bad_landing_is_refused_recorded_and_leaves_no_capture(tmp_path: Path, media, damage, message) -> None:
    folder, _, _ = make_landing(tmp_path / "land", media=media)
    damage(folder)
    store, manifest = stores(tmp_path)
    with pytest.raises(IngestError, match=message):
        ingest_capture(folder, store, manifest, capture_id="bad")
    assert store.list() == [] and not store.path("bad").exists()
    assert not store.tmp_dir.exists() or list(store.tmp_dir.iterdir()) == []
    row = manifest.get("bad")
    assert row["success"] is False and row["stage_states"] == {"ingest": "failed"}
    assert row["failure_reason"].startswith("ingest: ")


def test_trim_cuts_all_cameras_to_the_shortest(tmp_path: Path) -> None:
    folder, _, frames = make_landing(tmp_path / "land")
    _drop_frames(folder)
    store, _ = stores(tmp_path)
    ingest_capture(folder, store, capture_id="cap", trim=True)
    cap = store.open("cap")
    assert cap.n_frames == 4
    np.testing.assert_array_equal(cap.chunk(0, 4), frames[:4])
    assert "trimmed to 4 frames" in cap.attrs["ingest_notes"][0]


def test_killed_ingest_leaves_nothing_valid_and_a_rerun_succeeds(tmp_path: Path) -> None:
    folder, _, frames = make_landing(tmp_path / "land", n_views=4, n_frames=200, size=(96, 72))
    home = tmp_path / "home"
    env = {**os.environ, "HOSTPG_HOME": str(home)}
    proc = subprocess.Popen([sys.executable, "-m", "flows.cli", "ingest", str(folder), "--id", "big"],
                            cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    store = CaptureStore(home / "captures")
    deadline = time.monotonic() + 60
    written = 0
    while time.monotonic() < deadline and proc.poll() is None:
        chunks = list(store.tmp_dir.glob("*/frames/c.*")) if store.tmp_dir.exists() else []
        written = len(chunks)
        if written >= 100:
            proc.send_signal(signal.SIGKILL)
            break
        time.sleep(0.002)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL, f"ingest ended before it was killed ({written} chunks)"
    assert store.list() == [] and not store.path("big").exists()
    assert any(store.tmp_dir.iterdir())  # the half-written temporary is there ...
    ingest_capture(folder, store, Manifest(home / "manifest"), capture_id="big")
    assert store.list() == ["big"]
    assert list(store.tmp_dir.iterdir()) == []  # ... and the re-run removed it
    np.testing.assert_array_equal(store.open("big").chunk(0, 200), frames)


@pytest.mark.parametrize("fps", [-5.0, 0.0])
def test_a_bad_fps_option_is_refused(tmp_path: Path, fps: float) -> None:
    folder, _, _ = make_landing(tmp_path / "land")
    store, _ = stores(tmp_path)
    with pytest.raises(IngestError, match=f"--fps: fps is {fps:g}; a frame rate must be a positive finite number"):
        ingest_capture(folder, store, capture_id="cap", fps=fps)
    assert store.list() == []


@pytest.mark.parametrize("capture_id", ["../../x", "/abs", "", "a/b", ".hidden"])
def test_an_invalid_capture_id_is_refused_before_anything_is_written(tmp_path: Path, capture_id: str) -> None:
    folder, _, _ = make_landing(tmp_path / "land")
    store, manifest = stores(tmp_path)
    with pytest.raises(IngestError, match=r"^--id: invalid capture id .*: use letters, digits"):
        ingest_capture(folder, store, manifest, capture_id=capture_id)
    assert store.list() == [] and manifest.rows() == []
    assert not (tmp_path / "x").exists() and not (tmp_path.parent / "x").exists()
