"""Ingest throughput and HOST-chunk read latency, each beside its bare-OpenCV baseline.

For each resolution: (1) bare decode of every video frame by frame (what ingest cannot avoid)
vs. a full ingest of the same landing folder (decode + compress + write + hash): the ratio is
what storage costs; aim <= 1.3x. (2) Reading one HOST chunk (6 views x 5 frames) from the store
vs. decoding the same frames from the videos (open, seek, decode); aim >= 10x faster. The
zarr-python read path is shown too, to justify the direct chunk reader.

    python benchmarks/ingest.py            # default sizes, appends to benchmarks/RESULTS.md
    python benchmarks/ingest.py --quick    # small sizes, no RESULTS.md entry
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from results import append_results, markdown_table
from storage.capture_store import CaptureStore
from tasks.ingest import ingest_capture
from tasks.landing import write_landing
from tasks.synth.rig import ring_rig
from tasks.synth.toy_scene import render_box_frames

CHUNK_VIEWS, CHUNK_FRAMES = 6, 5
SENSOR_NOISE = 2.0  # grey levels: real footage is never flat, and noise is what codecs pay for


def noisy(frames, seed: int = 0):
    rng = np.random.default_rng(seed)
    for images in frames:
        yield np.clip(images + rng.normal(0.0, SENSOR_NOISE, images.shape), 0, 255).astype(np.uint8)


def bare_decode(videos: list[Path], n_frames: int) -> float:
    """Seconds to decode every frame of every video to RGB, one frame of all views at a time."""
    start = time.perf_counter()
    caps = [cv2.VideoCapture(str(v)) for v in videos]
    for _ in range(n_frames):
        for cap in caps:
            ok, frame = cap.read()
            assert ok
            cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)
    for cap in caps:
        cap.release()
    return time.perf_counter() - start


def decode_chunk_from_video(videos: list[Path], start: int) -> np.ndarray:
    out = []
    for path in videos:
        cap = cv2.VideoCapture(str(path))
        cap.set(cv2.CAP_PROP_POS_FRAMES, start)
        for _ in range(CHUNK_FRAMES):
            ok, frame = cap.read()
            assert ok
            out.append(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))
        cap.release()
    return np.stack(out)


def median_time(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def run_case(work: Path, n_views: int, n_frames: int, size: tuple[int, int], repeats: int) -> dict[str, float]:
    rig = ring_rig(n_views, size=size)
    landing = work / f"land-{size[0]}"
    write_landing(landing, rig, noisy(render_box_frames(rig, n_frames)), fps=30.0, media="video")
    videos = [landing / "videos" / f"{n}.mp4" for n in rig.names]
    raw_mb = n_views * n_frames * size[0] * size[1] * 3 / 1e6

    decode_s = min(bare_decode(videos, n_frames) for _ in range(repeats))
    ingest_s = []
    for i in range(repeats):
        store = CaptureStore(work / f"store-{size[0]}-{i}")
        t = time.perf_counter()
        ingest_capture(landing, store, capture_id="bench")
        ingest_s.append(time.perf_counter() - t)
    ingest_best = min(ingest_s)
    capture = store.open("bench")

    views = list(range(0, n_views, max(1, n_views // CHUNK_VIEWS)))[:CHUNK_VIEWS]
    starts = np.random.default_rng(0).integers(1, n_frames - CHUNK_FRAMES, size=repeats)
    store_read = statistics.median(median_time(lambda s=s: capture.chunk(int(s), CHUNK_FRAMES, views), 3) for s in starts)
    zarr_read = statistics.median(median_time(lambda s=s: np.stack(
        [capture.frames_array[v, int(s):int(s) + CHUNK_FRAMES] for v in views]), 3) for s in starts)
    chunk_videos = [videos[v] for v in views]
    video_read = statistics.median(median_time(lambda s=s: decode_chunk_from_video(chunk_videos, int(s)), 3) for s in starts)
    return {"views": n_views, "frames": n_frames, "size": size, "raw_mb": raw_mb,
            "decode_s": decode_s, "ingest_s": ingest_best,
            "store_ms": store_read * 1e3, "zarr_ms": zarr_read * 1e3, "video_ms": video_read * 1e3,
            "disk_mb": capture.size_bytes() / 1e6}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes, print only")
    args = parser.parse_args()
    cases = ([(21, 20, (128, 128)), (6, 20, (256, 256))] if args.quick else
             [(21, 150, (128, 128)), (21, 60, (512, 512)), (6, 60, (1280, 720))])
    repeats = 2 if args.quick else 3
    work = Path(tempfile.mkdtemp(prefix="hostpg-bench-"))
    try:
        results = [run_case(work, *case, repeats) for case in cases]
    finally:
        shutil.rmtree(work, ignore_errors=True)
    header = ["capture", "bare decode fr/s", "ingest fr/s", "ingest MB/s", "ingest / decode time",
              "chunk: store ms", "chunk: zarr API ms", "chunk: video ms", "video / store", "disk / raw"]
    rows = []
    for r in results:
        n = r["views"] * r["frames"]
        rows.append([f"{r['views']} views x {r['frames']} frames @ {r['size'][0]}x{r['size'][1]}", f"{n / r['decode_s']:.0f}",
                     f"{n / r['ingest_s']:.0f}", f"{r['raw_mb'] / r['ingest_s']:.0f}",
                     f"{r['ingest_s'] / r['decode_s']:.2f}x", f"{r['store_ms']:.1f}", f"{r['zarr_ms']:.1f}",
                     f"{r['video_ms']:.1f}", f"{r['video_ms'] / r['store_ms']:.1f}x",
                     f"{r['disk_mb'] / r['raw_mb']:.0%}"])
    table = markdown_table(header, rows)
    print(table)
    if not args.quick:
        append_results("Ingest throughput and chunk reads (benchmarks/ingest.py)",
                       "Aims: ingest / decode time <= 1.3x; a chunk read (6 views x 5 frames) >= 10x "
                       "faster from the store than from video. Footage: the tumbling-box scene plus sensor noise "
                       f"(sigma {SENSOR_NOISE:g}), H.264 4:4:4 crf 12 (PyAV/libx264), decoded by OpenCV.\n\n" + table)


if __name__ == "__main__":
    main()
