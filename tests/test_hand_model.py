"""HandModel forward pass: template, skinning locality, mirroring, gradients, shape, presets."""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch

from models.hand import (
    KEYPOINT_NAMES,
    OPENPOSE_ORDER,
    PARENTS,
    PRESET_NAMES,
    SHAPE_COMPONENTS,
    HandModel,
    hand_model,
)
from models.hand.procedural import procedural_right_hand

MIRROR = torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64)


@pytest.fixture(scope="module")
def right() -> HandModel:
    return hand_model("right", dtype=torch.float64)


@pytest.fixture(scope="module")
def left() -> HandModel:
    return hand_model("left", dtype=torch.float64)


def _subtree(j: int) -> list[int]:
    out = [j]
    for k in range(len(PARENTS)):
        if PARENTS[k] in out:
            out.append(k)
    return out


def test_template_generation_is_deterministic_and_cached():
    # speed is measured in benchmarks, not here; this checks the result and that builds are shared
    a, b = procedural_right_hand.__wrapped__(), procedural_right_hand.__wrapped__()  # uncached builds
    np.testing.assert_array_equal(a.v_template, b.v_template)
    np.testing.assert_array_equal(a.faces, b.faces)
    hand_model("right")
    hits = procedural_right_hand.cache_info().hits
    hand_model("right")
    assert procedural_right_hand.cache_info().hits == hits + 1  # the second model reuses the template


def test_template_stats(right: HandModel):
    V = right.num_vertices
    assert 1000 <= V <= 3000
    assert right.faces.dtype == torch.int64 and right.faces.shape[1] == 3
    assert int(right.faces.min()) == 0 and int(right.faces.max()) == V - 1
    out = right()
    kp = out.keypoints[0]
    wrist_to_middle_tip = float(torch.linalg.norm(kp[KEYPOINT_NAMES.index("middle_tip")] - kp[0]))
    assert 0.18 <= wrist_to_middle_tip <= 0.19
    # MANO-like rest frame: fingers along -x, thumb on +z, palm facing -y
    assert float(kp[18, 0]) < -0.17
    assert float(kp[16, 2]) > 0.04 and float(kp[20, 2]) < -0.03
    w = right.weights
    assert torch.all(w >= 0) and torch.allclose(w.sum(1), torch.ones(V, dtype=w.dtype))
    assert torch.allclose(right.j_regressor.sum(1), torch.ones(16, dtype=w.dtype))
    counts = torch.bincount(right.part_labels, minlength=16)
    assert torch.all(counts >= 30)  # every segment owns a real patch of skin
    assert right.parents_array.tolist() == PARENTS.tolist()


@pytest.mark.parametrize("side", ["right", "left"])
def test_zero_pose_zero_shape_is_template(side):
    hand = hand_model(side)
    out = hand(betas=torch.zeros(2, 10), pose=torch.zeros(2, 16, 3), transl=torch.zeros(2, 3))
    assert out.vertices.shape == (2, hand.num_vertices, 3)
    assert torch.allclose(out.vertices, hand.v_template.expand(2, -1, -1), atol=1e-7)
    assert torch.allclose(out.joints[0], hand.rest_joints(), atol=1e-7)
    assert out.keypoints.shape == (2, 21, 3)
    assert torch.allclose(out.keypoints[0, 16:], hand.v_template[hand.tip_ids])


@pytest.mark.parametrize("joint", [0, 1, 2, 3, 5, 8, 12, 13, 14, 15])
def test_rotating_one_joint_moves_only_what_it_skins(right: HandModel, joint: int):
    pose = torch.zeros(1, 16, 3, dtype=torch.float64)
    pose[0, joint] = torch.tensor([0.3, -0.2, 0.6], dtype=torch.float64)
    moved = torch.linalg.norm(right(pose=pose).vertices[0] - right.v_template, dim=1)
    influence = right.weights[:, _subtree(joint)].sum(1)
    still = moved[influence == 0]
    assert joint == 0 or still.numel() > 100
    assert still.numel() == 0 or float(still.max()) < 1e-12
    # vertices bound mostly to the joint itself really move (rotation of ~0.7 rad;
    # only skin right on the rotation axis stays put)
    strong = right.weights[:, joint] > 0.5
    assert int(strong.sum()) > 20
    assert float(moved[strong].median()) > 3e-3
    assert float((moved[strong] > 2e-4).float().mean()) > 0.95
    # and the joint's own position is unchanged by its own rotation
    assert torch.allclose(right(pose=pose).joints[0, joint], right.rest_joints()[joint], atol=1e-12)


def test_left_is_mirror_of_right(right: HandModel, left: HandModel):
    g = torch.Generator().manual_seed(0)
    betas = torch.randn(3, 10, generator=g, dtype=torch.float64)
    pose = 0.4 * torch.randn(3, 16, 3, generator=g, dtype=torch.float64)
    transl = 0.1 * torch.randn(3, 3, generator=g, dtype=torch.float64)
    r = right(betas, pose, transl)
    # mirror through x = 0: points (x, y, z) -> (-x, y, z), axis-angle (x, y, z) -> (x, -y, -z)
    l = left(betas, pose * -MIRROR, transl * MIRROR)
    assert torch.allclose(l.vertices, r.vertices * MIRROR, atol=1e-10)
    assert torch.allclose(l.keypoints, r.keypoints * MIRROR, atol=1e-10)
    # faces are re-wound so both hands have outward normals (positive volume)
    for hand, verts in ((right, r.vertices[0]), (left, l.vertices[0])):
        tri = verts[hand.faces]
        vol = torch.einsum("fi,fi->f", tri[:, 0], torch.cross(tri[:, 1], tri[:, 2], dim=1)).sum() / 6
        assert float(vol) > 1e-4  # positive, > 100 cm^3 for any plausible shape


def test_global_orientation_about_wrist_then_translation(right: HandModel):
    from models.hand.lbs import axis_angle_to_matrix

    betas = torch.linspace(-1, 1, 10, dtype=torch.float64)[None]
    hand_pose = torch.zeros(1, 16, 3, dtype=torch.float64)
    hand_pose[0, 1:] = 0.2
    rv = torch.tensor([[0.7, -1.1, 0.4]], dtype=torch.float64)
    t = torch.tensor([[0.3, -0.2, 0.5]], dtype=torch.float64)
    local = right(betas, hand_pose)
    posed = hand_pose.clone()
    posed[0, 0] = rv[0]
    out = right(betas, posed, t)
    R = axis_angle_to_matrix(rv)[0]
    wrist = local.joints[0, 0]
    expect = (local.vertices[0] - wrist) @ R.T + wrist + t[0]
    assert torch.allclose(out.vertices[0], expect, atol=1e-10)
    assert torch.allclose(out.joints[0, 0], wrist + t[0], atol=1e-12)


def test_gradients_flow_gradcheck():
    hand = hand_model("right", dtype=torch.float64)
    g = torch.Generator().manual_seed(1)
    betas = (0.5 * torch.randn(1, 10, generator=g, dtype=torch.float64)).requires_grad_()
    pose = (0.3 * torch.randn(1, 16, 3, generator=g, dtype=torch.float64)).requires_grad_()
    transl = (0.05 * torch.randn(1, 3, generator=g, dtype=torch.float64)).requires_grad_()
    sel = torch.linspace(0, hand.num_vertices - 1, 10).long()  # a spread of vertices over the hand
    kp = [3, 8, 15, 16, 20]  # keypoints at the ends of every kind of chain

    def f(b, p, t):
        out = hand(b, p, t)
        return torch.cat([out.vertices[:, sel].reshape(-1), out.keypoints[:, kp].reshape(-1)])

    assert torch.autograd.gradcheck(f, (betas, pose, transl), eps=1e-6, atol=1e-6)
    loss = hand(betas, pose, transl).vertices.square().sum()
    loss.backward()
    for x in (betas, pose, transl):
        assert x.grad is not None and torch.isfinite(x.grad).all() and float(x.grad.abs().sum()) > 0


def test_gradient_finite_at_zero_pose(right: HandModel):
    pose = torch.zeros(1, 16, 3, dtype=torch.float64, requires_grad=True)
    right(pose=pose).vertices.sum().backward()
    assert torch.isfinite(pose.grad).all() and float(pose.grad.abs().sum()) > 0


def _measure(hand: HandModel, betas: torch.Tensor) -> dict[str, float]:
    out = hand(betas=betas[None])
    k, v = out.keypoints[0], out.vertices[0]
    part = hand.part_labels
    seg = lambda a, b: float(torch.linalg.norm(k[a] - k[b]))  # noqa: E731
    palm = v[part == 0]
    return {
        "length": seg(0, 18),
        "middle_finger": seg(4, 18),
        "palm_length": seg(0, 4),
        "palm_width": seg(1, 7),
        "finger_width": float(v[part == 5][:, 2].max() - v[part == 5][:, 2].min()),
        "finger_depth": float(v[part == 5][:, 1].max() - v[part == 5][:, 1].min()),
        "palm_thickness": float(palm[:, 1].max() - palm[:, 1].min()),
        "thumb": seg(13, 16),
        "index": seg(1, 17),
        "ring": seg(10, 19),
        "pinky": seg(7, 20),
    }


def test_shape_components_change_what_they_name(right: HandModel):
    names = [n for n, _ in SHAPE_COMPONENTS]
    base = _measure(right, torch.zeros(10, dtype=torch.float64))

    def rel(component: str, key: str) -> float:
        b = torch.zeros(10, dtype=torch.float64)
        b[names.index(component)] = 1.0
        return _measure(right, b)[key] / base[key] - 1.0

    sigma = dict(SHAPE_COMPONENTS)
    assert rel("overall_size", "length") == pytest.approx(sigma["overall_size"], rel=1e-6)
    assert rel("palm_width", "palm_width") == pytest.approx(sigma["palm_width"], rel=0.1)
    assert abs(rel("palm_width", "middle_finger")) < 0.005
    assert rel("finger_length", "middle_finger") == pytest.approx(sigma["finger_length"], rel=0.05)
    assert abs(rel("finger_length", "palm_length")) < 0.005
    assert rel("finger_thickness", "finger_depth") > 0.8 * sigma["finger_thickness"]
    assert rel("finger_thickness", "finger_width") > 0.3 * sigma["finger_thickness"]  # sqrt: keeps finger gaps
    assert rel("palm_length", "palm_length") == pytest.approx(sigma["palm_length"], rel=0.1)
    assert rel("palm_thickness", "palm_thickness") > 0.6 * sigma["palm_thickness"]
    assert rel("thumb_length", "thumb") > 0.8 * sigma["thumb_length"]
    assert abs(rel("thumb_length", "middle_finger")) < 0.005
    assert rel("index_vs_ring_length", "index") > 0.8 * sigma["index_vs_ring_length"]
    assert rel("index_vs_ring_length", "ring") < -0.8 * sigma["index_vs_ring_length"]
    assert rel("little_finger_length", "pinky") > 0.8 * sigma["little_finger_length"]
    # shape directions are linearly independent
    s = right.shapedirs.reshape(-1, 10)
    assert torch.linalg.matrix_rank(s) == 10


def test_pose_presets(right: HandModel, left: HandModel):
    assert set(PRESET_NAMES) == {"flat", "relaxed", "fist", "power_grasp", "pinch"}
    flat = right.pose_preset("flat")
    assert flat.shape == (16, 3) and torch.all(flat == 0)
    kp = {n: right(pose=right.pose_preset(n)[None]).keypoints[0] for n in PRESET_NAMES}
    tips = slice(17, 21)
    reach = {n: torch.linalg.norm(kp[n][tips] - kp[n][0], dim=1) for n in PRESET_NAMES}
    assert torch.all(reach["fist"] < 0.75 * reach["flat"])
    assert torch.all(reach["relaxed"] < reach["flat"]) and torch.all(reach["relaxed"] > reach["power_grasp"])
    assert float(torch.linalg.norm(kp["pinch"][16] - kp["pinch"][17])) < 0.02  # thumb tip meets index tip
    assert float(torch.linalg.norm(kp["power_grasp"][16] - kp["power_grasp"][17])) > 0.03
    # left presets are the mirror images
    for n in PRESET_NAMES:
        lp = left.pose_preset(n)
        assert torch.allclose(lp, right.pose_preset(n) * -MIRROR, atol=1e-9)
    with pytest.raises(KeyError):
        right.pose_preset("jazz_hands")


def test_keypoint_tables():
    assert len(KEYPOINT_NAMES) == 21 and KEYPOINT_NAMES[0] == "wrist"
    assert sorted(OPENPOSE_ORDER) == list(range(21))
    assert [KEYPOINT_NAMES[i] for i in OPENPOSE_ORDER[1:5]] == ["thumb_cmc", "thumb_mcp", "thumb_ip", "thumb_tip"]


def test_dtype_device_and_batch_forms():
    hand = HandModel.procedural("right", device="cpu", dtype=torch.float64)
    assert hand.v_template.dtype == torch.float64
    pose = 0.1 * torch.ones(4, 48, dtype=torch.float64)
    out = hand(pose=pose)
    assert out.vertices.shape == (4, hand.num_vertices, 3)
    assert torch.allclose(out.vertices, hand(pose=pose.reshape(4, 16, 3)).vertices)
    hand32 = hand.to(torch.float32)
    assert hand32(pose=pose.float()).vertices.dtype == torch.float32
    assert hand32.faces.dtype == torch.int64


def test_interpolate_pose_batched_fractions_match_scalar_calls() -> None:
    from models.hand import interpolate_pose

    hand = hand_model("right")
    a, b = hand.pose_preset("relaxed").numpy(), hand.pose_preset("fist").numpy()
    fractions = np.random.default_rng(0).uniform(0, 1, size=(4, 16))
    batched = interpolate_pose(a, b, fractions)
    for k in range(4):
        for j in range(16):
            np.testing.assert_allclose(batched[k, j], interpolate_pose(a, b, fractions[k, j])[j], atol=1e-12)
    np.testing.assert_allclose(interpolate_pose(a, b, 0.0), a, atol=1e-12)
    np.testing.assert_allclose(interpolate_pose(a, b, 1.0), b, atol=1e-9)
    with pytest.raises(ValueError, match="expected a scalar"):
        interpolate_pose(a, b, np.zeros(5))
