"""Benchmark: HOST's held-out accuracy at 21 views, models side by side, with the trivial baselines.

Captures never trained on (their seeds lie outside every training range), 21 views x 16 frames at
96 px (the batch captures' size), synthesised into HOSTPG_HOME when missing: procedural objects
(``--seeds``), and objects loaded from mesh files unlike the procedural library (the example
meshes that ship with pyvista: a nut, an ant, an airplane; ``--mesh-seeds``). Each model runs the
production sliding-window inference; tasks/host_evaluation.py scores it. Columns: the model
shipped before (``--before``, e.g. a checkpoint taken from git), the model under test with the
network's own depth (stereo off) and with production's multi-view stereo refinement
(tasks/host_stereo.py, the default), optionally also with the class-map consensus
(tasks/host_consensus.py, ``--consensus``), the trivial baseline (no image evidence) and the aim
of the HOST issue.

Usage: python benchmarks/host_eval.py [--model PATH] [--before PATH] [--seeds 9003-9007]
       [--mesh-seeds 9500-9502] [--train-seeds 1000-1027 --train-prefix train] [--consensus] [--quick]
``--quick`` scores one procedural and one mesh capture and appends nothing to RESULTS.md.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from results import append_results, markdown_table

MESH_FILES = ("nut.ply", "ant.ply", "airplane.ply")


def mesh_capture(store, seed: int, index: int):
    """A 21 x 16 x 96 capture of a pyvista example mesh (scaled to hand-held size by the synth)."""
    import pyvista

    from tasks.synth.capture import SynthConfig, write_synthetic_capture

    path = Path(pyvista.__file__).parent / "examples" / MESH_FILES[index % len(MESH_FILES)]
    cid = f"mesh-{path.stem}-s{seed}"
    if store.exists(cid):
        return store.open(cid)
    return write_synthetic_capture(store, SynthConfig(views=21, frames=16, size=96, seed=seed, object=str(path)), cid)


def evaluate(model_path: Path, captures, prior, consensus: bool, stereo: bool = True) -> dict[str, dict[str, float]]:
    from models.host.checkpoint import load_checkpoint
    from tasks.host_evaluation import evaluate_capture, summarise
    from tasks.host_inference import InferenceConfig

    model = load_checkpoint(model_path)
    config = InferenceConfig(consensus=consensus, stereo=stereo)
    return summarise([evaluate_capture(model, c, prior, config=config) for c in captures])


def main() -> None:
    from storage.capture_store import CaptureStore
    from storage.settings import get_settings
    from tasks.host_evaluation import AIMS, LABELS, TrainingPrior
    from tasks.host_inference import SHIPPED_MODEL
    from tasks.host_training import SynthSpec, parse_seeds, synthetic_captures

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", type=Path, default=SHIPPED_MODEL)
    parser.add_argument("--before", type=Path, default=None, help="the previously shipped checkpoint")
    parser.add_argument("--seeds", default="9003-9007")
    parser.add_argument("--prefix", default="val")
    parser.add_argument("--mesh-seeds", default="9500-9502")
    parser.add_argument("--train-seeds", default="1000-1027")
    parser.add_argument("--train-prefix", default="train")
    parser.add_argument("--consensus", action="store_true", help="also a column with the class-map consensus")
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()

    store = CaptureStore(get_settings().captures_dir)
    seeds, mesh_seeds = parse_seeds(args.seeds), parse_seeds(args.mesh_seeds)
    if args.quick:
        seeds, mesh_seeds = seeds[:1], mesh_seeds[:1]
    spec = SynthSpec(views=21, frames=16, size=96)
    held = [store.open(c) for c in synthetic_captures(store, seeds, args.prefix, spec)]
    meshes = [mesh_capture(store, s, i) for i, s in enumerate(mesh_seeds)]
    train = [store.open(c) for c in synthetic_captures(store, parse_seeds(args.train_seeds)[:8], args.train_prefix, spec)]
    prior = TrainingPrior.from_captures(train)

    started = time.perf_counter()
    columns: list[tuple[str, dict, dict]] = []
    if args.before is not None:
        columns.append(("before (shipped until now)", evaluate(args.before, held, prior, False, False),
                        evaluate(args.before, meshes, prior, False, False)))
    columns.append(("network depth (stereo off)", evaluate(args.model, held, prior, False, False),
                    evaluate(args.model, meshes, prior, False, False)))
    columns.append(("+ multi-view stereo (default)", evaluate(args.model, held, prior, False),
                    evaluate(args.model, meshes, prior, False)))
    if args.consensus:
        columns.append(("+ stereo + consensus", evaluate(args.model, held, prior, True),
                        evaluate(args.model, meshes, prior, True)))
    keys = ["object_iou", "hand_iou", "depth_absrel", "object_depth_kept", "object_depth_err_mm", "rotation_err_deg_median", "rotation_err_deg",
            "translation_err_mm", "mpjpe_mm", "mpjpe_rr_mm"]
    header = ["figure"] + [name for name, _, _ in columns] + ["trivial baseline", "aim", "met (last column)"]
    rows = []

    def row(label: str, key: str, which: int) -> None:
        values = [c[which].get(key, {}).get("model", float("nan")) for c in columns]
        base = columns[-1][which].get(key, {}).get("baseline", float("nan"))
        aim = AIMS.get(key)
        if key == "object_iou" and which == 2:
            aim = (">=", 0.75)
        met = "-" if aim is None else ("yes" if (values[-1] >= aim[1] if aim[0] == ">=" else values[-1] <= aim[1])
                                       else "no")
        rows.append([label] + [f"{v:.3f}" for v in values] + ["-" if np.isnan(base) else f"{base:.3f}",
                                                              "-" if aim is None else f"{aim[0]} {aim[1]}", met])

    for key in keys:
        row(LABELS[key], key, 1)
    row("object mask IoU, objects from mesh files", "object_iou", 2)
    row("hand mask IoU, objects from mesh files", "hand_iou", 2)
    body = (f"Held-out captures {', '.join(c.capture_id for c in held)} and mesh-file captures "
            f"{', '.join(c.capture_id for c in meshes)} (21 views x 16 frames x 96 px, never trained on); "
            f"model `{args.model.name}`; baselines from {len(train)} training captures; "
            f"{time.perf_counter() - started:.0f} s in all.\n\n" + markdown_table(header, rows))
    print(body)
    if not args.quick:
        append_results("HOST held-out accuracy at 21 views (benchmarks/host_eval.py)", body)


if __name__ == "__main__":
    main()
