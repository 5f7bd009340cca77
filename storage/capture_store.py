"""The capture store: one Zarr v3 group per capture, written atomically, read in HOST chunks.

Layout (ARCHITECTURE.md)::

    captures/<capture_id>.zarr   attrs: schema, capture_id, fps, n_views, n_frames, height,
                                 width, source, content_hash, complete
      cameras/K (V,3,3) f8, cameras/dist (V,5) f8, cameras/world_to_cam (V,4,4) f8
      frames (V,F,H,W,3) u1, one image per chunk
      gt/ (synthetic captures only)

Atomicity: a capture is written under ``captures/.tmp/`` and only renamed to its final name
after every frame is written and ``complete`` is set, so a killed writer never leaves a group
that :meth:`CaptureStore.list` reports; the leftover temp folder is removed by the next writer.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import socket
import time
import uuid
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np
import zarr

from storage.cameras import CameraRig
from storage.chunk_io import ImageArrayReader, ImageArrayWriter, create_image_array

CAPTURE_SCHEMA = "hostpg.capture/1"
STALE_GRACE_S = 60.0
CAPTURE_ID_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")


class CaptureError(Exception):
    """A capture that cannot be created, found or read; the message says which and why."""


def check_capture_id(capture_id: str) -> str:
    if not CAPTURE_ID_PATTERN.match(capture_id) or capture_id.endswith(".zarr"):
        raise CaptureError(
            f"invalid capture id {capture_id!r}: use letters, digits, '.', '_' or '-' "
            "(starting with a letter or digit, at most 128 characters)")
    return capture_id


def sanitize_capture_id(name: str) -> str:
    """A valid capture id derived from a folder name (used when ``--id`` is not given)."""
    cleaned = re.sub(r"[^A-Za-z0-9._-]+", "-", name).strip("-._") or "capture"
    return check_capture_id(cleaned[:128])


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def directory_size(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


@dataclass(frozen=True)
class CaptureSummary:
    capture_id: str
    path: Path
    n_views: int
    n_frames: int
    height: int
    width: int
    fps: float
    content_hash: str
    source: str


class Capture:
    """A committed capture, opened read-only. Frames are read lazily, chunk by chunk."""

    def __init__(self, path: Path) -> None:
        self.path = path
        try:
            self.group = zarr.open_group(str(path), mode="r")
        except (FileNotFoundError, zarr.errors.GroupNotFoundError) as exc:
            raise CaptureError(f"{path}: not a Zarr group") from exc
        self.attrs: dict[str, Any] = dict(self.group.attrs)
        if self.attrs.get("schema") != CAPTURE_SCHEMA or not self.attrs.get("complete"):
            raise CaptureError(f"{path}: not a complete {CAPTURE_SCHEMA} group")
        self.frames_array: zarr.Array = self.group["frames"]
        self._frames = ImageArrayReader(self.frames_array)
        self._cameras: CameraRig | None = None

    # ---- metadata ---------------------------------------------------------------------
    @property
    def capture_id(self) -> str:
        return self.attrs["capture_id"]

    @property
    def n_views(self) -> int:
        return int(self.attrs["n_views"])

    @property
    def n_frames(self) -> int:
        return int(self.attrs["n_frames"])

    @property
    def height(self) -> int:
        return int(self.attrs["height"])

    @property
    def width(self) -> int:
        return int(self.attrs["width"])

    @property
    def fps(self) -> float:
        return float(self.attrs["fps"])

    @property
    def content_hash(self) -> str:
        return self.attrs["content_hash"]

    @property
    def has_ground_truth(self) -> bool:
        return "gt" in self.group

    @property
    def cameras(self) -> CameraRig:
        if self._cameras is None:
            cams = self.group["cameras"]
            n = self.n_views
            self._cameras = CameraRig(
                names=list(cams.attrs["names"]), K=cams["K"][:], dist=cams["dist"][:],
                world_to_cam=cams["world_to_cam"][:], width=[self.width] * n,
                height=[self.height] * n, fps=self.fps)
        return self._cameras

    def summary(self) -> CaptureSummary:
        return CaptureSummary(self.capture_id, self.path, self.n_views, self.n_frames, self.height,
                              self.width, self.fps, self.content_hash, self.attrs.get("source", ""))

    def size_bytes(self) -> int:
        return directory_size(self.path)

    # ---- frames -----------------------------------------------------------------------
    def frame(self, view: int, frame: int) -> np.ndarray:
        """One image: [H, W, 3] uint8 RGB."""
        self._check_index(view, frame)
        return self._frames.block([view], [frame])[0, 0]

    def chunk(self, start: int, n_frames: int, views: Sequence[int] | None = None) -> np.ndarray:
        """Frames start..start+n_frames-1 of the given views (default all): [F, V, H, W, 3] uint8.

        The frame-major order is HOST's input order (B, F, V, ...).
        """
        views = list(range(self.n_views)) if views is None else [int(v) for v in views]
        if n_frames < 1:
            raise CaptureError(f"{self.capture_id}: chunk of {n_frames} frames")
        for v in views:
            self._check_index(v, start)
        self._check_index(views[0], start + n_frames - 1)
        return self._frames.block(views, range(start, start + n_frames))

    def ground_truth_block(self, name: str, start: int, n_frames: int,
                           views: Sequence[int] | None = None) -> np.ndarray:
        """A per-(view, frame) ground-truth array (masks, depth, albedo): [F, V, ...]."""
        if not self.has_ground_truth or name not in self.group["gt"]:
            raise CaptureError(f"{self.capture_id}: no ground truth {name!r}")
        views = list(range(self.n_views)) if views is None else [int(v) for v in views]
        return ImageArrayReader(self.group["gt"][name]).block(views, range(start, start + n_frames))

    def _check_index(self, view: int, frame: int) -> None:
        if not 0 <= view < self.n_views:
            raise CaptureError(f"{self.capture_id}: view {view} out of range [0, {self.n_views})")
        if not 0 <= frame < self.n_frames:
            raise CaptureError(f"{self.capture_id}: frame {frame} out of range [0, {self.n_frames})")

    # ---- integrity --------------------------------------------------------------------
    def compute_content_hash(self) -> str:
        """Recompute the content hash from the stored cameras and frames (slow: reads all)."""
        hasher = ContentHasher(self.cameras)
        for f in range(self.n_frames):
            hasher.add_frame(self.chunk(f, 1)[0])
        return hasher.hexdigest()


class ContentHasher:
    """SHA-256 over the cameras then every frame in (frame, view) order, as written.

    SHA-256 rather than blake2b: CPUs with SHA extensions hash it twice as fast (measured
    1.4 vs 0.64 GB/s here), and ingest hashes every byte it stores.
    """

    def __init__(self, rig: CameraRig) -> None:
        self._h = hashlib.sha256()
        for arr in (rig.K, rig.dist[:, :5], rig.world_to_cam):
            self._h.update(np.ascontiguousarray(arr, dtype="<f8").tobytes())
        self._h.update(json.dumps(rig.names).encode())

    def add_frame(self, images: np.ndarray) -> None:
        self._h.update(np.ascontiguousarray(images, dtype=np.uint8).tobytes())

    def hexdigest(self) -> str:
        return "sha256:" + self._h.hexdigest()


class CaptureWriter:
    """Streams one capture into a temporary group; :meth:`commit` makes it visible.

    Frames must be written in order, one frame (all views) at a time, so the content hash
    is computed on the fly and a commit can verify that nothing is missing.
    """

    def __init__(self, store: "CaptureStore", capture_id: str, rig: CameraRig, n_frames: int,
                 height: int, width: int, fps: float, source: str, overwrite: bool,
                 extra_attrs: dict[str, Any] | None = None) -> None:
        self.store = store
        self.capture_id = check_capture_id(capture_id)
        self.final_path = store.path(capture_id)
        if store.exists(capture_id) and not overwrite:
            raise CaptureError(f"capture {capture_id!r} already exists at {self.final_path} "
                               "(use --overwrite to replace it)")
        store.tmp_dir.mkdir(parents=True, exist_ok=True)
        self.tmp_path = store.tmp_dir / f"{capture_id}.{uuid.uuid4().hex[:12]}.zarr"
        self.rig = rig
        self.n_frames, self.height, self.width = n_frames, height, width
        self.group = zarr.open_group(str(self.tmp_path), mode="w", zarr_format=3)
        (self.tmp_path / "writer.json").write_text(json.dumps(
            {"pid": os.getpid(), "host": socket.gethostname()}))
        self.group.attrs.update({
            "schema": CAPTURE_SCHEMA, "capture_id": capture_id, "fps": float(fps),
            "n_views": len(rig), "n_frames": n_frames, "height": height, "width": width,
            "source": source, "complete": False, **(extra_attrs or {})})
        cams = self.group.create_group("cameras")
        cams.attrs["names"] = list(rig.names)
        cams.create_array("K", data=rig.K.astype(np.float64))
        cams.create_array("dist", data=rig.dist[:, :5].astype(np.float64))
        cams.create_array("world_to_cam", data=rig.world_to_cam.astype(np.float64))
        self.frames = create_image_array(self.group, "frames", len(rig), n_frames, (height, width, 3), "uint8")
        self._frames_writer = ImageArrayWriter(self.frames)
        self._hasher = ContentHasher(rig)
        # One worker keeps frames in order; hashlib releases the GIL, so hashing overlaps writes.
        self._hash_thread = ThreadPoolExecutor(max_workers=1, thread_name_prefix="hostpg-hash")
        self._hash_pending: Future | None = None
        self.frames_written = 0
        self._done = False

    def write_frame(self, frame: int, images: np.ndarray) -> None:
        """Write frame ``frame`` of every view: images [V, H, W, 3] uint8 RGB."""
        expected = (len(self.rig), self.height, self.width, 3)
        if frame != self.frames_written:
            raise CaptureError(f"{self.capture_id}: frame {frame} written out of order "
                               f"(next expected {self.frames_written})")
        if images.shape != expected or images.dtype != np.uint8:
            raise CaptureError(f"{self.capture_id}: frame {frame} has shape {images.shape} "
                               f"{images.dtype}, expected {expected} uint8")
        self._frames_writer.write_frame(frame, images)
        if self._hash_pending is not None:
            self._hash_pending.result()
        self._hash_pending = self._hash_thread.submit(self._hasher.add_frame, images)
        self.frames_written += 1

    def ground_truth_group(self) -> zarr.Group:
        """The ``gt/`` subgroup, for synthetic captures to fill before commit."""
        return self.group.require_group("gt")

    def commit(self) -> Capture:
        if self.frames_written != self.n_frames:
            raise CaptureError(f"{self.capture_id}: commit after {self.frames_written} of "
                               f"{self.n_frames} frames")
        if self._hash_pending is not None:
            self._hash_pending.result()
        self._hash_thread.shutdown()
        self.group.attrs.update({"content_hash": self._hasher.hexdigest(), "complete": True})
        (self.tmp_path / "writer.json").unlink()
        replaced = None
        if self.final_path.exists():
            replaced = self.store.tmp_dir / f"{self.capture_id}.{uuid.uuid4().hex[:12]}.replaced"
            os.replace(self.final_path, replaced)
        os.replace(self.tmp_path, self.final_path)
        if replaced is not None:
            shutil.rmtree(replaced, ignore_errors=True)
        self._done = True
        return Capture(self.final_path)

    def abort(self) -> None:
        self._hash_thread.shutdown(cancel_futures=True)
        if not self._done:
            shutil.rmtree(self.tmp_path, ignore_errors=True)
            self._done = True

    def __enter__(self) -> "CaptureWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if not self._done:
            self.abort()  # leaving the block without commit() discards the capture


class CaptureStore:
    """All captures under ``<home>/captures``."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)

    @property
    def tmp_dir(self) -> Path:
        return self.root / ".tmp"

    def path(self, capture_id: str) -> Path:
        return self.root / f"{check_capture_id(capture_id)}.zarr"

    def exists(self, capture_id: str) -> bool:
        return self.validate(capture_id) == []

    def list(self) -> list[str]:
        """Ids of valid (complete, committed) captures, sorted."""
        if not self.root.is_dir():
            return []
        ids = [p.name[:-5] for p in self.root.glob("*.zarr") if p.is_dir()]
        return sorted(i for i in ids if CAPTURE_ID_PATTERN.match(i) and self.validate(i) == [])

    def validate(self, capture_id: str) -> list[str]:
        """Problems that make a capture unusable ([] = valid). Cheap: metadata and shapes only."""
        path = self.path(capture_id)
        if not (path / "zarr.json").is_file():
            return [f"{path}: no such capture"]
        try:
            group = zarr.open_group(str(path), mode="r")
            attrs = dict(group.attrs)
        except Exception as exc:  # any unreadable metadata makes it invalid, whatever the cause
            return [f"{path}: unreadable group metadata ({exc})"]
        problems = []
        if attrs.get("schema") != CAPTURE_SCHEMA:
            problems.append(f"{path}: schema {attrs.get('schema')!r}, expected {CAPTURE_SCHEMA!r}")
        if not attrs.get("complete"):
            problems.append(f"{path}: incomplete (its writer did not commit)")
        if problems:
            return problems
        try:
            V, F, H, W = (int(attrs[k]) for k in ("n_views", "n_frames", "height", "width"))
            shapes = {"frames": (V, F, H, W, 3), "cameras/K": (V, 3, 3), "cameras/dist": (V, 5),
                      "cameras/world_to_cam": (V, 4, 4)}
            for name, shape in shapes.items():
                if tuple(group[name].shape) != shape:
                    problems.append(f"{path}: {name} has shape {group[name].shape}, expected {shape}")
            if len(group["cameras"].attrs.get("names", [])) != V:
                problems.append(f"{path}: cameras/names does not list {V} cameras")
        except (KeyError, ValueError, TypeError) as exc:
            problems.append(f"{path}: missing or malformed entry ({exc})")
        return problems

    def open(self, capture_id: str) -> Capture:
        problems = self.validate(capture_id)
        if problems:
            known = ", ".join(self.list()) or "none"
            raise CaptureError("; ".join(problems) + f" (valid captures: {known})")
        return Capture(self.path(capture_id))

    def create(self, capture_id: str, rig: CameraRig, n_frames: int, height: int, width: int,
               fps: float, source: str, overwrite: bool = False,
               extra_attrs: dict[str, Any] | None = None) -> CaptureWriter:
        self.root.mkdir(parents=True, exist_ok=True)
        self.remove_stale_temporaries()
        return CaptureWriter(self, capture_id, rig, n_frames, height, width, fps, source,
                             overwrite, extra_attrs)

    def delete(self, capture_id: str) -> None:
        shutil.rmtree(self.path(capture_id), ignore_errors=True)

    def remove_stale_temporaries(self) -> list[Path]:
        """Delete temp groups whose writer process on this host is gone (killed ingests)."""
        removed = []
        if not self.tmp_dir.is_dir():
            return removed
        host = socket.gethostname()
        for tmp in self.tmp_dir.iterdir():
            info_path = tmp / "writer.json"
            try:
                info = json.loads(info_path.read_text())
                alive = info.get("host") != host or _pid_alive(int(info["pid"]))
            except (OSError, ValueError, KeyError):
                # No writer record: a replaced capture, a torn write, or a writer that has
                # created its folder but not yet its record; give the last a grace period.
                alive = time.time() - tmp.stat().st_mtime < STALE_GRACE_S
            if not alive:
                shutil.rmtree(tmp, ignore_errors=True)
                removed.append(tmp)
        return removed

    def iter_captures(self) -> Iterator[Capture]:
        for capture_id in self.list():
            yield Capture(self.path(capture_id))
