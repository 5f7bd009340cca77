"""HOST training loop (supplementary "Training Strategy and Hyperparameters").

AdamW; the newly added heads (pose heads, and the segmentation decoder when it is separate)
learn at ``head_lr_mult`` x the base rate; linear warm-up, then piecewise-constant decay by
(0.5, 0.2, 0.1) at (30 %, 40 %, 60 %) of the run (the paper's 60k / 80k / 120k of 200k steps);
a geometry warm-up that zeroes lambda_obj and lambda_hand for its first steps; gradient-norm
clipping; bf16 autocast where the device supports it. A run is resumable: ``last.pt`` holds the
model, optimiser, step and sampler state (tensors and plain values only, so it loads with
``weights_only=True``), written atomically every ``checkpoint_every`` steps.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import torch

from .checkpoint import save_checkpoint
from .config import host_config
from .data import ChunkSampler, SamplerConfig
from .losses import HOSTLoss, LossWeights
from .network import HOST

log = logging.getLogger(__name__)
STATE_FORMAT = "hostpg.host-train/1"


@dataclass(frozen=True)
class TrainConfig:
    preset: str = "tiny"
    overrides: dict[str, Any] = field(default_factory=dict)
    """HOSTConfig field overrides on top of the preset."""
    steps: int = 6000
    batch_size: int = 1
    lr: float = 1e-3
    """Base learning rate (paper stage 1: 8e-5 for a VGGT-initialised ViT-L; a from-scratch tiny
    model trains at a higher rate)."""
    head_lr_mult: float = 5.0
    weight_decay: float = 0.05
    warmup_steps: int = 300
    decay_at: tuple[float, ...] = (0.3, 0.4, 0.6)
    decay_factors: tuple[float, ...] = (0.5, 0.2, 0.1)
    geometry_warmup_steps: int = 300
    grad_clip: float = 1.0
    precision: str = "auto"
    """auto: bf16 autocast on CUDA, fp32 on CPU; bf16 / fp32 force one."""
    sampler: SamplerConfig = SamplerConfig()
    seed: int = 0
    log_every: int = 25
    checkpoint_every: int = 200

    def __post_init__(self) -> None:
        if len(self.decay_at) != len(self.decay_factors):
            raise ValueError("decay_at and decay_factors must have the same length")
        if self.precision not in ("auto", "bf16", "fp32"):
            raise ValueError(f"precision must be auto, bf16 or fp32, got {self.precision!r}")
        if isinstance(self.sampler, dict):
            object.__setattr__(self, "sampler", SamplerConfig(**self.sampler))
        object.__setattr__(self, "decay_at", tuple(self.decay_at))
        object.__setattr__(self, "decay_factors", tuple(self.decay_factors))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> "TrainConfig":
        return cls(**values)


def lr_factor(step: int, config: TrainConfig) -> float:
    """Multiplier of the base rate at ``step`` (0-based): linear warm-up, then piecewise decay."""
    if step < config.warmup_steps:
        return (step + 1) / config.warmup_steps
    factor = 1.0
    for at, f in zip(config.decay_at, config.decay_factors):
        if step >= at * config.steps:
            factor = f
    return factor


def head_parameter_names(model: HOST) -> set[str]:
    """The paper's "newly added" heads: pose heads and a separate segmentation decoder."""
    return {n for n, _ in model.named_parameters()
            if n.startswith("pose_heads.") or n.startswith("dense_heads.seg_head.")}


def make_optimizer(model: HOST, config: TrainConfig) -> torch.optim.AdamW:
    heads = head_parameter_names(model)
    base = [p for n, p in model.named_parameters() if p.requires_grad and n not in heads]
    head = [p for n, p in model.named_parameters() if p.requires_grad and n in heads]
    groups = [{"params": base, "lr": config.lr, "name": "base"},
              {"params": head, "lr": config.lr * config.head_lr_mult, "name": "heads"}]
    return torch.optim.AdamW([g for g in groups if g["params"]], lr=config.lr, weight_decay=config.weight_decay)


def autocast_dtype(config: TrainConfig, device: torch.device) -> torch.dtype | None:
    if config.precision == "bf16" or (config.precision == "auto" and device.type == "cuda"):
        return torch.bfloat16
    return None


def _save_state(path: Path, model: HOST, opt: torch.optim.Optimizer, step: int, sampler: ChunkSampler,
                config: TrainConfig, extra: dict[str, Any]) -> None:
    payload = {
        "format": STATE_FORMAT, "step": step, "train_config": json.dumps(config.to_dict(), sort_keys=True),
        "model_config": model.config.to_json(), "model": model.state_dict(), "optimizer": opt.state_dict(),
        "sampler_rng": sampler.generator.get_state(), "torch_rng": torch.get_rng_state(),
        "extra": json.dumps(extra, sort_keys=True),
    }
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)


def _load_state(path: Path) -> dict[str, Any]:
    payload = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(payload, dict) or payload.get("format") != STATE_FORMAT:
        raise ValueError(f"{path}: not a {STATE_FORMAT} training state")
    return payload


@dataclass
class TrainResult:
    model: HOST
    steps: int
    wall_s: float
    history: list[dict[str, float]]
    out_dir: Path


def train(config: TrainConfig, sampler: ChunkSampler, out_dir: str | Path, device: str | torch.device = "cpu",
          tracker: Any = None, validate: Callable[[HOST], dict[str, float]] | None = None,
          validate_every: int = 0, progress: bool = False, init_state: dict[str, torch.Tensor] | None = None,
          stop_after: int | None = None) -> TrainResult:
    """Train (or resume, if ``out_dir/last.pt`` exists with the same config) and write ``model.pt``.

    tracker: a :class:`storage.tracking.Tracker` (or None) receiving interval-mean loss terms;
    validate(model) -> metrics, called every ``validate_every`` steps; init_state: starting
    weights (fine-tuning); stop_after: end after this many steps of this call (tests of resume).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    device = torch.device(device)
    torch.manual_seed(config.seed)
    model = host_config(config.preset, **config.overrides).setup()
    if init_state is not None:
        model.load_state_dict(init_state, strict=True)
    model.to(device).train()
    opt = make_optimizer(model, config)
    criterion = HOSTLoss(LossWeights()).to(device)
    geometry_only = HOSTLoss(LossWeights(obj=0.0, hand=0.0), hands=dict(criterion.hands)).to(device)
    state_path, step, wall_before, history = out_dir / "last.pt", 0, 0.0, []
    if state_path.exists():
        state = _load_state(state_path)
        saved = TrainConfig.from_dict(json.loads(state["train_config"]))
        if json.dumps(saved.to_dict(), sort_keys=True) != json.dumps(config.to_dict(), sort_keys=True):
            raise ValueError(f"{state_path}: a run with another training config is there; use another "
                             f"output folder or delete it (saved {saved.to_dict()}, now {config.to_dict()})")
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        sampler.generator.set_state(state["sampler_rng"])
        torch.set_rng_state(state["torch_rng"])
        step = int(state["step"])
        extra = json.loads(state["extra"])
        wall_before, history = float(extra.get("wall_s", 0.0)), list(extra.get("history", []))
        log.info("resuming %s at step %d", out_dir, step)
    amp = autocast_dtype(config, device)
    start, acc, acc_n, end = time.perf_counter(), {}, 0, config.steps
    if stop_after is not None:
        end = min(end, step + stop_after)
    bar = None
    if progress:
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

        bar = Progress(TextColumn("train"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                       TextColumn("{task.fields[loss]}"))
        task = bar.add_task("train", total=config.steps, completed=step, loss="")
        bar.start()
    try:
        while step < end:
            factor = lr_factor(step, config)
            for g in opt.param_groups:
                g["lr"] = config.lr * factor * (config.head_lr_mult if g.get("name") == "heads" else 1.0)
            batch = sampler.sample(config.batch_size).to(device)
            loss_fn = geometry_only if step < config.geometry_warmup_steps else criterion
            with torch.autocast(device.type, dtype=amp, enabled=amp is not None):
                out = model(**batch.inputs())
            loss = loss_fn(_to_float(out), batch.targets)
            if not torch.isfinite(loss.total):
                raise FloatingPointError(f"non-finite loss at step {step}: "
                                         f"{ {k: float(v) for k, v in loss.terms.items()} }")
            opt.zero_grad(set_to_none=True)
            loss.total.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
            opt.step()
            step += 1
            for k, v in loss.terms.items():
                acc[k] = acc.get(k, 0.0) + float(v.detach())
            acc["total"] = acc.get("total", 0.0) + float(loss.total.detach())
            acc["grad_norm"] = acc.get("grad_norm", 0.0) + float(grad_norm)
            acc_n += 1
            if bar is not None:
                bar.update(task, completed=step, loss=f"loss {float(loss.total):.3f}")
            if step % config.log_every == 0 or step == end:
                row = {k: v / acc_n for k, v in acc.items()}
                row.update(step=step, lr=config.lr * factor, wall_s=wall_before + time.perf_counter() - start)
                if validate is not None and validate_every and (step % validate_every == 0 or step == config.steps):
                    model.eval()
                    row.update({f"val_{k}": v for k, v in validate(model).items()})
                    model.train()
                history.append(row)
                with open(out_dir / "log.jsonl", "a") as fh:
                    fh.write(json.dumps(row) + "\n")
                if tracker is not None:
                    tracker.log_metrics({k: v for k, v in row.items() if k != "step"}, step=step)
                acc, acc_n = {}, 0
            if step % config.checkpoint_every == 0 or step == end:
                _save_state(state_path, model, opt, step, sampler, config,
                            {"wall_s": wall_before + time.perf_counter() - start, "history": history[-2000:]})
    finally:
        if bar is not None:
            bar.stop()
    wall = wall_before + time.perf_counter() - start
    model.eval()
    if step >= config.steps:
        save_checkpoint(model, out_dir / "model.pt", {"train_config": config.to_dict(), "steps": step,
                                                      "wall_s": round(wall, 1)})
    return TrainResult(model, step, wall, history, out_dir)


def _to_float(out: Any) -> Any:
    """Losses in fp32 whatever the autocast dtype of the forward pass."""
    for f in dataclasses.fields(out):
        value = getattr(out, f.name)
        if torch.is_tensor(value) and value.is_floating_point() and value.dtype != torch.float32:
            setattr(out, f.name, value.float())
    return out


__all__ = ["TrainConfig", "TrainResult", "train", "lr_factor", "make_optimizer", "head_parameter_names"]
