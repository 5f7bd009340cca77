"""DINOv2 ViT with register tokens as HOST's (frozen) patch embedding.

Parameter names follow DINOv2 / VGGT's ``aggregator.patch_embed`` (patch_embed.proj, cls_token,
pos_embed, register_tokens, blocks.N.*, norm) so ``dinov2_vitl14_reg`` or VGGT weights load by
name. Its output is DINOv2's ``x_norm_patchtokens``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .layers import Block


class _ConvProj(nn.Module):
    """Holds ``proj`` so keys read ``patch_embed.proj.*`` as in DINOv2."""

    def __init__(self, patch_size: int, dim: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(3, dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """[S, 3, H, W] -> [S, N, C] (row-major patches)."""
        return self.proj(x).flatten(2).transpose(1, 2)


class DINOv2PatchEmbed(nn.Module):
    """ViT-L/14-style DINOv2 with registers; images [S, 3, H, W] (normalised) -> patch tokens [S, N, C]."""

    def __init__(self, dim: int = 1024, depth: int = 24, heads: int = 16, patch_size: int = 14,
                 register_tokens: int = 4, pretrain_grid: int = 37, mlp_ratio: float = 4.0) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.pretrain_grid = pretrain_grid
        self.patch_embed = _ConvProj(patch_size, dim)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + pretrain_grid**2, dim))
        self.register_tokens = nn.Parameter(torch.zeros(1, register_tokens, dim))
        # DINOv2 blocks: LayerNorm eps 1e-6, LayerScale, no qk-norm, no RoPE (learned positions instead).
        self.blocks = nn.ModuleList(
            Block(dim, heads, mlp_ratio, qk_norm=False, layerscale_init=1.0, norm_eps=1e-6) for _ in range(depth)
        )
        self.norm = nn.LayerNorm(dim, eps=1e-6)
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)
        nn.init.normal_(self.register_tokens, std=1e-6)

    def _positions(self, h: int, w: int, dtype: torch.dtype) -> torch.Tensor:
        """Learned positions for an h x w grid: [1, 1 + h*w, C] (bicubic, antialiased, as DINOv2)."""
        g = self.pretrain_grid
        if (h, w) == (g, g):
            return self.pos_embed.to(dtype)
        cls_pos, grid = self.pos_embed[:, :1], self.pos_embed[:, 1:]
        grid = grid.reshape(1, g, g, -1).permute(0, 3, 1, 2).float()
        grid = F.interpolate(grid, size=(h, w), mode="bicubic", antialias=True)
        grid = grid.permute(0, 2, 3, 1).reshape(1, h * w, -1)
        return torch.cat([cls_pos.float(), grid], dim=1).to(dtype)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        S, _, H, W = images.shape
        h, w = H // self.patch_size, W // self.patch_size
        x = self.patch_embed(images)
        x = torch.cat([self.cls_token.expand(S, -1, -1), x], dim=1) + self._positions(h, w, x.dtype)
        x = torch.cat([x[:, :1], self.register_tokens.expand(S, -1, -1), x[:, 1:]], dim=1)
        for block in self.blocks:
            x = block(x)
        return self.norm(x)[:, 1 + self.register_tokens.shape[1]:]


__all__ = ["DINOv2PatchEmbed"]
