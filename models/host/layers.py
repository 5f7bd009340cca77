"""Transformer building blocks shared by the DINOv2 embed, the aggregator and the pose trunks.

Attribute names follow VGGT/DINOv2 (norm1, attn.qkv, attn.q_norm, attn.k_norm, attn.proj, ls1.gamma,
norm2, mlp.fc1, mlp.fc2, ls2.gamma) so their checkpoints map by name.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class LayerScale(nn.Module):
    """Per-channel residual scale: x * gamma, gamma [C] initialised to ``init``."""

    def __init__(self, dim: int, init: float) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), float(init)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class Mlp(nn.Module):
    """fc1 -> GELU -> fc2: [..., C] -> [..., C]."""

    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


RopeTables = tuple[torch.Tensor, torch.Tensor]


class RoPE2D:
    """2D rotary embedding: the first half of each head rotates with y, the second with x.

    Within a half of size D, channel i pairs with i + D/2 and turns by pos * base^(-2i/D)
    (the convention of VGGT/CroCo, so pretrained weights keep their meaning). Tables are built
    once per forward pass and shared by every layer.
    """

    def __init__(self, base: float = 100.0) -> None:
        self.base = float(base)

    def tables(self, pos: torch.Tensor, head_dim: int, dtype: torch.dtype) -> RopeTables:
        """pos [N, 2] (y, x) -> (cos, sin), each [N, head_dim]."""
        D = head_dim // 2
        work = torch.float64 if dtype == torch.float64 else torch.float32  # never below fp32
        inv_freq = self.base ** (-torch.arange(0, D, 2, device=pos.device, dtype=work) / D)
        ay = pos[:, :1].to(work) * inv_freq
        ax = pos[:, 1:].to(work) * inv_freq
        angles = torch.cat([ay, ay, ax, ax], dim=-1)
        return angles.cos().to(dtype), angles.sin().to(dtype)


def apply_rope(x: torch.Tensor, tables: RopeTables) -> torch.Tensor:
    """x [..., N, head_dim] rotated by (cos, sin) [N, head_dim]."""
    cos, sin = tables[0].to(x.dtype), tables[1].to(x.dtype)  # autocast may have made q/k bf16
    q0, q1, q2, q3 = x.chunk(4, dim=-1)  # (y1, y2, x1, x2): pairs (y1, y2) and (x1, x2)
    return x * cos + torch.cat([-q1, q0, -q3, q2], dim=-1) * sin


class Attention(nn.Module):
    """Multi-head self-attention over [G, N, C] groups with optional qk-norm and 2D RoPE."""

    def __init__(self, dim: int, heads: int, qk_norm: bool = False, norm_eps: float = 1e-5) -> None:
        super().__init__()
        self.heads = heads
        self.head_dim = dim // heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.q_norm = nn.LayerNorm(self.head_dim, eps=norm_eps) if qk_norm else nn.Identity()
        self.k_norm = nn.LayerNorm(self.head_dim, eps=norm_eps) if qk_norm else nn.Identity()
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, rope: RopeTables | None = None) -> torch.Tensor:
        """x: [G, N, C]; rope: tables for the N positions or None. Each group attends only within itself."""
        G, N, C = x.shape
        q, k, v = self.qkv(x).reshape(G, N, 3, self.heads, self.head_dim).permute(2, 0, 3, 1, 4).unbind(0)
        q, k = self.q_norm(q), self.k_norm(k)
        if rope is not None:
            q, k = apply_rope(q, rope), apply_rope(k, rope)
        out = F.scaled_dot_product_attention(q, k, v)
        return self.proj(out.transpose(1, 2).reshape(G, N, C))


class Block(nn.Module):
    """Pre-norm ViT block: x + ls1(attn(norm1 x)) then x + ls2(mlp(norm2 x)); [G, N, C] -> same."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float = 4.0, qk_norm: bool = False,
                 layerscale_init: float = 0.01, norm_eps: float = 1e-5) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=norm_eps)
        self.attn = Attention(dim, heads, qk_norm=qk_norm)
        self.ls1 = LayerScale(dim, layerscale_init)
        self.norm2 = nn.LayerNorm(dim, eps=norm_eps)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.ls2 = LayerScale(dim, layerscale_init)

    def forward(self, x: torch.Tensor, rope: RopeTables | None = None) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x), rope))
        return x + self.ls2(self.mlp(self.norm2(x)))


def mlp_stack(dims: list[int]) -> nn.Sequential:
    """Linear layers with GELU between them (none after the last): dims[0] -> ... -> dims[-1]."""
    layers: list[nn.Module] = []
    for i in range(len(dims) - 1):
        layers.append(nn.Linear(dims[i], dims[i + 1]))
        if i < len(dims) - 2:
            layers.append(nn.GELU())
    return nn.Sequential(*layers)


__all__ = ["LayerScale", "Mlp", "RoPE2D", "RopeTables", "apply_rope", "Attention", "Block", "mlp_stack"]
