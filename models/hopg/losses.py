"""HOPG losses: photometric (L1, D-SSIM, optional LPIPS), normal-depth consistency, pose smoothness.

Images are [V, H, W, 3] in [0, 1]. Default weights (supplementary B.2): L1 1.0, D-SSIM 0.2,
LPIPS 2.0 (only when its local weights exist), normal consistency 1.0, smoothness 10.0,
Tet-ARAP 5000, Laplacian 20000 (the hand terms).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor

from models.hand.arap import ARAP_WEIGHT, LAPLACIAN_WEIGHT


@dataclass
class LossWeights:
    """Weights of the HOPG objective (paper supplementary B.2)."""

    l1: float = 1.0
    dssim: float = 0.2
    lpips: float = 2.0
    normal: float = 1.0
    smooth: float = 10.0
    """Temporal smoothness of the object's and the hands' motion (both in metres^2)."""
    background_smooth: float = 0.1
    """Colour smoothness of the background sphere (:meth:`BackgroundField.smoothness`, linear
    colour^2): fills in the parts of the sphere no training view sees."""
    arap: float = ARAP_WEIGHT
    laplacian: float = LAPLACIAN_WEIGHT
    collision: float = 0.0
    """Online hand-object collision term (m^2 summed over penetrating vertices); the paper resolves
    collisions only in the offline phases, so it is off by default."""
    coarse: float = 2.0
    """Weight of each level of the coarse-to-fine L1 (:func:`pyramid_l1`); used only while
    ``FitConfig.coarse_to_fine_steps`` runs, with ``FitConfig.coarse_pools`` as its levels.
    On the benchmark box fit (levels 4, 8, 16 for 200 of 300 steps) weight 1 gave 0.38 deg /
    1.03 mm, 2 gave 0.503 / 0.93 and 4 gave 0.72 / 0.94: more weight pulls the shared offset
    in but leaves less of the run for the rotations, which need the fine texture (RESULTS.md,
    2026-12-18 16:15)."""


def l1_loss(pred: Tensor, target: Tensor) -> Tensor:
    """Mean absolute error over [V, H, W, C]."""
    return (pred - target).abs().mean()


def pyramid_l1(pred: Tensor, target: Tensor, pools: tuple[int, ...]) -> Tensor:
    """Sum over ``pools`` of the L1 between k x k box-averaged copies of [V, H, W, C] images.

    Why: a texture learnt at slightly wrong poses pins them, since moving a pose alone
    misaligns every texture edge at once, while the silhouettes that could pull the poses back
    are a thin band. Averaging both images over k x k blocks blurs the texture edges away but
    keeps the object's outline against the background, so the coarse levels weigh the outline
    more (the image-pyramid schedule of photometric pose refinement, as in BARF's coarse-to-fine).
    """
    x, y = pred.permute(0, 3, 1, 2), target.permute(0, 3, 1, 2)
    loss = pred.new_zeros(())
    for k in pools:
        loss = loss + (F.avg_pool2d(x, k, ceil_mode=True) - F.avg_pool2d(y, k, ceil_mode=True)).abs().mean()
    return loss


def _gaussian_taps(size: int, sigma: float, like: Tensor) -> Tensor:
    """The normalised 1D Gaussian whose outer product is SSIM's window. [size]"""
    x = torch.arange(size, dtype=like.dtype, device=like.device) - (size - 1) / 2
    g = torch.exp(-x * x / (2 * sigma * sigma))
    return g / g.sum()


def ssim(pred: Tensor, target: Tensor, window: int = 11, sigma: float = 1.5) -> Tensor:
    """Mean SSIM (Gaussian window, constants for range 1) of [V, H, W, C] images.

    The window is separable, so the five local moments are blurred in one pass of a row and a
    column filter (2 x 11 taps instead of 11 x 11, one convolution call for all five): the
    same values to float rounding, a fraction of the photometric loss's cost per step."""
    x = pred.permute(0, 3, 1, 2)
    y = target.permute(0, 3, 1, 2)
    c = x.shape[1]
    g = _gaussian_taps(window, sigma, x)
    pad = window // 2
    moments = torch.cat([x, y, x * x, y * y, x * y], dim=1)  # [V, 5C, H, W]
    k = moments.shape[1]
    blurred = F.conv2d(F.pad(moments, (pad, pad, 0, 0), mode="reflect"), g.reshape(1, 1, 1, -1).expand(k, 1, 1, window),
                       groups=k)
    blurred = F.conv2d(F.pad(blurred, (0, 0, pad, pad), mode="reflect"), g.reshape(1, 1, -1, 1).expand(k, 1, window, 1),
                       groups=k)
    mx, my, bxx, byy, bxy = blurred.split(c, dim=1)
    sxx = bxx - mx * mx
    syy = byy - my * my
    sxy = bxy - mx * my
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    s = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2))
    return s.mean()


def dssim_loss(pred: Tensor, target: Tensor) -> Tensor:
    """D-SSIM = (1 - SSIM) / 2."""
    return (1.0 - ssim(pred, target)) / 2.0


class LPIPSUnavailable(RuntimeError):
    """LPIPS was asked for but the package or its local weights file is missing."""


class LPIPSLoss:
    """LPIPS via the ``lpips`` package with weights loaded from a local file only.

    ``weights_path`` must hold a full ``lpips.LPIPS`` state dict (backbone and linear heads;
    loaded strictly). Nothing is downloaded: construction fails with :class:`LPIPSUnavailable` when the
    package or ``weights_path`` is missing; callers decide (and report) whether to go on
    without it — see :func:`lpips_status`.
    """

    def __init__(self, weights_path: str | Path, net: str = "vgg") -> None:
        path = Path(weights_path)
        if not path.is_file():
            raise LPIPSUnavailable(f"LPIPS weights file {path} not found (nothing is downloaded)")
        try:
            import lpips  # type: ignore[import-not-found]
        except ImportError as err:
            raise LPIPSUnavailable("the 'lpips' package is not installed") from err
        self.model = lpips.LPIPS(net=net, pretrained=False, pnet_rand=True, verbose=False)
        self.model.load_state_dict(torch.load(path, map_location="cpu", weights_only=True), strict=True)
        self.model.eval().requires_grad_(False)

    def __call__(self, pred: Tensor, target: Tensor) -> Tensor:
        """Mean LPIPS of [V, H, W, 3] images in [0, 1]."""
        self.model.to(pred.device)
        to = lambda t: t.permute(0, 3, 1, 2) * 2 - 1  # noqa: E731
        return self.model(to(pred), to(target)).mean()


def lpips_status(weights_path: str | Path | None) -> tuple[LPIPSLoss | None, str]:
    """(loss or None, a one-line reason) for the run's report; never silently skipped."""
    if weights_path is None:
        return None, "LPIPS off: no local weights file configured"
    try:
        return LPIPSLoss(weights_path), f"LPIPS on ({weights_path})"
    except LPIPSUnavailable as err:
        return None, f"LPIPS off: {err}"


def depth_normals(depth: Tensor, K: Tensor) -> tuple[Tensor, Tensor]:
    """Camera-frame normals from depth by central finite differences of back-projected points.

    Args:
        depth: Depth along camera z, 0 = no hit. [V, H, W]
        K: Intrinsics. [V, 3, 3]

    Returns:
        (normals [V, H, W, 3] facing the camera, valid [V, H, W] bool: all 4 neighbours hit).
    """
    V, H, W = depth.shape
    v, u = torch.meshgrid(torch.arange(H, dtype=depth.dtype, device=depth.device),
                          torch.arange(W, dtype=depth.dtype, device=depth.device), indexing="ij")
    fx, fy = K[:, 0, 0, None, None], K[:, 1, 1, None, None]
    cx, cy = K[:, 0, 2, None, None], K[:, 1, 2, None, None]
    pts = torch.stack([(u - cx) / fx * depth, (v - cy) / fy * depth, depth], dim=-1)
    dx = torch.zeros_like(pts)
    dy = torch.zeros_like(pts)
    dx[:, :, 1:-1] = pts[:, :, 2:] - pts[:, :, :-2]
    dy[:, 1:-1] = pts[:, 2:] - pts[:, :-2]
    n = torch.cross(dx, dy, dim=-1)
    n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    n = torch.where((n * pts).sum(-1, keepdim=True) > 0, -n, n)
    hit = depth > 0
    valid = torch.zeros_like(hit)
    valid[:, 1:-1, 1:-1] = hit[:, 1:-1, 1:-1] & hit[:, :-2, 1:-1] & hit[:, 2:, 1:-1] & hit[:, 1:-1, :-2] & hit[:, 1:-1, 2:]
    return n, valid


def normal_depth_consistency(normals: Tensor, pgsr_depth: Tensor, alpha: Tensor, K: Tensor,
                             grazing_cos: float = 0.1, blend: float = 0.2) -> Tensor:
    """2DGS normal consistency against PGSR depth: mean of w * (1 - n_render . n_depth).

    The weight w is alpha times a soft mask that fades out grazing pixels: it ramps from 0 at
    ``|cos(n_depth, ray)| = grazing_cos`` to 1 at ``grazing_cos + blend``.

    Args:
        normals: Rendered camera-frame normals (not renormalised). [V, H, W, 3]
        pgsr_depth: PGSR depth. [V, H, W]
        alpha: Accumulated opacity. [V, H, W]
        K: Intrinsics. [V, 3, 3]
    """
    n_depth, valid = depth_normals(pgsr_depth, K)
    n_render = normals / normals.norm(dim=-1, keepdim=True).clamp_min(1e-8)
    V, H, W = pgsr_depth.shape
    v, u = torch.meshgrid(torch.arange(H, dtype=K.dtype, device=K.device),
                          torch.arange(W, dtype=K.dtype, device=K.device), indexing="ij")
    rays = torch.stack([(u - K[:, 0, 2, None, None]) / K[:, 0, 0, None, None],
                        (v - K[:, 1, 2, None, None]) / K[:, 1, 1, None, None], torch.ones_like(u).expand(V, H, W)], -1)
    rays = rays / rays.norm(dim=-1, keepdim=True)
    cos = (n_depth * rays).sum(-1).abs().detach()
    soft = ((cos - grazing_cos) / blend).clamp(0.0, 1.0)
    w = alpha.detach() * soft * valid
    err = 1.0 - (n_render * n_depth).sum(-1)
    return (w * err).sum() / w.sum().clamp_min(1.0)


def pose_smoothness(poses: Tensor, points: Tensor) -> Tensor:
    """Temporal smoothness of a rigid motion, in metres: the mean squared distance, over the
    object's canonical points, between where frame f+1 puts a point and where constant velocity
    from frames f-1, f would put it (rotation ``R_f R_{f-1}^T R_f``, translation ``2 t_f - t_{f-1}``).

    Zero under constant velocity. Measured on the object's own points (not on the pose matrices)
    so the weight has physical units: a pose-matrix form, whose rotation term is unitless, let a
    fast-turning object's true angular deceleration (~1 deg per frame^2 in the synthetic tests)
    outweigh the photometric loss and pulled optimised poses ~1.7 deg away from ground truth.

    Args:
        poses: Consecutive object_to_world poses. [B, 4, 4] (B < 3 gives 0)
        points: Canonical object points (e.g. the Gaussian centres, detached). [N, 3]
    """
    if poses.shape[0] < 3:
        return poses.new_zeros(())
    R, t = poses[:, :3, :3], poses[:, :3, 3]
    R_pred = R[1:-1] @ R[:-2].transpose(-1, -2) @ R[1:-1]
    t_pred = 2 * t[1:-1] - t[:-2]
    p = points.to(poses.dtype)
    residual = p @ (R[2:] - R_pred).transpose(-1, -2) + (t[2:] - t_pred)[:, None]
    return (residual ** 2).sum(-1).mean()


def psnr(pred: Tensor, target: Tensor, mask: Tensor | None = None) -> float:
    """PSNR in dB of images in [0, 1]; over ``mask`` [V, H, W] pixels if given."""
    err = (pred - target) ** 2
    if mask is not None:
        m = mask[..., None].expand_as(err)
        mse = err[m].mean()
    else:
        mse = err.mean()
    return float(-10 * torch.log10(mse.clamp_min(1e-12)))
