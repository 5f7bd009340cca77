"""Benchmark: HOPG surfel renderer, every CPU backend side by side: compiled, tile, dense reference.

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

The compiled backend (numba loops) is timed after one untimed call (its kernels load from
numba's on-disk cache, or compile once, ~20-40 s). All backends run in the same process, one
after the other per configuration, so the ratios compare like with like on a loaded machine.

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
from models.hopg.render.compiled import numba_available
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
    compiled = numba_available()
    if compiled:
        time_render(warm, "compiled", 1, args.tile_size)
    time_render(band_scene(warm, 4), "dense", 1, args.tile_size)
    rows = []
    for res, n in CONFIGS:
        scene = sphere_scene(n, args.views, res, res)
        tf, tb = time_render(scene, "tile", args.reps, args.tile_size)
        cf, cb = time_render(scene, "compiled", args.reps, args.tile_size) if compiled else (float("nan"),) * 2
        one = replace(scene, world_to_cam=scene.world_to_cam[:1], K=scene.K[:1])
        full = args.full_dense
        dense_scene = one if full else band_scene(one, args.band)
        scale = visible_pairs(one) / visible_pairs(dense_scene)
        df, db = (t * scale for t in time_render(dense_scene, "dense", args.dense_reps, args.tile_size))
        note = "full image" if full else f"{args.band}-row band, scaled x{scale:.0f}"
        rows.append((res, n, cf, cb, tf, tb, df, db, note))
        print(f"  done {res}x{res} {n} splats", flush=True)
    table = markdown_table(
        ["image", "splats", "compiled fwd / bwd s", "tile fwd / bwd s", "tile / compiled (total)", "dense total s",
         "dense / tile", "dense timing"],
        [[f"{res}x{res}", n, f"{cf:.3f} / {cb:.3f}", f"{tf:.3f} / {tb:.3f}", f"{(tf + tb) / (cf + cb):.1f}x",
          f"{df + db:.1f}", f"{(df + db) / (tf + tb):.0f}x", note] for res, n, cf, cb, tf, tb, df, db, note in rows])
    print()
    print(table)
    steps = []
    for res, n, cf, cb, tf, tb, *_ in (r for r in rows if r[0] == 128):
        steps.append(f"{n} splats: tile {85 * (tf + tb):.0f} s, compiled {85 * (cf + cb):.0f} s")
    print("HOPG step estimate (5 frames x 17 views at 128x128): " + "; ".join(steps))
    if not args.no_record:
        append_results("2DGS renderer, forward + backward per view, every CPU backend (benchmarks/render.py)",
                       f"Per view, min of {args.reps} runs, {args.views} views per call, CPU, "
                       f"{torch.get_num_threads()} torch (and numba) threads.\n\n{table}\n\n"
                       "Estimated renderer share of a full HOPG step (5 frames x 17 views at 128x128; paper: ~0.6 s "
                       "per step on an A100): " + "; ".join(steps) + ".")


if __name__ == "__main__":
    main()
