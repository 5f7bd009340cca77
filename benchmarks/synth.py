"""Synthetic capture speed: scene building, rendering and writing, against the 60 s aim.

The aim (issue 3): a 21-view x 30-frame 128x128 capture in under 60 s on 2 cores. Also shown:
the same capture with its landing folder (H.264 videos) and at 256x256.

    python benchmarks/synth.py           # appends to benchmarks/RESULTS.md
    python benchmarks/synth.py --quick   # smaller, print only
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

from results import append_results, markdown_table
from storage.capture_store import CaptureStore
from tasks.synth.capture import SynthConfig, build_scene, render_frames, write_synthetic_capture

AIM_S = 60.0


def measure(work: Path, config: SynthConfig, landing: bool) -> dict[str, float]:
    t = time.perf_counter()
    scene = build_scene(config)
    scene_s = time.perf_counter() - t
    t = time.perf_counter()
    for _ in render_frames(scene):
        pass
    render_s = time.perf_counter() - t
    store = CaptureStore(work / f"store-{config.size}-{landing}")
    t = time.perf_counter()
    write_synthetic_capture(store, config, "bench", landing=work / "landing" if landing else None)
    total_s = time.perf_counter() - t
    return {"scene_s": scene_s, "render_s": render_s, "total_s": total_s}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    frames = 10 if args.quick else 30
    cases = [("default (store only)", SynthConfig(frames=frames), False),
             ("default + landing videos", SynthConfig(frames=frames), True),
             ("256x256 (store only)", SynthConfig(frames=frames, size=256), False)]
    work = Path(tempfile.mkdtemp(prefix="hostpg-synth-bench-"))
    rows = []
    try:
        for name, config, landing in cases:
            r = measure(work, config, landing)
            renders = config.views * config.frames
            rows.append([name, f"{config.views}x{config.frames} @ {config.size}^2", f"{r['scene_s']:.1f}",
                         f"{r['render_s']:.1f}", f"{renders / r['render_s']:.1f}", f"{r['total_s']:.1f}",
                         f"{r['total_s'] / AIM_S:.2f}x" if config.size == 128 and frames == 30 else "-"])
    finally:
        shutil.rmtree(work, ignore_errors=True)
    table = markdown_table(["case", "capture", "scene build s", "render s", "views x frames / s",
                            "whole capture s", "vs 60 s aim"], rows)
    print(table)
    if not args.quick:
        append_results("Synthetic capture speed (benchmarks/synth.py)",
                       "Whole capture = scene build + render + writing frames and ground truth "
                       "(masks, depth, albedo) to the store (+ H.264 encoding where named).\n\n" + table)


if __name__ == "__main__":
    main()
