"""Render a small synthetic scene and save colour/depth/normals/alpha/labels panels.

Usage: python -m models.hopg.render.figure docs/render_example.png
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import cv2
import numpy as np
import torch

from . import render
from .scenes import look_at, sphere_scene


def example_scene(size: int = 160) -> tuple:
    """A splat sphere (object) resting on a tilted splat floor, seen from above-front."""
    obj = sphere_scene(6000, 1, size, size, radius=0.12, dtype=torch.float64)
    obj_labels = torch.full_like(obj.labels, 3)
    # Floor: a grid of flat splats in the plane y = 0.12 (below the sphere; y is down-ish).
    g = torch.linspace(-0.35, 0.35, 24, dtype=torch.float64)
    gx, gz = torch.meshgrid(g, g, indexing="ij")
    floor = torch.stack([gx.reshape(-1), torch.full_like(gx.reshape(-1), 0.125), gz.reshape(-1)], -1)
    nf = floor.shape[0]
    a = math.pi / 4  # rotate +z onto +-y: normal vertical
    floor_q = torch.tensor([[math.cos(a), math.sin(a), 0.0, 0.0]], dtype=torch.float64).expand(nf, 4)
    checker = ((torch.arange(24)[:, None] + torch.arange(24)[None, :]) % 2).reshape(-1).double()
    floor_c = torch.stack([0.35 + 0.4 * checker, 0.35 + 0.4 * checker, 0.4 + 0.3 * checker], -1)
    means = torch.cat([obj.means, floor])
    quats = torch.cat([obj.quats, floor_q])
    scales = torch.cat([1.6 * obj.scales, torch.full((nf, 2), 0.018, dtype=torch.float64)])
    opac = torch.cat([obj.opacities.clamp(min=0.9), torch.full((nf,), 0.95, dtype=torch.float64)])
    colors = torch.cat([obj.colors, floor_c])
    labels = torch.cat([obj_labels, torch.zeros(nf, dtype=torch.int64)])
    eye = torch.tensor([0.25, -0.3, -0.5], dtype=torch.float64)
    w2c = look_at(eye, torch.tensor([0.0, 0.03, 0.0], dtype=torch.float64), up=torch.tensor([0.0, -1.0, 0.0], dtype=torch.float64))
    f = 1.3 * size
    K = torch.tensor([[f, 0, (size - 1) / 2], [0, f, (size - 1) / 2], [0, 0, 1]], dtype=torch.float64)
    return means, quats, scales, opac, colors, labels, w2c[None], K[None], size, size


def panels(out) -> np.ndarray:
    """Colour | depth | normals | alpha | labels as one uint8 BGR image."""
    alpha = out.alpha[0].detach().numpy()
    color = out.color[0].detach().numpy().clip(0, 1)
    depth = out.depth[0].detach().numpy()
    hit = alpha > 0.5
    lo, hi = (depth[hit].min(), depth[hit].max()) if hit.any() else (0.0, 1.0)
    dn = np.where(hit, (depth - lo) / max(hi - lo, 1e-9), 0.0)
    depth_img = cv2.applyColorMap((255 * (1 - dn)).astype(np.uint8), cv2.COLORMAP_VIRIDIS)
    depth_img[~hit] = 0
    normals = out.normals[0].detach().numpy() / np.maximum(alpha[..., None], 1e-6)
    normal_img = ((normals * np.array([1, -1, -1]) + 1) / 2 * alpha[..., None]).clip(0, 1)
    palette = np.array([[0.5, 0.5, 0.5], [0.2, 0.4, 1.0], [1.0, 0.4, 0.2], [0.2, 0.9, 0.3]])
    label_img = (out.label_alpha[0].detach().numpy() @ palette).clip(0, 1)
    tiles = [
        (color[..., ::-1] * 255).astype(np.uint8),
        depth_img,
        (normal_img[..., ::-1] * 255).astype(np.uint8),
        cv2.cvtColor((alpha * 255).astype(np.uint8), cv2.COLOR_GRAY2BGR),
        (label_img[..., ::-1] * 255).astype(np.uint8),
    ]
    names = ["colour", "depth", "normals", "alpha", "labels"]
    for img, name in zip(tiles, names):
        cv2.putText(img, name, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    return np.concatenate(tiles, axis=1)


def main(path: str) -> None:
    out = render(*example_scene(), background=torch.tensor([0.08, 0.08, 0.1], dtype=torch.float64), backend="tile")
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(path, panels(out))


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "docs/render_example.png")
