"""What the live progress record costs a HOPG job (the issue's bound: under 1 % of the job's time).

Two measurements:

* the record's own cost: ``ProgressWriter.update`` called N times, writing every time (no
  interval: the worst case) and at its real interval (most calls return at once);
* inside a real job: a small synthetic capture's HOPG job (``run_hopg``, the cpu profile at
  ``--steps``), with ``ProgressWriter.update`` timed where the fit loop calls it. The total, over
  the job's own fit-loop time (the sum of its step times) and over its wall time, is the overhead.

    python benchmarks/hopg_progress.py --steps 30
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.results import append_results, markdown_table  # noqa: E402
from tasks.hopg_progress import ProgressWriter  # noqa: E402


def update_cost_us(calls: int, interval_s: float, folder: Path) -> tuple[float, int]:
    """Mean microseconds per ``update`` call, and how many calls wrote."""
    writer = ProgressWriter(folder / f"p-{interval_s:g}.json", total=calls + 1, min_interval_s=interval_s)
    started = time.perf_counter()
    for step in range(1, calls + 1):
        writer.update(step, 0.5)
    return (time.perf_counter() - started) / calls * 1e6, writer.writes


def job_overhead(steps: int, folder: Path) -> dict[str, float]:
    """Run a small HOPG job with the record's updates timed; seconds of each part."""
    from storage.asset_store import AssetStore
    from storage.capture_store import CaptureStore
    from tasks.hopg import run_hopg
    from tasks.hopg_inputs import GtNoise
    from tasks.synth.capture import SynthConfig, write_synthetic_capture

    captures, assets = CaptureStore(folder / "captures"), AssetStore(folder / "assets")
    write_synthetic_capture(captures, SynthConfig(views=8, frames=6, size=48, hands=1, seed=4, object="box"), "cap")
    spent = {"update_s": 0.0, "calls": 0}
    original = ProgressWriter.update

    def timed(self, step, loss):
        t0 = time.perf_counter()
        try:
            return original(self, step, loss)
        finally:
            spent["update_s"] += time.perf_counter() - t0
            spent["calls"] += 1

    ProgressWriter.update = timed
    try:
        started = time.perf_counter()
        out = run_hopg("cap", assets, captures, profile="cpu", steps=steps, from_gt_noise=GtNoise(points=600, seed=1),
                       cache_dir=folder / "cache")
        wall = time.perf_counter() - started
    finally:
        ProgressWriter.update = original
    fit_s = float(out["seconds_per_step"]) * steps  # the median step time, times the steps
    return {"update_s": spent["update_s"], "calls": spent["calls"], "wall_s": wall, "fit_s": fit_s,
            "median_step_s": float(out["seconds_per_step"])}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=30, help="steps of the measured job")
    parser.add_argument("--calls", type=int, default=2000, help="update calls of the micro measurement")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="hostpg-progress-") as tmp:
        folder = Path(tmp)
        every, wrote_every = update_cost_us(args.calls, 0.0, folder)
        spaced, wrote_spaced = update_cost_us(args.calls, 1.0, folder)
        job = job_overhead(args.steps, folder)
    rows = [
        ["update, writing every call", f"{every:.1f} µs per call", f"{wrote_every} writes of {args.calls}"],
        ["update, at its 1 s interval", f"{spaced:.2f} µs per call", f"{wrote_spaced} writes of {args.calls}"],
        [f"in a {args.steps}-step HOPG job (8 views x 6 frames, 48 px, cpu profile)",
         f"{1000 * job['update_s']:.2f} ms in {job['calls']} calls",
         f"{100 * job['update_s'] / job['fit_s']:.4f} % of the fit loop ({job['fit_s']:.1f} s: median step "
         f"{job['median_step_s']:.2f} s x {args.steps}); {100 * job['update_s'] / job['wall_s']:.4f} % of the "
         f"job's {job['wall_s']:.1f} s"],
    ]
    body = ("The live progress record of a HOPG job (`tasks/hopg_progress.py`), which `hostpg run|batch|demo` "
            "and the dashboard read. The job pays for `ProgressWriter.update` after each step; the bound is 1 %.\n\n"
            + markdown_table(["what", "cost", "share"], rows))
    print(body)
    append_results("HOPG live progress record: its cost to the job (benchmarks/hopg_progress.py)", body)


if __name__ == "__main__":
    main()
