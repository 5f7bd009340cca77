"""Dashboard speed: a 77-sequence batch page and its JSON endpoint, server side, against 1 s.

Builds a fake data root the way a batch leaves it mid-run (no pipeline runs): a batch record,
the manifest as the pipeline writes it (one fragment per stage transition, so it auto-compacts
once on the way), one small asset run per started sequence with its attrs, exports, quality
checks and three small PNG thumbnails, and tiny captures for the object names. Then times, in
this process (no sockets: the server's own routing and rendering):

* cold: a fresh app, first request (every manifest fragment and Zarr group read once; the
  server itself does this read in the background when it starts, so visitors rarely pay it);
* warm: the same app again, median of N (file-identity caches hit, as on auto-refresh);
* changed: one more manifest fragment and a batch-record update before each request (a running
  batch: only the new fragment and the changed files are re-read).

    python benchmarks/dashboard.py             # 77 sequences, 7 repeats, appends to RESULTS.md
    python benchmarks/dashboard.py --quick     # 3 repeats, print only
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from results import append_results, markdown_table

BUDGET_S = 1.0
OBJECTS = ["box", "cylinder", "bottle", "mug", "torus", "blob", "tool"]
STAGES = ("host_inference", "pose_graph", "icp", "hopg", "export", "quality")
CHECKS = ["stage.hopg", "stage.export", "frames", "finite.hopg", "heldout_psnr_db", "mask_iou", "object_jitter_mm",
          "object_jitter_deg", "hand_jitter_mm", "object_mesh_vertices", "icp_fitness_median",
          "icp_rejected_fraction", "object_rotation_err_deg", "object_translation_err_mm", "surface_accuracy_mm"]


def _thumb(path: Path, seed: int, size: tuple[int, int] = (160, 120)) -> None:
    rng = np.random.default_rng(seed)
    w, h = size
    y, x = np.mgrid[0:h, 0:w]
    image = np.stack([x * 255 // w, y * 255 // h, np.full_like(x, int(rng.integers(0, 255)))], -1).astype(np.uint8)
    cv2.circle(image, (w // 2, h // 2), h // 4, tuple(int(v) for v in rng.integers(0, 255, 3)), -1)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), image)


def build_fake_home(root: Path, n: int = 77):
    """A batch of ``n`` sequences mid-run: ~70 % succeeded, ~10 % failed, 5 running, the rest queued."""
    from storage.asset_store import AssetStore
    from storage.batches import BatchRecord
    from storage.capture_store import CaptureStore
    from storage.manifest import Manifest
    from storage.settings import get_settings
    from tasks.synth.rig import ring_rig

    settings = get_settings(home=root)
    captures, assets, manifest = CaptureStore(settings.captures_dir), AssetStore(settings.assets_dir), \
        Manifest(settings.manifest_dir)
    ids = [f"synth-{i:03d}" for i in range(n)]
    n_ok, n_bad, n_run = round(0.7 * n), round(0.1 * n), min(5, n)
    rig = ring_rig(2, size=(8, 8))
    for i, cid in enumerate(ids):
        with captures.create(cid, rig, 1, 8, 8, 30.0, source="benchmark",
                             extra_attrs={"object_name": OBJECTS[i % len(OBJECTS)]}) as writer:
            writer.write_frame(0, np.zeros((2, 8, 8, 3), np.uint8))
            writer.commit()
    record = BatchRecord.create(settings.batches_dir, "bench", ids, {"predictions": "gt-noise"}, "flow-run-id",
                                "parent-run", "1")
    for i, cid in enumerate(ids):
        if i >= n_ok + n_bad + n_run:
            continue  # queued
        run_id = f"run-{i:03d}"
        failed, running = n_ok <= i < n_ok + n_bad, i >= n_ok + n_bad
        upto = 2 if running else len(STAGES)
        states = {s: "succeeded" for s in STAGES[:upto]}
        if running:
            states[STAGES[upto]] = "running"
        if failed:
            states["quality"] = "failed"
        timings = {s: 0.5 + j for j, s in enumerate(STAGES[:upto])}
        metrics = {} if running else {"quality.heldout_psnr_db": 18.0 + i % 9, "quality.mask_iou": 0.9,
                                      "quality.object_jitter_mm": 1.2, "hopg.psnr": 24.0,
                                      "track.icp_fitness_median": 0.8, **{f"hopg.m{k}": k for k in range(20)}}
        reason = f"held-out PSNR {metrics.get('quality.heldout_psnr_db', 0):.1f} dB < 20 dB" if failed else None
        run = assets.create_run(cid, run_id, model_version="bench")
        exports = {}
        if not running:
            for name in ("thumb_input", "thumb_render", "thumb_mesh"):
                _thumb(run.path.parent / f"{run_id}.files/export/{name}.png", i * 3 + len(exports))
                exports[name] = f"{run_id}.files/export/{name}.png"
            exports.update({k.replace(".", "_"): f"{run_id}.files/export/{k}"
                            for k in ("preview.mp4", "object_mesh.ply", "poses.parquet")})
            checks = [{"name": c, "value": 1.0, "threshold": 0.5, "passed": not (failed and c == "heldout_psnr_db"),
                       "kind": "self", "comparison": ">=", "message": f"{c} 1.0 >= 0.5"} for c in CHECKS]
            with run.write_stage("quality") as group:
                group.attrs.update({"checks": checks, "success": not failed, "reason": reason})
        run.group.attrs.update({"pipeline_states": states, "pipeline_timings": timings, "exports": exports,
                                "metrics": metrics, "success": None if running else not failed,
                                "failure_reason": reason})
        # the manifest as flows.pipeline writes it: one fragment per transition
        manifest.update(cid, run_id, kind="run", asset_path=str(run.path), model_version="bench", n_views=21,
                        n_frames=30, width=128, height=128)
        record.capture_started(cid, run_id, f"mlflow-{i:03d}")
        for stage, state in states.items():
            manifest.update(cid, run_id, stage_states={stage: "running"})
            if state != "running":
                manifest.update(cid, run_id, stage_states={stage: state}, stage_timings={stage: timings[stage]})
        if not running:
            manifest.update(cid, run_id, success=not failed, failure_reason=reason, metrics=metrics)
            record.capture_finished(cid, run_id, not failed, reason, f"mlflow-{i:03d}")
    return settings, record, manifest


def timed(fn: Callable[[], object]) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sequences", type=int, default=77)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--quick", action="store_true", help="3 repeats, print only (no RESULTS.md)")
    args = parser.parse_args()
    repeats = 3 if args.quick else args.repeats

    from flows.dashboard import make_app, write_report

    with tempfile.TemporaryDirectory(prefix="hostpg-dash-bench-") as tmp:
        started = time.perf_counter()
        settings, record, manifest = build_fake_home(Path(tmp) / "home", args.sequences)
        built = time.perf_counter() - started
        fragments = len(list((settings.manifest_dir / "fragments").glob("*.parquet")))
        print(f"fake data root: {args.sequences} sequences, {fragments} manifest fragments, built in {built:.1f} s")
        targets = {"batch page": "/batch/bench", "JSON /api/batch": "/api/batch/bench",
                   "detail page": f"/batch/bench/capture/{record.data['captures'][0]}"}
        make_app(settings).get("/batch/bench")  # load the libraries once: "cold" = a fresh app, not process
        rows, worst = [], 0.0
        for label, target in targets.items():
            cold = timed(lambda: make_app(settings).get(target))
            app = make_app(settings)
            app.get(target)
            warm = statistics.median(timed(lambda: app.get(target)) for _ in range(repeats))

            def change_then_get() -> None:
                manifest.update(record.data["captures"][-1], "", kind="capture")
                record.save()

            changed = []
            for _ in range(repeats):
                change_then_get()
                changed.append(timed(lambda: app.get(target)))
            changed_s = statistics.median(changed)
            size = len(app.get(target).body)
            worst = max(worst, cold, warm, changed_s)
            rows.append([label, f"{cold * 1000:.0f}", f"{warm * 1000:.0f}", f"{changed_s * 1000:.0f}",
                         f"{BUDGET_S * 1000:.0f}", f"{size / 1024:.0f} KiB",
                         "yes" if max(cold, warm, changed_s) < BUDGET_S else "NO"])
        report_s = timed(lambda: write_report(settings, "bench", Path(tmp) / "report.html"))
        report_kib = (Path(tmp) / "report.html").stat().st_size / 1024
        rows.append(["report (write_report)", f"{report_s * 1000:.0f}", "–", "–", "–", f"{report_kib:.0f} KiB",
                     "(not budgeted)"])
    table = markdown_table(["request", "cold ms", "warm ms (median)", "after a change ms (median)", "budget ms",
                            "size", "within budget"], rows)
    body = (f"{args.sequences} sequences ({fragments} manifest fragments), {repeats} repeats; server-side "
            f"routing + rendering in-process (no socket). cold = a fresh app's first request; warm = caches hit; "
            f"after a change = one new manifest fragment and a rewritten batch record before each request.\n\n"
            f"{table}\n")
    print(body)
    if not args.quick:
        append_results("Dashboard: 77-sequence batch page", body)
    sys.exit(0 if worst < BUDGET_S else 1)


if __name__ == "__main__":
    main()
