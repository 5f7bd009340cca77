"""Direct chunk-file access for per-(view, frame) image arrays in a local Zarr v3 store.

zarr-python spends about 0.5-1 ms of Python machinery per chunk; an image chunk costs
0.1-0.3 ms to read and decode. For the frame arrays (one image per chunk, read in HOST chunks of
dozens of images, written once per frame at ingest) that overhead dominates, so this module
reads and writes those chunk files itself, exactly as the Zarr v3 spec lays them out:
``<array>/c<sep><i0><sep>...<sep><ik>`` (default chunk-key encoding; hostpg writes frames with
the "." separator, so a frame chunk is one file and needs no directories of its own), codecs
``bytes`` followed by at most one of ``blosc`` / ``zstd``. Arrays with any other layout, or
stores that are not a local directory, go through zarr itself (:func:`fast_path_supported`).
The round trip against zarr is tested both ways.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Sequence

import numpy as np
import zarr
from numcodecs import Blosc, Zstd

# The frames codec: lz4 + bit shuffle decodes at ~1 GB/s and halves a frame's size or better.
FRAMES_COMPRESSOR = zarr.codecs.BloscCodec(cname="lz4", clevel=5, shuffle="bitshuffle", typesize=1)
# Flat chunk files: "/" would cost three mkdir calls per image at ingest.
FRAMES_CHUNK_KEY_ENCODING = {"name": "default", "separator": "."}
_BLOSC = Blosc(cname="lz4", clevel=5, shuffle=Blosc.BITSHUFFLE)


class ChunkError(ValueError):
    """A chunk file on disk that cannot be decoded; the message names the file."""
_POOL = ThreadPoolExecutor(max_workers=max(2, min(8, os.cpu_count() or 2)),
                           thread_name_prefix="hostpg-chunk-io")


class ChunkLayout:
    """Where and how one array's chunks live on disk; built from the array's own metadata."""

    def __init__(self, array: zarr.Array, array_dir: Path) -> None:
        meta = array.metadata
        self.array_dir = array_dir
        self.shape = tuple(array.shape)
        self.chunks = tuple(array.chunks)
        self.dtype = np.dtype(array.dtype)
        self.fill_value = meta.fill_value
        self.separator = meta.chunk_key_encoding.separator
        self._prefix = str(array_dir) + os.sep + "c" + self.separator
        names = [c.to_dict()["name"] for c in meta.codecs]
        self.compressor = names[1] if len(names) == 2 else None

    def path(self, index: Sequence[int]) -> Path:
        return Path(self.key(index))

    def key(self, index: Sequence[int]) -> str:
        """The chunk's file path as a string (hot path: no Path objects)."""
        return self._prefix + self.separator.join(map(str, index))

    def decode(self, data: bytes, where: str = "chunk") -> np.ndarray:
        try:
            if self.compressor == "blosc":
                data = _BLOSC.decode(data)
            elif self.compressor == "zstd":
                data = Zstd().decode(data)
            return np.frombuffer(data, dtype=self.dtype).reshape(self.chunks)
        except (RuntimeError, ValueError) as exc:  # numcodecs raises RuntimeError on damaged bytes
            raise ChunkError(f"{where}: cannot decode ({len(data)} bytes, {self.compressor or 'raw'}): the "
                             f"file is damaged or truncated ({exc})") from exc

    def encode(self, chunk: np.ndarray) -> bytes:
        arr = np.ascontiguousarray(chunk, dtype=self.dtype)  # blosc takes its typesize from it
        if self.compressor == "blosc":
            return _BLOSC.encode(arr)
        if self.compressor == "zstd":
            return Zstd(level=0).encode(arr)
        return arr.tobytes()

    def read(self, index: Sequence[int]) -> np.ndarray:
        try:
            with open(self.key(index), "rb") as handle:
                data = handle.read()
        except FileNotFoundError:  # zarr does not write chunks equal to the fill value
            return np.full(self.chunks, self.fill_value, dtype=self.dtype)
        return self.decode(data, self.key(index))

    def write(self, index: Sequence[int], chunk: np.ndarray) -> None:
        key = self.key(index)
        if self.separator == "/":
            os.makedirs(os.path.dirname(key), exist_ok=True)
        data = self.encode(chunk)
        fd = os.open(key, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view):]
        finally:
            os.close(fd)


def create_image_array(group: zarr.Group, name: str, n_views: int, n_frames: int,
                       image_shape: tuple[int, ...], dtype: str) -> zarr.Array:
    """A (V, F, *image_shape) array with one image per chunk, in the layout this module reads."""
    compressor = FRAMES_COMPRESSOR if np.dtype(dtype).itemsize == 1 else zarr.codecs.BloscCodec(
        cname="lz4", clevel=5, shuffle="bitshuffle", typesize=np.dtype(dtype).itemsize)
    return group.create_array(name, shape=(n_views, n_frames, *image_shape),
                              chunks=(1, 1, *image_shape), dtype=dtype, compressors=compressor,
                              fill_value=0, chunk_key_encoding=FRAMES_CHUNK_KEY_ENCODING)


class ImageArrayWriter:
    """Writes a (V, F, ...) image array frame by frame, through the direct path when possible."""

    def __init__(self, array: zarr.Array) -> None:
        self.array = array
        array_dir = fast_path_supported(array)
        self.layout = ChunkLayout(array, array_dir) if array_dir else None

    def write_frame(self, frame: int, images: np.ndarray) -> None:
        """images: [V, *image_shape] for frame ``frame``."""
        if self.layout is not None:
            write_images(self.layout, [(v, frame) for v in range(len(images))], list(images))
        else:
            self.array[:, frame] = images


class ImageArrayReader:
    """Reads (V, F, ...) image arrays by (view, frame), through the direct path when possible."""

    def __init__(self, array: zarr.Array) -> None:
        self.array = array
        array_dir = fast_path_supported(array)
        self.layout = ChunkLayout(array, array_dir) if array_dir else None

    def block(self, views: Sequence[int], frames: Sequence[int]) -> np.ndarray:
        """[len(frames), len(views), *image_shape], frame-major (HOST's input order)."""
        if self.layout is not None:
            images = read_images(self.layout, [(v, f) for f in frames for v in views])
            return np.stack(images).reshape(len(frames), len(views), *self.array.shape[2:])
        return np.stack([np.stack([self.array[v, f] for v in views]) for f in frames])


def fast_path_supported(array: zarr.Array) -> Path | None:
    """The array's directory if its chunks can be handled here, else None (use zarr)."""
    store = array.store
    root = getattr(store, "root", None)
    meta = array.metadata
    if root is None or getattr(meta, "zarr_format", None) != 3:
        return None
    try:
        names = [c.to_dict()["name"] for c in meta.codecs]
        encoding = meta.chunk_key_encoding.to_dict()["name"]
    except (AttributeError, KeyError):
        return None
    if encoding != "default" or names[0] != "bytes" or len(names) > 2:
        return None
    if len(names) == 2 and names[1] not in ("blosc", "zstd"):
        return None
    if array.ndim < 3 or tuple(array.chunks) != (1, 1) + tuple(array.shape[2:]):
        return None  # only (view, frame)-indexed arrays with one whole image per chunk
    return Path(str(root)) / array.path


# Below this many bytes per image, thread hand-off costs more than the decode it spreads.
PARALLEL_MIN_BYTES = 256 * 1024


def _map(layout: ChunkLayout, fn, items) -> list:
    if layout.dtype.itemsize * int(np.prod(layout.chunks)) >= PARALLEL_MIN_BYTES:
        return list(_POOL.map(fn, items))
    return [fn(item) for item in items]


def read_images(layout: ChunkLayout, leading: Sequence[Sequence[int]]) -> list[np.ndarray]:
    """Read the images at (view, frame) indices ``leading``; each has the array's trailing shape."""
    tail = (0,) * (len(layout.shape) - 2)
    return _map(layout, lambda idx: layout.read((*idx, *tail))[0, 0], leading)


def write_images(layout: ChunkLayout, leading: Sequence[Sequence[int]], images: Sequence[np.ndarray]) -> None:
    """Encode and write images at (view, frame) indices (in parallel for large images)."""
    tail = (0,) * (len(layout.shape) - 2)
    shape = layout.chunks
    _map(layout, lambda pair: layout.write((*pair[0], *tail), pair[1].reshape(shape)),
         list(zip(leading, images)))
