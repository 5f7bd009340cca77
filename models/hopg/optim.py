"""Adam with per-parameter learning rates and the temporal batch sampler (5 frames)."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import nn


def default_learning_rates() -> dict[str, float]:
    """Per-parameter Adam learning rates, keyed by the parameter's own name.

    Adam's step is about lr per coordinate, so rates carry the parameters' units: metres
    for means and pose translation, radians for pose rotation, logits elsewhere.
    """
    return {
        "means": 5e-5, "quats": 1e-3, "log_scales": 5e-3, "opacity_logit": 5e-2,
        "albedo_logit": 2e-2, "transfer": 1e-3, "environment": 2e-1,
        "roughness_logit": 2e-2, "specular_logit": 3e-2, "specular_mlp": 5e-3,
        "sh": 2e-2, "colour_logit": 5e-2,
        "pose_rotation": 2e-3, "pose_translation": 3e-4,
        "sun_direction": 1.5e-2, "sun_log_strength": 2e-2,
    }


def _group_key(name: str, rates: dict[str, float]) -> str:
    for part in reversed(name.split(".")):
        if part in rates:
            return part
    raise KeyError(f"no learning rate for parameter {name!r}; known keys: {sorted(rates)}")


def build_optimizer(modules: dict[str, nn.Module], rates: dict[str, float] | None = None,
                    frozen: tuple[str, ...] = ()) -> torch.optim.Adam:
    """Adam with one parameter group per parameter kind, each with its own learning rate.

    Args:
        modules: Named modules whose parameters are optimised (e.g. object, background).
        rates: Overrides of :func:`default_learning_rates`.
        frozen: Parameter kinds left out (e.g. ``("pose_rotation", "pose_translation")``).
    """
    rates = {**default_learning_rates(), **(rates or {})}
    groups: dict[str, list[nn.Parameter]] = {}
    for module in modules.values():
        for pname, p in module.named_parameters():
            key = _group_key(pname, rates)
            if p.requires_grad and key not in frozen:
                groups.setdefault(key, []).append(p)
    return torch.optim.Adam([{"params": ps, "lr": rates[k], "name": k} for k, ps in groups.items()], eps=1e-15)


@dataclass
class TemporalBatches:
    """Windows of ``size`` consecutive frames (the paper's N_b = 5), in epochs that tile the sequence.

    Each epoch lays windows end to end from a random offset (the partial ones at the ends
    clamped into the sequence) and visits them in random order: every frame is in one window of
    every epoch (frames near the ends in up to two). Uniformly random window starts would put an
    end frame in only one of ``n_frames - size + 1`` windows, and its pose would barely be optimised.
    Sequences shorter than ``size`` give the whole sequence every time. The order depends only
    on ``seed`` and ``position`` (batches drawn so far), which is all a checkpoint keeps.
    """

    n_frames: int
    size: int = 5
    seed: int = 0
    position: int = 0
    _epoch: tuple[int, int, list[int]] = field(init=False, repr=False, default=(-1, 0, []))

    def __post_init__(self) -> None:
        if self.n_frames <= 0:
            raise ValueError(f"n_frames must be positive, got {self.n_frames}")

    def _starts(self, epoch: int) -> list[int]:
        size = min(self.size, self.n_frames)
        gen = torch.Generator().manual_seed(self.seed * 1_000_003 + epoch)
        offset = int(torch.randint(0, size, (1,), generator=gen))
        starts = sorted({min(max(s, 0), self.n_frames - size) for s in range(offset - size, self.n_frames, size)})
        return [starts[int(i)] for i in torch.randperm(len(starts), generator=gen)]

    def sample(self) -> list[int]:
        """Frame ids of the next batch, ascending and consecutive."""
        epoch, first, starts = self._epoch
        if epoch < 0 or self.position < first:  # fresh, or rewound by a checkpoint load
            epoch, first, starts = 0, 0, self._starts(0)
        while self.position >= first + len(starts):
            epoch, first = epoch + 1, first + len(starts)
            starts = self._starts(epoch)
        self._epoch = (epoch, first, starts)
        start = starts[self.position - first]
        self.position += 1
        return list(range(start, start + min(self.size, self.n_frames)))


def sample_views(views: list[int], count: int, generator: torch.Generator) -> list[int]:
    """``count`` distinct views from ``views`` (all of them if count >= len)."""
    if count >= len(views):
        return list(views)
    idx = torch.randperm(len(views), generator=generator)[:count]
    return sorted(views[int(i)] for i in idx)
