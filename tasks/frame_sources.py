"""Per-camera frame sources of a landing folder: a video file or a folder of numbered images.

Each source can be probed cheaply (frame count, size, fps) and then streamed frame by frame as
uint8 RGB, so ingest never holds more than one frame per camera in memory.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".m4v")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
FRAME_NAME = re.compile(r"^(\d+)$")


class SourceError(ValueError):
    """A frame source that cannot be read as promised; the message names the file."""


@dataclass(frozen=True)
class SourceInfo:
    n_frames: int
    width: int
    height: int
    fps: float | None


class VideoSource:
    """A video decoded with OpenCV (FFmpeg backend).

    probe() keeps the opened decoder and its first frame, so the stream that follows does not
    open and seek the file a second time (opening H.264 costs about as much as a few frames).
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self._probed: tuple[cv2.VideoCapture, np.ndarray] | None = None

    def _open(self) -> cv2.VideoCapture:
        cap = cv2.VideoCapture(str(self.path))
        if not cap.isOpened():
            raise SourceError(f"{self.path}: unreadable video (OpenCV/FFmpeg cannot open it)")
        return cap

    def probe(self) -> SourceInfo:
        self.close()
        cap = self._open()
        n = int(round(cap.get(cv2.CAP_PROP_FRAME_COUNT)))
        fps = cap.get(cv2.CAP_PROP_FPS)
        ok, frame = cap.read()
        if not ok or frame is None:
            cap.release()
            raise SourceError(f"{self.path}: unreadable video (no frame decodes)")
        height, width = frame.shape[:2]
        if n <= 0:  # container without a frame count: count by decoding, then reopen
            n = 1
            while cap.grab():
                n += 1
            cap.release()
        else:
            self._probed = (cap, frame)
        return SourceInfo(n, width, height, float(fps) if fps and fps > 0 else None)

    def close(self) -> None:
        if self._probed is not None:
            self._probed[0].release()
            self._probed = None

    def frames(self, n_frames: int) -> Iterator[np.ndarray]:
        """RGB frames [H, W, 3] uint8."""
        for bgr in self.bgr_frames(n_frames):
            yield cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def bgr_frames(self, n_frames: int) -> Iterator[np.ndarray]:
        """Frames as OpenCV decodes them (BGR), so a caller can convert into its own buffer."""
        if self._probed is not None:
            cap, first = self._probed
            self._probed = None
        else:
            cap, first = self._open(), None
        try:
            for index in range(n_frames):
                if index == 0 and first is not None:
                    frame = first
                else:
                    ok, frame = cap.read()
                    if not ok or frame is None:
                        raise SourceError(f"{self.path}: truncated video: decoding stopped at frame "
                                          f"{index} of {n_frames}")
                yield frame
        finally:
            cap.release()


class ImageFolderSource:
    """Numbered images ``000000.png, 000001.png, ...`` (any supported suffix), from 0 without gaps."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        files = [p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES]
        numbered = {}
        for p in files:
            m = FRAME_NAME.match(p.stem)
            if not m:
                raise SourceError(f"{p}: image name is not a frame number (expected e.g. 000000{p.suffix})")
            numbered[int(m.group(1))] = p
        if not numbered:
            raise SourceError(f"{folder}: no images ({', '.join(IMAGE_SUFFIXES)})")
        missing = sorted(set(range(max(numbered) + 1)) - set(numbered))
        if missing:
            shown = ", ".join(str(i) for i in missing[:5]) + (" ..." if len(missing) > 5 else "")
            raise SourceError(f"{folder}: frames missing from the sequence: {shown}")
        self.paths = [numbered[i] for i in range(len(numbered))]

    def _read_bgr(self, path: Path) -> np.ndarray:
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise SourceError(f"{path}: unreadable image")
        return image

    def close(self) -> None:
        """Nothing held between probe and stream (images are opened one by one)."""

    def probe(self) -> SourceInfo:
        height, width = self._read_bgr(self.paths[0]).shape[:2]
        return SourceInfo(len(self.paths), width, height, None)

    def frames(self, n_frames: int) -> Iterator[np.ndarray]:
        """RGB frames [H, W, 3] uint8."""
        for bgr in self.bgr_frames(n_frames):
            yield cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def bgr_frames(self, n_frames: int) -> Iterator[np.ndarray]:
        first = None
        for path in self.paths[:n_frames]:
            image = self._read_bgr(path)
            if first is None:
                first = image.shape
            elif image.shape != first:
                raise SourceError(f"{path}: image is {image.shape[1]}x{image.shape[0]}, the first "
                                  f"frame of this camera is {first[1]}x{first[0]}")
            yield image


FrameSource = VideoSource | ImageFolderSource


def find_sources(landing: Path) -> dict[str, FrameSource]:
    """Camera name -> source, from ``videos/<camera>.<ext>`` or ``frames/<camera>/``."""
    videos_dir, frames_dir = landing / "videos", landing / "frames"
    sources: dict[str, FrameSource] = {}
    if videos_dir.is_dir():
        for p in sorted(videos_dir.iterdir()):
            if p.suffix.lower() in VIDEO_SUFFIXES:
                if p.stem in sources:
                    raise SourceError(f"{p}: camera {p.stem!r} has more than one video")
                sources[p.stem] = VideoSource(p)
    if frames_dir.is_dir():
        for p in sorted(frames_dir.iterdir()):
            if p.is_dir():
                if p.name in sources:
                    raise SourceError(f"{p}: camera {p.name!r} has both a video and a frames folder")
                sources[p.name] = ImageFolderSource(p)
    if not sources:
        raise SourceError(f"{landing}: no camera media; expected videos/<camera>.mp4 files or "
                          "frames/<camera>/000000.png folders")
    return sources
