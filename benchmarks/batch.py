"""The factory's batch throughput: 1 vs 2 Ray workers, and what orchestration costs.

Runs ``process_batch`` (real Prefect, a real local Ray, MLflow on SQLite) over the same tiny
synthetic captures twice, in two fresh data roots: once with Ray limited to one CPU (HOPG jobs
one after another) and once with two (two jobs at a time). HOST is replaced by its GT + noise
stand-in (``--predictions gt-noise``) so the numbers measure the factory, not the tiny model.
Orchestration overhead = flow wall time minus the sum of every stage's compute, for the
one-worker run where nothing overlaps.

    python benchmarks/batch.py            # 4 captures, appends to benchmarks/RESULTS.md
    python benchmarks/batch.py --quick    # 2 captures, print only
    python benchmarks/batch.py --captures 20 --views 12 --frames 16 --size 96 --steps 0 --workers 2 --success-only
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from statistics import median

from results import append_results, markdown_table

OBJECTS = ["box", "cylinder", "bottle", "mug", "torus", "blob", "tool"]
TEXTURES = ["checker", "stripes", "noise", "plain"]


def synthesize(root: Path, n: int, views: int, frames: int, size: int) -> list[str]:
    """Varied captures: every object (symmetric, thin, with a hole), textures incl. plain, speeds."""
    from storage.capture_store import CaptureStore
    from tasks.synth.capture import SynthConfig, write_synthetic_capture

    store = CaptureStore(root / "captures")
    ids = []
    for i in range(n):
        obj, texture = OBJECTS[i % len(OBJECTS)], TEXTURES[(i // len(OBJECTS) + i) % len(TEXTURES)]
        speed = (60.0, 150.0, 300.0)[i % 3]
        cid = f"bench-{i:02d}-{obj}-{texture}"
        write_synthetic_capture(store, SynthConfig(views=views, frames=frames, size=size, seed=500 + i, object=obj,
                                                   texture=texture, hands=1 + i % 2, max_rotation_speed_deg=speed), cid)
        ids.append(cid)
    return ids


def run_batch(home: Path, ids: list[str], workers: int, steps: int) -> dict:
    """One process_batch in ``home`` with Ray limited to ``workers`` CPUs."""
    os.environ["HOSTPG_HOME"] = str(home)
    os.environ["HOSTPG_HOPG_CPUS_PER_JOB"] = "1"
    import ray

    from flows.runtime import configure, ray_init
    from storage.settings import get_settings

    settings = configure(get_settings())
    if ray.is_initialized():
        ray.shutdown()
    ray_init(settings, num_cpus=workers)
    from flows.process import process_batch

    started = time.perf_counter()
    summary = process_batch(ids, predictions="gt-noise", hopg_steps=steps or None, batch_name=f"bench-{workers}w")
    summary["measured_wall_s"] = time.perf_counter() - started
    ray.shutdown()
    return summary


def failure_kind(reason: str) -> str:
    """The failing stage or check without its numbers, so alike failures are counted together."""
    head = reason.split(":", 1)[0] if ":" in reason else reason
    return re.sub(r"[-+]?\d+(\.\d+)?", "#", head)[:100]


def compute_seconds(summary: dict) -> float:
    return sum(sum(r.get("stage_timings", {}).values()) for r in summary["results"])


def metric_medians(results: list[dict]) -> list[list[str]]:
    """Median, min and max of every metric the captures recorded (failed captures included)."""
    values: dict[str, list[float]] = {}
    for result in results:
        for name, value in result.get("metrics", {}).items():
            if value == value:  # not NaN
                values.setdefault(name, []).append(float(value))
    rows = []
    for name in sorted(values):
        v = values[name]
        rows.append([name, str(len(v)), f"{median(v):.3g}", f"{min(v):.3g}", f"{max(v):.3g}"])
    return rows


#: "No worse" allows this much (float rounding of a 300-step fit; a real regression is larger).
NO_WORSE_DEG, NO_WORSE_MM = 0.05, 0.05
#: The same for the surface displacement (ADD, mm): the mean distance the object's surface is off.
NO_WORSE_ADD_MM = 0.05


def gate_report(home: Path) -> str:
    """Per capture of the batch in data root ``home``: the object error after ICP (HOPG's input
    poses) and after HOPG, and the quality gate's verdict on the GT-free checks alone against its
    verdict on the ground-truth limits (the gate re-run on the committed runs: ``assess_run``).

    Returns markdown: the per-capture table, the share no worse after HOPG, and the 2 x 2 table."""
    from storage.asset_store import AssetStore
    from storage.capture_store import CaptureStore
    from tasks.quality import HOPG_STAGE, assess_run

    captures, assets = CaptureStore(home / "captures"), AssetStore(home / "assets")
    rows, verdicts, no_worse, no_worse_add, compared = [], Counter(), 0, 0, 0
    for cid in sorted(c for c in captures.list() if c.startswith("bench-")):
        runs = assets.list_runs(cid)
        if not runs:
            rows.append([cid, "no run"] + [""] * 8)
            continue
        run = assets.open_run(*runs[-1], mode="r")
        if run.stage_states.get(HOPG_STAGE) not in ("succeeded", "failed") and not run.attrs.get("failure_reason"):
            rows.append([cid, f"not finished (hopg: {run.stage_states.get(HOPG_STAGE, 'never run')})"] + [""] * 8)
            continue  # an interrupted batch: judged once it is resumed
        report = assess_run(run, captures.open(cid))
        free = [c for c in report.checks if c.kind == "self" and not c.passed]
        truth = [c for c in report.checks if c.kind == "gt" and not c.passed]
        free_ok, truth_ok = not free, not truth and any(c.kind == "gt" for c in report.checks)
        verdicts[(free_ok, truth_ok)] += 1
        m = run.read_stage(HOPG_STAGE).attrs.get("metrics", {}) if run.has_stage(HOPG_STAGE) else {}
        cells = ["", "", "", "", ""]
        if "object_rotation_err_deg_before" in m:
            rb, ra = m["object_rotation_err_deg_before"], m["object_rotation_err_deg_after"]
            tb, ta = m["object_translation_err_mm_before"], m["object_translation_err_mm_after"]
            db, da = m["object_surface_displacement_mm_before"], m["object_surface_displacement_mm_after"]
            ok = ra <= rb + NO_WORSE_DEG and ta <= tb + NO_WORSE_MM
            ok_add = da <= db + NO_WORSE_ADD_MM
            compared += 1
            no_worse += ok
            no_worse_add += ok_add
            cells = [f"{rb:.2f} -> {ra:.2f}", f"{tb:.2f} -> {ta:.2f}", "yes" if ok else "**no**",
                     f"{db:.2f} -> {da:.2f}", "yes" if ok_add else "**no**"]
        kept = m.get("object_frames_kept_from_input")
        iou = report.metrics.get("quality.mask_iou")
        rows.append([cid, *cells, "" if kept is None else f"{kept:.0f}", "" if iou is None else f"{iou:.2f}",
                     "pass" if free_ok else f"fail: {free[0].message}", "pass" if truth_ok else
                     f"fail: {truth[0].message}" if truth else "fail: no ground-truth checks"])
    table = markdown_table(["capture", "object rot after ICP -> after HOPG (deg)", "trans (mm)", "no worse (rot and trans)",
                            "surface displacement, ADD (mm)", "no worse (ADD)",
                            "frames kept from ICP (held-out error)", "object silhouette vs HOST mask IoU",
                            "GT-free gate", "ground-truth limits"], rows)
    n = sum(verdicts.values())
    agree = verdicts[(True, True)] + verdicts[(False, False)]
    two_by_two = markdown_table(["", "ground-truth limits pass", "ground-truth limits fail"],
                                [["GT-free gate passes", str(verdicts[(True, True)]), str(verdicts[(True, False)])],
                                 ["GT-free gate fails", str(verdicts[(False, True)]), str(verdicts[(False, False)])]])
    lines = [table, "",
             f"HOPG no worse than ICP by the object's surface (ADD within {NO_WORSE_ADD_MM} mm of its input's): "
             f"{no_worse_add}/{compared}" + (f" = {no_worse_add / compared:.0%} (aim >= 90 %)" if compared else "")
             + f"; by rotation (within {NO_WORSE_DEG} deg) and translation (within {NO_WORSE_MM} mm) apart: "
             f"{no_worse}/{compared}" + (f" = {no_worse / compared:.0%}" if compared else "") + ".",
             "", two_by_two, "",
             f"Verdicts agree on {agree}/{n}" + (f" = {agree / n:.0%} (aim >= 95 %)" if n else "")
             + f"; captures failing the ground-truth limits that pass the GT-free gate: {verdicts[(True, False)]} (aim 0)."]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--captures", type=int, default=4)
    parser.add_argument("--views", type=int, default=8)
    parser.add_argument("--frames", type=int, default=8)
    parser.add_argument("--size", type=int, default=64)
    parser.add_argument("--steps", type=int, default=10, help="HOPG steps per capture (0: the cpu profile)")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--success-only", action="store_true", help="report success rate and failures only")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--keep", type=Path, help="move the last batch's data root here instead of deleting it "
                        "(e.g. the pseudo-label ablation in benchmarks/retrain.py reuses its HOPG runs)")
    parser.add_argument("--report", type=Path, help="only print the gate report (ICP vs HOPG object error, "
                        "GT-free vs ground-truth verdicts) of the batch in this data root, and append it")
    parser.add_argument("--resume", type=Path, help="finish a batch in this existing data root (a kept or "
                        "interrupted one): finished stages are skipped, HOPG jobs resume from their checkpoints; "
                        "one worker count only, and its wall time covers this call alone")
    args = parser.parse_args()
    if args.report is not None:
        text = gate_report(args.report)
        print(text)
        append_results(f"Factory batch: the gate's verdicts and HOPG against ICP ({args.report.name})", text)
        return
    if args.quick:
        args.captures, args.steps = 2, 3
    if args.resume is not None and len(args.workers) != 1:
        parser.error("--resume runs one batch: give one --workers value")
    base = Path(tempfile.mkdtemp(prefix="hostpg-batch-bench-"))
    template = base / "template"
    if args.resume is None:
        ids = synthesize(template, args.captures, args.views, args.frames, args.size)
    else:
        from storage.capture_store import CaptureStore

        ids = sorted(c for c in CaptureStore(args.resume / "captures").list() if c.startswith("bench-"))
    rows, results = [], {}
    for workers in args.workers:
        home = args.resume or base / f"home-{workers}w"
        if args.resume is None:
            shutil.copytree(template / "captures", home / "captures")
        summary = run_batch(home, ids, workers, args.steps)
        results[workers] = summary
        wall, compute = summary["measured_wall_s"], compute_seconds(summary)
        rows.append([str(workers), f"{wall:.0f}", f"{compute:.0f}", f"{60 * len(ids) / wall:.2f}",
                     f"{summary['succeeded']}/{len(ids)}"])
        print(f"{workers} worker(s): {wall:.0f} s wall, {compute:.0f} s stage compute", file=sys.stderr)
    steps = f"{args.steps} HOPG steps" if args.steps else "the cpu profile"
    size = f"{args.captures} captures ({args.views} views x {args.frames} frames at {args.size} px), {steps}"
    body = []
    if not args.success_only:
        body.append(markdown_table(["Ray workers", "wall (s)", "sum of stage compute (s)", "captures / min",
                                    "succeeded"], rows))
        if 1 in results:
            one = results[1]
            overhead = one["measured_wall_s"] - compute_seconds(one)
            body.append(f"\nOrchestration overhead (1 worker, nothing overlaps): {overhead:.0f} s of "
                        f"{one['measured_wall_s']:.0f} s wall ({overhead / one['measured_wall_s']:.0%}), "
                        f"{overhead / len(ids):.1f} s per capture (Prefect task runs, Ray scheduling, MLflow, "
                        "the manifest, and the Prefect/Ray start-up once per batch).")
        if 1 in results and 2 in results:
            body.append(f"\nSpeed-up of 2 workers over 1: {results[1]['measured_wall_s'] / results[2]['measured_wall_s']:.2f}x "
                        "(2 cores: HOST + tracking of the next capture compete with the HOPG jobs).")
    last = results[args.workers[-1]]
    failures = Counter(failure_kind(reason) for reason in last["failed"].values())
    body.append(f"\nSuccess rate ({args.workers[-1]} workers): {last['succeeded']}/{len(ids)} = "
                f"{last['succeeded'] / len(ids):.1%} (the paper: 72/77 = 93.5%).")
    for kind, count in failures.most_common():
        body.append(f"- {count} x {kind}")
    for cid, reason in sorted(last["failed"].items()):
        body.append(f"  - {cid}: {reason[:160]}")
    medians = metric_medians(last["results"])
    if medians:
        body.append("\nPer-capture metrics over the batch (quality gate's inputs; medians):\n")
        body.append(markdown_table(["metric", "captures", "median", "min", "max"], medians))
    stage_totals: dict[str, list[float]] = {}
    for result in last["results"]:
        for stage, seconds in result.get("stage_timings", {}).items():
            stage_totals.setdefault(stage, []).append(float(seconds))
    if stage_totals:
        body.append("\nStage compute per capture (median s): " + ", ".join(
            f"{stage} {median(v):.0f}" for stage, v in stage_totals.items())
            + f"; batch wall {last['measured_wall_s']:.0f} s.")
    body.append("\n" + gate_report(args.resume or base / f"home-{args.workers[-1]}w"))
    text = "\n".join(body)
    print(f"\n{size}\n{text}")
    if not args.quick:
        append_results(f"Factory batch: {size}", text)
    if args.keep is not None and args.resume is None:
        shutil.rmtree(args.keep, ignore_errors=True)
        shutil.move(str(base / f"home-{args.workers[-1]}w"), str(args.keep))
        print(f"kept the data root of the {args.workers[-1]}-worker batch in {args.keep}", file=sys.stderr)
    shutil.rmtree(base, ignore_errors=True)


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    main()
