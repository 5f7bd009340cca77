"""Benchmark: HOPG surfel renderer, tile backend vs dense reference (CPU).

Forward and backward time per view at 128x128 and 256x256 for 10k and 50k
splats tangent to a sphere (a stand-in for a converged hand/object model: a few
overlapping splats per pixel, front and back surface). The loss touches every
output map, so backward covers all of them.

The dense reference evaluates every visible splat at every pixel; at 50k splats
x 256^2 pixels that is ~3e9 pairs per view (minutes per view), so by default it
is timed on one view, on a band of rows through the image centre, and scaled by
(pixels x visible splats), which is how its cost grows: every pixel evaluates
every visible splat, in fixed-size checkpointed chunks. ``--full-dense`` times
full images instead (slow: ~3 min for 128x128 / 10k alone on 2 cores).

Usage: python benchmarks/render.py [--reps 5] [--dense-reps 2] [--views 2] [--band 8] [--tile-size 4]
Prints a table; figures vary a lot on shared machines, so each is the minimum
over ``--reps`` runs.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import torch

from models.hopg.render import render
from results import append_results, markdown_table
from models.hopg.render.geometry import project_splats
from models.hopg.render.scenes import SplatScene, sphere_scene
from models.hopg.render.types import prepare_inputs

CONFIGS = [(128, 10_000), (128, 50_000), (256, 10_000), (256, 50_000)]


def _loss(out) -> torch.Tensor:
    return (
        out.color.sum() + out.alpha.sum() + out.depth.sum() + out.median_depth.sum()
        + out.pgsr_depth.sum() + out.normals.sum() + out.distortion.sum() + out.label_alpha.sum()
    )


def time_render(scene: SplatScene, backend: str, reps: int, tile_size: int) -> tuple[float, float]:
    """Min over reps of (forward, backward) seconds per view."""
    best = (float("inf"), float("inf"))
    views = scene.world_to_cam.shape[0]
    for _ in range(reps):
        params = [p.detach().clone().requires_grad_(True) for p in scene.params()]
        t0 = time.perf_counter()
        out = render(*params, *scene.args()[5:], backend=backend, tile_size=tile_size)
        t1 = time.perf_counter()
        _loss(out).backward()
        t2 = time.perf_counter()
        if (t1 - t0) + (t2 - t1) < sum(best):
            best = ((t1 - t0) / views, (t2 - t1) / views)
    return best


def band_scene(scene: SplatScene, rows: int) -> SplatScene:
    """The same cameras cropped to ``rows`` rows around the image centre."""
    K = scene.K.clone()
    K[:, 1, 2] -= (scene.height - rows) / 2.0
    return replace(scene, K=K, height=rows)


def visible_pairs(scene: SplatScene) -> float:
    """Pixels x visible splats summed over views: the dense backend's work."""
    inp = prepare_inputs(*scene.args())
    with torch.no_grad():
        valid = project_splats(inp).valid
    return float(valid.sum()) * scene.width * scene.height


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--dense-reps", type=int, default=2)
    ap.add_argument("--views", type=int, default=2)
    ap.add_argument("--band", type=int, default=8, help="rows timed for the dense reference")
    ap.add_argument("--tile-size", type=int, default=4)
    ap.add_argument("--full-dense", action="store_true", help="time dense on full images (slow)")
    ap.add_argument("--no-record", action="store_true", help="print only; do not append to RESULTS.md")
    args = ap.parse_args()
    torch.manual_seed(0)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, float32, "
          f"{args.views} views per call, min of {args.reps}")
    warm = sphere_scene(2000, 1, 64, 64)
    time_render(warm, "tile", 1, args.tile_size)
    time_render(band_scene(warm, 4), "dense", 1, args.tile_size)
    rows = []
    for res, n in CONFIGS:
        scene = sphere_scene(n, args.views, res, res)
        tf, tb = time_render(scene, "tile", args.reps, args.tile_size)
        one = replace(scene, world_to_cam=scene.world_to_cam[:1], K=scene.K[:1])
        full = args.full_dense
        dense_scene = one if full else band_scene(one, args.band)
        scale = visible_pairs(one) / visible_pairs(dense_scene)
        df, db = (t * scale for t in time_render(dense_scene, "dense", args.dense_reps, args.tile_size))
        note = "full image" if full else f"{args.band}-row band, scaled x{scale:.0f}"
        rows.append((res, n, tf, tb, df, db, note))
        print(f"  done {res}x{res} {n} splats", flush=True)
    hdr = f"{'image':>9} {'splats':>7} | {'tile fwd':>9} {'tile bwd':>9} {'tile tot':>9} | {'dense fwd':>9} {'dense bwd':>9} {'dense tot':>9} | {'ratio':>6} | dense timing"
    print()
    print(hdr)
    print("-" * len(hdr))
    for res, n, tf, tb, df, db, note in rows:
        print(
            f"{res:>4}x{res:<4} {n:>7} | {tf:>8.3f}s {tb:>8.3f}s {tf + tb:>8.3f}s | "
            f"{df:>8.2f}s {db:>8.2f}s {df + db:>8.2f}s | {(df + db) / (tf + tb):>5.0f}x | {note}"
        )
    t128 = [r for r in rows if r[0] == 128]
    steps = []
    for res, n, tf, tb, *_ in t128:
        print(f"HOPG step estimate (5 frames x 17 views, {res}x{res}, {n} splats, tile): {85 * (tf + tb):.0f}s")
        steps.append(f"{n} splats: {85 * (tf + tb):.0f} s (paper: ~0.6 s per step on an A100)")
    if not args.no_record:
        table = markdown_table(
            ["image", "splats", "tile fwd s", "tile bwd s", "tile total s", "dense total s", "dense / tile", "dense timing"],
            [[f"{res}x{res}", n, f"{tf:.3f}", f"{tb:.3f}", f"{tf + tb:.3f}", f"{df + db:.1f}",
              f"{(df + db) / (tf + tb):.0f}x", note] for res, n, tf, tb, df, db, note in rows])
        append_results("2DGS renderer, forward + backward per view (benchmarks/render.py)",
                       f"Per view, min of {args.reps} runs, {args.views} views per call, CPU.\n\n{table}\n\n"
                       "Estimated full HOPG step (5 frames x 17 views at 128x128, tile backend): "
                       + "; ".join(steps) + ".")


if __name__ == "__main__":
    main()
