"""load_vggt maps a state dict with VGGT-1B's key names and shapes (at reduced width and depth)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
import torch

from models.host import host_config, load_vggt, map_vggt_state_dict

C, HEADS, DEPTH, DINO_DEPTH, GRID0 = 64, 2, 4, 2, 37
FEATURES, OUT = 16, (8, 16, 32, 32)
VGGT_LAYERS = 2 * DEPTH + 2  # two more than HOST uses: they must be reported as unmapped


def _vit_block(prefix: str, qk_norm: bool) -> dict[str, tuple[int, ...]]:
    shapes = {"norm1.weight": (C,), "norm1.bias": (C,), "attn.qkv.weight": (3 * C, C), "attn.qkv.bias": (3 * C,),
              "attn.proj.weight": (C, C), "attn.proj.bias": (C,), "ls1.gamma": (C,), "norm2.weight": (C,),
              "norm2.bias": (C,), "mlp.fc1.weight": (4 * C, C), "mlp.fc1.bias": (4 * C,),
              "mlp.fc2.weight": (C, 4 * C), "mlp.fc2.bias": (C,), "ls2.gamma": (C,)}
    if qk_norm:
        hd = C // HEADS
        shapes.update({"attn.q_norm.weight": (hd,), "attn.q_norm.bias": (hd,), "attn.k_norm.weight": (hd,),
                       "attn.k_norm.bias": (hd,)})
    return {f"{prefix}.{k}": v for k, v in shapes.items()}


def _dpt(prefix: str, out_dim: int) -> dict[str, tuple[int, ...]]:
    s = {"norm.weight": (2 * C,), "norm.bias": (2 * C,)}
    for i, oc in enumerate(OUT):
        s[f"projects.{i}.weight"], s[f"projects.{i}.bias"] = (oc, 2 * C, 1, 1), (oc,)
        s[f"scratch.layer{i + 1}_rn.weight"] = (FEATURES, oc, 3, 3)
    s.update({"resize_layers.0.weight": (OUT[0], OUT[0], 4, 4), "resize_layers.0.bias": (OUT[0],),
              "resize_layers.1.weight": (OUT[1], OUT[1], 2, 2), "resize_layers.1.bias": (OUT[1],),
              "resize_layers.3.weight": (OUT[3], OUT[3], 3, 3), "resize_layers.3.bias": (OUT[3],)})
    for r in range(1, 5):
        units = ["resConfUnit2"] + (["resConfUnit1"] if r < 4 else [])
        s[f"scratch.refinenet{r}.out_conv.weight"] = (FEATURES, FEATURES, 1, 1)
        s[f"scratch.refinenet{r}.out_conv.bias"] = (FEATURES,)
        for u in units:
            for conv in ("conv1", "conv2"):
                s[f"scratch.refinenet{r}.{u}.{conv}.weight"] = (FEATURES, FEATURES, 3, 3)
                s[f"scratch.refinenet{r}.{u}.{conv}.bias"] = (FEATURES,)
    s.update({"scratch.output_conv1.weight": (FEATURES // 2, FEATURES, 3, 3),
              "scratch.output_conv1.bias": (FEATURES // 2,),
              "scratch.output_conv2.0.weight": (32, FEATURES // 2, 3, 3), "scratch.output_conv2.0.bias": (32,),
              "scratch.output_conv2.2.weight": (out_dim, 32, 1, 1), "scratch.output_conv2.2.bias": (out_dim,)})
    return {f"{prefix}.{k}": v for k, v in s.items()}


def vggt_like_state_dict(seed: int = 0) -> dict[str, torch.Tensor]:
    """VGGT-1B's layout (aggregator.patch_embed DINOv2 with 4 registers, frame/global blocks, heads)."""
    shapes: dict[str, tuple[int, ...]] = {
        "aggregator.camera_token": (1, 2, 1, C), "aggregator.register_token": (1, 2, 4, C),
        "aggregator.patch_embed.cls_token": (1, 1, C), "aggregator.patch_embed.pos_embed": (1, 1 + GRID0**2, C),
        "aggregator.patch_embed.register_tokens": (1, 4, C), "aggregator.patch_embed.mask_token": (1, C),
        "aggregator.patch_embed.patch_embed.proj.weight": (C, 3, 14, 14),
        "aggregator.patch_embed.patch_embed.proj.bias": (C,),
        "aggregator.patch_embed.norm.weight": (C,), "aggregator.patch_embed.norm.bias": (C,),
        "camera_head.trunk.0.norm1.weight": (2 * C,), "camera_head.pose_branch.fc1.weight": (C, 2 * C),
        "track_head.feature_extractor.norm.weight": (2 * C,),
    }
    for j in range(DINO_DEPTH):
        shapes.update(_vit_block(f"aggregator.patch_embed.blocks.{j}", qk_norm=False))
    for i in range(VGGT_LAYERS):
        shapes.update(_vit_block(f"aggregator.frame_blocks.{i}", qk_norm=True))
        shapes.update(_vit_block(f"aggregator.global_blocks.{i}", qk_norm=True))
    shapes.update(_dpt("depth_head", 2))
    shapes.update(_dpt("point_head", 4))
    g = torch.Generator().manual_seed(seed)
    return {k: torch.randn(v, generator=g) for k, v in shapes.items()}


def _config():
    return host_config("paper", image_size=28, width=C, heads=HEADS, depth=DEPTH, dino_depth=DINO_DEPTH,
                       dino_heads=HEADS, dpt_taps=(0, 1, 2, 3), dpt_features=FEATURES, dpt_out_channels=OUT,
                       pose_dim=32, pose_trunk_heads=2)


def test_every_vggt_key_lands_in_depth_order_and_leftovers_are_reported(tmp_path: Path) -> None:
    vggt = vggt_like_state_dict()
    path = tmp_path / "model.pt"
    torch.save(vggt, path)
    model, report = load_vggt(path, config=_config())
    state = model.state_dict()
    for b in range(DEPTH):
        for name, src in (("frame1", f"frame_blocks.{2 * b}"), ("spatial", f"global_blocks.{2 * b}"),
                          ("frame2", f"frame_blocks.{2 * b + 1}"), ("temporal", f"global_blocks.{2 * b + 1}")):
            for leaf in ("attn.qkv.weight", "attn.q_norm.weight", "ls1.gamma", "mlp.fc2.weight"):
                assert torch.equal(state[f"aggregator.blocks.{b}.{name}.{leaf}"], vggt[f"aggregator.{src}.{leaf}"])
    assert torch.equal(state["aggregator.patch_embed.blocks.1.mlp.fc1.weight"],
                       vggt["aggregator.patch_embed.blocks.1.mlp.fc1.weight"])
    assert torch.equal(state["dense_heads.point_head.scratch.refinenet2.resConfUnit1.conv1.weight"],
                       vggt["point_head.scratch.refinenet2.resConfUnit1.conv1.weight"])
    assert torch.equal(state["aggregator.register_token"], vggt["aggregator.register_token"][:, 1])
    assert torch.equal(state["aggregator.time_tokens.base"], vggt["aggregator.camera_token"][:, 1, 0])
    assert {r[0] for r in report.reshaped} == {"aggregator.camera_token", "aggregator.register_token"}
    leftover = set(report.unmapped)
    assert {"aggregator.patch_embed.mask_token", "camera_head.trunk.0.norm1.weight",
            "track_head.feature_extractor.norm.weight"} <= leftover
    extra = tuple(f"aggregator.{kind}_blocks.{i}." for kind in ("frame", "global") for i in (2 * DEPTH, 2 * DEPTH + 1))
    assert {k for k in leftover if "_blocks." in k} == {k for k in vggt if k.startswith(extra)}
    assert len(report.mapped) + len(report.reshaped) + len(report.unmapped) == len(vggt)
    assert not report.mismatched
    new = set(report.uninitialised)
    assert any(k.startswith("dense_heads.seg_head.") for k in new) and any(k.startswith("pose_heads.") for k in new)
    assert "aggregator.time_tokens.table.weight" in new and not any(k.startswith("dense_heads.depth_head") for k in new)
    assert "mapped" in report.summary()
    with torch.no_grad():  # the initialised model runs
        model(torch.rand(1, 2, 2, 3, 28, 28), torch.eye(3).expand(1, 2, 3, 3) * 20, torch.eye(4).expand(1, 2, 4, 4))


def test_wrong_width_is_refused_with_a_report(tmp_path: Path) -> None:
    path = tmp_path / "model.pt"
    torch.save({"model": vggt_like_state_dict()}, path)  # wrapped checkpoints unwrap too
    with pytest.raises(ValueError, match="do not fit"):
        load_vggt(path, config=_config().replace(width=128, pose_trunk_heads=2))
    _, report = map_vggt_state_dict(vggt_like_state_dict(), _config().replace(width=128).setup().state_dict(),
                                    _config().replace(width=128))
    assert report.mismatched and "MISMATCH" in report.summary()


@pytest.mark.skipif(importlib.util.find_spec("safetensors") is not None, reason="safetensors is installed")
def test_safetensors_without_the_package_says_so(tmp_path: Path) -> None:
    path = tmp_path / "model.safetensors"
    path.write_bytes(b"\0" * 16)
    with pytest.raises(ImportError, match="safetensors"):
        load_vggt(path, config=_config())
