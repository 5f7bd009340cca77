"""HOST: images of F frames x V views + cameras + relative frame ids -> dense maps and kinematics."""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch
import torch.nn.functional as F
from torch import nn

from .aggregator import Aggregator
from .config import HOSTConfig
from .geometry import class_centroids, scale_intrinsics
from .heads import DenseHeads, PoseHeads
from .rotations import matrix_to_axis_angle, rotation_6d_to_matrix

_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)
HAND_ORDER = ("left", "right")


@dataclass
class HOSTOutput:
    """Predictions for one batch of chunks; H, W are the network resolution (``image_size``).

    Hands are ordered [left, right] on their axis; object rotations are relative to the chunk's
    first frame in the world frame (dR_{0->f} = R_f R_0^T, tasks/tracking_types.py's window
    convention), object translations absolute in world (metres).
    """

    depth: torch.Tensor  # [B, F, V, H, W] metres along camera z
    depth_conf: torch.Tensor  # [B, F, V, H, W] > 1
    points: torch.Tensor  # [B, F, V, H, W, 3] world
    points_conf: torch.Tensor  # [B, F, V, H, W] > 1
    seg_logits: torch.Tensor  # [B, F, V, 4, H, W]
    hand_betas: torch.Tensor  # [B, F, 2, 10]
    hand_rot6d: torch.Tensor  # [B, F, 2, 6] global orientation
    hand_trans: torch.Tensor  # [B, F, 2, 3]
    hand_local_pose: torch.Tensor  # [B, F, 2, 15, 3] axis-angle, MANO joint order 1..15
    hand_view_weights: torch.Tensor  # [B, F, 2, V] softmax over views
    object_trans: torch.Tensor  # [B, F, 3]
    object_rot6d: torch.Tensor  # [B, F, 6]
    object_view_weights: torch.Tensor  # [B, F, V]
    intrinsics: torch.Tensor  # [B, V, 3, 3] K at network resolution

    def seg_probs(self) -> torch.Tensor:
        """[B, F, V, 4, H, W] class probabilities."""
        return self.seg_logits.softmax(dim=3)

    def hand_rotation(self) -> torch.Tensor:
        """[B, F, 2, 3, 3] global hand orientation."""
        return rotation_6d_to_matrix(self.hand_rot6d)

    def hand_pose(self) -> torch.Tensor:
        """[B, F, 2, 16, 3] MANO-layout axis-angle pose (global orientation first)."""
        glob = matrix_to_axis_angle(self.hand_rotation())[..., None, :]
        return torch.cat([glob, self.hand_local_pose], dim=-2)

    def object_relative_rotation(self) -> torch.Tensor:
        """[B, F, 3, 3] dR_{0->f}."""
        return rotation_6d_to_matrix(self.object_rot6d)

    def to_dict(self) -> dict[str, torch.Tensor]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


class HOST(nn.Module):
    """Hand-Object Spatiotemporal Transformer (paper section 3.1)."""

    def __init__(self, config: HOSTConfig) -> None:
        super().__init__()
        self.config = config
        self.aggregator = Aggregator(config)
        self.dense_heads = DenseHeads(config)
        self.pose_heads = PoseHeads(config)
        self.register_buffer("image_mean", torch.tensor(_IMAGENET_MEAN).view(3, 1, 1), persistent=False)
        self.register_buffer("image_std", torch.tensor(_IMAGENET_STD).view(3, 1, 1), persistent=False)

    def prepare_inputs(self, images: torch.Tensor, K: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Images to float in [0, 1], resized to ``image_size`` (K scaled alike), then normalised.

        images: [B, F, V, 3, H, W] uint8 or float in [0, 1]; K: [B, V, 3, 3] for that H, W.
        Returns (images [B, F, V, 3, S, S] normalised, K [B, V, 3, 3] at S x S).
        """
        B, F_, V, _, H, W = images.shape
        x = images.float() / 255.0 if images.dtype == torch.uint8 else images.to(self.image_mean.dtype)
        S = self.config.image_size
        K = K.to(torch.float32)
        if (H, W) != (S, S):
            x = F.interpolate(x.flatten(0, 2), size=(S, S), mode="bilinear", align_corners=False, antialias=True)
            x = x.reshape(B, F_, V, 3, S, S)
            K = scale_intrinsics(K, S / W, S / H)
        return (x - self.image_mean) / self.image_std, K

    @staticmethod
    def _check(images: torch.Tensor, K: torch.Tensor, world_to_cam: torch.Tensor, frame_ids: torch.Tensor) -> None:
        if images.ndim != 6 or images.shape[3] != 3:
            raise ValueError(f"images must be [B, F, V, 3, H, W], got {tuple(images.shape)}")
        B, F_, V = images.shape[:3]
        if tuple(K.shape) != (B, V, 3, 3):
            raise ValueError(f"K must be [B={B}, V={V}, 3, 3], got {tuple(K.shape)}")
        if tuple(world_to_cam.shape) != (B, V, 4, 4):
            raise ValueError(f"world_to_cam must be [B={B}, V={V}, 4, 4], got {tuple(world_to_cam.shape)}")
        if tuple(frame_ids.shape) != (B, F_):
            raise ValueError(f"frame_ids must be [B={B}, F={F_}], got {tuple(frame_ids.shape)}")

    def forward(self, images: torch.Tensor, K: torch.Tensor, world_to_cam: torch.Tensor,
                frame_ids: torch.Tensor | None = None) -> HOSTOutput:
        """images [B, F, V, 3, H, W] (uint8, or float in [0, 1]); K [B, V, 3, 3] pixels for H x W;
        world_to_cam [B, V, 4, 4]; frame_ids [B, F] relative frame ids (default 0..F-1).
        V and F may change from call to call."""
        B, F_ = images.shape[:2]
        if frame_ids is None:
            frame_ids = torch.arange(F_, device=images.device).expand(B, F_)
        self._check(images, K, world_to_cam, frame_ids)
        x, K_net = self.prepare_inputs(images, K)
        agg = self.aggregator(x, K_net, world_to_cam.to(torch.float32), frame_ids)
        grid = (self.config.grid, self.config.grid)
        dense = self.dense_heads(agg.taps, agg.specials, grid, x)
        pose = self.pose_heads(agg.last[:, :, :, 0])  # final time tokens [B, F, V, 2C]
        if self.config.translation_anchor == "points":
            anchors = class_centroids(dense["points"], dense["seg_logits"])  # [B, F, classes, 3]
            for side, cls in zip(HAND_ORDER, (1, 2)):
                pose[side]["trans"] = pose[side]["trans"] + anchors[:, :, cls].to(pose[side]["trans"].dtype)
            pose["object"]["trans"] = pose["object"]["trans"] + anchors[:, :, 3].to(pose["object"]["trans"].dtype)
        hands = [pose[side] for side in HAND_ORDER]
        stack = lambda key: torch.stack([h[key] for h in hands], dim=2)  # noqa: E731
        return HOSTOutput(
            **dense,
            hand_betas=stack("betas"), hand_rot6d=stack("rot6d"), hand_trans=stack("trans"),
            hand_local_pose=stack("local_pose"), hand_view_weights=stack("view_weights"),
            object_trans=pose["object"]["trans"], object_rot6d=pose["object"]["rot6d"],
            object_view_weights=pose["object"]["view_weights"], intrinsics=K_net,
        )


def count_parameters(model: nn.Module, trainable_only: bool = False) -> int:
    return sum(p.numel() for p in model.parameters() if p.requires_grad or not trainable_only)


__all__ = ["HOST", "HOSTOutput", "HAND_ORDER", "count_parameters"]
