"""Spatiotemporal aggregator: tokens per image, then blocks of Frame -> Spatial -> Frame -> Temporal.

Token tensor layout throughout: [B, F, V, P, C] with P = 1 time token + R registers + N patches.
Each attention layer regroups it (the paper's Fig. "Detailed Architecture"):

* frame:    [B*F*V, P, C]   within one image
* spatial:  [B*F, V*P, C]   across views, per frame
* temporal: [B*V, F*P, C]   across frames, per view
* global:   [B, F*V*P, C]   all images of the chunk (VGGT's frame-global; ``attention="global"``
                            makes both cross layers global, the paper's ablation (a))
"""

from __future__ import annotations

from contextlib import nullcontext
from dataclasses import dataclass
from typing import Literal

import torch
from torch import nn

from .config import HOSTConfig
from .dinov2 import DINOv2PatchEmbed
from .embeddings import CameraRayEmbedding, ConvPatchEmbed, TimeTokens
from .layers import Block, RoPE2D, RopeTables

Grouping = Literal["frame", "spatial", "temporal", "global"]


def group_tokens(x: torch.Tensor, grouping: Grouping) -> torch.Tensor:
    """[B, F, V, P, C] -> [G, n*P, C] for one attention grouping (see module docstring)."""
    B, F, V, P, C = x.shape
    if grouping == "frame":
        return x.reshape(B * F * V, P, C)
    if grouping == "spatial":
        return x.reshape(B * F, V * P, C)
    if grouping == "temporal":
        return x.transpose(1, 2).reshape(B * V, F * P, C)
    if grouping == "global":
        return x.reshape(B, F * V * P, C)
    raise ValueError(f"unknown grouping {grouping!r}")


def ungroup_tokens(x: torch.Tensor, grouping: Grouping, shape: torch.Size) -> torch.Tensor:
    """Inverse of :func:`group_tokens`: [G, n*P, C] -> [B, F, V, P, C]."""
    B, F, V, P, C = shape
    if grouping == "temporal":
        return x.reshape(B, V, F, P, C).transpose(1, 2)
    return x.reshape(B, F, V, P, C)


def images_per_group(grouping: Grouping, F: int, V: int) -> int:
    return {"frame": 1, "spatial": V, "temporal": F, "global": F * V}[grouping]


def token_positions(grid: int, specials: int, device: torch.device) -> torch.Tensor:
    """2D RoPE positions of one image's tokens: [P, 2] (y, x); specials at 0, patches from 1."""
    ys, xs = torch.meshgrid(torch.arange(grid, device=device), torch.arange(grid, device=device), indexing="ij")
    patches = torch.stack([ys.reshape(-1), xs.reshape(-1)], dim=-1) + 1
    return torch.cat([torch.zeros(specials, 2, dtype=patches.dtype, device=device), patches], dim=0)


class RopeCache:
    """RoPE tables for groups of n images (the per-image table tiled n times), built on demand."""

    def __init__(self, per_image: RopeTables | None) -> None:
        self.per_image = per_image
        self._tiled: dict[int, RopeTables] = {}

    def __call__(self, n: int) -> RopeTables | None:
        if self.per_image is None:
            return None
        if n not in self._tiled:
            self._tiled[n] = (self.per_image[0].repeat(n, 1), self.per_image[1].repeat(n, 1))
        return self._tiled[n]


def attend(block: Block, x: torch.Tensor, grouping: Grouping, rope: RopeCache) -> torch.Tensor:
    """Run ``block`` on x [B, F, V, P, C] grouped as ``grouping``; every image keeps its own 2D positions."""
    n = images_per_group(grouping, x.shape[1], x.shape[2])
    return ungroup_tokens(block(group_tokens(x, grouping), rope(n)), grouping, x.shape)


class SpatioTemporalBlock(nn.Module):
    """frame1 -> spatial -> frame2 -> temporal, each a ViT block with qk-norm, LayerScale, 2D RoPE."""

    def __init__(self, cfg: HOSTConfig) -> None:
        super().__init__()
        kw = dict(mlp_ratio=cfg.mlp_ratio, qk_norm=cfg.qk_norm, layerscale_init=cfg.layerscale_init)
        self.frame1 = Block(cfg.width, cfg.heads, **kw)
        self.spatial = Block(cfg.width, cfg.heads, **kw)
        self.frame2 = Block(cfg.width, cfg.heads, **kw)
        self.temporal = Block(cfg.width, cfg.heads, **kw)
        self.cross: tuple[Grouping, Grouping] = (
            ("global", "global") if cfg.attention == "global" else ("spatial", "temporal"))

    def forward(self, x: torch.Tensor, rope: RopeCache) -> tuple[torch.Tensor, torch.Tensor]:
        """x: [B, F, V, P, C] -> (output, tap) with tap [B, F, V, P, 2C] = [frame2 out, temporal out].

        The tap pairs a frame layer with the cross layer after it, as VGGT's intermediate outputs
        (frame_i, global_i) do, so VGGT's DPT heads (dim_in 2C) map unchanged.
        """
        x = attend(self.frame1, x, "frame", rope)
        x = attend(self.spatial, x, self.cross[0], rope)
        f = attend(self.frame2, x, "frame", rope)
        x = attend(self.temporal, f, self.cross[1], rope)
        return x, torch.cat([f, x], dim=-1)


@dataclass
class AggregatorOutput:
    """taps: one [B, F, V, P, 2C] per ``dpt_taps`` block; last: the final block's [B, F, V, P, 2C]."""

    taps: list[torch.Tensor]
    last: torch.Tensor
    specials: int  # tokens before the patches (1 time + R registers)


class Aggregator(nn.Module):
    """Images + cameras + frame ids -> spatiotemporal tokens."""

    def __init__(self, cfg: HOSTConfig) -> None:
        super().__init__()
        self.cfg = cfg
        if cfg.patch_embed == "dinov2":
            self.patch_embed: nn.Module = DINOv2PatchEmbed(cfg.width, cfg.dino_depth, cfg.dino_heads, cfg.patch_size,
                                                           cfg.dino_register_tokens, cfg.dino_pretrain_grid)
        else:
            self.patch_embed = ConvPatchEmbed(cfg.width, cfg.patch_size)
        if cfg.freeze_patch_embed:
            self.patch_embed.requires_grad_(False)
        self.camera_embed = CameraRayEmbedding(cfg.width, cfg.camera_mlp_layers)
        self.time_tokens = TimeTokens(cfg.width, cfg.max_frames)
        # One register set for every image: HOST has no reference view (VGGT's first-frame variant).
        self.register_token = nn.Parameter(torch.randn(1, cfg.register_tokens, cfg.width) * 1e-6)
        self.rope = RoPE2D(cfg.rope_frequency) if cfg.rope_frequency > 0 else None
        self.blocks = nn.ModuleList(SpatioTemporalBlock(cfg) for _ in range(cfg.depth))

    def embed(self, images: torch.Tensor, K: torch.Tensor, world_to_cam: torch.Tensor,
              frame_ids: torch.Tensor) -> torch.Tensor:
        """images [B, F, V, 3, H, W] (normalised), K [B, V, 3, 3], world_to_cam [B, V, 4, 4],
        frame_ids [B, F] -> tokens [B, F, V, P, C]."""
        B, F, V = images.shape[:3]
        cfg = self.cfg
        # A frozen embed runs without autograd: it saves the activations of 24 ViT-L blocks.
        with torch.no_grad() if cfg.freeze_patch_embed else nullcontext():
            patches = self.patch_embed(images.flatten(0, 2))  # [B*F*V, N, C]
        patches = patches.reshape(B, F, V, -1, cfg.width)
        patches = patches + self.camera_embed(K, world_to_cam, cfg.grid, cfg.patch_size)[:, None]
        time = self.time_tokens(frame_ids)[:, :, None, None].expand(B, F, V, 1, cfg.width)  # view-shared
        registers = self.register_token.to(patches.dtype).expand(B, F, V, -1, -1)
        return torch.cat([time.to(patches.dtype), registers, patches], dim=3)

    def forward(self, images: torch.Tensor, K: torch.Tensor, world_to_cam: torch.Tensor,
                frame_ids: torch.Tensor) -> AggregatorOutput:
        x = self.embed(images, K, world_to_cam, frame_ids)
        specials = 1 + self.cfg.register_tokens
        # Tables in fp32 (fp64 for fp64 models) even under autocast: bf16 angles would blur positions.
        table_dtype = torch.float64 if x.dtype == torch.float64 else torch.float32
        rope = RopeCache(None if self.rope is None else self.rope.tables(
            token_positions(self.cfg.grid, specials, x.device), self.cfg.width // self.cfg.heads, table_dtype))
        taps, tap_set = [], set(self.cfg.dpt_taps)
        tap = x
        for b, block in enumerate(self.blocks):
            x, tap = block(x, rope)
            if b in tap_set:
                taps.append(tap)
        return AggregatorOutput(taps=taps, last=tap, specials=specials)


__all__ = ["Aggregator", "AggregatorOutput", "SpatioTemporalBlock", "group_tokens", "ungroup_tokens",
           "token_positions", "attend", "RopeCache"]
