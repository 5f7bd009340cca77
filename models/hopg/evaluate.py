"""Figures of a rigid fit: pose errors, held-out PSNR, albedo PSNR against ground truth."""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial.transform import Rotation
from torch import Tensor

from .fields import BackgroundField, ObjectField
from .losses import psnr
from .render import Backend
from .scene import render_reflectance, render_frame


def pose_errors(estimated: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame rotation error (degrees) and translation error (millimetres).

    Args:
        estimated, truth: object_to_world poses. [F, 4, 4]
    """
    rel = np.einsum("fji,fjk->fik", estimated[:, :3, :3], truth[:, :3, :3])
    cos = np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1.0, 1.0)
    return np.degrees(np.arccos(cos)), 1000 * np.linalg.norm(estimated[:, :3, 3] - truth[:, :3, 3], axis=1)


def surface_displacement_mm(estimated: np.ndarray, truth: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Per-frame ADD: the mean distance (mm) between the object's surface placed by the estimated
    and by the true pose.

    Why next to the angle: a rotation about an axis the object barely extends away from (the roll
    of a thin rod, the turn of a torus about its axis) moves its surface by a fraction of a pixel,
    so its angle says little about how far the surface is off.

    Args:
        estimated, truth: object_to_world poses. [F, 4, 4]
        points: Area-uniform samples of the surface, in the poses' object frame. [P, 3]
    """
    p = np.asarray(points, np.float64)
    delta = np.einsum("fij,pj->fpi", estimated[:, :3, :3] - truth[:, :3, :3], p)
    delta += (estimated[:, :3, 3] - truth[:, :3, 3])[:, None]
    return 1000 * np.linalg.norm(delta, axis=-1).mean(1)


def near_symmetry_axis(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray, turn_deg: float = 5.0,
                       tolerance: float = 0.1) -> np.ndarray | None:
    """The axis an object is (nearly) a body of revolution about, or None.

    Each principal axis of the surface samples is tried: turn the samples by ``turn_deg`` about it
    and compare their mean distance from the surface with the mean distance they moved. About a
    symmetry axis the turned samples stay on the surface (ratio ~0); about a generic axis they
    leave it (0.25-0.6 for the synthetic objects). Below ``tolerance`` the silhouette hardly
    changes with the turn, so its angle rests on the texture alone: a torus's or bottle's axis
    (0.01), a thin tool's length (0.04), a mug's height (0.07, the handle being small), and a thin
    plate's normal (only its outline moves).

    Args:
        vertices, faces: The object's surface, object frame. [V, 3], [T, 3]
        points: Area-uniform samples of it. [P, 3]
    Returns:
        The unit axis in the object frame [3], or None for an object without one.
    """
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(vertices, np.float32)), o3d.core.Tensor(np.asarray(faces, np.uint32)))
    p = np.asarray(points, np.float64)
    centre = p.mean(0)
    _, axes = np.linalg.eigh(np.cov((p - centre).T))
    best, best_ratio = None, tolerance
    for axis in axes.T:
        turned = (p - centre) @ Rotation.from_rotvec(np.radians(turn_deg) * axis).as_matrix().T + centre
        off = scene.compute_distance(o3d.core.Tensor(turned.astype(np.float32))).numpy().mean()
        ratio = off / np.linalg.norm(turned - p, axis=1).mean()
        if ratio < best_ratio:
            best, best_ratio = axis, ratio
    return best


def rotation_error_about_axis(estimated: np.ndarray, truth: np.ndarray, axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame swing-twist split (degrees) of the error rotation ``R_truth^T R_est`` (object frame):
    the twist about ``axis`` and the swing off it, so that an object's turn about its symmetry axis
    can be told from the rest.

    Args:
        estimated, truth: object_to_world poses. [F, 4, 4]
        axis: Unit axis in the object frame. [3]
    Returns:
        |twist| and swing angle per frame. [F], [F]
    """
    rel = np.einsum("fji,fjk->fik", truth[:, :3, :3], estimated[:, :3, :3])
    xyzw = Rotation.from_matrix(rel).as_quat()  # the quaternion's sign drops out of both angles
    w, v = xyzw[:, 3], xyzw[:, :3]
    a = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    along = v @ a
    twist = 2 * np.arctan2(np.abs(along), np.abs(w))
    # q = swing * twist: cos(swing/2) = sqrt(w^2 + along^2), sin(swing/2) = |q's vector part off the axis|
    off = np.linalg.norm(v - along[:, None] * a, axis=1)
    swing = 2 * np.arctan2(off, np.sqrt(w ** 2 + along ** 2))
    return np.degrees(twist), np.degrees(swing)


def common_pose_offset(estimated: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """The one rigid offset G (object frame) with ``estimated_f ~ truth_f @ G`` for all frames.

    A template-free fit cannot tell an offset shared by every frame from a canonical model (its
    texture) shifted the other way, so this is the part of the pose error no photometric loss
    sees; ``pose_errors(estimated @ inv(G), truth)`` is what is left (as ATE after alignment).
    Rotation: the chordal mean of the per-frame offsets; translation: their mean.

    Args:
        estimated, truth: object_to_world poses. [F, 4, 4]
    """
    offsets = np.linalg.inv(truth) @ estimated
    U, _, Vt = np.linalg.svd(offsets[:, :3, :3].mean(0))
    G = np.eye(4)
    G[:3, :3] = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    G[:3, 3] = offsets[:, :3, 3].mean(0)
    return G


REGIONS = {"background": (0,), "hands": (1, 2), "object": (3,)}
"""Ground-truth classes of each region (the capture's mask ids)."""


@torch.no_grad()
def region_masks(labels: Tensor) -> dict[str, Tensor]:
    """Pixel regions of ground-truth labels: "background", "hands", "object" (each without its
    boundary) and "edges", the pixels with another class in their 3x3 neighbourhood.

    Args:
        labels: Ground-truth class per pixel (0 background, 1/2 hands, 3 object). [..., H, W]
    Returns: bool masks [B, H, W] (leading dims flattened).
    """
    lab = labels.to(torch.float32).reshape(-1, 1, *labels.shape[-2:])
    hi = torch.nn.functional.max_pool2d(lab, 3, 1, 1)[:, 0]
    lo = -torch.nn.functional.max_pool2d(-lab, 3, 1, 1)[:, 0]
    edges = hi != lo
    lab = lab[:, 0]
    regions = {name: torch.isin(lab, torch.tensor(ids, dtype=lab.dtype, device=lab.device)) & ~edges
               for name, ids in REGIONS.items()}
    regions["edges"] = edges
    return regions


@torch.no_grad()
def error_by_region(pred: Tensor, target: Tensor, labels: Tensor) -> dict[str, dict[str, float]]:
    """Where the squared error of rendered images lies: per region (:func:`region_masks`), its
    PSNR, its share of the total error and its share of the pixels. Boundary pixels form their
    own region, "edges", so blur at silhouettes is not charged to the background or the object.

    Args:
        pred, target: Images in [0, 1]. [..., H, W, 3]
        labels: Ground-truth class per pixel (0 background, 1/2 hands, 3 object). [..., H, W]
    """
    err = ((pred - target) ** 2).mean(-1).flatten(0, -3)
    regions = region_masks(labels)
    total = err.sum().clamp_min(1e-20)
    out = {}
    for name, m in regions.items():
        if m.any():
            mse = err[m].mean()
            out[name] = {"psnr_db": float(-10 * torch.log10(mse.clamp_min(1e-12))),
                         "error_share": float(err[m].sum() / total), "pixel_share": float(m.float().mean())}
    return out


@torch.no_grad()
def heldout_psnr(obj: ObjectField, background: BackgroundField | None, images: Tensor, world_to_cam: Tensor,
                 K: Tensor, views: list[int], backend: Backend = "auto", antialias: bool = True) -> float:
    """PSNR (dB) of rendered vs captured display images over all frames and ``views``.

    Args:
        images: Captured frames in [0, 1]. [F, V, H, W, 3]
    """
    H, W = images.shape[2:4]
    preds, targets = [], []
    for f in range(images.shape[0]):
        preds.append(render_frame(obj, background, f, world_to_cam[views], K[views], W, H, backend,
                                  antialias=antialias).image)
        targets.append(images[f, views])
    return psnr(torch.stack(preds), torch.stack(targets))


def _scale_aligned(pred: Tensor, target: Tensor, mask: Tensor) -> Tensor:
    """pred scaled per channel by least squares onto target inside mask (albedo vs light scale)."""
    p = pred[mask]
    t = target[mask]
    scale = (p * t).sum(0) / (p * p).sum(0).clamp_min(1e-12)
    return pred * scale


@torch.no_grad()
def albedo_psnr(obj: ObjectField, albedo: Tensor, masks: Tensor, world_to_cam: Tensor, K: Tensor,
                views: list[int], backend: Backend = "auto", antialias: bool = True) -> dict[str, float]:
    """PSNR of the rendered reflectance against ground-truth linear albedo, on object pixels.

    Albedo and light trade a global factor per channel, so besides the raw PSNR we report
    ``aligned``: after the least-squares per-channel scale over all masked pixels.

    Args:
        albedo: Ground-truth linear albedo in [0, 1]. [F, V, H, W, 3]
        masks: Object pixels. [F, V, H, W] bool
    """
    H, W = albedo.shape[2:4]
    preds = torch.stack([render_reflectance(obj, f, world_to_cam[views], K[views], W, H, backend,
                                            antialias=antialias).color for f in range(albedo.shape[0])])
    target = albedo[:, views]
    mask = masks[:, views]
    return {"raw": psnr(preds.clamp(0, 1), target, mask),
            "aligned": psnr(_scale_aligned(preds, target, mask).clamp(0, 1), target, mask)}
