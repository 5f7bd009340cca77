"""Rotations and rigid motions in torch: quaternions (wxyz), so(3)/se(3) exponential maps."""

from __future__ import annotations

import torch
from torch import Tensor


def _rotation_from_outer_operator() -> Tensor:
    """[16, 9]: the entries of q q^T (w, x, y, z order) -> the rotation matrix of a unit q, row-major."""
    w, x, y, z = range(4)
    terms = {  # R entry -> (i, j, coefficient) of q_i q_j
        0: [(w, w, 1), (x, x, 1), (y, y, -1), (z, z, -1)], 1: [(x, y, 2), (w, z, -2)], 2: [(x, z, 2), (w, y, 2)],
        3: [(x, y, 2), (w, z, 2)], 4: [(w, w, 1), (x, x, -1), (y, y, 1), (z, z, -1)], 5: [(y, z, 2), (w, x, -2)],
        6: [(x, z, 2), (w, y, -2)], 7: [(y, z, 2), (w, x, 2)], 8: [(w, w, 1), (x, x, -1), (y, y, -1), (z, z, 1)],
    }
    C = torch.zeros(16, 9, dtype=torch.float64)
    for entry, products in terms.items():
        for i, j, k in products:
            C[4 * i + j, entry] += k
    return C


_ROTATION_FROM_OUTER = _rotation_from_outer_operator()


def quat_to_matrix(quats: Tensor) -> Tensor:
    """Unit (normalised here) quaternions wxyz [..., 4] -> rotation matrices [..., 3, 3].

    Each entry is a quadratic form of q (``1 - 2(y^2 + z^2) = w^2 + x^2 - y^2 - z^2`` on the
    unit sphere): one outer product and one matrix product."""
    q = quats / quats.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    outer = (q[..., :, None] * q[..., None, :]).reshape(*q.shape[:-1], 16)
    return (outer @ _ROTATION_FROM_OUTER.to(q)).reshape(*q.shape[:-1], 3, 3)


def _quat_rows_operator() -> Tensor:
    """[16, 10]: (1, m00, m01, ..., m22) -> the symmetric 4x4 matrix whose row i is 4 q_i q
    (Bar-Itzhack), rows in (w, x, y, z) order."""
    A = torch.zeros(4, 4, 10, dtype=torch.float64)

    def put(i: int, j: int, *terms: tuple[int, float]) -> None:
        for k, v in terms:
            A[i, j, k] += v
            if i != j:
                A[j, i, k] += v

    m = {f"{r}{c}": 1 + 3 * r + c for r in range(3) for c in range(3)}  # column of m_rc
    put(0, 0, (0, 1), (m["00"], 1), (m["11"], 1), (m["22"], 1))
    put(1, 1, (0, 1), (m["00"], 1), (m["11"], -1), (m["22"], -1))
    put(2, 2, (0, 1), (m["00"], -1), (m["11"], 1), (m["22"], -1))
    put(3, 3, (0, 1), (m["00"], -1), (m["11"], -1), (m["22"], 1))
    put(0, 1, (m["21"], 1), (m["12"], -1))
    put(0, 2, (m["02"], 1), (m["20"], -1))
    put(0, 3, (m["10"], 1), (m["01"], -1))
    put(1, 2, (m["01"], 1), (m["10"], 1))
    put(1, 3, (m["02"], 1), (m["20"], 1))
    put(2, 3, (m["12"], 1), (m["21"], 1))
    return A.reshape(16, 10)


_QUAT_ROWS = _quat_rows_operator()


def matrix_to_quat(rotations: Tensor) -> Tensor:
    """Rotation matrices [..., 3, 3] -> unit quaternions wxyz [..., 4] with w >= 0.

    Row i of Bar-Itzhack's symmetric matrix is 4 q_i q, linear in the matrix entries; the row
    with the largest diagonal entry (the largest |q_i|) is normalised (stable everywhere), in a
    few tensor operations for any batch.
    """
    flat = rotations.reshape(*rotations.shape[:-2], 9)
    rows = (torch.cat([torch.ones_like(flat[..., :1]), flat], -1) @ _QUAT_ROWS.to(flat).T).reshape(*flat.shape[:-1], 4, 4)
    best = rows.diagonal(dim1=-2, dim2=-1).argmax(dim=-1)
    q = rows.gather(-2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(-2)
    q = torch.where(q[..., :1] < 0, -q, q)
    return q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)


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
