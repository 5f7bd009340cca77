"""DPT decoders (Ranftl et al.) over four aggregator taps, laid out as VGGT's ``DPTHead``.

Module names (norm, projects.i, resize_layers.i, scratch.layerK_rn, scratch.refinenetK.*,
scratch.output_conv1, scratch.output_conv2.{0,2}) match VGGT so its depth and point heads load.
"""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

from ..config import HOSTConfig

Activation = Literal["exp", "inv_log", "linear"]


class ResidualConvUnit(nn.Module):
    """relu -> conv3x3 -> relu -> conv3x3, plus the skip; [S, C, h, w] -> same.

    The skip adds relu(x), not x: VGGT's unit applies an in-place ReLU to its input before the
    addition, and its pretrained weights were trained with that.
    """

    def __init__(self, features: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, 3, padding=1)
        self.conv2 = nn.Conv2d(features, features, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        a = F.relu(x)
        return self.conv2(F.relu(self.conv1(a))) + a


class FusionBlock(nn.Module):
    """(coarse + RCU(skip)) -> RCU -> bilinear upsample -> 1x1 conv."""

    def __init__(self, features: int, has_residual: bool = True) -> None:
        super().__init__()
        self.out_conv = nn.Conv2d(features, features, 1)
        if has_residual:
            self.resConfUnit1 = ResidualConvUnit(features)
        self.has_residual = has_residual
        self.resConfUnit2 = ResidualConvUnit(features)

    def forward(self, x: torch.Tensor, skip: torch.Tensor | None = None,
                size: tuple[int, int] | None = None) -> torch.Tensor:
        if skip is not None and self.has_residual:
            x = x + self.resConfUnit1(skip)
        x = self.resConfUnit2(x)
        size = size or (x.shape[-2] * 2, x.shape[-1] * 2)
        x = F.interpolate(x, size=size, mode="bilinear", align_corners=True)
        return self.out_conv(x)


def uv_sincos_embedding(h: int, w: int, channels: int, aspect: float, device: torch.device,
                        dtype: torch.dtype, omega0: float = 100.0) -> torch.Tensor:
    """Sin-cos code of normalised view-plane uv (diagonal = 1): [channels, h, w].

    Half the channels encode u, half v; each half is [sin, cos] over frequencies omega0^(-k/(D/2)).
    """
    span_x = aspect / (1 + aspect**2) ** 0.5
    span_y = 1 / (1 + aspect**2) ** 0.5
    u = torch.linspace(-span_x * (w - 1) / w, span_x * (w - 1) / w, w, device=device, dtype=torch.float64)
    v = torch.linspace(-span_y * (h - 1) / h, span_y * (h - 1) / h, h, device=device, dtype=torch.float64)
    vv, uu = torch.meshgrid(v, u, indexing="ij")

    def code(p: torch.Tensor, dim: int) -> torch.Tensor:
        omega = 1.0 / omega0 ** (torch.arange(dim // 2, device=device, dtype=torch.float64) / (dim / 2.0))
        ang = p.reshape(-1, 1) * omega
        return torch.cat([ang.sin(), ang.cos()], dim=-1)

    emb = torch.cat([code(uu, channels // 2), code(vv, channels // 2)], dim=-1)  # [h*w, C]
    return emb.reshape(h, w, channels).permute(2, 0, 1).to(dtype)


CONF_LOGIT_MAX = 5.0
"""Confidences are 1 + exp(min(logit, this)) <= 150. The confidence loss pays -alpha log c, so a
pixel fitted exactly (which an image skip makes possible) drives c to infinity: the loss turns NaN,
and a huge c multiplies the error's gradient until the trunk diverges. At the optimum
c = alpha / error, so 150 stands for ~1 mm of depth error at alpha 0.2; the labels are not finer."""


def confidence(logit: torch.Tensor) -> torch.Tensor:
    """VGGT's "expp1" confidence, bounded (see CONF_LOGIT_MAX)."""
    return 1.0 + torch.exp(logit.clamp(max=CONF_LOGIT_MAX))


def activate(x: torch.Tensor, kind: Activation) -> torch.Tensor:
    if kind == "exp":
        return torch.exp(x)
    if kind == "inv_log":  # signed expm1: metric points with a log-like output range
        return torch.sign(x) * torch.expm1(x.abs())
    return x


class ImageSkip(nn.Module):
    """Full-resolution features of the input image, added to the DPT decoder's last map.

    The decoder sees the image only through patch tokens, so a boundary inside a patch (a finger
    2-3 px wide, the object's outline) is guessed from its 8x8 or 12x12 block. Two small
    convolutions on the normalised image give the output layers pixel-exact edges, as a U-Net's
    shallowest skip does. Zero-initialised output: at the start the head is the plain DPT.
    """

    def __init__(self, channels: int, out_channels: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(3, channels, 3, padding=1)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=2, dilation=2)
        self.proj = nn.Conv2d(channels, out_channels, 1)
        nn.init.zeros_(self.proj.weight)
        nn.init.zeros_(self.proj.bias)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.proj(F.relu(self.conv2(F.relu(self.conv1(image)))))


class DPTHead(nn.Module):
    """Taps [B, F, V, P, 2C] x4 -> maps [B, F, V, out, H, W] (value channels, then conf if any).

    ``activation`` applies to the value channels; with ``confidence`` the last channel becomes
    1 + exp(.) (VGGT's "expp1", bounded: :func:`confidence`), so confidences are > 1. ``image_skip`` > 0 adds
    :class:`ImageSkip` features of that many channels (then ``forward`` needs the images).
    """

    def __init__(self, dim_in: int, out_dim: int, patch_size: int, features: int = 256,
                 out_channels: tuple[int, int, int, int] = (256, 512, 1024, 1024),
                 activation: Activation = "linear", confidence: bool = True, chunk_images: int = 8,
                 image_skip: int = 0) -> None:
        super().__init__()
        self.image_skip = ImageSkip(image_skip, features // 2) if image_skip > 0 else None
        self.patch_size = patch_size
        self.activation = activation
        self.confidence = confidence
        self.chunk_images = max(1, chunk_images)
        self.norm = nn.LayerNorm(dim_in)
        self.projects = nn.ModuleList(nn.Conv2d(dim_in, oc, 1) for oc in out_channels)
        self.resize_layers = nn.ModuleList([
            nn.ConvTranspose2d(out_channels[0], out_channels[0], 4, stride=4),
            nn.ConvTranspose2d(out_channels[1], out_channels[1], 2, stride=2),
            nn.Identity(),
            nn.Conv2d(out_channels[3], out_channels[3], 3, stride=2, padding=1),
        ])
        self.scratch = nn.Module()
        for i, oc in enumerate(out_channels, start=1):
            setattr(self.scratch, f"layer{i}_rn", nn.Conv2d(oc, features, 3, padding=1, bias=False))
        self.scratch.refinenet1 = FusionBlock(features)
        self.scratch.refinenet2 = FusionBlock(features)
        self.scratch.refinenet3 = FusionBlock(features)
        self.scratch.refinenet4 = FusionBlock(features, has_residual=False)
        self.scratch.output_conv1 = nn.Conv2d(features, features // 2, 3, padding=1)
        self.scratch.output_conv2 = nn.Sequential(
            nn.Conv2d(features // 2, 32, 3, padding=1), nn.ReLU(), nn.Conv2d(32, out_dim, 1))

    def _decode(self, taps: list[torch.Tensor], specials: int, grid: tuple[int, int],
                images: torch.Tensor | None = None) -> torch.Tensor:
        """taps: 4 x [S, P, 2C] (images [S, 3, H, W] with an image skip) -> raw maps [S, out, H, W]."""
        gh, gw = grid
        H, W = gh * self.patch_size, gw * self.patch_size
        feats = []
        for i, t in enumerate(taps):
            x = self.norm(t[:, specials:])
            x = x.transpose(1, 2).reshape(x.shape[0], x.shape[-1], gh, gw)
            x = self.projects[i](x)
            x = x + 0.1 * uv_sincos_embedding(gh, gw, x.shape[1], W / H, x.device, x.dtype)
            feats.append(self.resize_layers[i](x))
        s = self.scratch
        l1, l2, l3, l4 = (getattr(s, f"layer{i}_rn")(f) for i, f in enumerate(feats, start=1))
        out = s.refinenet4(l4, size=l3.shape[-2:])
        out = s.refinenet3(out, l3, size=l2.shape[-2:])
        out = s.refinenet2(out, l2, size=l1.shape[-2:])
        out = s.refinenet1(out, l1)
        out = s.output_conv1(out)
        out = F.interpolate(out, size=(H, W), mode="bilinear", align_corners=True)
        out = out + 0.1 * uv_sincos_embedding(H, W, out.shape[1], W / H, out.device, out.dtype)
        if self.image_skip is not None:
            if images is None:
                raise ValueError("this DPT head has an image skip: pass the network's input images")
            out = out + self.image_skip(images.to(out.dtype))
        return s.output_conv2(out)

    def forward(self, taps: list[torch.Tensor], specials: int, grid: tuple[int, int],
                images: torch.Tensor | None = None) -> torch.Tensor:
        """images: [B, F, V, 3, H, W] normalised network inputs (used by an image skip only)."""
        B, F_, V = taps[0].shape[:3]
        flat = [t.flatten(0, 2) for t in taps]
        S = flat[0].shape[0]
        img = images.flatten(0, 2) if images is not None and self.image_skip is not None else None
        raw = torch.cat([self._decode([t[i:i + self.chunk_images] for t in flat], specials, grid,
                                      None if img is None else img[i:i + self.chunk_images])
                         for i in range(0, S, self.chunk_images)], dim=0)
        if self.confidence:
            raw = torch.cat([activate(raw[:, :-1], self.activation), confidence(raw[:, -1:])], dim=1)
        else:
            raw = activate(raw, self.activation)
        return raw.reshape(B, F_, V, *raw.shape[1:])


class DenseHeads(nn.Module):
    """depth (+conf), world point map (+conf) and segmentation logits from the DPT taps.

    Separate decoders per output as in VGGT (so its depth and point heads load), or, with
    ``dpt_shared``, one decoder whose last layer emits all ten channels: a third of the
    convolution cost, which is what makes the tiny preset trainable on a CPU.
    """

    def __init__(self, cfg: HOSTConfig) -> None:
        super().__init__()
        kw = dict(dim_in=2 * cfg.width, patch_size=cfg.patch_size, features=cfg.dpt_features,
                  out_channels=cfg.dpt_out_channels, chunk_images=cfg.dpt_chunk_images, image_skip=cfg.dpt_image_skip)
        self.shared = cfg.dpt_shared
        if self.shared:
            self.dense_head = DPTHead(out_dim=6 + cfg.seg_classes, activation="linear", confidence=False, **kw)
        else:
            self.depth_head = DPTHead(out_dim=2, activation="exp", **kw)
            self.point_head = DPTHead(out_dim=4, activation="inv_log", **kw)
            self.seg_head = DPTHead(out_dim=cfg.seg_classes, activation="linear", confidence=False, **kw)

    def forward(self, taps: list[torch.Tensor], specials: int, grid: tuple[int, int],
                images: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Returns depth, depth_conf [B, F, V, H, W]; points [B, F, V, H, W, 3]; points_conf;
        seg_logits [B, F, V, classes, H, W]. images: the normalised inputs (for an image skip)."""
        if self.shared:
            raw = self.dense_head(taps, specials, grid, images)
            d = torch.cat([activate(raw[:, :, :, 0:1], "exp"), confidence(raw[:, :, :, 1:2])], dim=3)
            p = torch.cat([activate(raw[:, :, :, 2:5], "inv_log"), confidence(raw[:, :, :, 5:6])], dim=3)
            seg = raw[:, :, :, 6:]
        else:
            d = self.depth_head(taps, specials, grid, images)
            p = self.point_head(taps, specials, grid, images)
            seg = self.seg_head(taps, specials, grid, images)
        return {
            "depth": d[:, :, :, 0], "depth_conf": d[:, :, :, 1],
            "points": p[:, :, :, :3].movedim(3, -1), "points_conf": p[:, :, :, 3],
            "seg_logits": seg,
        }


__all__ = ["DPTHead", "ImageSkip", "DenseHeads", "FusionBlock", "ResidualConvUnit", "uv_sincos_embedding", "activate"]
