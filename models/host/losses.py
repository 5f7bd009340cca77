"""HOST training losses (supplementary "Loss Formulation").

L_total = l_depth L_depth + l_point L_point + l_mask L_mask + l_obj L_obj + l_hand L_hand with
weights (0.5, 0.5, 1, 1, 1); inside L_obj and L_hand l_trans = l_vert = 5, all others 1.

* Dense (VGGT style), per valid pixel with error e = ||pred - gt||_2 over channels and
  confidence c > 1:  L = mean(gamma e c - alpha log c) + mean(e) + L_grad, gamma = 1, alpha = 0.2;
  L_grad averages over ``grad_scales`` scales (stride 2^s) the sum of |Delta_x (pred - gt)|_1 and
  |Delta_y (pred - gt)|_1 over neighbour pairs that are both valid, divided by the valid pixels.
  Depth 0 means no depth; points are valid where depth is (or where ``points_valid`` says).
* Mask: class-weighted 4-class cross-entropy plus soft Dice of the three foreground classes
  (255 = unlabelled, ignored).
* Rotations: geodesic arccos((tr(R_pred R_gt^T) - 1) / 2); translations, shapes and vertices:
  Euclidean norms ||.||_2 (per vector, per vertex), averaged.
* Object: translation absolute in world; rotation relative to the chunk's first frame in the
  world frame, dR_gt = R_f R_0^T from ``object_to_world`` (what cameras observe of an object
  without a template; tasks/tracking_types.py's window convention).
* Hands: only where ``hand_present`` is true; vertices through :class:`models.hand.HandModel`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from models.hand import HandModel, hand_model

from .geometry import depth_to_world_points
from .network import HAND_ORDER, HOSTOutput
from .rotations import axis_angle_to_matrix, geodesic_distance, rotation_6d_to_matrix


@dataclass(frozen=True)
class LossWeights:
    """Loss weights lambda and the confidence-loss constants."""

    depth: float = 0.5
    point: float = 0.5
    mask: float = 1.0
    mask_class_weights: tuple[float, ...] = (1.0, 2.0, 2.0, 5.0)
    """Cross-entropy weight per class (bg, left, right, object): the object covers 1-5 % of the
    pixels, and with equal weights a small model never predicts it (shipped tiny model: IoU 0)."""
    mask_dice: float = 1.0
    """Weight of the soft Dice loss of the foreground classes (left, right, object), added to the
    cross-entropy: Dice scores each class by its overlap whatever its pixel share, so a class of
    2 % of the pixels weighs as much as the background."""
    obj: float = 1.0
    hand: float = 1.0
    trans: float = 5.0
    rot: float = 1.0
    joint: float = 1.0
    shape: float = 1.0
    vert: float = 5.0
    conf_gamma: float = 1.0
    conf_alpha: float = 0.2
    grad_scales: int = 4


@dataclass
class HOSTTargets:
    """Ground truth for one batch; any field may be None (its loss term is then skipped).

    Dense targets are at the network resolution H, W of the predictions.
    """

    depth: torch.Tensor | None = None  # [B, F, V, H, W] metres, 0 = no depth
    points: torch.Tensor | None = None  # [B, F, V, H, W, 3] world; None = unproject depth (needs world_to_cam)
    points_valid: torch.Tensor | None = None  # [B, F, V, H, W] bool; None = depth > 0
    world_to_cam: torch.Tensor | None = None  # [B, V, 4, 4], to unproject depth into points
    masks: torch.Tensor | None = None  # [B, F, V, H, W] int classes (0 bg, 1 left, 2 right, 3 object)
    object_to_world: torch.Tensor | None = None  # [B, F, 4, 4]
    hand_betas: torch.Tensor | None = None  # [B, 2, 10] or [B, F, 2, 10]
    hand_pose: torch.Tensor | None = None  # [B, F, 2, 16, 3] axis-angle
    hand_trans: torch.Tensor | None = None  # [B, F, 2, 3]
    hand_present: torch.Tensor | None = None  # [B, F, 2] bool; None = both hands in every frame


@dataclass
class LossOutput:
    """total: the weighted scalar to minimise; terms: every unweighted component (scalars)."""

    total: torch.Tensor
    terms: dict[str, torch.Tensor] = field(default_factory=dict)


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of x over mask (same shape); 0 (still in the graph) when the mask is empty."""
    m = mask.to(x.dtype)
    return (x * m).sum() / m.sum().clamp_min(1.0)


def soft_dice_loss(logits: torch.Tensor, labels: torch.Tensor, classes: tuple[int, ...] = (1, 2, 3),
                   ignore_index: int = 255, smooth: float = 1.0) -> torch.Tensor:
    """Mean over ``classes`` of 1 - soft Dice, pixels pooled over the batch.

    logits: [N, C, H, W]; labels: [N, H, W] int (``ignore_index`` pixels left out). A class absent
    from the batch still counts (its Dice is smooth / (sum of its probabilities + smooth)), which
    penalises predicting it where it is not.
    """
    valid = (labels != ignore_index).to(logits.dtype)[:, None]
    probs = logits.softmax(dim=1) * valid
    onehot = F.one_hot(labels.clamp(0, logits.shape[1] - 1).long(), logits.shape[1]).permute(0, 3, 1, 2)
    onehot = onehot.to(logits.dtype) * valid
    idx = list(classes)
    inter = (probs[:, idx] * onehot[:, idx]).sum(dim=(0, 2, 3))
    total = probs[:, idx].sum(dim=(0, 2, 3)) + onehot[:, idx].sum(dim=(0, 2, 3))
    return (1.0 - (2.0 * inter + smooth) / (total + smooth)).mean()


def gradient_loss(pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor, scales: int = 4) -> torch.Tensor:
    """Multi-scale gradient matching. pred, gt: [N, H, W, C]; valid: [N, H, W] bool -> scalar."""
    total = pred.new_zeros(())
    for s in range(scales):
        step = 2**s
        d = (pred - gt)[:, ::step, ::step]
        m = valid[:, ::step, ::step].to(pred.dtype)
        d = d * m[..., None]
        mx = m[:, :, 1:] * m[:, :, :-1]
        my = m[:, 1:] * m[:, :-1]
        gx = (d[:, :, 1:] - d[:, :, :-1]).abs().sum(-1) * mx
        gy = (d[:, 1:] - d[:, :-1]).abs().sum(-1) * my
        total = total + (gx.sum() + gy.sum()) / m.sum().clamp_min(1.0)
    return total / scales


def confidence_regression_loss(pred: torch.Tensor, gt: torch.Tensor, conf: torch.Tensor, valid: torch.Tensor,
                               gamma: float = 1.0, alpha: float = 0.2, grad_scales: int = 4) -> dict[str, torch.Tensor]:
    """VGGT's dense loss. pred, gt: [..., H, W, C]; conf, valid: [..., H, W].

    Returns conf (gamma e c - alpha log c), reg (e) and grad terms, each a scalar mean.
    """
    H, W, C = pred.shape[-3:]
    pred, gt = pred.reshape(-1, H, W, C), gt.reshape(-1, H, W, C)
    conf, valid = conf.reshape(-1, H, W), valid.reshape(-1, H, W).bool()
    # Invalid pixels may hold anything (NaN included): zero them before any arithmetic.
    gt = torch.where(valid[..., None], gt, torch.zeros_like(gt))
    err = (pred - gt).norm(dim=-1)
    return {
        "conf": masked_mean(gamma * err * conf - alpha * torch.log(conf), valid),
        "reg": masked_mean(err, valid),
        "grad": gradient_loss(pred, gt, valid, grad_scales),
    }


def _check_dense(name: str, target: torch.Tensor, pred_shape: torch.Size) -> None:
    if tuple(target.shape[:5]) != tuple(pred_shape[:5]):
        raise ValueError(f"targets.{name} has shape {tuple(target.shape)}; predictions are "
                         f"{tuple(pred_shape[:5])} (resize targets to the network resolution)")


def hand_vertices_from_prediction(hand: HandModel, betas: torch.Tensor, rot6d: torch.Tensor,
                                  local_pose: torch.Tensor, trans: torch.Tensor) -> torch.Tensor:
    """Mesh of predicted parameters: betas [N, 10], rot6d [N, 6], local_pose [N, 15, 3], trans [N, 3] -> [N, V, 3].

    MANO's global orientation turns the hand about its (shaped) wrist joint, so posing with a zero
    global rotation and turning the result about the wrist equals posing with the full rotation,
    without converting the 6D output back to axis-angle (singular at pi).
    """
    zero = torch.zeros_like(local_pose[:, :1])
    out = hand(betas, torch.cat([zero, local_pose], dim=1), torch.zeros_like(trans))
    wrist = out.joints[:, :1]  # [N, 1, 3]
    R = rotation_6d_to_matrix(rot6d)
    return (out.vertices - wrist) @ R.transpose(-1, -2) + wrist + trans[:, None]


class HOSTLoss(nn.Module):
    """Multi-task HOST loss; ``forward(output, targets) -> LossOutput``."""

    def __init__(self, weights: LossWeights = LossWeights(), hands: dict[str, HandModel] | None = None) -> None:
        super().__init__()
        self.weights = weights
        hands = hands or {side: hand_model(side) for side in HAND_ORDER}
        self.hands = nn.ModuleDict({side: hands[side] for side in HAND_ORDER})

    # ---- dense -----------------------------------------------------------------------------
    def _dense(self, out: HOSTOutput, t: HOSTTargets, terms: dict[str, torch.Tensor]) -> list[torch.Tensor]:
        w = self.weights
        kw = dict(gamma=w.conf_gamma, alpha=w.conf_alpha, grad_scales=w.grad_scales)
        weighted = []
        if t.depth is not None:
            _check_dense("depth", t.depth, out.depth.shape)
            parts = confidence_regression_loss(out.depth[..., None], t.depth[..., None].to(out.depth.dtype),
                                               out.depth_conf, t.depth > 0, **kw)
            terms.update({f"depth_{k}": v for k, v in parts.items()})
            terms["depth"] = sum(parts.values())
            weighted.append(w.depth * terms["depth"])
        points = t.points
        if points is None and t.depth is not None and t.world_to_cam is not None:
            w2c = t.world_to_cam[:, None].expand(*t.depth.shape[:3], 4, 4)
            K = out.intrinsics[:, None].expand(*t.depth.shape[:3], 3, 3)
            points = depth_to_world_points(t.depth.float(), K, w2c)
        if points is not None:
            _check_dense("points", points, out.points.shape)
            valid = t.points_valid if t.points_valid is not None else (
                t.depth > 0 if t.depth is not None else torch.isfinite(points).all(-1))
            parts = confidence_regression_loss(out.points, points.to(out.points.dtype), out.points_conf, valid, **kw)
            terms.update({f"point_{k}": v for k, v in parts.items()})
            terms["point"] = sum(parts.values())
            weighted.append(w.point * terms["point"])
        if t.masks is not None:
            _check_dense("masks", t.masks, out.seg_logits.shape[:3] + out.seg_logits.shape[4:])
            logits = out.seg_logits.flatten(0, 2)
            class_weights = torch.tensor(w.mask_class_weights, dtype=logits.dtype, device=logits.device)
            labels = t.masks.flatten(0, 2).long()
            terms["mask_ce"] = F.cross_entropy(logits, labels, weight=class_weights, ignore_index=255)
            terms["mask_dice"] = soft_dice_loss(logits, labels)
            terms["mask"] = terms["mask_ce"] + w.mask_dice * terms["mask_dice"]
            weighted.append(w.mask * terms["mask"])
        return weighted

    # ---- object -----------------------------------------------------------------------------
    def _object(self, out: HOSTOutput, t: HOSTTargets, terms: dict[str, torch.Tensor]) -> list[torch.Tensor]:
        if t.object_to_world is None:
            return []
        w = self.weights
        pose = t.object_to_world.to(out.object_trans.dtype)
        R = pose[..., :3, :3]
        rel_gt = R @ R[:, :1].transpose(-1, -2)  # R_f R_0^T
        terms["obj_rot"] = geodesic_distance(out.object_relative_rotation(), rel_gt).mean()
        terms["obj_trans"] = (out.object_trans - pose[..., :3, 3]).norm(dim=-1).mean()
        terms["obj"] = w.trans * terms["obj_trans"] + w.rot * terms["obj_rot"]
        return [w.obj * terms["obj"]]

    # ---- hands ------------------------------------------------------------------------------
    def _hands(self, out: HOSTOutput, t: HOSTTargets, terms: dict[str, torch.Tensor]) -> list[torch.Tensor]:
        if t.hand_pose is None and t.hand_trans is None and t.hand_betas is None:
            return []
        w = self.weights
        B, F_ = out.hand_trans.shape[:2]
        dt = out.hand_trans.dtype
        present = (t.hand_present.bool() if t.hand_present is not None
                   else torch.ones(B, F_, 2, dtype=torch.bool, device=out.hand_trans.device))
        betas_gt = None
        if t.hand_betas is not None:
            betas_gt = t.hand_betas.to(dt)
            if betas_gt.ndim == 3:  # one shape per sequence: the same in every frame
                betas_gt = betas_gt[:, None].expand(B, F_, 2, betas_gt.shape[-1])
        parts: dict[str, torch.Tensor] = {}
        if t.hand_trans is not None:
            parts["hand_trans"] = masked_mean((out.hand_trans - t.hand_trans.to(dt)).norm(dim=-1), present)
        if t.hand_pose is not None:
            R_gt = axis_angle_to_matrix(t.hand_pose.to(dt))  # [B, F, 2, 16, 3, 3]
            parts["hand_rot"] = masked_mean(geodesic_distance(out.hand_rotation(), R_gt[..., 0, :, :]), present)
            joint = geodesic_distance(axis_angle_to_matrix(out.hand_local_pose), R_gt[..., 1:, :, :]).mean(-1)
            parts["hand_joint"] = masked_mean(joint, present)
        if betas_gt is not None:
            parts["hand_shape"] = masked_mean((out.hand_betas - betas_gt).norm(dim=-1), present)
        if t.hand_pose is not None and t.hand_trans is not None and betas_gt is not None:
            parts["hand_vert"] = self._vertex_loss(out, t, betas_gt, present)
        scale = {"hand_trans": w.trans, "hand_rot": w.rot, "hand_joint": w.joint, "hand_shape": w.shape,
                 "hand_vert": w.vert}
        terms.update(parts)
        terms["hand"] = sum(scale[k] * v for k, v in parts.items())
        return [w.hand * terms["hand"]]

    def _vertex_loss(self, out: HOSTOutput, t: HOSTTargets, betas_gt: torch.Tensor,
                     present: torch.Tensor) -> torch.Tensor:
        dt = out.hand_trans.dtype
        total, count = out.hand_trans.new_zeros(()), 0
        for h, side in enumerate(HAND_ORDER):
            sel = present[:, :, h]
            n = int(sel.sum())
            if n == 0:
                continue
            hand = self.hands[side]
            pred = hand_vertices_from_prediction(hand, out.hand_betas[:, :, h][sel], out.hand_rot6d[:, :, h][sel],
                                                 out.hand_local_pose[:, :, h][sel], out.hand_trans[:, :, h][sel])
            gt = hand(betas_gt[:, :, h][sel], t.hand_pose[:, :, h][sel].to(dt), t.hand_trans[:, :, h][sel].to(dt))
            total = total + (pred - gt.vertices).norm(dim=-1).mean(-1).sum()
            count += n
        # Mean over present (frame, hand) entries; zero (in the graph) when no hand is present.
        return total / max(count, 1) + 0.0 * out.hand_betas.sum()

    def forward(self, output: HOSTOutput, targets: HOSTTargets) -> LossOutput:
        terms: dict[str, torch.Tensor] = {}
        weighted = self._dense(output, targets, terms) + self._object(output, targets, terms) \
            + self._hands(output, targets, terms)
        total = sum(weighted) if weighted else output.depth.sum() * 0.0
        return LossOutput(total=total, terms=terms)


__all__ = ["LossWeights", "HOSTTargets", "LossOutput", "HOSTLoss", "confidence_regression_loss", "gradient_loss",
           "masked_mean", "hand_vertices_from_prediction", "soft_dice_loss"]
