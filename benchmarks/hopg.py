"""Benchmark: HOPG rigid fields (object + background) on a synthetic object-only capture.

1. Time of one full HOPG optimisation step: a temporal batch of 5 frames x 17 training
   views at 128x128 (forward + backward + Adam), decomposed appearance.
2. A fit at the benchmark's default size (``--size``, ``--steps``, ``--views-per-frame``):
   starting from the GT canonical surface sampled to points (mid-grey colours) and GT poses
   perturbed by 3 deg / 5 mm, for the decomposed model and the 3DGS SH-colour baseline:
   median pose errors, held-out PSNR (4 of 21 views) and albedo PSNR on object pixels.

Usage: python benchmarks/hopg.py [--quick] [--steps 60] [--size 48] [--views-per-frame 2] [--threads 1]
Without ``--quick`` the table is appended to benchmarks/RESULTS.md.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from models.hopg.evaluate import albedo_psnr, heldout_psnr, pose_errors
from models.hopg.fields import BackgroundField, ObjectField
from models.hopg.fit import FitConfig, fit_scene, photometric_loss
from models.hopg.losses import LossWeights, normal_depth_consistency, pose_smoothness
from models.hopg.optim import build_optimizer
from models.hopg.scene import camera_centres, render_frame
from results import append_results, markdown_table
from tasks.hopg_problem import HELD_OUT, Problem, build_problem

def time_full_step(problem: Problem, train: list[int], reps: int, learn_scales: bool = False) -> tuple[float, float]:
    """(one-off backdrop build s, seconds of one step): 5 frames x all training views, forward +
    backward + Adam. learn_scales=True renders the background with the object every time (before)."""
    t = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32)  # noqa: E731
    obj = ObjectField(t(problem.points), t(problem.normals), t(problem.colours).clamp(0.02, 0.98),
                      torch.as_tensor(problem.init_poses))
    w2c, K = t(problem.world_to_cam), t(problem.K)
    bg = BackgroundField(camera_centres(w2c).mean(0), 10.0, 2000, learn_scales=learn_scales)
    opt = build_optimizer({"object": obj, "background": bg})
    target = t(problem.images) / 255.0
    H, W = target.shape[2:4]
    t0 = time.perf_counter()
    if bg.static:
        bg.backdrop(w2c[train], K[train], W, H)
    build = time.perf_counter() - t0
    w = LossWeights()
    best = float("inf")
    for _ in range(reps):
        t0 = time.perf_counter()
        opt.zero_grad()
        for f in range(5):
            r = render_frame(obj, bg, f, w2c[train], K[train], W, H)
            loss = photometric_loss(r.image, target[f, train], w) + w.normal * normal_depth_consistency(
                r.output.normals, r.output.pgsr_depth, r.output.alpha, K[train])
            (loss / 5).backward()
        (w.smooth * pose_smoothness(obj.poses(torch.arange(5)), obj.means.detach())).backward()
        opt.step()
        best = min(best, time.perf_counter() - t0)
    return build, best


def fit_figures(problem: Problem, train: list[int], appearance: str, steps: int, views_per_frame: int) -> dict:
    cfg = FitConfig(steps=steps, views_per_frame=views_per_frame, appearance=appearance, lr_final_factor=0.3,
                         background_splats=1000, pose_warmup_steps=min(10, steps // 5), backend="tile")
    t0 = time.perf_counter()
    res = fit_scene(problem.images, problem.K, problem.world_to_cam, problem.init_poses, problem.points,
                          problem.normals, problem.colours, train, cfg)
    seconds = time.perf_counter() - t0
    t = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32)  # noqa: E731
    w2c, K = t(problem.world_to_cam), t(problem.K)
    rot, trans = pose_errors(res.poses, problem.gt_poses)
    return {"rot": float(np.median(rot)), "trans": float(np.median(trans)),
            "psnr": heldout_psnr(res.object_field, res.background, t(problem.images) / 255.0, w2c, K, HELD_OUT),
            "albedo": albedo_psnr(res.object_field, t(problem.albedo), torch.as_tensor(problem.object_mask),
                                  w2c, K, HELD_OUT),
            "seconds": seconds, "lpips": res.lpips, "pruned": res.pruned}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="tiny sizes, nothing appended")
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--size", type=int, default=48)
    ap.add_argument("--views-per-frame", type=int, default=2)
    ap.add_argument("--points", type=int, default=1500)
    ap.add_argument("--step-reps", type=int, default=1)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest on a shared CPU)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.quick:
        args.steps, args.size, args.points = 4, 32, 500
    train = [v for v in range(21) if v not in HELD_OUT]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        step_size = 32 if args.quick else 128
        step_problem = build_problem(Path(tmp) / "step", step_size, 5, args.points)
        build_s, step_s = time_full_step(step_problem, train, args.step_reps)
        _, joint_s = time_full_step(step_problem, train, 1, learn_scales=True)
        label = f"one HOPG step, 5 frames x 17 views, {step_size}px, {args.points} obj + 2000 bg splats"
        rows.append([f"{label}, background jointly rendered (before)", f"{joint_s:.1f} s", "", "", "", ""])
        rows.append([f"{label}, static backdrop (built once: {build_s:.1f} s)",
                     f"{step_s:.1f} s ({joint_s / step_s:.1f}x faster)", "", "", "", ""])
        problem = build_problem(Path(tmp) / "fit", args.size, 5, args.points)
        r0, t0 = pose_errors(problem.init_poses, problem.gt_poses)
        rows.append(["initial poses", "", f"{np.median(r0):.2f}", f"{np.median(t0):.2f}", "", ""])
        for appearance in ("decomposed", "baseline"):
            fig = fit_figures(problem, train, appearance, args.steps, args.views_per_frame)
            rows.append([f"fit {appearance}, {args.size}px, {args.steps} steps x 5 frames x {args.views_per_frame} views",
                         f"{fig['seconds']:.0f} s", f"{fig['rot']:.2f}", f"{fig['trans']:.2f}", f"{fig['psnr']:.2f}",
                         f"{fig['albedo']['aligned']:.2f} ({fig['albedo']['raw']:.2f} raw)"])
            lpips_note = fig["lpips"]
    header = ["case", "time", "median rot err (deg)", "median trans err (mm)", "held-out PSNR (dB)",
              "albedo PSNR, scale-aligned (dB)"]
    table = markdown_table(header, rows)
    print(table)
    print(lpips_note)
    if not args.quick:
        append_results("HOPG rigid fields: step time and synthetic fit (benchmarks/hopg.py)",
                       table + f"\n\n{lpips_note}. Synthetic box, checker texture, seed 17 (roughness 0.19, "
                       "specular 0.58), 21 views (4 held out), 5 frames at 30 fps, 600 deg/s peak rotation, tile backend on CPU.")


if __name__ == "__main__":
    main()
