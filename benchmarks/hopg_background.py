"""Benchmark: the HOPG background field alone, held-out-view PSNR of its blends side by side.

On the benchmark job's capture (``benchmarks/hopg.py --parts job``: 21 views x 30 frames at
128 px, two hands, seed 5), only the background sphere is fitted: Adam on its colours, L1 on the
background pixels of 3 random training views per step (ground-truth masks, the 1-px boundary
left out, as ``evaluate.region_masks``), the job's held-out views (4) scored on theirs. Rows:

* composited, overlap 0.8: front-to-back compositing, the job's background before 2026-12-20;
* normalised, overlap 2.0: the Gaussian-weighted mean per pixel (``BackgroundField`` default),
  on its 4-px grid and, for comparison, at every pixel;
* either with the colours set from the true backdrop radiance (the representation's ceiling).

The synthetic backdrop is a smooth radiance at infinity, so the sphere's parallax (cameras 0.6 m
from its centre, radius 10 m) is part of every row's error.

Usage: python benchmarks/hopg_background.py [--steps 300] [--smooth 0.1] [--no-record]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from results import append_results, markdown_table


def fit_background(bg, images: torch.Tensor, mask: torch.Tensor, K: torch.Tensor, w2c: torch.Tensor,
                   train: list[int], steps: int, smooth: float, lr: float = 5e-2) -> None:
    """Adam on the colours: L1 on the masked pixels of 3 training views of one frame per step."""
    from models.hopg.scene import linear_to_display

    opt = torch.optim.Adam([bg.colour_logit], lr=lr, eps=1e-15)
    F, H, W = images.shape[0], images.shape[2], images.shape[3]
    rng = np.random.default_rng(0)
    for step in range(steps):
        views = list(rng.choice(train, 3, replace=False))
        f = step % F
        image = linear_to_display(bg.backdrop(w2c[views], K[views], W, H)[..., :3])
        loss = (image - images[f, views]).abs()[mask[f, views]].mean() + smooth * bg.smoothness()
        opt.zero_grad()
        loss.backward()
        opt.step()


@torch.no_grad()
def background_psnr(bg, images: torch.Tensor, mask: torch.Tensor, K: torch.Tensor, w2c: torch.Tensor,
                    views: list[int]) -> float:
    from models.hopg.scene import linear_to_display

    H, W = images.shape[2], images.shape[3]
    image = linear_to_display(bg.backdrop(w2c[views], K[views], W, H)[..., :3])
    se = ((image[None] - images[:, views]) ** 2).mean(-1)[mask[:, views]]
    return float(-10 * torch.log10(se.mean()))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--smooth", type=float, default=0.1, help="weight of BackgroundField.smoothness (the job's)")
    ap.add_argument("--no-record", action="store_true")
    args = ap.parse_args()

    from models.hopg.appearance import logit
    from models.hopg.evaluate import region_masks
    from models.hopg.fields import BackgroundField
    from models.hopg.scene import camera_centres
    from storage.capture_store import CaptureStore
    from tasks.hopg import evenly_spaced_views
    from tasks.hopg_inputs import load_frames
    from tasks.synth.capture import SynthConfig, build_scene, write_synthetic_capture

    config = SynthConfig(views=21, frames=30, size=128, hands=2, seed=5)
    captures = CaptureStore(Path(tempfile.mkdtemp(prefix="hopg_background")))
    capture = write_synthetic_capture(captures, config, "job")
    frames, K, w2c = load_frames(capture, 128)
    F, V = frames.shape[:2]
    images = torch.as_tensor(frames, dtype=torch.float32) / 255.0
    K, w2c = torch.as_tensor(K, dtype=torch.float32), torch.as_tensor(w2c, dtype=torch.float32)
    labels = torch.as_tensor(capture.ground_truth_block("masks", 0, F, list(range(V))))
    mask = region_masks(labels)["background"].reshape(labels.shape)
    held = evenly_spaced_views(V, 4)
    train = [v for v in range(V) if v not in held]
    lighting = build_scene(config).lighting
    centre = camera_centres(w2c).mean(0)

    rows = []
    for label, blend, overlap, grid, oracle in (
            ("composited, overlap 0.8 (before)", "composited", 0.8, None, False),
            ("normalised, overlap 2.0, 4-px grid (default)", "normalised", 2.0, None, False),
            ("normalised, overlap 2.0, every pixel", "normalised", 2.0, 1, False),
            ("composited, overlap 0.8, true colours", "composited", 0.8, None, True),
            ("normalised, overlap 2.0, 4-px grid, true colours", "normalised", 2.0, None, True)):
        torch.manual_seed(0)
        bg = BackgroundField(centre, 10.0, 1000, overlap=overlap, blend=blend, grid_step=grid)
        t0 = time.perf_counter()
        if oracle:  # the synthetic studio walls: radiance by direction from the sphere's centre, x 0.6
            dirs = ((bg.means - centre) / 10.0).double().numpy()
            with torch.no_grad():
                bg.colour_logit.copy_(logit(torch.as_tensor(lighting.radiance(dirs) * 0.6, dtype=torch.float32)))
        else:
            fit_background(bg, images, mask, K, w2c, train, args.steps, args.smooth)
        seconds = time.perf_counter() - t0
        rows.append([label, f"{background_psnr(bg, images, mask, K, w2c, held):.2f}",
                     f"{background_psnr(bg, images, mask, K, w2c, train):.2f}",
                     "-" if oracle else f"{1000 * seconds / args.steps:.0f} ms",
                     f"{sum(len(bg._view_backdrop(w2c[v], K[v], 128, 128, 4)[0]) for v in held) / (len(held) * 128 ** 2):.1f}"])
        print(" | ".join(rows[-1]), flush=True)
    base = float(rows[0][1])
    for row in rows:
        row.insert(2, f"{float(row[1]) - base:+.2f}")
    table = markdown_table(["background (1000 splats on a 10 m sphere)", "held-out PSNR (dB)", "vs before (dB)",
                            "training-view PSNR (dB)", "time per fit step (3 views)",
                            "(pixel, splat) weights per image pixel"], rows)
    print(table)
    if not args.no_record:
        append_results("HOPG background field alone, held-out views (benchmarks/hopg_background.py)",
                       f"Capture: 21 views x 30 frames at 128 px, two hands, seed 5 (the job benchmark's); "
                       f"{args.steps} steps, smoothness weight {args.smooth}; background pixels beyond the 1-px "
                       f"boundary; held-out views {held}.\n\n{table}")


if __name__ == "__main__":
    main()
