"""HOST checkpoints: a plain state dict and the config as JSON in one torch file.

The file holds only tensors and strings, so it loads with ``torch.load(weights_only=True)``
(no pickled objects). Layout: {"format": "hostpg.host/1", "config": <HOSTConfig JSON>,
"metadata": <JSON>, "state_dict": {name: tensor}}.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import torch

from .config import HOSTConfig
from .network import HOST

FORMAT = "hostpg.host/1"


def save_checkpoint(model: HOST, path: str | Path, metadata: dict[str, Any] | None = None) -> Path:
    """Write ``model``'s weights and config to ``path`` (atomically, via a temporary file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": FORMAT,
        "config": model.config.to_json(),
        "metadata": json.dumps(metadata or {}, sort_keys=True),
        "state_dict": {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()},
    }
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)
    return path


def read_checkpoint(path: str | Path) -> tuple[HOSTConfig, dict[str, torch.Tensor], dict[str, Any]]:
    """(config, state dict, metadata) from a checkpoint written by :func:`save_checkpoint`."""
    payload = torch.load(Path(path), map_location="cpu", weights_only=True)
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise ValueError(f"{path}: not a {FORMAT} checkpoint")
    return HOSTConfig.from_json(payload["config"]), payload["state_dict"], json.loads(payload["metadata"])


def load_checkpoint(path: str | Path, device: torch.device | str | None = None) -> HOST:
    """Rebuild the HOST saved at ``path`` (its own config), weights loaded strictly, in eval mode."""
    config, state, _ = read_checkpoint(path)
    model = config.setup()
    model.load_state_dict(state, strict=True)
    return model.to(device).eval() if device is not None else model.eval()


__all__ = ["save_checkpoint", "load_checkpoint", "read_checkpoint", "FORMAT"]
