"""Train HOST on captures of the store (synthetic ones made on the fly by seed), tracked in MLflow.

``hostpg train --config tiny --seeds 1000-1039 --val-seeds 9000-9001 --steps 4000 --out DIR``:
captures ``synth-train-s<seed>`` / ``synth-val-s<seed>`` are synthesised if missing (21 views x
30 frames at 128 px by default), loaded at the network resolution, and fed to
:func:`models.host.train.train`; validation losses on fixed chunks of the validation captures are
logged next to the training losses.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import torch

from models.host.config import host_config
from models.host.data import CaptureTensors, ChunkSampler, SamplerConfig, evenly_spaced_views
from models.host.losses import HOSTLoss
from models.host.network import HOST
from models.host.train import TrainConfig, TrainResult, train
from storage.capture_store import CaptureStore
from storage.settings import Settings, get_settings

log = logging.getLogger(__name__)
EXPERIMENT = "host-training"


def parse_seeds(text: str) -> list[int]:
    """'1000-1039,1050' -> [1000, ..., 1039, 1050]."""
    seeds: list[int] = []
    for part in filter(None, (p.strip() for p in text.split(","))):
        m = re.fullmatch(r"(\d+)(?:-(\d+))?", part)
        if not m:
            raise ValueError(f"bad seed range {part!r}: use e.g. 1000-1039,1050")
        a, b = int(m.group(1)), int(m.group(2) or m.group(1))
        if b < a:
            raise ValueError(f"bad seed range {part!r}: end before start")
        seeds.extend(range(a, b + 1))
    return seeds


@dataclass(frozen=True)
class SynthSpec:
    views: int = 21
    frames: int = 30
    size: int = 128


def synthetic_captures(store: CaptureStore, seeds: Sequence[int], prefix: str,
                       spec: SynthSpec = SynthSpec()) -> list[str]:
    """Ids ``<prefix>-s<seed>``, synthesising those not in the store yet."""
    from tasks.synth.capture import SynthConfig, write_synthetic_capture

    ids = []
    for seed in seeds:
        cid = f"{prefix}-s{seed}"
        if not store.exists(cid):
            log.info("synthesising %s", cid)
            write_synthetic_capture(store, SynthConfig(views=spec.views, frames=spec.frames, size=spec.size,
                                                       seed=seed), cid)
        ids.append(cid)
    return ids


def validation_chunks(captures: list[CaptureTensors], frames: int, views: int = 6, per_capture: int = 2):
    """Fixed chunks (no jitter): evenly spaced windows and views, the same in every evaluation."""
    sampler = ChunkSampler(captures, SamplerConfig(frames=frames, min_views=min(views, 4), max_views=views))
    chunks = []
    for cap in captures:
        view_ids = evenly_spaced_views(cap.n_views, views)
        starts = cap.valid_starts(frames)  # pseudo-labelled captures may have dropped frames
        for k in range(min(per_capture, len(starts))):
            start = starts[round(k * (len(starts) - 1) / max(per_capture - 1, 1))]
            chunks.append(sampler.chunk(cap, start, view_ids, jitter=False))
    return chunks


def make_validator(chunks, device: torch.device):
    """validate(model) -> mean unweighted loss terms over the fixed chunks, and the per-class mask
    IoU (pixels pooled over the chunks): a total loss can fall while the rare object class is
    never predicted, the IoU cannot."""
    criterion = HOSTLoss().to(device)
    keys = ("total", "depth_reg", "point_reg", "mask", "obj_rot", "obj_trans", "hand_vert")
    class_names = {1: "left", 2: "right", 3: "object"}

    @torch.no_grad()
    def validate(model: HOST) -> dict[str, float]:
        sums = dict.fromkeys(keys, 0.0)
        inter, union = dict.fromkeys(class_names, 0), dict.fromkeys(class_names, 0)
        for chunk in chunks:
            batch = chunk.to(device)
            out = model(**batch.inputs())
            loss = criterion(out, batch.targets)
            sums["total"] += float(loss.total)
            for k in keys[1:]:
                sums[k] += float(loss.terms[k])
            pred, true = out.seg_logits.argmax(dim=3), batch.targets.masks
            for c in class_names:
                inter[c] += int(((pred == c) & (true == c)).sum())
                union[c] += int(((pred == c) | (true == c)).sum())
        metrics = {k: v / len(chunks) for k, v in sums.items()}
        metrics.update({f"iou_{name}": inter[c] / max(union[c], 1) for c, name in class_names.items()})
        return metrics

    return validate


def run_training(config: TrainConfig, train_ids: Sequence[str], val_ids: Sequence[str], out_dir: Path,
                 settings: Settings | None = None, device: str | None = None, progress: bool = True,
                 track: bool = True, init_checkpoint: Path | None = None,
                 store: CaptureStore | None = None) -> TrainResult:
    """Load captures, train, log to MLflow (experiment ``host-training``) and return the result."""
    from storage.tracking import mlflow_run

    settings = settings or get_settings()
    store = store or CaptureStore(settings.captures_dir)
    size = host_config(config.preset, **config.overrides).image_size
    dev = torch.device(device or settings.torch_device)
    train_caps = [CaptureTensors.load(store.open(c), size) for c in train_ids]
    val_caps = [CaptureTensors.load(store.open(c), size) for c in val_ids]
    sampler = ChunkSampler(train_caps, config.sampler, seed=config.seed)
    validate = make_validator(validation_chunks(val_caps, config.sampler.frames), dev) if val_caps else None
    init_state = None
    if init_checkpoint is not None:
        from models.host.checkpoint import read_checkpoint

        _, init_state, _ = read_checkpoint(init_checkpoint)
    params = {"train": config.to_dict(), "train_captures": ",".join(train_ids), "val_captures": ",".join(val_ids),
              "device": str(dev)}
    kwargs = dict(device=dev, validate=validate, validate_every=max(config.log_every * 8, 1), progress=progress,
                  init_state=init_state)
    if not track:
        return train(config, sampler, out_dir, **kwargs)
    with mlflow_run(EXPERIMENT, run_name=out_dir.name, params=params, settings=settings) as tracker:
        result = train(config, sampler, out_dir, tracker=tracker, **kwargs)
        if (out_dir / "model.pt").exists():
            tracker.log_artifact(out_dir / "model.pt")
        return result


__all__ = ["parse_seeds", "SynthSpec", "synthetic_captures", "validation_chunks", "make_validator", "run_training",
           "EXPERIMENT"]
