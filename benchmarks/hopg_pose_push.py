"""Diagnostic: the photometric pull on the HOPG job's object poses at ground truth.

Started at exact inputs, the cpu-profile job moves the object ~3 mm off ground truth
(RESULTS.md, 2026-12-18 14:18). This script looks at the cause directly: after the warm-up
(poses still exact), it back-propagates each loss term, and the L1 of each image region
(``evaluate.region_masks``), of every frame over all training views to the object pose, and
reports the mean over frames of the world-frame translation gradient, how consistent it is
across frames (|mean| / mean |g|: 1 = every frame pushed the same way), and the cosine of the
descent direction with the cameras' mean viewing direction (+1: the loss falls as the object
moves away from the cameras). It also reports how much larger the rendered alpha is than the
ground-truth mask (alpha mass / mask area), and can render the loss images supersampled
(``--supersample 2``: render at twice the size, average 2x2 blocks, as a camera integrates),
with or without the renderer's low-pass compensation (``--no-antialias``; RESULTS.md 2026-12-19
22:40 has the variants). It runs once per sampling of the synthetic capture
(``--capture-samples 1,3``: one ray per pixel, the old aliased images, and the default 3 x 3
rays averaged in linear light), side by side.

Usage: python benchmarks/hopg_pose_push.py [--size 96] [--warmup 20] [--supersample 1] [--hands 0] [--points 3000] [--no-antialias] [--capture-samples 1,3] [--quick]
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
import torch.nn.functional as F

from models.hopg.evaluate import region_masks
from models.hopg.losses import dssim_loss, pyramid_l1
from models.hopg.scene import camera_centres, render_frame
from models.host.data import evenly_spaced_views
from results import append_results, markdown_table
from storage.capture_store import CaptureStore
from tasks.hopg import PROFILES, build_fit
from tasks.hopg_inputs import GtNoise, inputs_from_gt_noise
from tasks.synth.capture import SynthConfig, write_synthetic_capture


def supersampled_intrinsics(K: torch.Tensor, factor: int) -> torch.Tensor:
    """Intrinsics of an image ``factor`` times larger (pixel centres at integers in both)."""
    K = K.clone()
    K[:, :2, :] *= factor
    K[:, :2, 2] += 0.5 * factor - 0.5
    return K


def pose_pulls(size: int, frames: int, warmup: int, supersample: int, hands: int, points: int, antialias: bool,
               capture_samples: int, root: Path) -> tuple[list[list[str]], str]:
    capture = write_synthetic_capture(CaptureStore(root), SynthConfig(views=21, frames=frames, size=size, hands=hands,
                                                                      seed=5, supersample=capture_samples), "push")
    profile = PROFILES["cpu"]
    profile = replace(profile, pose_warmup_steps=max(warmup, profile.pose_warmup_steps),  # poses held throughout
                      antialias=antialias)
    held_out = evenly_spaced_views(capture.n_views, profile.held_out_views)
    train = [v for v in range(capture.n_views) if v not in held_out]
    inputs = inputs_from_gt_noise(capture, GtNoise(0.0, 0.0, 0.0, 0.0, 0.0, points=points), profile.max_size, train)
    fit = build_fit(inputs, profile, 0, None, "decomposed", True, train)
    t0 = time.perf_counter()
    for _ in range(warmup):
        fit.step()
    views = torch.tensor(train)
    K = supersampled_intrinsics(fit.K[views], supersample)
    labels = torch.as_tensor(capture.ground_truth_block("masks", 0, frames, train))
    regions = region_masks(labels)
    regions = {k: m.reshape(labels.shape) for k, m in regions.items() if k != "hands" or hands}
    centres = camera_centres(fit.w2c[views]).double().numpy()
    w = fit.config.weights
    grads: dict[str, list[np.ndarray]] = {}
    view_dirs, mass, area = [], 0.0, 0.0
    for f in range(frames):
        pose = fit.obj.poses().detach().double().numpy()[f]
        d = pose[:3, 3] - centres
        view_dirs.append((d / np.linalg.norm(d, axis=1, keepdims=True)).mean(0))
        out = render_frame(fit.obj, fit.background, f, fit.w2c[views], K, supersample * fit.width,
                           supersample * fit.height, "tile", hands=fit.hands, hand_sides=fit.sides_in(f) if hands else (),
                           antialias=antialias, sun=fit.sun)
        pred = out.image
        if supersample > 1:
            pred = F.avg_pool2d(pred.permute(0, 3, 1, 2), supersample).permute(0, 2, 3, 1)
        target = fit.target[f, views]
        alpha = F.avg_pool2d(out.output.label_alpha[..., 3].unsqueeze(1), supersample)[:, 0] if supersample > 1 \
            else out.output.label_alpha[..., 3]
        mass += float(alpha.detach().sum())
        area += float((labels[f] == 3).sum())
        per_pixel = (pred - target).abs().mean(-1) / pred[..., 0].numel()  # sums to l1_loss
        terms = {f"L1, {name}": per_pixel[m[f]].sum() for name, m in regions.items()}
        terms["D-SSIM (x0.2)"] = w.dssim * dssim_loss(pred, target)
        terms["coarse-to-fine L1 (x2)"] = w.coarse * pyramid_l1(pred, target, tuple(fit.config.coarse_pools))
        R = pose[:3, :3]
        for name, loss in terms.items():
            fit.obj.pose_translation.grad = None
            loss.backward(retain_graph=True)
            grads.setdefault(name, []).append(R @ fit.obj.pose_translation.grad[f].double().numpy())
    view_dir = np.mean(view_dirs, 0)
    view_dir /= np.linalg.norm(view_dir)
    rows = []
    for name, gs in grads.items():
        g = np.array(gs)
        mean = g.mean(0)
        consistency = np.linalg.norm(mean) / max(np.linalg.norm(g, axis=1).mean(), 1e-30)
        cos = float(-mean @ view_dir / max(np.linalg.norm(mean), 1e-30))
        rows.append([f"{capture_samples}x{capture_samples}", name, " ".join(f"{x:+.3f}" for x in mean), f"{consistency:.2f}", f"{cos:+.2f}"])
    note = (f"{capture_samples}x{capture_samples} rays per pixel in the capture: rendered object alpha mass / GT mask "
            f"area {mass / max(area, 1):.3f}, {time.perf_counter() - t0:.0f} s. "
            f"Seed-5 capture without hands{'' if not hands else ' (with two hands)'}: 21 views x {frames} frames at "
            f"{size} px, {points} object points; cpu profile (antialias {'on' if antialias else 'off'}), {warmup} steps "
            f"from exact inputs with the poses held, then gradients at the "
            f"GT poses over all {len(train)} training views, loss images rendered at {supersample}x and "
            f"area-averaged. Cameras' mean viewing direction (world): {' '.join(f'{x:+.2f}' for x in view_dir)}.")
    return rows, note


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", type=int, default=96)
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--warmup", type=int, default=20)
    ap.add_argument("--supersample", type=int, default=1)
    ap.add_argument("--hands", type=int, default=0)
    ap.add_argument("--points", type=int, default=GtNoise().points, help="object splats (surface samples)")
    ap.add_argument("--no-antialias", action="store_true", help="render without the low-pass compensation")
    ap.add_argument("--capture-samples", default="1,3",
                    help="rays per pixel side of the synthetic capture, one run each (1: point-sampled pixels)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--quick", action="store_true", help="tiny sizes, nothing appended")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.quick:
        args.size, args.frames, args.warmup = 32, 5, 2
    rows, notes = [], []
    for samples in (int(x) for x in args.capture_samples.split(",")):
        with tempfile.TemporaryDirectory() as tmp:
            r, n = pose_pulls(args.size, args.frames, args.warmup, args.supersample, args.hands, args.points,
                              not args.no_antialias, samples, Path(tmp))
        rows, notes = rows + r, notes + [n]
    note = "\n\n".join(notes)
    header = ["capture rays per pixel", "term", "mean world translation gradient over frames (loss / m)", "consistency over frames",
              "cos(descent, mean viewing direction)"]
    table = markdown_table(header, rows)
    print(table)
    print(note)
    if not args.quick:
        append_results("HOPG object poses at ground truth: the photometric pull (benchmarks/hopg_pose_push.py)",
                       table + "\n\n" + note)


if __name__ == "__main__":
    main()
