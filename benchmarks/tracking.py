"""Object tracking back-end: PGO + ICP throughput and the paper's ablation, measured here.

Input: a synthetic capture (21 views, 128x128, 150 frames, a textured box held by one hand) and
GT-derived window predictions (F=5, stride 1) with the issue's noise: 2 deg per-window rotation
noise, 0.1 deg/frame rotation bias, 5 mm translation noise, 10% outlier windows, 2 mm depth
noise, 5% missing depth. Speed is PGO + ICP frames per second beside the paper's ~1 frame/s (an
H100 machine, its own implementation); the aim here is >= 10 frames/s on 2 CPU cores. The
ablation: naive chain of consecutive relative rotations, chain + ICP, PGO, PGO + ICP, and PGO + ICP
under per-prediction (rather than per-window) rotation noise.

    python benchmarks/tracking.py           # appends to benchmarks/RESULTS.md
    python benchmarks/tracking.py --quick   # 8 views, 80 px, print only
"""

from __future__ import annotations

import argparse
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from results import append_results, markdown_table
from storage.capture_store import Capture, CaptureStore
from tasks.gt_predictions import (GroundTruthObservations, NoiseModel, canonical_gt_mesh, surface_accuracy_m,
                                  trajectory_errors, window_predictions_from_gt)
from tasks.icp import IcpConfig, icp_refine
from tasks.pose_graph import naive_chain, optimise_pose_graph
from tasks.synth.capture import SynthConfig, write_synthetic_capture
from tasks.tracking_types import FLAG_DEGENERATE, FLAG_REJECTED, IcpResult
from tasks.tsdf import integrate_tsdf

PAPER_FPS = 1.0
AIM_FPS = 10.0
NOISE = NoiseModel(seed=0)


def errors(poses: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    fit = trajectory_errors(poses, gt, "fit")
    first = trajectory_errors(poses, gt, "first")
    rot = fit["rotation_deg"]
    n = len(rot) // 5
    return {"rot": float(np.median(rot)), "rot_first": float(np.median(first["rotation_deg"])),
            "rot_start": float(np.median(rot[:n])), "rot_end": float(np.median(rot[-n:])),
            "trans_mm": float(1000 * np.median(fit["translation_m"]))}


def row(name: str, e: dict[str, float], icp: IcpResult | None, capture: Capture) -> list[str]:
    sa = "-"
    notes = "-"
    if icp is not None:
        if len(icp.cloud):
            sa = f"{1000 * np.median(surface_accuracy_m(icp.cloud.points, canonical_gt_mesh(capture))):.2f}"
        notes = f"{int(icp.flagged(FLAG_REJECTED).sum())} rejected, {int(icp.flagged(FLAG_DEGENERATE).sum())} degenerate"
    return [name, f"{e['rot']:.2f}", f"{e['rot_first']:.2f}", f"{e['rot_start']:.2f}", f"{e['rot_end']:.2f}",
            f"{e['trans_mm']:.2f}", sa, notes]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="8 views at 80 px; print only")
    parser.add_argument("--frames", type=int, default=150)
    args = parser.parse_args()
    views, size = (8, 80) if args.quick else (21, 128)
    with tempfile.TemporaryDirectory(prefix="hostpg-track-bench-") as tmp:
        t = time.perf_counter()
        capture = write_synthetic_capture(CaptureStore(Path(tmp)), SynthConfig(
            views=views, frames=args.frames, size=size, seed=3, object="box", texture="checker", hands=1), "bench")
        print(f"rendered {views} views x {args.frames} frames at {size}x{size} in {time.perf_counter() - t:.1f} s")
        gt = capture.group["gt"]["object_to_world"][:]
        windows, _ = window_predictions_from_gt(gt, NOISE)
        dense = GroundTruthObservations(capture, NOISE).to_arrays()  # in memory: time the algorithms only

        pgo = optimise_pose_graph(windows)
        icp = icp_refine(dense, pgo.object_to_world, IcpConfig())
        fps = args.frames / (pgo.seconds + icp.seconds)
        t = time.perf_counter()
        mesh = integrate_tsdf(dense, icp.object_to_world)
        tsdf_s = time.perf_counter() - t
        speed = markdown_table(
            ["step", "seconds", "frames/s"],
            [["PGO (gtsam LM, 2 passes)", f"{pgo.seconds:.2f}", f"{args.frames / pgo.seconds:.0f}"],
             ["ICP + fusion (open3d)", f"{icp.seconds:.2f}", f"{args.frames / icp.seconds:.1f}"],
             ["**PGO + ICP**", f"{pgo.seconds + icp.seconds:.2f}", f"**{fps:.1f}** (paper ~{PAPER_FPS:g}, aim >= {AIM_FPS:g})"],
             [f"TSDF mesh (every 3rd frame, {len(mesh.faces)} faces)", f"{tsdf_s:.2f}", "-"]])

        chain = naive_chain(windows)
        clean_chain = naive_chain(window_predictions_from_gt(gt, replace(NOISE, outlier_fraction=0.0))[0])
        chain_icp = icp_refine(dense, chain, IcpConfig())
        hard = replace(NOISE, rotation_noise_per="prediction")
        hard_windows, _ = window_predictions_from_gt(gt, hard)
        hard_pgo = optimise_pose_graph(hard_windows)
        hard_icp = icp_refine(dense, hard_pgo.object_to_world, IcpConfig())
        rows = [
            row("naive chain (no PGO, no ICP)", errors(chain, gt), None, capture),
            row("naive chain, without the outlier windows", errors(clean_chain, gt), None, capture),
            row("chain + ICP (no PGO)", errors(chain_icp.object_to_world, gt), chain_icp, capture),
            row("PGO (no ICP)", errors(pgo.object_to_world, gt), None, capture),
            row("**PGO + ICP**", errors(icp.object_to_world, gt), icp, capture),
            row("PGO, per-prediction noise", errors(hard_pgo.object_to_world, gt), None, capture),
            row("PGO + ICP, per-prediction noise", errors(hard_icp.object_to_world, gt), hard_icp, capture),
        ]
        ablation = markdown_table(
            ["variant", "rot med (deg)", "rot med, first-frame gauge", "rot first 20%", "rot last 20%",
             "trans med (mm)", "cloud SA med (mm)", "ICP frames"], rows)
    body = (f"{views} views, {size}x{size}, {args.frames} frames, textured box + 1 hand; window predictions "
            f"from GT with {NOISE}.\nRotation errors after fitting one constant canonical rotation "
            "(column 3: without, i.e. the first-frame gauge).\n\n" + speed + "\n\n" + ablation)
    print(body)
    if not args.quick:
        append_results("Object tracking: PGO + ICP speed and ablation", body)


if __name__ == "__main__":
    main()
