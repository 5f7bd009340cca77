"""Write a landing folder: one video (or image folder) per camera plus a calibration file.

This is the input format ingest reads; synthetic captures, the demo and tests produce it with
this module so every path a user's data takes is exercised. Videos are H.264 in MP4 through
PyAV's libx264 (4:4:4, constant quality), which OpenCV decodes at ingest; OpenCV's own wheel
cannot encode H.264, so its MPEG-4 part 2 writer (``codec="mp4v"``) is the fallback.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable, Literal, Protocol

import cv2
import numpy as np

from storage.calibration import CalibrationFormat, write_calibration
from storage.cameras import CameraRig

Media = Literal["video", "frames"]
VideoCodec = Literal["h264", "mp4v"]


class _VideoSink(Protocol):
    def write(self, rgb: np.ndarray) -> None: ...
    def close(self) -> None: ...


class _H264Sink:
    """libx264 through PyAV: yuv444p keeps colour edges sharp; crf 12 is visually lossless."""

    def __init__(self, path: Path, fps: float, width: int, height: int, crf: int) -> None:
        import av

        self._container = av.open(str(path), mode="w")
        self._stream = self._container.add_stream("libx264", rate=round(fps))
        self._stream.width, self._stream.height = width, height
        self._stream.pix_fmt = "yuv444p"
        self._stream.options = {"crf": str(crf), "preset": "fast"}
        self._frame_type = av.VideoFrame

    def write(self, rgb: np.ndarray) -> None:
        for packet in self._stream.encode(self._frame_type.from_ndarray(rgb, format="rgb24")):
            self._container.mux(packet)

    def close(self) -> None:
        for packet in self._stream.encode():
            self._container.mux(packet)
        self._container.close()


class _Mp4vSink:
    def __init__(self, path: Path, fps: float, width: int, height: int) -> None:
        self._writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (width, height))
        if not self._writer.isOpened():
            raise RuntimeError(f"{path}: OpenCV cannot open an mp4v writer")

    def write(self, rgb: np.ndarray) -> None:
        self._writer.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))

    def close(self) -> None:
        self._writer.release()


def open_video_sink(path: Path, fps: float, width: int, height: int, codec: VideoCodec = "h264",
                    crf: int = 12) -> _VideoSink:
    if codec == "h264":
        return _H264Sink(path, fps, width, height, crf)
    return _Mp4vSink(path, fps, width, height)


def write_landing(folder: Path, rig: CameraRig, frames: Iterable[np.ndarray], fps: float,
                  media: Media = "video", calibration: CalibrationFormat = "hostpg-json",
                  codec: VideoCodec = "h264", crf: int = 12, ready_marker: bool = True) -> Path:
    """Stream frames [V, H, W, 3] uint8 RGB into ``folder``; returns the folder.

    ``media="frames"`` writes lossless PNGs (``frames/<camera>/000000.png``); ``"video"`` writes
    ``videos/<camera>.mp4``. A ``READY`` marker is written last so watchers know it is complete.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    rig.fps = fps
    write_calibration(rig, folder, calibration)
    sinks: list[_VideoSink] = []
    try:
        for index, images in enumerate(frames):
            if media == "video" and not sinks:
                (folder / "videos").mkdir(exist_ok=True)
                h, w = images.shape[1:3]
                sinks = [open_video_sink(folder / "videos" / f"{name}.mp4", fps, w, h, codec, crf)
                         for name in rig.names]
            for v, name in enumerate(rig.names):
                if media == "video":
                    sinks[v].write(images[v])
                else:
                    cam_dir = folder / "frames" / name
                    cam_dir.mkdir(parents=True, exist_ok=True)
                    cv2.imwrite(str(cam_dir / f"{index:06d}.png"), cv2.cvtColor(images[v], cv2.COLOR_RGB2BGR))
    finally:
        for sink in sinks:
            sink.close()
    if ready_marker:
        (folder / "READY").write_text("")
    return folder
