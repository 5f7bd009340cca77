"""HOST output shapes for both presets, runtime V and F, resizing, and config handling."""

from __future__ import annotations

import pytest
import torch

from models.host import HOST, HOSTConfig, count_parameters, host_config
from models.host.testing import micro_config, random_chunk


def _expect_shapes(out, B: int, F: int, V: int, S: int) -> None:
    assert out.depth.shape == (B, F, V, S, S) and out.depth_conf.shape == (B, F, V, S, S)
    assert out.points.shape == (B, F, V, S, S, 3) and out.points_conf.shape == (B, F, V, S, S)
    assert out.seg_logits.shape == (B, F, V, 4, S, S)
    assert out.hand_betas.shape == (B, F, 2, 10) and out.hand_rot6d.shape == (B, F, 2, 6)
    assert out.hand_trans.shape == (B, F, 2, 3) and out.hand_local_pose.shape == (B, F, 2, 15, 3)
    assert out.hand_view_weights.shape == (B, F, 2, V)
    assert out.object_trans.shape == (B, F, 3) and out.object_rot6d.shape == (B, F, 6)
    assert out.object_view_weights.shape == (B, F, V) and out.intrinsics.shape == (B, V, 3, 3)


@pytest.mark.parametrize("attention", ["factorized", "global"])
def test_tiny_shapes_with_views_and_frames_changing_at_run_time(attention: str) -> None:
    model = micro_config(attention=attention).setup().eval()
    with torch.no_grad():
        for B, F, V in [(1, 2, 3), (2, 3, 2)]:
            out = model(**random_chunk(B, F, V, 32))
            _expect_shapes(out, B, F, V, 32)
            assert torch.isfinite(out.depth).all() and (out.depth_conf > 1).all() and (out.depth > 0).all()
            assert torch.allclose(out.hand_view_weights.sum(-1), torch.ones(B, F, 2))
            assert out.hand_pose().shape == (B, F, 2, 16, 3)


def test_inputs_of_another_size_are_resized_and_K_scaled() -> None:
    model = micro_config().setup().eval()
    chunk = random_chunk(1, 2, 2, 48)
    with torch.no_grad():
        out = model(**chunk)
    _expect_shapes(out, 1, 2, 2, 32)
    K = out.intrinsics[0, 0]
    assert torch.allclose(K[0, 0], chunk["K"][0, 0, 0, 0] * 32 / 48)
    assert torch.allclose(K[0, 2], (chunk["K"][0, 0, 0, 2] + 0.5) * 32 / 48 - 0.5)


def test_uint8_images_match_float_images() -> None:
    model = micro_config().setup().eval()
    chunk = random_chunk(1, 2, 2, 32)
    u8 = (chunk["images"] * 255).round().to(torch.uint8)
    with torch.no_grad():
        a = model(**{**chunk, "images": u8})
        b = model(**{**chunk, "images": u8.float() / 255})
    assert torch.equal(a.depth, b.depth)


def test_paper_preset_on_meta_device_has_vggt_sized_parts() -> None:
    cfg = host_config("paper")
    assert (cfg.image_size, cfg.patch_size, cfg.width, cfg.heads, cfg.depth, cfg.register_tokens) == \
        (308, 14, 1024, 16, 12, 4)
    assert cfg.dpt_taps == (2, 5, 8, 11) and cfg.patch_embed == "dinov2" and cfg.freeze_patch_embed
    chunk = {k: v.to("meta") for k, v in random_chunk(1, 5, 4, 308).items()}
    with torch.device("meta"):
        model = cfg.setup()
        out = model(**chunk)
    _expect_shapes(out, 1, 5, 4, 308)
    total, trainable = count_parameters(model), count_parameters(model, trainable_only=True)
    dino = count_parameters(model.aggregator.patch_embed)
    assert 300e6 < dino < 310e6  # ViT-L/14
    assert total - trainable == dino  # frozen patch embed
    block = model.aggregator.blocks[0].spatial
    assert block.attn.qkv.weight.shape == (3072, 1024) and block.attn.q_norm.weight.shape == (64,)
    assert block.mlp.fc1.weight.shape == (4096, 1024) and block.ls1.gamma.shape == (1024,)


def test_paper_structure_runs_at_reduced_width() -> None:
    cfg = host_config("paper", image_size=56, width=64, heads=2, dino_depth=1, dino_heads=2, depth=4,
                      dpt_taps=(0, 1, 2, 3), dpt_features=16, dpt_out_channels=(8, 16, 32, 32), pose_dim=32,
                      pose_trunk_heads=2)
    model = HOST(cfg).eval()
    with torch.no_grad():
        out = model(**random_chunk(1, 2, 3, 56))
    _expect_shapes(out, 1, 2, 3, 56)
    assert not any(p.requires_grad for p in model.aggregator.patch_embed.parameters())


def test_config_overrides_and_json_round_trip() -> None:
    cfg = host_config("tiny", image_size=60, attention="global")
    assert cfg.image_size == 60 and cfg.width == host_config("tiny").width
    assert HOSTConfig.from_json(cfg.to_json()) == cfg
    with pytest.raises(TypeError, match="no field"):
        host_config("tiny", widht=3)
    with pytest.raises(ValueError, match="multiple of patch_size"):
        host_config("tiny", image_size=100)
    with pytest.raises(KeyError, match="unknown HOST preset"):
        host_config("huge")


def test_bad_inputs_are_named() -> None:
    model = micro_config().setup()
    chunk = random_chunk(1, 2, 2, 32)
    with pytest.raises(ValueError, match="K must be"):
        model(**{**chunk, "K": chunk["K"][:, :1]})
    with pytest.raises(ValueError, match="relative frame ids"):
        model(**{**chunk, "frame_ids": chunk["frame_ids"] + 100})
