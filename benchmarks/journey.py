"""Benchmark: the user's journey on captures without ground truth, and what real perception costs.

Each capture is synthesised with a landing folder (``hostpg synth --landing``), ingested from it
(the pipeline sees only videos + calibration, no ``gt/``) and processed by ``process_batch`` with
HOST's own predictions; the synthetic copy's ``gt/`` is kept aside and scores the committed assets
(tasks/journey.py). The same synthetic copies then go through the same batch with
``--predictions gt-noise`` (ground truth + tracking noise in HOST's layout), so the two success
rates and error medians sit side by side. Objects cycle through the procedural library (symmetric,
thin, with a hole) and textures (plain = textureless).

    python benchmarks/journey.py --captures 20                      # the HOST issue's batch
    python benchmarks/journey.py --captures 3 --hopg-steps 60 --quick   # a short look, print only
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path
from statistics import median

from results import append_results, markdown_table

OBJECTS = ["torus", "tool", "box", "bottle", "mug", "cylinder", "blob"]
TEXTURES = ["plain", "checker", "noise", "stripes"]


def prepare(home: Path, n: int, views: int, frames: int, size: int, first_seed: int) -> list[tuple[str, str]]:
    """(ingested id, synthetic id) pairs: landing folders written by the synth, ingested as a user's."""
    from storage.capture_store import CaptureStore
    from storage.manifest import Manifest
    from storage.settings import get_settings
    from tasks.ingest import ingest_capture
    from tasks.synth.capture import SynthConfig, write_synthetic_capture

    settings = get_settings()
    store = CaptureStore(settings.captures_dir)
    pairs = []
    for i in range(n):
        obj, texture = OBJECTS[i % len(OBJECTS)], TEXTURES[(i + i // len(OBJECTS)) % len(TEXTURES)]
        seed = first_seed + i
        synth_id, user_id = f"truth-{seed}-{obj}-{texture}", f"user-{seed}-{obj}-{texture}"
        landing = home / "landing-src" / user_id
        write_synthetic_capture(store, SynthConfig(views=views, frames=frames, size=size, seed=seed, object=obj,
                                                   texture=texture), synth_id, landing=landing, overwrite=True)
        ingest_capture(landing, store, Manifest(settings.manifest_dir), capture_id=user_id, overwrite=True)
        pairs.append((user_id, synth_id))
    return pairs


def score(results: list[dict], truth_of: dict[str, str]) -> list[dict]:
    from storage.asset_store import AssetStore
    from storage.capture_store import CaptureStore
    from storage.settings import get_settings
    from tasks.journey import score_run

    settings = get_settings()
    assets, store = AssetStore(settings.assets_dir), CaptureStore(settings.captures_dir)
    rows = []
    for r in results:
        row = {"capture": r["capture_id"], "success": r["success"], "reason": r.get("failure_reason") or ""}
        if r.get("run_id"):
            run = assets.open_run(r["capture_id"], r["run_id"], mode="r")
            row.update(score_run(run, store.open(r["capture_id"]), store.open(truth_of[r["capture_id"]])))
        rows.append(row)
    return rows


def summary_row(name: str, rows: list[dict]) -> list[str]:
    ok = [r for r in rows if r["success"]]

    def med(key: str) -> str:
        values = [r[key] for r in ok if key in r]
        return f"{median(values):.2f}" if values else "-"

    return [name, f"{len(ok)}/{len(rows)} ({100 * len(ok) / max(len(rows), 1):.0f} %)",
            med("object_rotation_err_deg"), med("object_translation_err_mm"),
            med("object_surface_accuracy_mm_median"), med("hand_mpvpe_mm")]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--captures", type=int, default=20)
    parser.add_argument("--views", type=int, default=21)
    parser.add_argument("--frames", type=int, default=16)
    parser.add_argument("--size", type=int, default=96)
    parser.add_argument("--first-seed", type=int, default=7000, help="held out: no training range starts here")
    parser.add_argument("--hopg-steps", type=int, default=None, help="default: the cpu profile's")
    parser.add_argument("--home", type=Path, default=None)
    parser.add_argument("--quick", action="store_true", help="print only, nothing appended")
    args = parser.parse_args()
    home = args.home or Path(tempfile.mkdtemp(prefix="hostpg-journey-"))
    os.environ["HOSTPG_HOME"] = str(home)
    from flows.process import process_batch

    started = time.perf_counter()
    pairs = prepare(home, args.captures, args.views, args.frames, args.size, args.first_seed)
    truth_of = {u: s for u, s in pairs} | {s: s for _, s in pairs}
    host = process_batch([u for u, _ in pairs], predictions="host", hopg_steps=args.hopg_steps, batch_name="journey-host")
    host_rows = score(host["results"], truth_of)
    oracle = process_batch([s for _, s in pairs], predictions="gt-noise", hopg_steps=args.hopg_steps,
                           batch_name="journey-gt-noise")
    oracle_rows = score(oracle["results"], truth_of)
    header = ["predictions", "succeeded", "object rot med (deg)", "object trans med (mm)", "object SA med (mm)",
              "hand MPVPE (mm)"]
    table = markdown_table(header, [summary_row("HOST (ingested, no gt/)", host_rows),
                                    summary_row("GT + noise (synthetic copy)", oracle_rows)])
    per = markdown_table(["capture", "HOST: result", "rot deg", "SA mm", "GT + noise: result", "rot deg"], [
        [h["capture"], "ok" if h["success"] else f"failed: {h['reason'][:90]}", f"{h.get('object_rotation_err_deg', float('nan')):.2f}",
         f"{h.get('object_surface_accuracy_mm_median', float('nan')):.2f}", "ok" if o["success"] else f"failed: {o['reason'][:60]}",
         f"{o.get('object_rotation_err_deg', float('nan')):.2f}"] for h, o in zip(host_rows, oracle_rows)])
    body = (f"{args.captures} held-out captures ({args.views} views x {args.frames} frames x {args.size} px, seeds "
            f"{args.first_seed}..{args.first_seed + args.captures - 1}, objects {', '.join(OBJECTS)}), HOPG "
            f"{args.hopg_steps or 'cpu-profile'} steps; {time.perf_counter() - started:.0f} s in all.\n\n{table}\n\n{per}")
    print(body)
    if not args.quick:
        append_results("The journey: ingested captures with HOST predictions vs GT + noise (benchmarks/journey.py)", body)
    if args.home is None:
        shutil.rmtree(home, ignore_errors=True)


if __name__ == "__main__":
    main()
