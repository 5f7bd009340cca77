"""Typed HOST configuration and its named presets (one registry, overridable field by field).

Quick use::

    from models.host.config import host_config
    cfg = host_config("tiny", image_size=56, depth=2)   # preset + overrides
    model = cfg.setup()                                  # -> HOST
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from typing import Any, Literal

AttentionMode = Literal["factorized", "global"]
PatchEmbedKind = Literal["conv", "dinov2"]


@dataclass(frozen=True)
class HOSTConfig:
    """Everything that decides the HOST network's shape (weights aside)."""

    image_size: int = 308
    """Square network input side in pixels; inputs of another size are resized (and K scaled)."""
    patch_size: int = 14
    """Patch side in pixels; image_size must be a multiple of it."""
    width: int = 1024
    """Token width C of the aggregator (and of the DINOv2 patch embed)."""
    heads: int = 16
    """Attention heads in every aggregator layer."""
    depth: int = 12
    """Spatiotemporal blocks; each is Frame -> Spatial -> Frame -> Temporal."""
    mlp_ratio: float = 4.0
    """Hidden width of each block's MLP relative to width."""
    register_tokens: int = 4
    """Register tokens per image (shared by all views and frames)."""
    qk_norm: bool = True
    """LayerNorm on queries and keys per head (VGGT's attn.q_norm / attn.k_norm)."""
    layerscale_init: float = 0.01
    """Initial LayerScale gamma of aggregator layers (VGGT uses 0.01)."""
    rope_frequency: float = 100.0
    """Base frequency of the 2D rotary position embedding; 0 disables RoPE."""
    attention: AttentionMode = "factorized"
    """factorized: spatial (across views per frame) and temporal (across frames per view) layers;
    global: both cross layers attend over all V*F images (VGGT's frame-global, the ablation)."""
    dpt_taps: tuple[int, ...] = (2, 5, 8, 11)
    """Blocks whose outputs feed the DPT heads (0-based, ascending, exactly 4)."""
    dpt_features: int = 256
    """Fusion width of the DPT decoders."""
    dpt_out_channels: tuple[int, int, int, int] = (256, 512, 1024, 1024)
    """Per-tap projection widths of the DPT decoders."""
    dpt_shared: bool = False
    """One DPT decoder for depth, points and segmentation (a third of the cost) instead of VGGT's
    one per output; VGGT weights load only into separate heads."""
    dpt_image_skip: int = 0
    """Channels of a two-convolution path from the input image to each DPT decoder's last map
    (0 = none, as VGGT); gives masks and depth edges finer than a patch (heads/dpt.py ImageSkip)."""
    dpt_chunk_images: int = 8
    """Images decoded at once by each DPT head (bounds activation memory at inference)."""
    patch_embed: PatchEmbedKind = "dinov2"
    """dinov2: a ViT-L/14-style DINOv2 with registers (VGGT's aggregator.patch_embed); conv: one
    trainable strided convolution."""
    freeze_patch_embed: bool = True
    """Keep the patch embed frozen (no gradients); the paper freezes the DINOv2 embedding."""
    dino_depth: int = 24
    """Transformer blocks inside the DINOv2 patch embed."""
    dino_heads: int = 16
    """Attention heads inside the DINOv2 patch embed."""
    dino_register_tokens: int = 4
    """DINOv2's own register tokens (dinov2_vitl14_reg has 4)."""
    dino_pretrain_grid: int = 37
    """Side of DINOv2's learned position grid (518 / 14); interpolated to the input grid."""
    camera_mlp_layers: int = 4
    """Layers of the ray-based camera embedding MLP (MapAnything style)."""
    max_frames: int = 16
    """Size of the learnable time-token table; relative frame ids must lie in [0, max_frames)."""
    pose_dim: int = 512
    """Width of the pose heads (pooling, temporal trunk, regressors)."""
    pose_trunk_depth: int = 2
    """Self-attention blocks over F in each entity's temporal trunk."""
    pose_trunk_heads: int = 8
    """Attention heads in the temporal trunks."""
    seg_classes: int = 4
    """Segmentation classes: 0 background, 1 left hand, 2 right hand, 3 object."""
    translation_anchor: str = "none"
    """none: hand and object translations are regressed from the time tokens alone (the paper);
    points: the regressors predict an offset from the entity's centroid in the predicted point
    map (softmax-class weighted over all views of the frame, detached), which a small model
    trained briefly cannot infer from pooled tokens (benchmarks/RESULTS.md, HOST training)."""

    def __post_init__(self) -> None:
        problems = []
        if self.image_size % self.patch_size:
            problems.append(f"image_size {self.image_size} is not a multiple of patch_size {self.patch_size}")
        if self.width % self.heads or (self.width // self.heads) % 4:
            problems.append(f"width {self.width} / heads {self.heads} must give a head dim divisible by 4 (2D RoPE)")
        if self.patch_embed == "dinov2" and self.width % self.dino_heads:
            problems.append(f"width {self.width} not divisible by dino_heads {self.dino_heads}")
        if self.pose_dim % self.pose_trunk_heads:
            problems.append(f"pose_dim {self.pose_dim} not divisible by pose_trunk_heads {self.pose_trunk_heads}")
        taps = tuple(self.dpt_taps)
        if len(taps) != 4 or list(taps) != sorted(set(taps)) or taps[0] < 0 or taps[-1] >= self.depth:
            problems.append(f"dpt_taps {taps} must be 4 ascending block indices in [0, {self.depth})")
        if self.attention not in ("factorized", "global"):
            problems.append(f"attention must be 'factorized' or 'global', got {self.attention!r}")
        if self.patch_embed not in ("conv", "dinov2"):
            problems.append(f"patch_embed must be 'conv' or 'dinov2', got {self.patch_embed!r}")
        if self.translation_anchor not in ("none", "points"):
            problems.append(f"translation_anchor must be 'none' or 'points', got {self.translation_anchor!r}")
        if self.camera_mlp_layers < 1:
            problems.append("camera_mlp_layers must be >= 1")
        if problems:
            raise ValueError("HOSTConfig: " + "; ".join(problems))
        # JSON round trips give lists; keep tuples so configs compare and hash.
        object.__setattr__(self, "dpt_taps", taps)
        object.__setattr__(self, "dpt_out_channels", tuple(self.dpt_out_channels))

    @property
    def grid(self) -> int:
        """Patches per image side."""
        return self.image_size // self.patch_size

    @property
    def tokens_per_image(self) -> int:
        """1 time token + registers + patches."""
        return 1 + self.register_tokens + self.grid**2

    def replace(self, **overrides: Any) -> "HOSTConfig":
        """A copy with some fields changed; unknown names are an error."""
        known = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(overrides) - known)
        if unknown:
            raise TypeError(f"HOSTConfig has no field(s) {unknown}; known: {sorted(known)}")
        return dataclasses.replace(self, **overrides)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> "HOSTConfig":
        return cls().replace(**values)

    @classmethod
    def from_json(cls, text: str) -> "HOSTConfig":
        return cls.from_dict(json.loads(text))

    def setup(self):
        """Build the network this config describes."""
        from .network import HOST

        return HOST(self)


PRESETS: dict[str, HOSTConfig] = {
    # Supplementary "Patch and Camera Embeddings" / "Spatiotemporal Attention": 308 px, frozen
    # DINOv2 ViT-L/14 (4 registers), C = 1024, 12 blocks, DPT taps {2, 5, 8, 11}; block internals
    # as VGGT-1B so that its weights map one to one.
    "paper": HOSTConfig(),
    # Trains on 2 CPU cores (benchmarks/host.py): 96 px, patch 12 (8 x 8 tokens per image), conv
    # patch embed, C = 128, 4 blocks, one shared DPT decoder with a full-resolution image skip;
    # ~4.8 M parameters (a 19 MB checkpoint), about 1.7 s per training step at V = 4, F = 5 on one
    # core. The tokens cost what the 64 px / patch 8 model's did; the masks come out at 96 px, the
    # batch captures' own resolution. The 112 px / C = 192 / 6-block version took 4.4 s per step.
    "tiny": HOSTConfig(
        image_size=96, patch_size=12, dpt_image_skip=16, width=128, heads=2, depth=4, dpt_taps=(0, 1, 2, 3),
        dpt_features=48, dpt_out_channels=(24, 48, 96, 96), dpt_shared=True, dpt_chunk_images=64,
        patch_embed="conv", freeze_patch_embed=False, pose_dim=128, pose_trunk_depth=1,
        pose_trunk_heads=4, layerscale_init=0.1, translation_anchor="points",
    ),
}


def host_config(preset: str = "paper", **overrides: Any) -> HOSTConfig:
    """A named preset with field overrides, e.g. ``host_config("tiny", image_size=56)``."""
    if preset not in PRESETS:
        raise KeyError(f"unknown HOST preset {preset!r}; choose from {sorted(PRESETS)}")
    return PRESETS[preset].replace(**overrides)


__all__ = ["HOSTConfig", "PRESETS", "host_config", "AttentionMode", "PatchEmbedKind"]
