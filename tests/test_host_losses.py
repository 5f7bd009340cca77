"""Each HOST loss term equals a value computed by hand on a small case."""

from __future__ import annotations

import math

import torch

from models.hand import hand_model
from models.host import HOSTLoss, HOSTOutput, HOSTTargets, LossWeights
from models.host.geometry import depth_to_world_points
from models.host.losses import confidence_regression_loss, hand_vertices_from_prediction
from models.host.rotations import (axis_angle_to_matrix, geodesic_distance, matrix_to_axis_angle,
                                   matrix_to_rotation_6d, rotation_6d_to_matrix)
from models.host.testing import ring_cameras

HANDS = {side: hand_model(side) for side in ("left", "right")}


def rot_z(angle: float) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def output(B: int = 1, F: int = 2, V: int = 1, H: int = 2, W: int = 2, **values: torch.Tensor) -> HOSTOutput:
    """A HOSTOutput of the given size: ones/identities unless given."""
    eye6 = torch.tensor([1.0, 0, 0, 0, 1, 0])
    fields = dict(
        depth=torch.ones(B, F, V, H, W), depth_conf=torch.full((B, F, V, H, W), 2.0),
        points=torch.zeros(B, F, V, H, W, 3), points_conf=torch.full((B, F, V, H, W), 2.0),
        seg_logits=torch.zeros(B, F, V, 4, H, W), hand_betas=torch.zeros(B, F, 2, 10),
        hand_rot6d=eye6.expand(B, F, 2, 6).clone(), hand_trans=torch.zeros(B, F, 2, 3),
        hand_local_pose=torch.zeros(B, F, 2, 15, 3), hand_view_weights=torch.full((B, F, 2, V), 1.0 / V),
        object_trans=torch.zeros(B, F, 3), object_rot6d=eye6.expand(B, F, 6).clone(),
        object_view_weights=torch.full((B, F, V), 1.0 / V), intrinsics=torch.eye(3).expand(B, V, 3, 3).clone())
    fields.update(values)
    return HOSTOutput(**fields)


def test_confidence_regression_loss_by_hand() -> None:
    pred = torch.tensor([[1.0, 2.0], [3.0, 4.0]])[None, ..., None]
    gt = torch.tensor([[1.5, 2.0], [2.0, 0.0]])[None, ..., None]
    conf = torch.tensor([[2.0, 1.5], [3.0, 1.2]])[None]
    valid = torch.tensor([[True, True], [True, False]])[None]
    got = confidence_regression_loss(pred, gt, conf, valid, gamma=1.0, alpha=0.2, grad_scales=1)
    # errors 0.5, 0, 1 on the three valid pixels
    conf_terms = [0.5 * 2 - 0.2 * math.log(2), 0 - 0.2 * math.log(1.5), 1.0 * 3 - 0.2 * math.log(3)]
    assert math.isclose(got["conf"].item(), sum(conf_terms) / 3, rel_tol=1e-6)
    assert math.isclose(got["reg"].item(), 1.5 / 3, rel_tol=1e-6)
    # diff = [[-0.5, 0], [1, x]]: x-pair in row 0 gives 0.5, y-pair in column 0 gives 1.5; 3 valid pixels
    assert math.isclose(got["grad"].item(), (0.5 + 1.5) / 3, rel_tol=1e-6)


def test_depth_zero_is_ignored_and_total_uses_paper_weights() -> None:
    depth_gt = torch.tensor([[0.5, 0.0], [2.0, 1.0]]).expand(1, 2, 1, 2, 2).clone()
    w2c = torch.eye(4)[None, None]
    masks = torch.tensor([[3, 0], [1, 2]]).expand(1, 2, 1, 2, 2).clone()
    targets = HOSTTargets(depth=depth_gt, world_to_cam=w2c, masks=masks,
                          object_to_world=torch.eye(4).expand(1, 2, 4, 4))
    loss = HOSTLoss(hands=HANDS)
    a = loss(output(), targets)
    wild = output(depth=torch.tensor([[1.0, 50.0], [1.0, 1.0]]).expand(1, 2, 1, 2, 2).clone())
    b = loss(wild, targets)  # only the pixel without depth changed (gradient pairs need both pixels valid)
    for term in ("depth_conf", "depth_reg", "depth_grad"):
        assert torch.equal(a.terms[term], b.terms[term]), term
    expected = 0.5 * a.terms["depth"] + 0.5 * a.terms["point"] + 1.0 * a.terms["mask"] + 1.0 * a.terms["obj"]
    torch.testing.assert_close(a.total, expected)
    # Uniform logits: cross-entropy is log 4 on every pixel.
    assert math.isclose(a.terms["mask_ce"].item(), math.log(4), rel_tol=1e-6)
    # Soft Dice of each foreground class: 1 labelled pixel of 4 in each of 2 frames, probability 1/4
    # everywhere: intersection 0.5, sums 2 + 2, (2 * 0.5 + 1) / (4 + 1) = 0.4.
    assert math.isclose(a.terms["mask_dice"].item(), 0.6, rel_tol=1e-6)
    assert math.isclose(a.terms["mask"].item(), math.log(4) + 0.6, rel_tol=1e-6)


def test_mask_cross_entropy_by_hand() -> None:
    logits = torch.tensor([2.0, 0.0, 0.0, 1.0]).reshape(1, 1, 1, 4, 1, 1)
    got = HOSTLoss(hands=HANDS)(output(F=1, H=1, W=1, seg_logits=logits),
                                HOSTTargets(masks=torch.full((1, 1, 1, 1, 1), 3)))
    expected = -math.log(math.e / (math.e**2 + 2 + math.e))
    assert math.isclose(got.terms["mask_ce"].item(), expected, rel_tol=1e-6)


def test_mask_class_weights_make_the_rare_class_count_more() -> None:
    # two pixels, both predicted as background: one really background, one really object
    logits = torch.tensor([[2.0, 0.0, 0.0, 0.0], [2.0, 0.0, 0.0, 0.0]]).T.reshape(1, 1, 1, 4, 1, 2)
    masks = torch.tensor([0, 3]).reshape(1, 1, 1, 1, 2)
    nll_bg = -math.log(math.e**2 / (math.e**2 + 3))
    nll_obj = -math.log(1 / (math.e**2 + 3))
    for weights in [(1.0, 1.0, 1.0, 1.0), (1.0, 2.0, 2.0, 5.0)]:
        loss = HOSTLoss(LossWeights(mask_class_weights=weights), hands=HANDS)
        got = loss(output(F=1, H=1, W=2, seg_logits=logits), HOSTTargets(masks=masks)).terms["mask_ce"].item()
        expected = (weights[0] * nll_bg + weights[3] * nll_obj) / (weights[0] + weights[3])
        assert math.isclose(got, expected, rel_tol=1e-6)


def rot_x(angle: float) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def test_object_rotation_target_is_the_world_frame_relative_rotation() -> None:
    """With rotations that do not commute, the target is R_f R_0^T (world frame), not R_0^T R_f."""
    R0, R1 = rot_x(0.9), rot_z(0.6) @ rot_x(0.9)  # frame 1 = frame 0 turned 0.6 rad about world z
    pose = torch.eye(4).repeat(1, 2, 1, 1)
    pose[0, 0, :3, :3], pose[0, 1, :3, :3] = R0, R1
    world = torch.stack([matrix_to_rotation_6d(torch.eye(3)), matrix_to_rotation_6d(rot_z(0.6))])[None]
    body = torch.stack([matrix_to_rotation_6d(torch.eye(3)), matrix_to_rotation_6d(R0.T @ R1)])[None]
    loss = HOSTLoss(hands=HANDS)
    assert loss(output(object_rot6d=world), HOSTTargets(object_to_world=pose)).terms["obj_rot"].item() < 1e-5
    expected = geodesic_distance(R0.T @ R1, rot_z(0.6)).item() / 2
    got = loss(output(object_rot6d=body), HOSTTargets(object_to_world=pose)).terms["obj_rot"].item()
    assert expected > 0.1 and math.isclose(got, expected, rel_tol=1e-4)


def test_object_loss_by_hand() -> None:
    pose = torch.eye(4).repeat(1, 2, 1, 1)
    pose[0, 0, :3, :3], pose[0, 1, :3, :3] = rot_z(0.3), rot_z(0.8)  # relative rotation of frame 1: 0.5
    pose[0, :, :3, 3] = torch.tensor([0.3, 0.4, 0.0])
    rot6d = torch.stack([matrix_to_rotation_6d(torch.eye(3)), matrix_to_rotation_6d(rot_z(0.2))])[None]
    got = HOSTLoss(hands=HANDS)(output(object_rot6d=rot6d), HOSTTargets(object_to_world=pose))
    assert math.isclose(got.terms["obj_rot"].item(), (0.0 + 0.3) / 2, rel_tol=1e-5)
    assert math.isclose(got.terms["obj_trans"].item(), 0.5, rel_tol=1e-6)
    assert math.isclose(got.total.item(), 5 * 0.5 + got.terms["obj_rot"].item(), rel_tol=1e-6)


def test_hand_loss_by_hand_with_an_absent_hand() -> None:
    present = torch.tensor([[[True, True], [False, True]]])  # left hand absent in frame 1
    trans_pred = torch.zeros(1, 2, 2, 3)
    trans_gt = torch.zeros(1, 2, 2, 3)
    trans_gt[0, 0, 0, 0], trans_gt[0, 0, 1, 1], trans_gt[0, 1, 1, 2] = 0.1, 0.2, 0.3
    trans_pred[0, 1, 0] = 100.0  # garbage where the hand is absent
    pose_gt = torch.zeros(1, 2, 2, 16, 3)
    pose_gt[..., 0, 0] = 0.4  # global: 0.4 rad about x
    pose_gt[..., 1, 1] = 0.6  # one local joint: 0.6 rad about y
    betas_gt = torch.zeros(1, 2, 10)
    betas_gt[0, 0, 0] = 0.3
    targets = HOSTTargets(hand_betas=betas_gt, hand_pose=pose_gt, hand_trans=trans_gt, hand_present=present)
    got = HOSTLoss(hands=HANDS)(output(hand_trans=trans_pred), targets).terms
    assert math.isclose(got["hand_trans"].item(), (0.1 + 0.2 + 0.3) / 3, rel_tol=1e-5)
    assert math.isclose(got["hand_rot"].item(), 0.4, rel_tol=1e-4)
    assert math.isclose(got["hand_joint"].item(), 0.6 / 15, rel_tol=1e-4)
    assert math.isclose(got["hand_shape"].item(), (0.3 + 0.0 + 0.0) / 3, rel_tol=1e-5)
    # Vertices straight from HandModel for the three present (frame, hand) entries.
    dists = []
    for f, h in [(0, 0), (0, 1), (1, 1)]:
        hand = HANDS[("left", "right")[h]]
        pred = hand(torch.zeros(1, 10), torch.zeros(1, 16, 3), trans_pred[:, f, h]).vertices
        gt = hand(betas_gt[:, h], pose_gt[:, f, h], trans_gt[:, f, h]).vertices
        dists.append((pred - gt).norm(dim=-1).mean())
    assert math.isclose(got["hand_vert"].item(), float(sum(dists) / 3), rel_tol=1e-4)
    expected = 5 * got["hand_trans"] + got["hand_rot"] + got["hand_joint"] + got["hand_shape"] + 5 * got["hand_vert"]
    torch.testing.assert_close(got["hand"], expected)


def test_no_hand_present_gives_zero_hand_loss_with_finite_gradients() -> None:
    trans = torch.zeros(1, 2, 2, 3, requires_grad=True)
    targets = HOSTTargets(hand_betas=torch.zeros(1, 2, 10), hand_pose=torch.zeros(1, 2, 2, 16, 3),
                          hand_trans=torch.ones(1, 2, 2, 3), hand_present=torch.zeros(1, 2, 2, dtype=torch.bool))
    got = HOSTLoss(weights=LossWeights(), hands=HANDS)(output(hand_trans=trans), targets)
    assert got.total.item() == 0.0
    got.total.backward()
    assert torch.isfinite(trans.grad).all()


def test_prediction_vertices_equal_hand_model_with_full_pose() -> None:
    g = torch.Generator().manual_seed(0)
    pose = torch.randn(3, 16, 3, generator=g) * 0.5
    betas, trans = torch.randn(3, 10, generator=g), torch.randn(3, 3, generator=g) * 0.1
    hand = HANDS["right"]
    rot6d = matrix_to_rotation_6d(axis_angle_to_matrix(pose[:, 0]))
    got = hand_vertices_from_prediction(hand, betas, rot6d, pose[:, 1:], trans)
    torch.testing.assert_close(got, hand(betas, pose, trans).vertices, rtol=1e-4, atol=1e-5)


def test_rotation_conversions_and_geodesic() -> None:
    g = torch.Generator().manual_seed(0)
    aa = torch.randn(50, 3, generator=g)
    aa = aa / aa.norm(dim=-1, keepdim=True) * torch.rand(50, 1, generator=g) * 3.1
    R = axis_angle_to_matrix(aa)
    torch.testing.assert_close(rotation_6d_to_matrix(matrix_to_rotation_6d(R)), R, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(axis_angle_to_matrix(matrix_to_axis_angle(R)), R, rtol=1e-4, atol=1e-4)
    assert math.isclose(geodesic_distance(rot_z(0.7), rot_z(-0.2)).item(), 0.9, rel_tol=1e-5)
    R_req = R.clone().requires_grad_(True)
    geodesic_distance(R_req, R).sum().backward()  # zero angle: the gradient must stay finite
    assert torch.isfinite(R_req.grad).all()
    near_pi = axis_angle_to_matrix(torch.tensor([0.0, math.pi - 1e-4, 0.0]))
    torch.testing.assert_close(axis_angle_to_matrix(matrix_to_axis_angle(near_pi)), near_pi, rtol=1e-3, atol=1e-3)


def test_depth_unprojection_reprojects_to_its_pixels() -> None:
    K, w2c = ring_cameras(2, 16)
    depth = torch.rand(2, 16, 16) + 0.3
    pts = depth_to_world_points(depth, K, w2c)  # [2, 16, 16, 3]
    cam = torch.einsum("vij,vhwj->vhwi", w2c[:, :3, :3], pts) + w2c[:, None, None, :3, 3]
    torch.testing.assert_close(cam[..., 2], depth, rtol=1e-5, atol=1e-5)
    uv = torch.einsum("vij,vhwj->vhwi", K, cam)
    v, u = torch.meshgrid(torch.arange(16.0), torch.arange(16.0), indexing="ij")
    torch.testing.assert_close(uv[..., 0] / uv[..., 2], u.expand(2, 16, 16), rtol=1e-4, atol=1e-4)


def test_class_centroids_by_hand() -> None:
    """Confident pixels of a class average to its points; an unseen class falls back to the scene mean."""
    from models.host.geometry import class_centroids

    points = torch.zeros(1, 1, 2, 1, 2, 3, dtype=torch.float64)  # 2 views x 1 x 2 pixels
    points[0, 0, 0, 0, 0] = torch.tensor([1.0, 0, 0])  # view 0: object
    points[0, 0, 0, 0, 1] = torch.tensor([0.0, 2, 0])  # view 0: left hand
    points[0, 0, 1, 0, 0] = torch.tensor([3.0, 0, 0])  # view 1: object
    points[0, 0, 1, 0, 1] = torch.tensor([0.0, 0, 4])  # view 1: background
    logits = torch.full((1, 1, 2, 4, 1, 2), -60.0, dtype=torch.float64)
    logits[0, 0, 0, 3, 0, 0] = logits[0, 0, 1, 3, 0, 0] = 60.0
    logits[0, 0, 0, 1, 0, 1] = logits[0, 0, 1, 0, 0, 1] = 60.0
    got = class_centroids(points, logits, prior_pixels=1e-9)[0, 0]
    torch.testing.assert_close(got[3], torch.tensor([2.0, 0, 0], dtype=torch.float64))
    torch.testing.assert_close(got[1], torch.tensor([0.0, 2, 0], dtype=torch.float64))
    scene = points[0, 0].reshape(-1, 3).mean(0)
    torch.testing.assert_close(class_centroids(points, logits, prior_pixels=1.0)[0, 0, 2], scene)


def test_soft_dice_is_zero_for_a_perfect_guess_and_counts_a_rare_class_fully() -> None:
    from models.host.losses import soft_dice_loss

    labels = torch.zeros(1, 16, 16, dtype=torch.long)
    labels[0, 3:5, 3:5] = 3  # a rare object: 4 of 256 pixels
    labels[0, 8:, :] = 1
    labels[0, :8, 8:] = 2
    perfect = torch.nn.functional.one_hot(labels, 4).permute(0, 3, 1, 2).float() * 40.0
    assert soft_dice_loss(perfect, labels).item() < 1e-3
    blind = perfect.clone()
    blind[:, 3] = -40.0  # never predicts the object: its pixels go to the background
    blind[0, 0, 3:5, 3:5] = 40.0
    # The object's Dice is 1 / (4 + 1) (smooth 1 over its 4 pixels): loss (1 - 0.2) / 3, a quarter of
    # the total though the object is 1.6 % of the pixels.
    assert math.isclose(soft_dice_loss(blind, labels).item(), 0.8 / 3, rel_tol=1e-4)
