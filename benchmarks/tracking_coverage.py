"""Benchmark: how much of the object tracking's fused cloud covers, on HOST's own predictions.

Surface Accuracy measures from the prediction, so a cloud that holds a fifth of the object scores
as well as a whole one; HOPG's Gaussians start from that cloud and the exported mesh inherits its
holes. This runs the journey's first half on held-out synthetic captures (landing folder, ingest,
HOST inference with the default stereo, no ``gt/`` seen) and then tracking twice from the same
``host/`` outputs: the ICP's unprojection without and with lone pixels (``IcpConfig.lone_points``:
speckled stereo pixels without four continuous neighbours). Per capture, side by side: ICP
rotation / translation against the truth, cloud points, cloud accuracy (median / p90 distance to
the true surface) and completeness (share of the true surface within 3 / 5 mm of the cloud).

    python benchmarks/tracking_coverage.py --captures 4          # seeds 7000.. (the journey's)
    python benchmarks/tracking_coverage.py --home DIR --quick    # reuse DIR's captures and host/ runs
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import tempfile
import time
from pathlib import Path
from statistics import median

import numpy as np

from results import append_results, markdown_table


def cloud_figures(points: np.ndarray, poses: np.ndarray, truth) -> dict[str, float]:
    """Accuracy and completeness of a canonical cloud against the truth's mesh, in the first frame's
    placement (canonical -> world by the track's pose, world -> true canonical by the true pose)."""
    import trimesh
    from scipy.spatial import cKDTree

    if len(points) == 0:
        return {"points": 0, "acc_med": float("nan"), "acc_p90": float("nan"), "complete_3": 0.0, "complete_5": 0.0}
    gt = truth.group["gt"]
    true_poses = np.asarray(gt["object_to_world"][:], np.float64)
    mesh = trimesh.Trimesh(np.asarray(gt["object_mesh/vertices"][:]), np.asarray(gt["object_mesh/faces"][:]),
                           process=False)
    samples = trimesh.sample.sample_surface(mesh, 20000, seed=0)[0]
    A = np.linalg.inv(true_poses[0]) @ poses[0]
    placed = points @ A[:3, :3].T + A[:3, 3]
    accuracy = cKDTree(samples).query(placed)[0]
    reach = cKDTree(placed).query(samples)[0]
    return {"points": len(points), "acc_med": 1000 * float(np.median(accuracy)),
            "acc_p90": 1000 * float(np.percentile(accuracy, 90)),
            "complete_3": float(np.mean(reach < 0.003)), "complete_5": float(np.mean(reach < 0.005))}


def track_both_ways(capture, host_group, truth) -> dict[bool, dict[str, float]]:
    """Tracking from one host/ with lone points off and on: ICP errors and cloud figures each."""
    from tasks.frame_registration import register_windows
    from tasks.gt_predictions import align_to_first_frame
    from tasks.journey import origin_aligned_errors
    from tasks.track import ImageColours, TrackConfig, run_tracking
    from tasks.tracking_types import read_host_predictions

    windows, source = read_host_predictions(host_group, capture.capture_id)
    true_poses = align_to_first_frame(np.asarray(truth.group["gt"]["object_to_world"][:], np.float64))
    out = {}
    for lone in (False, True):
        base = TrackConfig()
        config = dataclasses.replace(base, icp=dataclasses.replace(base.icp, lone_points=lone))
        registered, _ = register_windows(windows, source, config.icp, config.registration)
        started = time.perf_counter()
        result = run_tracking(registered, ImageColours(source, capture), config)
        rot, trans, _ = origin_aligned_errors(result.icp.object_to_world, true_poses)
        out[lone] = {"rot": float(np.median(rot)), "trans": float(np.median(trans)),
                     "seconds": time.perf_counter() - started,
                     **cloud_figures(result.icp.cloud.points, result.icp.object_to_world, truth)}
    return out


def host_runs(home: Path, n: int, views: int, frames: int, size: int, first_seed: int) -> list[tuple[str, str]]:
    """(ingested id, synthetic id) pairs with a HOST run each: made (journey.prepare + infer) unless
    the home already has them."""
    from journey import prepare

    from storage.asset_store import AssetStore
    from storage.capture_store import CaptureStore
    from storage.settings import get_settings
    from tasks.host_inference import infer_capture

    settings = get_settings()
    assets, store = AssetStore(settings.assets_dir), CaptureStore(settings.captures_dir)
    existing = sorted(p.name for p in settings.assets_dir.glob("user-*")) if settings.assets_dir.exists() else []
    if existing:
        return [(u, "truth-" + u.removeprefix("user-")) for u in existing]
    pairs = prepare(home, n, views, frames, size, first_seed)
    for user, _ in pairs:
        infer_capture(user, assets, store)
    return pairs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--captures", type=int, default=4)
    parser.add_argument("--views", type=int, default=21)
    parser.add_argument("--frames", type=int, default=16)
    parser.add_argument("--size", type=int, default=96)
    parser.add_argument("--first-seed", type=int, default=7000)
    parser.add_argument("--home", type=Path, default=None, help="a data root to make or reuse the captures in")
    parser.add_argument("--quick", action="store_true", help="print only, nothing appended")
    args = parser.parse_args()
    home = args.home or Path(tempfile.mkdtemp(prefix="hostpg-coverage-"))
    os.environ["HOSTPG_HOME"] = str(home)
    from storage.asset_store import AssetStore
    from storage.capture_store import CaptureStore
    from storage.settings import get_settings
    from tasks.track import latest_host_run

    settings = get_settings()
    started = time.perf_counter()
    pairs = host_runs(home, args.captures, args.views, args.frames, args.size, args.first_seed)
    assets, store = AssetStore(settings.assets_dir), CaptureStore(settings.captures_dir)
    rows, ratios = [], []
    for user, synth in pairs:
        capture, truth = store.open(user), store.open(synth)
        fig = track_both_ways(capture, latest_host_run(assets, user).read_stage("host"), truth)
        off, on = fig[False], fig[True]
        ratio = on["complete_5"] / off["complete_5"] if off["complete_5"] > 0 else None
        if ratio is not None:
            ratios.append(ratio)
        rows.append([user.removeprefix("user-"), f"{off['rot']:.2f} / {on['rot']:.2f}", f"{off['trans']:.2f} / {on['trans']:.2f}",
                     f"{off['points']} / {on['points']}", f"{off['acc_med']:.1f} ({off['acc_p90']:.1f}) / "
                     f"{on['acc_med']:.1f} ({on['acc_p90']:.1f})", f"{off['complete_3']:.2f} / {on['complete_3']:.2f}",
                     f"{off['complete_5']:.2f} / **{on['complete_5']:.2f}**", f"{ratio:.2f}x" if ratio else "from none"])
    table = markdown_table(["capture", "ICP rot (deg)", "ICP trans (mm)", "cloud points", "cloud acc med (p90), mm",
                            "complete 3 mm", "complete 5 mm", "ratio"], rows)
    body = (f"{len(pairs)} ingested captures ({args.views} views x {args.frames} frames x {args.size} px), HOST's "
            f"predictions with the default stereo; each cell: grid-only unprojection / with lone pixels (the default). "
            f"Completeness: share of the true surface within 3 / 5 mm of the fused cloud; median ratio "
            f"{median(ratios) if ratios else float('nan'):.2f}x. {time.perf_counter() - started:.0f} s in all.\n\n{table}")
    print(body)
    if not args.quick:
        append_results("Tracking's fused cloud on HOST inputs: coverage of the object (benchmarks/tracking_coverage.py)",
                       body)


if __name__ == "__main__":
    main()
