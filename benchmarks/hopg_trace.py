"""Benchmark: how the HOPG job's object poses and hands move during the cpu-profile fit.

Traces, every ``--every`` steps, the median object pose error against ground truth, the same
after removing the one rigid offset all frames share (``common_pose_offset``: the part a learned
texture can absorb), that offset, and the hand MPVPE. Cases side by side on one capture (21
views x 30 frames, two hands, seed 5): the job's inputs (GT + noise), exact GT hands, the
capture without hands, and everything exact, with or without hands (how far the poses wander when there is nothing
to correct). The 2026-12-14 diagnosis of issue 7 (object poses drift in the object frame when
hands are in the images, exact or not) is reproduced with ``--cases noisy,gt-hands,no-hands``;
``--cases exact`` with and without ``--rates`` shows the drift growing with the pose rates.

Usage: python benchmarks/hopg_trace.py [--size 96] [--steps 150] [--every 15]
       [--cases noisy,gt-hands,no-hands,exact,exact-no-hands] [--rates pose_rotation=0.036,pose_translation=0.00345] [--quick]
Without ``--quick`` the table is appended to benchmarks/RESULTS.md.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from models.hopg.evaluate import common_pose_offset, pose_errors
from models.host.data import evenly_spaced_views
from results import append_results, markdown_table
from storage.capture_store import CaptureStore
from tasks.hopg import PROFILES, build_fit, ground_truth_metrics
from tasks.hopg_inputs import GtNoise, inputs_from_gt_noise
from tasks.synth.capture import SynthConfig, write_synthetic_capture

CASES = {
    "noisy": (2, GtNoise()),
    "gt-hands": (2, GtNoise(joint_rotation_deg=0.0, hand_rotation_deg=0.0, hand_translation_mm=0.0)),
    "no-hands": (0, GtNoise()),
    # Started at ground truth: how far the poses move when there is nothing to correct.
    "exact": (2, GtNoise(0.0, 0.0, 0.0, 0.0, 0.0)),
    "exact-no-hands": (0, GtNoise(0.0, 0.0, 0.0, 0.0, 0.0)),
}


def describe_start(hands: int, noise: GtNoise) -> str:
    """The initial errors of a case, in words."""
    obj = f"object {noise.object_rotation_deg:g} deg / {noise.object_translation_mm:g} mm"
    if hands == 0:
        return obj + ", no hands"
    return (f"{obj}, hands {noise.joint_rotation_deg:g} deg per joint + {noise.hand_rotation_deg:g} deg / "
            f"{noise.hand_translation_mm:g} mm")


def trace(root: Path, case: str, size: int, frames: int, steps: int, every: int, rates: dict[str, float]) -> list[list[str]]:
    """Rows (step, errors, offset, MPVPE) of one case's fit."""
    hands, noise = CASES[case]
    capture = write_synthetic_capture(CaptureStore(root / case), SynthConfig(views=21, frames=frames, size=size,
                                      hands=hands, seed=5), "trace")
    profile = replace(PROFILES["cpu"], steps=steps)
    held_out = evenly_spaced_views(capture.n_views, profile.held_out_views)
    train = [v for v in range(capture.n_views) if v not in held_out]
    inputs = inputs_from_gt_noise(capture, noise, profile.max_size, train)
    fit = build_fit(inputs, profile, 0, None, "decomposed", True, train, learning_rates=rates)
    truth = np.asarray(capture.group["gt"]["object_to_world"][:], np.float64)
    rows, t0 = [], time.perf_counter()
    while True:
        if fit.step_index % every == 0 or fit.step_index == steps:
            poses = fit.obj.poses().detach().double().cpu().numpy()
            rot, trans = pose_errors(poses, truth)
            G = common_pose_offset(poses, truth)
            rot_a, trans_a = pose_errors(poses @ np.linalg.inv(G), truth)
            m = ground_truth_metrics(fit, inputs, capture, [])
            rows.append([case, str(fit.step_index), f"{np.median(rot):.2f} / {np.median(trans):.2f}",
                         f"{np.median(rot_a):.2f} / {np.median(trans_a):.2f}",
                         " ".join(f"{1000 * x:+.2f}" for x in G[:3, 3]),
                         f"{m['hand_mpvpe_mm_after']:.2f}" if "hand_mpvpe_mm_after" in m else "-",
                         f"{time.perf_counter() - t0:.0f} s"])
            print(" | ".join(rows[-1]), flush=True)
        if fit.step_index >= steps:
            return rows
        fit.step()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", type=int, default=96)
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--every", type=int, default=15)
    ap.add_argument("--cases", default="noisy,gt-hands,no-hands")
    ap.add_argument("--rates", default="", help="learning-rate overrides, e.g. pose_rotation=0.036")
    ap.add_argument("--quick", action="store_true", help="tiny sizes, nothing appended")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.quick:
        args.size, args.frames, args.steps, args.every = 32, 6, 4, 2
    cases = [c for c in args.cases.split(",") if c]
    unknown = sorted(set(cases) - set(CASES))
    if unknown:
        raise SystemExit(f"unknown case(s) {unknown}; choose from {sorted(CASES)}")
    rates = {k: float(v) for k, v in (item.split("=", 1) for item in args.rates.split(",") if item)}
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for case in cases:
            rows += trace(Path(tmp), case, args.size, args.frames, args.steps, args.every, rates)
    header = ["case", "step", "object rot / trans err (deg / mm)", "after removing the common offset (deg / mm)",
              "common offset, object frame (mm)", "hand MPVPE (mm)", "time"]
    table = markdown_table(header, rows)
    print(table)
    if not args.quick:
        starts = "; ".join(f"{case}: {describe_start(*CASES[case])}" for case in cases)
        note = (f"Capture: 21 views x {args.frames} frames at {args.size} px, seed 5. Initial errors, {starts}. "
                f"cpu profile with {args.steps} steps; rate overrides: {rates or 'none'}.")
        append_results("HOPG job pose trace (benchmarks/hopg_trace.py)", table + "\n\n" + note)


if __name__ == "__main__":
    main()
