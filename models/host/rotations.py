"""Rotation conversions used by HOST: 6D (two columns) <-> matrix, axis-angle <-> matrix, geodesic.

The 6D representation is the first two columns of the rotation matrix, concatenated
(c1, c2) as ARCHITECTURE.md fixes; Gram-Schmidt turns any 6-vector back into a rotation.
"""

from __future__ import annotations

import torch

_EPS = 1e-8


def rotation_6d_to_matrix(d6: torch.Tensor) -> torch.Tensor:
    """[..., 6] (column 1, column 2) -> [..., 3, 3] rotation, by Gram-Schmidt."""
    a1, a2 = d6[..., :3], d6[..., 3:6]
    b1 = a1 / a1.norm(dim=-1, keepdim=True).clamp_min(_EPS)
    a2 = a2 - (b1 * a2).sum(-1, keepdim=True) * b1
    b2 = a2 / a2.norm(dim=-1, keepdim=True).clamp_min(_EPS)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)  # columns


def matrix_to_rotation_6d(R: torch.Tensor) -> torch.Tensor:
    """[..., 3, 3] -> [..., 6]: the first two columns, column 1 first."""
    return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)


def axis_angle_to_matrix(rotvec: torch.Tensor) -> torch.Tensor:
    """Rodrigues: [..., 3] axis-angle -> [..., 3, 3]; Taylor terms keep the zero pose finite."""
    t2 = (rotvec * rotvec).sum(-1)[..., None, None]
    small = t2 < 1e-8
    t2_safe = torch.where(small, torch.ones_like(t2), t2)
    t = t2_safe.sqrt()
    a = torch.where(small, 1.0 - t2 / 6.0, torch.sin(t) / t)
    b = torch.where(small, 0.5 - t2 / 24.0, (1.0 - torch.cos(t)) / t2_safe)
    x, y, z = rotvec.unbind(-1)
    o = torch.zeros_like(x)
    K = torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).reshape(rotvec.shape[:-1] + (3, 3))
    eye = torch.eye(3, dtype=rotvec.dtype, device=rotvec.device)
    return eye + a * K + b * (K @ K)


def matrix_to_axis_angle(R: torch.Tensor) -> torch.Tensor:
    """[..., 3, 3] -> [..., 3] axis-angle with angle in [0, pi] (for export, not for losses)."""
    cos = ((R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0).clamp(-1.0, 1.0)
    angle = torch.acos(cos)
    skew = torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    sin = torch.sin(angle)
    axis = skew / (2.0 * sin.clamp_min(1e-6))[..., None]
    # Near pi the skew part vanishes; take the axis from the symmetric part instead.
    near_pi = angle > torch.pi - 1e-3
    if near_pi.any():
        sym = (R + R.transpose(-1, -2)) / 2.0 - cos[..., None, None] * torch.eye(3, dtype=R.dtype, device=R.device)
        col = sym.diagonal(dim1=-2, dim2=-1).argmax(-1)
        v = torch.gather(sym, -1, col[..., None, None].expand(*sym.shape[:-1], 1))[..., 0]
        v = v / v.norm(dim=-1, keepdim=True).clamp_min(_EPS)
        # Keep the sign consistent with the (small) skew part.
        sign = torch.where((v * skew).sum(-1, keepdim=True) < 0, -1.0, 1.0)
        axis = torch.where(near_pi[..., None], v * sign, axis)
    rotvec = axis * angle[..., None]
    return torch.where((angle < 1e-6)[..., None], torch.zeros_like(rotvec), rotvec)


def geodesic_distance(R_pred: torch.Tensor, R_gt: torch.Tensor) -> torch.Tensor:
    """arccos((tr(R_pred R_gt^T) - 1) / 2): [..., 3, 3] x2 -> [...] radians.

    Evaluated as atan2(|vee(M - M^T)| / 2, (tr M - 1) / 2) with M = R_pred R_gt^T: the same angle,
    but exact near 0 and pi where arccos loses precision and its gradient blows up.
    """
    M = R_pred @ R_gt.transpose(-1, -2)
    cos = (M.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0
    skew = torch.stack([M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]], -1)
    sin = torch.linalg.vector_norm(skew, dim=-1) / 2.0
    return torch.atan2(sin, cos)


__all__ = ["rotation_6d_to_matrix", "matrix_to_rotation_6d", "axis_angle_to_matrix", "matrix_to_axis_angle",
           "geodesic_distance"]
