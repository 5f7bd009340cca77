"""Kinematic pose heads: view-adaptive pooling of time tokens, a temporal trunk, MLP regressors.

Per entity (left hand, right hand, object), as the supplementary describes:
alpha[f, v] = softmax_v(MLP_attn(T[f, v])), z_f = sum_v alpha[f, v] T[f, v], then self-attention
blocks over F, then dedicated MLPs. Softmax pooling over views makes every output invariant to
the order of the views.
"""

from __future__ import annotations

import torch
from torch import nn

from ..config import HOSTConfig
from ..layers import Block, mlp_stack

# 6D of the identity rotation (first two columns): regressors predict an offset from it.
_IDENTITY_6D = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0)


class EntityPoseHead(nn.Module):
    """Time tokens [B, F, V, Cin] -> temporally smoothed per-frame features [B, F, D] and view weights."""

    def __init__(self, in_dim: int, dim: int, trunk_depth: int, trunk_heads: int) -> None:
        super().__init__()
        self.proj = nn.Sequential(nn.LayerNorm(in_dim), nn.Linear(in_dim, dim))
        self.view_attention = mlp_stack([dim, dim // 2, 1])
        self.trunk = nn.ModuleList(
            Block(dim, trunk_heads, mlp_ratio=4.0, qk_norm=True, layerscale_init=0.1) for _ in range(trunk_depth))
        self.norm = nn.LayerNorm(dim)

    def forward(self, time_tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """time_tokens [B, F, V, Cin] -> (features [B, F, D], view weights [B, F, V])."""
        h = self.proj(time_tokens)
        weights = torch.softmax(self.view_attention(h).squeeze(-1), dim=-1)  # over V
        z = (weights[..., None] * h).sum(dim=2)
        for block in self.trunk:  # self-attention over F, one sequence per chunk
            z = block(z)
        return self.norm(z), weights


def _regressor(dim: int, out: int, bias: tuple[float, ...] | None = None) -> nn.Sequential:
    mlp = mlp_stack([dim, dim, out])
    # Small last layer: heads start near their bias (identity rotation, zero pose/offsets).
    nn.init.normal_(mlp[-1].weight, std=1e-3)
    with torch.no_grad():
        mlp[-1].bias.copy_(torch.tensor(bias) if bias is not None else torch.zeros(out))
    return mlp


class HandHead(nn.Module):
    """One hand: betas [B, F, 10], global rotation 6D [B, F, 6], transl [B, F, 3], local pose [B, F, 15, 3]."""

    def __init__(self, in_dim: int, dim: int, trunk_depth: int, trunk_heads: int) -> None:
        super().__init__()
        self.features = EntityPoseHead(in_dim, dim, trunk_depth, trunk_heads)
        self.betas = _regressor(dim, 10)
        self.rotation = _regressor(dim, 6, _IDENTITY_6D)
        self.translation = _regressor(dim, 3)
        self.local_pose = _regressor(dim, 45)

    def forward(self, time_tokens: torch.Tensor) -> dict[str, torch.Tensor]:
        z, w = self.features(time_tokens)
        return {"betas": self.betas(z), "rot6d": self.rotation(z), "trans": self.translation(z),
                "local_pose": self.local_pose(z).unflatten(-1, (15, 3)), "view_weights": w}


class ObjectHead(nn.Module):
    """Object: absolute centroid translation in world [B, F, 3] and rotation relative to the
    chunk's first frame as 6D [B, F, 6]."""

    def __init__(self, in_dim: int, dim: int, trunk_depth: int, trunk_heads: int) -> None:
        super().__init__()
        self.features = EntityPoseHead(in_dim, dim, trunk_depth, trunk_heads)
        self.translation = _regressor(dim, 3)
        self.rotation = _regressor(dim, 6, _IDENTITY_6D)

    def forward(self, time_tokens: torch.Tensor) -> dict[str, torch.Tensor]:
        z, w = self.features(time_tokens)
        return {"trans": self.translation(z), "rot6d": self.rotation(z), "view_weights": w}


class PoseHeads(nn.Module):
    """Left hand, right hand and object heads on the final time tokens [B, F, V, 2C]."""

    def __init__(self, cfg: HOSTConfig) -> None:
        super().__init__()
        args = (2 * cfg.width, cfg.pose_dim, cfg.pose_trunk_depth, cfg.pose_trunk_heads)
        self.left_hand = HandHead(*args)
        self.right_hand = HandHead(*args)
        self.object = ObjectHead(*args)

    def forward(self, time_tokens: torch.Tensor) -> dict[str, dict[str, torch.Tensor]]:
        return {"left": self.left_hand(time_tokens), "right": self.right_hand(time_tokens),
                "object": self.object(time_tokens)}


__all__ = ["EntityPoseHead", "HandHead", "ObjectHead", "PoseHeads"]
