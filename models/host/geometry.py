"""Camera geometry shared by the embeddings and the losses (OpenCV cameras, metres).

world_to_cam: [..., 4, 4] (R|t), K: [..., 3, 3] pixels; pixel centres at integer coordinates.
"""

from __future__ import annotations

import torch


def scale_intrinsics(K: torch.Tensor, sx: float, sy: float) -> torch.Tensor:
    """K for an image resized by (sx, sy): [..., 3, 3] -> [..., 3, 3].

    Pixel centres map as (u + 0.5) * s - 0.5, so the principal point moves with that rule.
    """
    K = K.clone()
    K[..., 0, 0] *= sx
    K[..., 0, 1] *= sx
    K[..., 1, 1] *= sy
    K[..., 0, 2] = (K[..., 0, 2] + 0.5) * sx - 0.5
    K[..., 1, 2] = (K[..., 1, 2] + 0.5) * sy - 0.5
    return K


def camera_centres(world_to_cam: torch.Tensor) -> torch.Tensor:
    """Camera centres in world: [..., 4, 4] -> [..., 3] (c = -R^T t)."""
    R, t = world_to_cam[..., :3, :3], world_to_cam[..., :3, 3]
    return -(R.transpose(-1, -2) @ t[..., None])[..., 0]


def pixel_rays_world(K: torch.Tensor, world_to_cam: torch.Tensor, u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Unit ray directions in world through pixels (u, v).

    K: [..., 3, 3]; world_to_cam: [..., 4, 4]; u, v: [N] pixel coordinates.
    Returns [..., N, 3].
    """
    pix = torch.stack([u, v, torch.ones_like(u)], dim=-1).to(K.dtype)  # [N, 3]
    d_cam = pix @ torch.linalg.inv(K).transpose(-1, -2)  # K^-1 [u v 1] per pixel: [..., N, 3]
    R = world_to_cam[..., :3, :3]
    d_world = d_cam @ R  # R^T d for row vectors
    return d_world / d_world.norm(dim=-1, keepdim=True)


def depth_to_world_points(depth: torch.Tensor, K: torch.Tensor, world_to_cam: torch.Tensor) -> torch.Tensor:
    """Unproject z-depth maps to world points.

    depth: [..., H, W] metres (0 = no depth); K: [..., 3, 3]; world_to_cam: [..., 4, 4] (same
    leading dims as depth, or broadcastable). Returns [..., H, W, 3]; pixels without depth give
    the camera centre (mask them with depth > 0).
    """
    H, W = depth.shape[-2:]
    v, u = torch.meshgrid(torch.arange(H, dtype=depth.dtype, device=depth.device),
                          torch.arange(W, dtype=depth.dtype, device=depth.device), indexing="ij")
    pix = torch.stack([u, v, torch.ones_like(u)], dim=-1)  # [H, W, 3]
    Kinv = torch.linalg.inv(K.to(depth.dtype))
    cam = torch.einsum("...ij,hwj->...hwi", Kinv, pix) * depth[..., None]  # z-depth: K^-1 [u v 1] * z
    R = world_to_cam[..., :3, :3].to(depth.dtype)
    t = world_to_cam[..., :3, 3].to(depth.dtype)
    return torch.einsum("...ji,...hwj->...hwi", R, cam - t[..., None, None, :])


__all__ = ["scale_intrinsics", "camera_centres", "pixel_rays_world", "depth_to_world_points"]


def class_centroids(points: torch.Tensor, seg_logits: torch.Tensor, prior_pixels: float = 1.0) -> torch.Tensor:
    """Per-frame centroid of each class in a predicted world point map (no gradient).

    points: [B, F, V, H, W, 3]; seg_logits: [B, F, V, C, H, W]. Each pixel counts with its class
    probability, pooled over all views of the frame; ``prior_pixels`` of the frame's mean point
    keep the centroid defined for a class nobody sees. Returns [B, F, C, 3].
    """
    with torch.no_grad():
        dtype = torch.promote_types(points.dtype, torch.float32)  # bf16 -> fp32, fp64 stays
        p = seg_logits.to(dtype).softmax(dim=3)
        pts = points.to(dtype)
        weighted = torch.einsum("bfvchw,bfvhwk->bfck", p, pts)
        mass = p.sum(dim=(2, 4, 5))
        scene = pts.mean(dim=(2, 3, 4))
        return (weighted + prior_pixels * scene[:, :, None]) / (mass + prior_pixels)[..., None]
