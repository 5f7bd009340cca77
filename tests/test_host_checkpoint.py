"""A saved HOST checkpoint is a plain state dict + config JSON and reproduces outputs bit for bit."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from models.host import load_checkpoint, read_checkpoint, save_checkpoint
from models.host.testing import micro_config, random_chunk


def test_checkpoint_round_trip_is_bit_exact(tmp_path: Path) -> None:
    torch.manual_seed(0)
    model = micro_config(attention="global", depth=5, dpt_taps=(0, 2, 3, 4)).setup().eval()
    for p in model.parameters():  # move off the init values (zero camera MLP, LayerScale) to test every tensor
        p.data.add_(torch.randn_like(p) * 1e-2)
    path = save_checkpoint(model, tmp_path / "host.pt", metadata={"step": 7})
    raw = torch.load(path, weights_only=True)  # tensors and strings only: no pickled objects
    assert json.loads(raw["config"])["attention"] == "global"
    config, state, metadata = read_checkpoint(path)
    assert config == model.config and metadata == {"step": 7} and set(state) == set(model.state_dict())
    loaded = load_checkpoint(path)
    chunk = random_chunk(1, 3, 2, 32, seed=5)
    with torch.no_grad():
        a, b = model(**chunk), loaded(**chunk)
    for name, value in a.to_dict().items():
        assert torch.equal(value, getattr(b, name)), name


def test_foreign_files_are_refused(tmp_path: Path) -> None:
    path = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(1)}, path)
    with pytest.raises(ValueError, match="not a hostpg.host/1 checkpoint"):
        read_checkpoint(path)
