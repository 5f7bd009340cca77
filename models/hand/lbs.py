"""MANO forward pass in batched, differentiable torch.

shape blend shapes -> joint regression -> (optional) pose blend shapes ->
forward kinematics -> linear blend skinning -> translation.
"""

from __future__ import annotations

import torch


def axis_angle_to_matrix(rotvec: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula. rotvec: [..., 3] -> rotation matrices [..., 3, 3].

    Uses R = I + A(t) K + B(t) K^2 with K = [r]_x, A = sin t / t and
    B = (1 - cos t) / t^2, switching to Taylor series near t = 0 so that value
    and gradient stay finite at the zero pose.
    """
    t2 = (rotvec * rotvec).sum(-1, keepdim=True)[..., None]  # [..., 1, 1]
    small = t2 < 1e-8
    t2_safe = torch.where(small, torch.ones_like(t2), t2)
    t = torch.sqrt(t2_safe)
    A = torch.where(small, 1.0 - t2 / 6.0 + t2 * t2 / 120.0, torch.sin(t) / t)
    B = torch.where(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, (1.0 - torch.cos(t)) / t2_safe)
    x, y, z = rotvec.unbind(-1)
    zero = torch.zeros_like(x)
    K = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(rotvec.shape[:-1] + (3, 3))
    eye = torch.eye(3, dtype=rotvec.dtype, device=rotvec.device).expand(K.shape)
    return eye + A * K + B * (K @ K)


def forward_kinematics(rot: torch.Tensor, joints: torch.Tensor, parents: list[int]) -> torch.Tensor:
    """World transforms of every joint.

    rot: [B, J, 3, 3] local rotations; joints: [B, J, 3] rest joint positions;
    parents: length J, parents[0] == -1 and parents[j] < j. Returns [B, J, 4, 4]
    (rotation about each rest joint, chained to the root).
    """
    B, J = joints.shape[:2]
    rel = joints.clone()
    rel[:, 1:] = joints[:, 1:] - joints[:, parents[1:]]
    local = torch.cat([rot, rel[..., None]], dim=-1)  # [B, J, 3, 4]
    bottom = torch.zeros(B, J, 1, 4, dtype=rot.dtype, device=rot.device)
    bottom[..., 3] = 1.0
    local = torch.cat([local, bottom], dim=-2)
    chain = [local[:, 0]]
    for j in range(1, J):
        chain.append(chain[parents[j]] @ local[:, j])
    return torch.stack(chain, dim=1)


def lbs(
    betas: torch.Tensor,
    pose: torch.Tensor,
    transl: torch.Tensor,
    v_template: torch.Tensor,
    shapedirs: torch.Tensor,
    j_regressor: torch.Tensor,
    weights: torch.Tensor,
    parents: list[int],
    posedirs: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """MANO skinning.

    betas: [B, S]; pose: [B, J, 3] axis-angle (joint 0 = global orientation
    about the wrist); transl: [B, 3]; v_template: [V, 3]; shapedirs: [V, 3, S];
    j_regressor: [J, V]; weights: [V, J]; posedirs: [V, 3, 9 (J - 1)] or None.
    Returns vertices [B, V, 3] and posed joints [B, J, 3].
    """
    B = betas.shape[0]
    v_shaped = v_template + torch.einsum("bs,vcs->bvc", betas, shapedirs)
    j_rest = torch.einsum("jv,bvc->bjc", j_regressor, v_shaped)
    rot = axis_angle_to_matrix(pose)  # [B, J, 3, 3]
    v_posed = v_shaped
    if posedirs is not None:
        eye = torch.eye(3, dtype=rot.dtype, device=rot.device)
        feat = (rot[:, 1:] - eye).reshape(B, -1)  # [B, 9 (J - 1)], row-major per joint
        v_posed = v_shaped + torch.einsum("bp,vcp->bvc", feat, posedirs)
    G = forward_kinematics(rot, j_rest, parents)
    # remove the rest-pose joint location so G maps rest-space points
    offset = G[..., :3, :3] @ j_rest[..., None]
    A = torch.cat([G[..., :3, :3], G[..., :3, 3:] - offset], dim=-1)  # [B, J, 3, 4]
    T = torch.einsum("vj,bjrc->bvrc", weights, A)  # [B, V, 3, 4]
    verts = (T[..., :3] @ v_posed[..., None])[..., 0] + T[..., 3]
    joints = G[..., :3, 3]
    return verts + transl[:, None], joints + transl[:, None]
