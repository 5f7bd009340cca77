"""HOST input embeddings: conv patch embed, ray-based camera embedding, time tokens."""

from __future__ import annotations

import torch
from torch import nn

from .geometry import camera_centres, pixel_rays_world
from .layers import mlp_stack


class ConvPatchEmbed(nn.Module):
    """One trainable strided convolution: images [S, 3, H, W] -> patch tokens [S, N, C].

    Positions come from the aggregator's 2D RoPE and the camera rays, so no learned grid here.
    """

    def __init__(self, dim: int, patch_size: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(3, dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.proj(images).flatten(2).transpose(1, 2)


class CameraRayEmbedding(nn.Module):
    """MapAnything-style camera encoding added to every patch token.

    Per patch: the unit ray direction through the patch centre and the camera centre, both in
    world (so the code is consistent across views), through an MLP of ``layers`` linear layers.
    The last layer starts at zero so a pretrained backbone sees unchanged tokens at step 0.
    """

    def __init__(self, dim: int, layers: int = 4) -> None:
        super().__init__()
        self.mlp = mlp_stack([6] + [dim] * layers)
        nn.init.zeros_(self.mlp[-1].weight)
        nn.init.zeros_(self.mlp[-1].bias)

    def forward(self, K: torch.Tensor, world_to_cam: torch.Tensor, grid: int, patch_size: int) -> torch.Tensor:
        """K: [B, V, 3, 3] (network resolution); world_to_cam: [B, V, 4, 4] -> [B, V, grid*grid, C]."""
        centres = (torch.arange(grid, device=K.device, dtype=torch.float32) + 0.5) * patch_size - 0.5
        v, u = torch.meshgrid(centres, centres, indexing="ij")
        rays = pixel_rays_world(K.float(), world_to_cam.float(), u.reshape(-1), v.reshape(-1))  # [B, V, N, 3]
        origin = camera_centres(world_to_cam.float())[..., None, :].expand_as(rays)
        feats = torch.cat([rays, origin], dim=-1)
        return self.mlp(feats.to(self.mlp[0].weight.dtype))


class TimeTokens(nn.Module):
    """Learnable, view-shared time token per relative frame id: ids [B, F] -> [B, F, C].

    token = base + table[id]; ``base`` takes VGGT's camera token when initialised from VGGT.
    """

    def __init__(self, dim: int, max_frames: int) -> None:
        super().__init__()
        self.max_frames = max_frames
        self.base = nn.Parameter(torch.zeros(1, dim))
        self.table = nn.Embedding(max_frames, dim)
        nn.init.normal_(self.base, std=1e-6)
        nn.init.normal_(self.table.weight, std=0.02)

    def forward(self, frame_ids: torch.Tensor) -> torch.Tensor:
        ids = frame_ids.long()
        if ids.numel() and ids.device.type != "meta" and (int(ids.min()) < 0 or int(ids.max()) >= self.max_frames):
            raise ValueError(f"relative frame ids must lie in [0, {self.max_frames}), got "
                             f"[{int(ids.min())}, {int(ids.max())}] (raise HOSTConfig.max_frames)")
        return self.base + self.table(ids)


__all__ = ["ConvPatchEmbed", "CameraRayEmbedding", "TimeTokens"]
