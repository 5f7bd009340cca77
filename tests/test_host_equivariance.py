"""Permuting the views permutes the dense outputs and leaves the pose outputs unchanged."""

from __future__ import annotations

import pytest
import torch

from models.host.testing import micro_config, random_chunk

DENSE = ("depth", "depth_conf", "points", "points_conf", "seg_logits")
POSE = ("hand_betas", "hand_rot6d", "hand_trans", "hand_local_pose", "object_trans", "object_rot6d")


@pytest.mark.parametrize("attention", ["factorized", "global"])
def test_dense_equivariant_and_pose_invariant_to_view_order(attention: str) -> None:
    torch.manual_seed(0)
    model = micro_config(attention=attention).setup().double().eval()
    torch.nn.init.normal_(model.aggregator.camera_embed.mlp[-1].weight, std=0.1)  # zero at init: wake it up
    chunk = {k: (v.double() if v.is_floating_point() else v) for k, v in random_chunk(1, 2, 4, 32, seed=3).items()}
    perm = torch.tensor([2, 0, 3, 1])
    permuted = {**chunk, "images": chunk["images"][:, :, perm], "K": chunk["K"][:, perm],
                "world_to_cam": chunk["world_to_cam"][:, perm]}
    with torch.no_grad():
        a, b = model(**chunk), model(**permuted)
    for name in DENSE:
        torch.testing.assert_close(getattr(b, name), getattr(a, name)[:, :, perm], rtol=1e-9, atol=1e-9)
    for name in POSE:
        torch.testing.assert_close(getattr(b, name), getattr(a, name), rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(b.object_view_weights, a.object_view_weights[..., perm], rtol=1e-9, atol=1e-9)
    # The camera embedding matters: other cameras give other outputs.
    with torch.no_grad():
        moved = model(**{**chunk, "world_to_cam": chunk["world_to_cam"][:, perm]})
    assert not torch.allclose(moved.depth, a.depth)
