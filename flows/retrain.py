"""The pseudo-label retraining loop: fine-tune the champion HOST, promote it only if it is better.

``retrain_host`` (Prefect flow ``retrain-host``, deployed on a cron schedule; ``hostpg retrain``):

1. pseudo-labels (tasks/pseudo_labels.py) for the newest successful run of every capture, each a
   task; a run that cannot give labels is recorded with its reason and left out;
2. a fixed split: pseudo-labelled captures whose stable id hash falls under
   ``retrain.pseudo_validation_fraction`` are held out; synthetic training and validation
   captures come from fixed seeds (synthesised once into the store);
3. fine-tuning of the current champion (registry ``host@champion``, else the shipped checkpoint)
   on the mixture (``retrain.pseudo_fraction`` of chunks from pseudo-labelled captures) at the
   paper's stage-2 rate (1e-5) with warm-up;
4. champion and candidate evaluated on the held-out *synthetic* captures, whose labels are exact
   (pseudo-labels cannot vouch for themselves, so a candidate trained on bad labels cannot pass by
   agreeing with them): full sliding-window inference scored into the figures that matter
   (object and hand mask IoU, foreground depth AbsRel, object rotation in the window, hand MPJPE;
   tasks/host_evaluation.py). The validation losses on the synthetic and pseudo-labelled
   captures are logged beside them;
5. the candidate is registered as a new version of ``host`` with its metrics; the alias
   ``champion`` moves to it only if one figure is better by more than its margin and none is worse
   by more than it (``retrain.promotion_iou_margin`` absolute for IoUs,
   ``retrain.promotion_relative_margin`` of the champion's value for errors); otherwise the
   version is tagged with the reason, figure by figure.

Everything is one MLflow run in the experiment ``host-retraining``.
"""

from __future__ import annotations

import hashlib
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from prefect import flow, task
from prefect.cache_policies import NO_CACHE

from storage.settings import Settings, get_settings
from tasks.host_evaluation import promotion_verdict

log = logging.getLogger(__name__)
EXPERIMENT = "host-retraining"
PRIMARY = "synthetic_val_total"
SYNTH_TRAIN_PREFIX, SYNTH_VAL_PREFIX = "synth-train", "synth-val"


def held_out(capture_id: str, fraction: float) -> bool:
    """Whether a pseudo-labelled capture belongs to validation: a stable hash of its id, so the
    split of a capture never changes as others arrive."""
    digest = hashlib.blake2b(capture_id.encode(), digest_size=8).digest()
    return int.from_bytes(digest, "big") / 2.0 ** 64 < fraction


@dataclass(frozen=True)
class LabelledCapture:
    """A capture to train or validate on: the store id, and the asset run of its pseudo-labels
    (None: the capture's own gt/)."""

    capture_id: str
    pseudo_run: str | None = None

    @property
    def name(self) -> str:
        return self.capture_id if self.pseudo_run is None else f"{self.capture_id}@{self.pseudo_run}"


# ---- tasks ------------------------------------------------------------------------------------
@task(name="pseudo-labels", retries=0, cache_policy=NO_CACHE)
def pseudo_label_task(capture_id: str, run_id: str) -> dict[str, Any]:
    """Pseudo-labels of one run; a summary (or the reason it could not)."""
    settings = get_settings()
    from storage.asset_store import AssetStore
    from storage.capture_store import CaptureStore
    from tasks.pseudo_labels import PseudoLabelConfig, make_pseudo_labels

    try:
        capture = CaptureStore(settings.captures_dir).open(capture_id)
        run = AssetStore(settings.assets_dir).open_run(capture_id, run_id)
        config = PseudoLabelConfig(min_frame_psnr_db=settings.retrain.min_frame_psnr_db)
        return {"ok": True, **make_pseudo_labels(capture, run, config,
                                                 cache_dir=settings.home / "cache" / "tetproxy")}
    except Exception as exc:  # one bad run never stops the loop: recorded and left out
        return {"ok": False, "capture_id": capture_id, "run_id": run_id, "reason": f"{type(exc).__name__}: {exc}"}


def load_tensors(items: list[LabelledCapture], size: int, settings: Settings):
    """CaptureTensors of each item at the network resolution (gt/ or the run's pseudo/)."""
    from models.host.data import CaptureTensors
    from storage.asset_store import AssetStore
    from storage.capture_store import CaptureStore
    from tasks.pseudo_labels import read_pseudo_labels

    store, assets = CaptureStore(settings.captures_dir), AssetStore(settings.assets_dir)
    out = []
    for item in items:
        labels = None
        if item.pseudo_run is not None:
            labels = read_pseudo_labels(assets.open_run(item.capture_id, item.pseudo_run, mode="r"))
        out.append(CaptureTensors.load(store.open(item.capture_id), size, labels=labels, name=item.name))
    return out


@torch.no_grad()
def validation_losses(model_path: Path, val_sets: dict[str, list], device: str) -> dict[str, float]:
    """Mean HOST loss terms of a checkpoint on each validation set's fixed chunks ({set}_val_{term})."""
    from models.host.checkpoint import load_checkpoint
    from tasks.host_training import make_validator, validation_chunks

    from models.host.data import SamplerConfig

    model = load_checkpoint(model_path, device)
    frames = SamplerConfig().frames  # the inference window
    out: dict[str, float] = {}
    for name, caps in val_sets.items():
        if not caps:
            continue
        validate = make_validator(validation_chunks(caps, frames), torch.device(device))
        out.update({f"{name}_val_{k}": v for k, v in validate(model).items()})
    return out


def held_out_figures(model_path: Path, items: list[LabelledCapture], settings: Settings) -> dict[str, float]:
    """HOST's held-out figures (tasks/host_evaluation.py) of a checkpoint: full sliding-window inference
    on each validation capture, scored against its gt/, averaged over the captures."""
    from models.host.checkpoint import load_checkpoint
    from storage.capture_store import CaptureStore
    from tasks.host_evaluation import evaluate_capture, summarise

    store = CaptureStore(settings.captures_dir)
    model = load_checkpoint(model_path, settings.torch_device)
    results = [evaluate_capture(model, store.open(i.capture_id), None, device=settings.torch_device) for i in items]
    return {k: row["model"] for k, row in summarise(results).items()}


@task(name="fine-tune-host", retries=0, cache_policy=NO_CACHE)
def fine_tune_task(champion_path: str, train_items: list[LabelledCapture], pseudo_fraction: float,
                   out_dir: str, steps: int, seed: int, tracker: Any = None) -> dict[str, Any]:
    """Fine-tune the champion's weights on the mixture; the candidate checkpoint's path."""
    settings = get_settings()
    from models.host.checkpoint import read_checkpoint
    from models.host.data import ChunkSampler, SamplerConfig
    from models.host.train import TrainConfig, train

    config, state, _ = read_checkpoint(champion_path)
    caps = load_tensors(train_items, config.image_size, settings)
    pseudo = [i.pseudo_run is not None for i in train_items]
    n_pseudo, n_synth = sum(pseudo), len(pseudo) - sum(pseudo)
    share = pseudo_fraction if n_pseudo and n_synth else (1.0 if n_pseudo else 0.0)
    weights = [share / n_pseudo if p else (1 - share) / n_synth for p in pseudo]
    r = settings.retrain
    views = min(r.views, min(c.n_views for c in caps))
    train_config = TrainConfig(preset="tiny", overrides=config.to_dict(), steps=steps, lr=r.lr,
                               warmup_steps=min(r.warmup_steps, steps), decay_at=(), decay_factors=(),
                               geometry_warmup_steps=0, sampler=SamplerConfig(min_views=views, max_views=views),
                               seed=seed, log_every=max(1, min(25, steps)), checkpoint_every=max(1, min(50, steps)))
    sampler = ChunkSampler(caps, train_config.sampler, seed=seed, weights=weights)
    result = train(train_config, sampler, out_dir, device=settings.torch_device, tracker=tracker,
                   init_state=state, progress=False)
    return {"candidate": str(Path(out_dir) / "model.pt"), "steps": result.steps, "wall_s": result.wall_s,
            "train_loss_last": result.history[-1]["total"] if result.history else float("nan"),
            "pseudo_share": share}


# ---- the flow ----------------------------------------------------------------------------------
def synthetic_items(settings: Settings, seeds: str, prefix: str) -> list[LabelledCapture]:
    from storage.capture_store import CaptureStore
    from tasks.host_training import SynthSpec, parse_seeds, synthetic_captures

    r = settings.retrain
    spec = SynthSpec(views=r.synthetic_views, frames=r.synthetic_frames, size=r.synthetic_size)
    ids = synthetic_captures(CaptureStore(settings.captures_dir), parse_seeds(seeds), prefix, spec)
    return [LabelledCapture(cid) for cid in ids]


@flow(name="retrain-host", log_prints=False)
def retrain_host(steps: int | None = None, pseudo_fraction: float | None = None, use_pseudo: bool = True,
                 promote: bool = True, seed: int = 0, name: str | None = None) -> dict[str, Any]:
    """Fine-tune the champion on synthetic + pseudo-labelled captures; promote only if better on the
    held-out figures (mask IoUs, depth, object rotation, hand MPJPE; tasks.host_evaluation.promotion_verdict).

    steps / pseudo_fraction override the settings' ``retrain`` values; ``use_pseudo=False`` trains
    on synthetic captures alone (the ablation); ``promote=False`` registers without moving the alias.
    Returns a summary: champion and candidate versions and metrics, whether it was promoted and why.
    """
    from flows.pipeline import resolve_host_model
    from flows.runtime import configure
    from storage import registry
    from storage.tracking import mlflow_run
    from tasks.pseudo_labels import successful_runs

    settings = configure(get_settings())
    r = settings.retrain
    steps = steps or r.steps
    fraction = r.pseudo_fraction if pseudo_fraction is None else pseudo_fraction
    started = time.perf_counter()
    name = name or time.strftime("retrain-%Y%m%dT%H%M%S")
    champion = resolve_host_model("champion", settings)

    from models.host.data import SamplerConfig

    window = SamplerConfig().frames  # a capture with fewer kept frames cannot give a training window
    labelled, skipped = [], {}
    if use_pseudo and fraction > 0:
        for cid, rid in successful_runs(settings):
            outcome = pseudo_label_task(cid, rid)
            if outcome["ok"] and outcome.get("frames_kept", 0) >= window:
                labelled.append(outcome)
            else:
                skipped[cid] = outcome.get("reason") or f"{outcome.get('frames_kept', 0)} frames passed the filter"
    pseudo_train = [LabelledCapture(o["capture_id"], o["run_id"]) for o in labelled
                    if not held_out(o["capture_id"], r.pseudo_validation_fraction)]
    pseudo_val = [LabelledCapture(o["capture_id"], o["run_id"]) for o in labelled
                  if held_out(o["capture_id"], r.pseudo_validation_fraction)]
    synth_train = synthetic_items(settings, r.synthetic_seeds, SYNTH_TRAIN_PREFIX)
    synth_val = synthetic_items(settings, r.validation_seeds, SYNTH_VAL_PREFIX)
    if not synth_val:
        raise ValueError("retrain: no synthetic validation captures (settings retrain.validation_seeds)")

    out_dir = settings.home / "retrain" / name
    params = {"champion_version": champion.version, "steps": steps, "lr": r.lr, "warmup_steps": r.warmup_steps,
              "pseudo_fraction": fraction if pseudo_train else 0.0, "use_pseudo": use_pseudo, "seed": seed,
              "synthetic_train": ",".join(i.capture_id for i in synth_train),
              "synthetic_val": ",".join(i.capture_id for i in synth_val),
              "pseudo_train": ",".join(i.name for i in pseudo_train)[:5000],
              "pseudo_val": ",".join(i.name for i in pseudo_val)[:5000]}
    with mlflow_run(EXPERIMENT, run_name=name, params=params, settings=settings) as tracker:
        tuned = fine_tune_task(str(champion.path), synth_train + pseudo_train, fraction, str(out_dir), steps,
                               seed, tracker)
        from models.host.checkpoint import read_checkpoint

        size = read_checkpoint(champion.path)[0].image_size
        val_sets = {"synthetic": load_tensors(synth_val, size, settings),
                    "pseudo": load_tensors(pseudo_val, size, settings)}
        before = validation_losses(champion.path, val_sets, settings.torch_device)
        after = validation_losses(Path(tuned["candidate"]), val_sets, settings.torch_device)
        figures_before = held_out_figures(champion.path, synth_val, settings)
        figures_after = held_out_figures(Path(tuned["candidate"]), synth_val, settings)
        better, reason = promotion_verdict(figures_before, figures_after, r.promotion_iou_margin,
                                           r.promotion_relative_margin)
        tracker.log_metrics({**{f"champion_{k}": v for k, v in before.items()},
                             **{f"candidate_{k}": v for k, v in after.items()},
                             **{f"champion_heldout_{k}": v for k, v in figures_before.items()},
                             **{f"candidate_heldout_{k}": v for k, v in figures_after.items()},
                             "pseudo_captures_train": len(pseudo_train), "pseudo_captures_val": len(pseudo_val),
                             "pseudo_runs_skipped": len(skipped), "promoted": float(better and promote)})
        tracker.log_artifact(Path(tuned["candidate"]))
        run = tracker.run.info
        version = registry.register_candidate(settings, run.run_id, run.artifact_uri, {
            "primary_metric": PRIMARY, PRIMARY: f"{after[PRIMARY]:.6f}",
            f"champion_{PRIMARY}": f"{before[PRIMARY]:.6f}", "compared_with": champion.version,
            **{f"heldout_{k}": f"{v:.6f}" for k, v in figures_after.items()},
            "pseudo_captures": str(len(pseudo_train)), "steps": str(steps)})
        promoted = better and promote
        if promoted:
            registry.promote(settings, version)
            decision = f"promoted: {reason}"
        else:
            decision = f"kept the champion {champion.version}: {reason}" if not better else \
                f"not promoted (promote=False): {reason}"
        registry.tag_version(settings, version, {"decision": decision})
        tracker.set_tags({"decision": decision, "candidate_version": version})
    summary = {"name": name, "champion": champion.version, "candidate_version": version,
               "candidate_path": tuned["candidate"], "promoted": promoted, "decision": decision,
               "champion_metrics": before, "candidate_metrics": after, "champion_figures": figures_before,
               "candidate_figures": figures_after, "pseudo_train": [i.name for i in pseudo_train],
               "pseudo_val": [i.name for i in pseudo_val], "pseudo_skipped": skipped,
               "fine_tune": tuned, "wall_seconds": time.perf_counter() - started, "mlflow_run_id": run.run_id}
    log.info("retrain %s: %s", name, decision)
    return summary


__all__ = ["retrain_host", "held_out", "LabelledCapture", "validation_losses", "load_tensors", "EXPERIMENT",
           "PRIMARY"]
