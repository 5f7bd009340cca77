"""Rotations and rigid motions in torch: quaternions (wxyz), so(3)/se(3) exponential maps."""

from __future__ import annotations

import torch
from torch import Tensor


def quat_to_matrix(quats: Tensor) -> Tensor:
    """Unit (normalised here) quaternions wxyz [..., 4] -> rotation matrices [..., 3, 3]."""
    q = quats / quats.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], dim=-1).reshape(*q.shape[:-1], 3, 3)


def matrix_to_quat(rotations: Tensor) -> Tensor:
    """Rotation matrices [..., 3, 3] -> unit quaternions wxyz [..., 4] with w >= 0.

    Uses the largest of the four candidate denominators per matrix (stable everywhere).
    """
    m = rotations
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    cands = torch.stack([
        1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22,
    ], dim=-1)
    best = cands.argmax(dim=-1)
    s = torch.sqrt(cands.clamp_min(1e-12)) * 2  # 4 * (the chosen component)
    qs = [
        torch.stack([s[..., 0] / 4, (m[..., 2, 1] - m[..., 1, 2]) / s[..., 0],
                     (m[..., 0, 2] - m[..., 2, 0]) / s[..., 0], (m[..., 1, 0] - m[..., 0, 1]) / s[..., 0]], -1),
        torch.stack([(m[..., 2, 1] - m[..., 1, 2]) / s[..., 1], s[..., 1] / 4,
                     (m[..., 0, 1] + m[..., 1, 0]) / s[..., 1], (m[..., 0, 2] + m[..., 2, 0]) / s[..., 1]], -1),
        torch.stack([(m[..., 0, 2] - m[..., 2, 0]) / s[..., 2], (m[..., 0, 1] + m[..., 1, 0]) / s[..., 2],
                     s[..., 2] / 4, (m[..., 1, 2] + m[..., 2, 1]) / s[..., 2]], -1),
        torch.stack([(m[..., 1, 0] - m[..., 0, 1]) / s[..., 3], (m[..., 0, 2] + m[..., 2, 0]) / s[..., 3],
                     (m[..., 1, 2] + m[..., 2, 1]) / s[..., 3], s[..., 3] / 4], -1),
    ]
    q = torch.stack(qs, dim=-2).gather(-2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(-2)
    q = torch.where(q[..., :1] < 0, -q, q)
    return q / q.norm(dim=-1, keepdim=True)


def frame_from_normals(normals: Tensor) -> Tensor:
    """Right-handed frames whose z axis is the given normal (tangents by Gram-Schmidt).

    Args:
        normals: Directions, normalised here. [N, 3]

    Returns:
        Rotation matrices with columns (t1, t2, n). [N, 3, 3]
    """
    n = normals / normals.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    ref = torch.zeros_like(n)
    use_x = n[:, 0].abs() < 0.9
    ref[use_x, 0] = 1.0
    ref[~use_x, 1] = 1.0
    t1 = ref - (ref * n).sum(-1, keepdim=True) * n
    t1 = t1 / t1.norm(dim=-1, keepdim=True)
    t2 = torch.cross(n, t1, dim=-1)
    return torch.stack([t1, t2, n], dim=-1)


def hat(v: Tensor) -> Tensor:
    """Skew-symmetric matrices of vectors [..., 3] -> [..., 3, 3]."""
    o = torch.zeros_like(v[..., 0])
    x, y, z = v.unbind(-1)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).reshape(*v.shape, 3)


def so3_exp(omega: Tensor) -> Tensor:
    """Axis-angle vectors [..., 3] -> rotation matrices [..., 3, 3] (Rodrigues; smooth at 0)."""
    theta2 = (omega * omega).sum(-1, keepdim=True)[..., None]
    theta = torch.sqrt(theta2.clamp_min(1e-24))
    small = theta2 < 1e-8
    a = torch.where(small, 1 - theta2 / 6, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(theta)) / theta2.clamp_min(1e-24))
    W = hat(omega)
    eye = torch.eye(3, dtype=omega.dtype, device=omega.device).expand_as(W)
    return eye + a * W + b * (W @ W)


def se3_exp(xi: Tensor) -> Tensor:
    """Twists (omega, v) [..., 6] -> rigid transforms [..., 4, 4] (exponential map)."""
    omega, v = xi[..., :3], xi[..., 3:]
    theta2 = (omega * omega).sum(-1, keepdim=True)[..., None]
    theta = torch.sqrt(theta2.clamp_min(1e-24))
    small = theta2 < 1e-8
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(theta)) / theta2.clamp_min(1e-24))
    c = torch.where(small, 1.0 / 6 - theta2 / 120, (theta - torch.sin(theta)) / (theta2 * theta).clamp_min(1e-30))
    W = hat(omega)
    eye = torch.eye(3, dtype=xi.dtype, device=xi.device).expand_as(W)
    Vm = eye + b * W + c * (W @ W)
    out = torch.zeros(*xi.shape[:-1], 4, 4, dtype=xi.dtype, device=xi.device)
    out[..., :3, :3] = so3_exp(omega)
    out[..., :3, 3] = (Vm @ v[..., None])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def rotation_angle(rotations: Tensor) -> Tensor:
    """Angle (radians) of rotation matrices [..., 3, 3] -> [...]."""
    tr = rotations.diagonal(dim1=-2, dim2=-1).sum(-1)
    return torch.arccos(((tr - 1) / 2).clamp(-1.0, 1.0))


def quat_multiply(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product of wxyz quaternions a [..., 4] and b [..., 4] (rotation a after b)."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], dim=-1)
