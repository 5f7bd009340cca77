"""The pseudo-label ablation (the paper's supplementary table, row f): HOST fine-tuned with and
without HOPG pseudo-labels, scored on held-out captures against their ground truth.

Needs a data root with successful factory runs (their HOPG fits give the labels), e.g. the one
``benchmarks/batch.py --keep DIR`` leaves. Its successful synthetic captures are split by the
retraining loop's stable hash (``--holdout`` of all its synthetic captures held out, with or
without a run, never trained on in either arm);
both arms fine-tune the same champion for the same steps with the same seed, one on synthetic
captures only, one on the synthetic + pseudo-labelled mixture; then the champion and both
candidates run HOST inference on the held-out captures (all views) and are scored against gt/
(tasks/host_evaluation.py: mask IoU, depth AbsRel, object rotation/translation, hand MPJPE), with
the loop's own primary metric (loss on its synthetic validation captures) beside them. Nothing is
promoted.

    python benchmarks/retrain.py --home /work/exp/batch20-home --steps 150
    python benchmarks/retrain.py --home DIR --steps 10 --quick      # print only
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
from pathlib import Path

from results import append_results, markdown_table

METRICS = ("object_iou", "hand_iou", "depth_absrel", "rotation_err_deg", "translation_err_mm", "mpjpe_mm")
HIGHER_IS_BETTER = {"object_iou", "hand_iou"}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--home", type=Path, required=True, help="data root with successful factory runs")
    parser.add_argument("--steps", type=int, default=150)
    parser.add_argument("--holdout", type=float, default=0.3, help="share of pseudo-labelled captures held out")
    parser.add_argument("--pseudo-fraction", type=float, default=0.5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--lr", type=float, help="fine-tuning rate (default: settings retrain.lr, the paper's 1e-5; "
                        "a tiny model trained from scratch at 1e-3 barely moves at 1e-5 in a CPU-sized run)")
    parser.add_argument("--quick", action="store_true", help="print only")
    args = parser.parse_args()
    work = args.home.resolve()
    os.environ["HOSTPG_HOME"] = str(work)
    # the arms' candidates go to a registry of their own, never the factory's (and no SQLite writer
    # is shared with a batch that may still be running in this data root)
    os.environ["HOSTPG_MLFLOW_TRACKING_URI"] = f"sqlite:///{work / 'ablation-mlflow.db'}"
    os.environ["PREFECT_HOME"] = str(work / "prefect-ablation")
    os.environ["HOSTPG_RETRAIN__PSEUDO_VALIDATION_FRACTION"] = str(args.holdout)
    os.environ["HOSTPG_RETRAIN__PSEUDO_FRACTION"] = str(args.pseudo_fraction)
    if args.lr is not None:
        os.environ["HOSTPG_RETRAIN__LR"] = str(args.lr)
    from flows.runtime import configure
    from storage.settings import get_settings

    configure(get_settings())  # Prefect reads its log level and home at import: before the flows
    from flows.pipeline import resolve_host_model
    from flows.retrain import PRIMARY, SYNTH_TRAIN_PREFIX, SYNTH_VAL_PREFIX, held_out, retrain_host
    from storage.capture_store import CaptureStore
    from tasks.host_evaluation import LABELS, evaluate_model
    from tasks.pseudo_labels import successful_runs

    settings = get_settings()
    champion = resolve_host_model("champion", settings)
    runs = successful_runs(settings)
    if not runs:
        sys.exit(f"{work}: no successful runs in the manifest; run a batch first (benchmarks/batch.py --keep DIR)")
    arms = {}
    for arm, use_pseudo in (("synthetic only", False), ("synthetic + pseudo-labels", True)):
        name = f"ablation-{'pseudo' if use_pseudo else 'synthetic'}-s{args.steps}"
        shutil.rmtree(settings.home / "retrain" / name, ignore_errors=True)
        arms[arm] = retrain_host(steps=args.steps, use_pseudo=use_pseudo, promote=False, seed=args.seed, name=name)
    pseudo = arms["synthetic + pseudo-labels"]
    store = CaptureStore(settings.captures_dir)
    trained = sorted(i.split("@")[0] for i in pseudo["pseudo_train"])
    # held out: every synthetic capture of the data root the loop's hash keeps out of training,
    # with or without a run (scored against gt/ only; the loop's own synthetic captures excluded)
    held = sorted(cid for cid in store.list() if held_out(cid, args.holdout) and store.open(cid).has_ground_truth
                  and not cid.startswith((SYNTH_TRAIN_PREFIX, SYNTH_VAL_PREFIX)))
    if not held:
        sys.exit(f"no capture of {work} falls in the held-out share {args.holdout}; raise --holdout")
    models = {"champion (no fine-tuning)": champion.path,
              **{arm: Path(summary["candidate_path"]) for arm, summary in arms.items()}}
    train_ids = trained or held  # the trivial baselines' prior
    scores = {label: evaluate_model(path, store, held, train_ids, device=settings.torch_device)[1]
              for label, path in models.items()}
    rows = []
    for key in METRICS:
        if not all(key in s for s in scores.values()):
            continue
        values = [scores[label][key]["model"] for label in models]
        base, synth, mixed = values
        better = mixed > synth if key in HIGHER_IS_BETTER else mixed < synth
        rows.append([LABELS[key], *(f"{v:.3f}" for v in values), "pseudo" if better else "synthetic"])
    losses = [pseudo["champion_metrics"][PRIMARY], arms["synthetic only"]["candidate_metrics"][PRIMARY],
              pseudo["candidate_metrics"][PRIMARY]]
    rows.append([f"loop's primary metric ({PRIMARY})", *(f"{v:.4f}" for v in losses),
                 "pseudo" if losses[2] < losses[1] else "synthetic"])
    table = markdown_table(["metric (held-out captures, all views)", *models, "better arm"], rows)
    text = (f"{table}\n\nChampion {champion.version}; {args.steps} fine-tuning steps per arm at lr "
            f"{settings.retrain.lr:g} ({settings.retrain.warmup_steps} warm-up), {settings.retrain.views} views "
            f"per chunk, seed {args.seed}; mixture {args.pseudo_fraction:.0%} pseudo-labelled chunks.\n"
            f"Pseudo-labelled training captures ({len(trained)}): {', '.join(trained)}.\n"
            f"Held-out captures ({len(held)}, scored against gt/): {', '.join(held)}.\n"
            f"Pseudo-label runs left out: {pseudo['pseudo_skipped'] or 'none'}.\n"
            f"Fine-tuning wall: {arms['synthetic only']['fine_tune']['wall_s']:.0f} s (synthetic only), "
            f"{pseudo['fine_tune']['wall_s']:.0f} s (with pseudo-labels).")
    print(text)
    if not args.quick:
        append_results("HOST fine-tuning with vs without HOPG pseudo-labels (row f)", text)


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    main()
