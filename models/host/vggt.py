"""Initialise HOST from a local VGGT checkpoint (VGGT-1B layout), reporting what went where.

Mapping (one to one, VGGT's depth order kept):

* ``aggregator.patch_embed.*`` (DINOv2 ViT-L/14, 4 registers) -> ``aggregator.patch_embed.*``
  (only with ``patch_embed="dinov2"``; DINOv2's unused ``mask_token`` is left out)
* HOST block b: ``frame1`` <- ``frame_blocks[2b]``, ``spatial`` <- ``global_blocks[2b]``,
  ``frame2`` <- ``frame_blocks[2b+1]``, ``temporal`` <- ``global_blocks[2b+1]``; so the DPT tap of
  block b (frame2 and temporal outputs) is VGGT's intermediate 2b+1 and taps (2, 5, 8, 11)
  read VGGT depths 5, 11, 17, 23 (VGGT's heads read 4, 11, 17, 23).
* ``register_token`` [1, 2, R, C] -> ``register_token`` [1, R, C] and ``camera_token``
  [1, 2, 1, C] -> ``time_tokens.base`` [1, C]: VGGT keeps a first-frame variant (index 0) for its
  reference camera; HOST has no reference view, so every image takes VGGT's variant 1.
* ``depth_head.*`` -> ``dense_heads.depth_head.*``, ``point_head.*`` -> ``dense_heads.point_head.*``.
* Not mapped: ``camera_head.*``, ``track_head.*``, blocks past 2 * depth, anything else.
"""

from __future__ import annotations

import importlib.util
import re
from dataclasses import dataclass, field
from pathlib import Path

import torch

from .config import HOSTConfig, host_config
from .network import HOST

_BLOCK = re.compile(r"^aggregator\.(frame|global)_blocks\.(\d+)\.(.+)$")


@dataclass
class VGGTLoadReport:
    """Where every VGGT key went.

    mapped: (vggt_key, host_key) copied as is; reshaped: (vggt_key, host_key, vggt_shape,
    host_shape, how); unmapped: VGGT keys HOST does not use; mismatched: (vggt_key, host_key,
    vggt_shape, host_shape) with incompatible shapes (not loaded); uninitialised: HOST keys no
    VGGT key wrote (new parts: camera/time embeddings, segmentation and pose heads).
    """

    mapped: list[tuple[str, str]] = field(default_factory=list)
    reshaped: list[tuple[str, str, tuple[int, ...], tuple[int, ...], str]] = field(default_factory=list)
    unmapped: list[str] = field(default_factory=list)
    mismatched: list[tuple[str, str, tuple[int, ...], tuple[int, ...]]] = field(default_factory=list)
    uninitialised: list[str] = field(default_factory=list)

    def summary(self) -> str:
        groups: dict[str, int] = {}
        for key in self.unmapped:
            groups[key.split(".")[0]] = groups.get(key.split(".")[0], 0) + 1
        lines = [f"VGGT -> HOST: {len(self.mapped)} mapped, {len(self.reshaped)} reshaped, "
                 f"{len(self.unmapped)} unmapped, {len(self.mismatched)} mismatched, "
                 f"{len(self.uninitialised)} HOST keys left at their initialisation"]
        lines += [f"  unmapped {prefix}.*: {n}" for prefix, n in sorted(groups.items())]
        lines += [f"  reshaped {s} {tuple(a)} -> {d} {tuple(b)} ({how})" for s, d, a, b, how in self.reshaped]
        lines += [f"  MISMATCH {s} {tuple(a)} vs {d} {tuple(b)}" for s, d, a, b in self.mismatched]
        return "\n".join(lines)


def read_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """A plain state dict from ``model.pt`` / ``.pth`` (weights-only unpickling) or ``.safetensors``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"VGGT checkpoint {path} does not exist")
    if path.suffix == ".safetensors":
        if importlib.util.find_spec("safetensors") is None:
            raise ImportError(f"{path}: reading .safetensors needs the 'safetensors' package, which is not "
                              "installed; install it or convert the file to a torch state dict (model.pt)")
        from safetensors.torch import load_file

        state = load_file(str(path), device="cpu")
    else:
        state = torch.load(path, map_location="cpu", weights_only=True)
    for wrapper in ("model", "state_dict"):  # training checkpoints wrap the weights
        if isinstance(state, dict) and wrapper in state and isinstance(state[wrapper], dict):
            state = state[wrapper]
    if not isinstance(state, dict):
        raise ValueError(f"{path}: expected a state dict, found {type(state).__name__}")
    return {k.removeprefix("module."): v for k, v in state.items() if isinstance(v, torch.Tensor)}


def _target(key: str, cfg: HOSTConfig) -> tuple[str | None, str | None]:
    """HOST key for one VGGT key and how to convert it (None = copy); (None, None) = unmapped."""
    if key.startswith("aggregator.patch_embed."):
        if cfg.patch_embed != "dinov2" or key.endswith(".mask_token"):
            return None, None
        return key, None
    if key == "aggregator.camera_token":
        return "aggregator.time_tokens.base", "variant1_token"
    if key == "aggregator.register_token":
        return "aggregator.register_token", "variant1"
    m = _BLOCK.match(key)
    if m:
        kind, index, rest = m.group(1), int(m.group(2)), m.group(3)
        block, second = divmod(index, 2)
        if block >= cfg.depth:
            return None, None
        name = {("frame", 0): "frame1", ("global", 0): "spatial", ("frame", 1): "frame2",
                ("global", 1): "temporal"}[(kind, second)]
        return f"aggregator.blocks.{block}.{name}.{rest}", None
    for head in ("depth_head", "point_head"):
        if key.startswith(head + "."):
            return f"dense_heads.{key}", None
    return None, None


def _convert(value: torch.Tensor, how: str | None) -> torch.Tensor:
    if how == "variant1":  # [1, 2, n, C] -> [1, n, C]
        return value[:, 1]
    if how == "variant1_token":  # [1, 2, 1, C] -> [1, C]
        return value[:, 1, 0]
    return value


def map_vggt_state_dict(vggt: dict[str, torch.Tensor], host_state: dict[str, torch.Tensor],
                        cfg: HOSTConfig) -> tuple[dict[str, torch.Tensor], VGGTLoadReport]:
    """Translate a VGGT state dict to HOST keys; host_state gives the expected shapes.

    Returns (tensors to load, report). Nothing is written into host_state.
    """
    report, out = VGGTLoadReport(), {}
    for key in sorted(vggt):
        dst, how = _target(key, cfg)
        if dst is None or dst not in host_state:
            report.unmapped.append(key)
            continue
        value = vggt[key]
        converted = _convert(value, how)
        if tuple(converted.shape) != tuple(host_state[dst].shape):
            report.mismatched.append((key, dst, tuple(value.shape), tuple(host_state[dst].shape)))
            continue
        out[dst] = converted
        if how is None:
            report.mapped.append((key, dst))
        else:
            report.reshaped.append((key, dst, tuple(value.shape), tuple(converted.shape),
                                    "VGGT's non-reference-frame variant (index 1)"))
    report.uninitialised = sorted(set(host_state) - set(out))
    return out, report


def load_vggt(path: str | Path, model: HOST | None = None, config: HOSTConfig | None = None,
              strict: bool = True) -> tuple[HOST, VGGTLoadReport]:
    """Initialise ``model`` (default: a new HOST of ``config``, default the paper preset) from VGGT.

    strict: raise if any mapped key has the wrong shape (e.g. a width other than VGGT's 1024).
    """
    model = model if model is not None else (config or host_config("paper")).setup()
    state = model.state_dict()
    tensors, report = map_vggt_state_dict(read_state_dict(path), state, model.config)
    if strict and report.mismatched:
        raise ValueError(f"{path}: {len(report.mismatched)} VGGT tensors do not fit this HOST config:\n"
                         + report.summary())
    with torch.no_grad():
        for key, value in tensors.items():
            state[key].copy_(value)
    return model, report


__all__ = ["VGGTLoadReport", "load_vggt", "map_vggt_state_dict", "read_state_dict"]
