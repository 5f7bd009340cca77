"""Ingest: a landing folder (one video or image folder per camera + a calibration) -> a capture.

The stage validates everything it can before writing (cameras vs media, frame counts, image
sizes, calibration sanity), then streams frames into the capture store: a decoder thread
reads one frame of every camera while the store compresses and writes the previous one.
A refused capture is recorded in the manifest with its reason and leaves no valid group.
"""

from __future__ import annotations

import hashlib
import logging
import queue
import threading
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from storage.calibration import read_calibration
from storage.cameras import CalibrationError, CameraRig, check_fps
from storage.capture_store import CaptureError, CaptureStore, CaptureSummary, check_capture_id, sanitize_capture_id
from storage.manifest import Manifest
from tasks.frame_sources import FrameSource, SourceError, SourceInfo, find_sources

log = logging.getLogger(__name__)
FPS_TOLERANCE = 1e-3


class IngestError(ValueError):
    """The landing folder cannot become a capture; the message names the file and problem."""


@dataclass(frozen=True)
class IngestPlan:
    """What ingest will write, decided before a single frame is stored."""

    capture_id: str
    rig: CameraRig
    sources: list[FrameSource]
    n_frames: int
    height: int
    width: int
    fps: float
    calibration_format: str
    fingerprint: str
    notes: list[str]


def source_fingerprint(landing: Path, trim: bool) -> str:
    """Identity of the landing folder's files (names, sizes, mtimes): same inputs, same capture."""
    h = hashlib.blake2b(digest_size=16)
    for path in sorted(p for p in landing.rglob("*") if p.is_file()):
        st = path.stat()
        h.update(f"{path.relative_to(landing)}|{st.st_size}|{st.st_mtime_ns}\n".encode())
    h.update(f"trim={trim}".encode())
    return h.hexdigest()


def _check_frame_counts(infos: dict[str, SourceInfo], media: dict[str, str], trim: bool) -> tuple[int, list[str]]:
    counts = {name: info.n_frames for name, info in infos.items()}
    shortest = min(counts.values())
    if len(set(counts.values())) == 1:
        return shortest, []
    majority = Counter(counts.values()).most_common(1)[0][0]
    odd = [f"{media[n]} has {c} frames" for n, c in counts.items() if c != majority]
    detail = f"{'; '.join(odd)}; the others have {majority}"
    if not trim:
        raise IngestError(f"frame counts differ: {detail} (use --trim to cut all cameras to {shortest})")
    return shortest, [f"trimmed to {shortest} frames: {detail}"]


def plan_ingest(landing: Path, capture_id: str | None = None, trim: bool = False,
                fps: float | None = None) -> IngestPlan:
    """Validate a landing folder and decide the capture's shape; raises IngestError.

    The plan's sources stay open (probed decoders); stream them or call ``close_sources``.
    """
    sources: list[FrameSource] = []
    try:
        return _plan(landing, capture_id, trim, fps, sources)
    except BaseException:
        close_sources(sources)
        raise


def close_sources(sources: list[FrameSource]) -> None:
    for source in sources:
        source.close()


def _plan(landing: Path, capture_id: str | None, trim: bool, fps: float | None,
          opened: list[FrameSource]) -> IngestPlan:
    landing = Path(landing)
    if not landing.is_dir():
        raise IngestError(f"{landing}: not a folder")
    try:
        rig, fmt = read_calibration(landing)
        sources = find_sources(landing)
    except (CalibrationError, SourceError) as exc:
        raise IngestError(str(exc)) from exc
    calib_name = {"hostpg-json": "calibration.json", "easymocap-yaml": "intri.yml/extri.yml",
                  "colmap-text": "cameras.txt/images.txt"}[fmt]
    media = {n: str(s.path if hasattr(s, "path") else s.folder) for n, s in sources.items()}
    no_media = [n for n in rig.names if n not in sources]
    no_camera = [media[n] for n in sources if n not in rig.names]
    if no_media:
        raise IngestError(f"cameras without video: {', '.join(no_media)} ({calib_name} lists them; "
                          f"no videos/<camera>.* or frames/<camera>/ found)")
    if no_camera:
        raise IngestError(f"videos without camera: {', '.join(no_camera)} (not in {calib_name})")
    try:
        rig.validate(str(landing / calib_name.split("/")[0]))
    except CalibrationError as exc:
        raise IngestError(str(exc)) from exc
    ordered = [sources[n] for n in rig.names]
    opened.extend(ordered)
    try:
        infos = {n: s.probe() for n, s in zip(rig.names, ordered)}
    except SourceError as exc:
        raise IngestError(str(exc)) from exc

    for i, name in enumerate(rig.names):
        info = infos[name]
        cw, ch = int(rig.width[i]), int(rig.height[i])
        if (cw, ch) != (0, 0) and (cw, ch) != (info.width, info.height):
            raise IngestError(f"{media[name]}: frames are {info.width}x{info.height}, "
                              f"{calib_name} says {cw}x{ch} for camera {name!r}")
        rig.width[i], rig.height[i] = info.width, info.height
    sizes = {(i.width, i.height) for i in infos.values()}
    if len(sizes) > 1:
        listing = ", ".join(f"{n} {i.width}x{i.height}" for n, i in infos.items())
        raise IngestError(f"cameras have different image sizes ({listing}); one capture needs one resolution")

    n_frames, notes = _check_frame_counts(infos, media, trim)
    video_fps = {i.fps for i in infos.values() if i.fps is not None}
    if len(video_fps) > 1 and max(video_fps) - min(video_fps) > FPS_TOLERANCE * max(video_fps):
        listing = ", ".join(f"{media[n]} {i.fps:g}" for n, i in infos.items() if i.fps)
        raise IngestError(f"videos are not synchronised: frame rates differ ({listing})")
    if fps is not None:
        try:
            check_fps(fps, "--fps")
        except CalibrationError as exc:
            raise IngestError(str(exc)) from exc
    chosen = fps or rig.fps or (video_fps.pop() if video_fps else None)
    if chosen is None:
        raise IngestError(f"{landing}: frame rate unknown: put 'fps' in calibration.json or pass --fps")
    if rig.fps and video_fps and abs(min(video_fps) - rig.fps) > FPS_TOLERANCE * rig.fps and not fps:
        raise IngestError(f"{calib_name} says {rig.fps:g} fps but the videos are {min(video_fps):g} fps")
    rig.fps = float(chosen)
    width, height = sizes.pop()
    return IngestPlan(
        capture_id=capture_id or sanitize_capture_id(landing.name), rig=rig, sources=ordered,
        n_frames=n_frames, height=height, width=width, fps=float(chosen), calibration_format=fmt,
        fingerprint=source_fingerprint(landing, trim), notes=notes)


def _decode_frames(plan: IngestPlan, out: "queue.Queue", stop: threading.Event) -> None:
    """Producer: put [V, H, W, 3] frames (or the exception that ended decoding) on ``out``."""
    try:
        streams = [s.bgr_frames(plan.n_frames) for s in plan.sources]
        shape = (len(streams), plan.height, plan.width, 3)
        for _ in range(plan.n_frames):
            frame = np.empty(shape, np.uint8)  # converted in place: no stacking copy
            for v, stream in enumerate(streams):
                bgr = next(stream)
                if bgr.shape != shape[1:]:
                    raise SourceError(f"{plan.sources[v]}: a frame is {bgr.shape[1]}x{bgr.shape[0]}, "
                                      f"the capture is {plan.width}x{plan.height}")
                cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB, dst=frame[v])
            while not stop.is_set():
                try:
                    out.put(frame, timeout=0.1)
                    break
                except queue.Full:
                    continue
            if stop.is_set():
                return
        out.put(None)
    except BaseException as exc:  # handed to the consumer, which re-raises it
        out.put(exc)


def iter_decoded(plan: IngestPlan, prefetch: int = 4) -> Iterator[np.ndarray]:
    """Frames [V, H, W, 3] decoded in a background thread, at most ``prefetch`` ahead."""
    frames: queue.Queue = queue.Queue(maxsize=prefetch)
    stop = threading.Event()
    thread = threading.Thread(target=_decode_frames, args=(plan, frames, stop), daemon=True)
    thread.start()
    try:
        while True:
            item = frames.get()
            if item is None:
                return
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()
        thread.join(timeout=5)


def ingest_capture(landing: Path, store: CaptureStore, manifest: Manifest | None = None, *,
                   capture_id: str | None = None, trim: bool = False, overwrite: bool = False,
                   fps: float | None = None, progress: bool = False) -> CaptureSummary:
    """Ingest ``landing`` into ``store``; re-ingesting unchanged inputs returns the existing capture.

    Failures raise IngestError after recording ``ingest: failed`` and the reason in the manifest.
    """
    landing = Path(landing).resolve()
    started = time.perf_counter()
    try:  # refused before anything is read or recorded: no manifest row can carry an invalid id
        cid = check_capture_id(capture_id) if capture_id is not None else sanitize_capture_id(landing.name)
    except CaptureError as exc:
        raise IngestError(f"--id: {exc}") from exc
    try:
        plan = plan_ingest(landing, cid, trim=trim, fps=fps)
        if store.exists(cid):
            existing = store.open(cid)
            if existing.attrs.get("source_fingerprint") == plan.fingerprint and not overwrite:
                log.info("capture %s already ingested from unchanged inputs", cid)
                close_sources(plan.sources)
                return existing.summary()
            if not overwrite:
                close_sources(plan.sources)
                raise IngestError(f"capture {cid!r} already exists with different content "
                                  "(use --overwrite to replace it)")
        summary = _write_capture(plan, store, landing, overwrite, progress)
    except (IngestError, CaptureError, SourceError) as exc:
        if manifest is not None:
            manifest.update(cid, kind="capture", stage_states={"ingest": "failed"}, success=False,
                            failure_reason=f"ingest: {exc}", capture_path=str(store.path(cid)))
        raise IngestError(str(exc)) from exc
    if manifest is not None:
        manifest.update(
            cid, kind="capture", capture_path=str(summary.path), n_views=summary.n_views,
            n_frames=summary.n_frames, height=summary.height, width=summary.width, fps=summary.fps,
            size_bytes=store.open(cid).size_bytes(), content_hash=summary.content_hash,
            stage_states={"ingest": "succeeded"},
            stage_timings={"ingest": time.perf_counter() - started}, success=True,
            clear=("failure_reason",))
    return summary


def _write_capture(plan: IngestPlan, store: CaptureStore, landing: Path, overwrite: bool,
                   progress: bool) -> CaptureSummary:
    extra = {"source_fingerprint": plan.fingerprint, "calibration_format": plan.calibration_format,
             "ingest_notes": plan.notes}
    with store.create(plan.capture_id, plan.rig, plan.n_frames, plan.height, plan.width, plan.fps,
                      source=str(landing), overwrite=overwrite, extra_attrs=extra) as writer:
        frames = iter_decoded(plan)
        if progress:
            from rich.progress import track

            frames = track(frames, total=plan.n_frames, description=f"ingest {plan.capture_id}",
                           transient=True)
        try:
            for index, images in enumerate(frames):
                writer.write_frame(index, images)
        except SourceError as exc:
            raise IngestError(str(exc)) from exc
        capture = writer.commit()
    return capture.summary()
