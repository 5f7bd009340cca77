"""Collision: containment and nearest points, the penetration loss, hand pairs, self collision, offline phase."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from models.hand import PRESET_NAMES, hand_model
from models.hand.collision import (
    ReferenceSurface,
    collision_loss,
    hand_hand_loss,
    penetration_loss,
    resolve_collisions,
    self_collision_loss,
)

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def hand():
    return hand_model("right")


def _box() -> trimesh.Trimesh:
    return trimesh.creation.box((0.04, 0.04, 0.04))  # centred at the origin, faces at +-2 cm


def test_box_containment_nearest_point_outward_normal_and_depth():
    ref = ReferenceSurface.of(_box())
    pts = np.array([[0.0, 0.0, 0.017], [0.0, 0.019, 0.0], [0.0, 0.0, 0.03], [0.05, 0.0, 0.0]])
    q = ref.query(pts)
    np.testing.assert_array_equal(q.inside, [True, True, False, False])
    np.testing.assert_allclose(q.nearest[0], [0, 0, 0.02], atol=1e-6)
    np.testing.assert_allclose(q.normal[:2], [[0, 0, 1], [0, 1, 0]], atol=1e-9)
    np.testing.assert_allclose(q.depth, [0.003, 0.001, 0.0, 0.0], atol=1e-6)
    assert q.max_depth == pytest.approx(0.003, abs=1e-6)
    # an inward-wound copy is re-wound: normals still point out
    box = _box()
    inward = ReferenceSurface(box.vertices, box.faces[:, ::-1])
    np.testing.assert_allclose(inward.query(pts).normal[:2], q.normal[:2], atol=1e-9)


def test_open_reference_mesh_is_refused_with_its_label():
    box = _box()
    with pytest.raises(ValueError, match="lid: mesh is not closed"):
        ReferenceSurface(box.vertices, box.faces[:-2], label="lid")


def test_penetration_loss_is_squared_depth_along_the_normal_with_exact_gradient():
    ref = ReferenceSurface.of(_box())
    pts = torch.tensor([[0.005, 0.0, 0.017], [0.0, -0.016, 0.002], [0.0, 0.0, 0.03]], dtype=torch.float64,
                       requires_grad=True)
    loss, q = collision_loss(pts, ref)
    assert float(loss.detach()) == pytest.approx(0.003 ** 2 + 0.004 ** 2, rel=1e-5)
    loss.backward()
    expected = torch.tensor([[0.0, 0.0, -0.006], [0.0, 0.008, 0.0], [0.0, 0.0, 0.0]], dtype=torch.float64)
    assert torch.allclose(pts.grad, expected, atol=1e-8)  # descent moves each point out along the normal
    outside = torch.tensor([[0.0, 0.0, 0.03]], dtype=torch.float64, requires_grad=True)
    assert float(penetration_loss(outside, ref.query(outside)).detach()) == 0.0


def test_hand_hand_loss_is_zero_apart_and_positive_when_overlapping(hand):
    pose = hand.pose_preset("relaxed")[None]
    a = hand(None, pose).vertices[0]
    apart, depth_apart = hand_hand_loss(a, hand.faces, a + torch.tensor([0.0, 0.08, 0.0]), hand.faces)
    assert float(apart) == 0.0 and depth_apart == 0.0
    b = (a + torch.tensor([0.0, 0.01, 0.0])).requires_grad_(True)
    overlap, depth = hand_hand_loss(a.clone().requires_grad_(True), hand.faces, b, hand.faces)
    assert float(overlap.detach()) > 0 and 1e-3 < depth < 0.02
    overlap.backward()
    assert float(b.grad.norm()) > 0


def test_self_collision_has_no_false_positives_in_the_pose_presets(hand):
    for name in PRESET_NAMES:
        verts = hand(None, hand.pose_preset(name)[None]).vertices[0]
        loss, depth = self_collision_loss(verts, hand.part_labels, parents=hand.parents)
        assert float(loss) == 0.0 and depth == 0.0, name


def _index_into_middle(ang: float = -0.25) -> torch.Tensor:
    """Flat hand with the index finger swung (about the dorsal axis) into the middle finger."""
    pose = torch.zeros(16, 3)
    pose[1, 1] = ang
    return pose


def test_self_collision_detects_the_index_finger_inside_the_middle_finger(hand):
    verts = hand(None, _index_into_middle()[None]).vertices[0]
    loss, depth = self_collision_loss(verts, hand.part_labels, parents=hand.parents)
    assert float(loss) > 0 and depth > 3e-3


def _sphere_under_index_tip(hand, depth: float = 0.005) -> trimesh.Trimesh:
    """A 1.5 cm sphere under the index distal pad of the flat hand, pressed in by ~``depth``."""
    verts = hand(None).vertices[0].numpy()
    seg = verts[hand.part_labels.numpy() == 3]
    centroid, low = seg.mean(0), seg[:, 1].min()
    r, shift = 0.015, depth
    for _ in range(3):  # a sphere is round: correct the shift for the measured depth
        sphere = trimesh.creation.icosphere(subdivisions=3, radius=r)
        sphere.apply_translation([centroid[0], low - r + shift, centroid[2]])
        shift += depth - ReferenceSurface.of(sphere).query(verts).max_depth
    return sphere


def test_resolve_collisions_removes_5mm_penetration_with_small_displacement(hand):
    sphere = _sphere_under_index_tip(hand)
    betas, pose, transl = torch.zeros(10), torch.zeros(16, 3), torch.zeros(3)
    new_pose, new_transl, report = resolve_collisions(hand, betas, pose, transl, sphere, iterations=60, lr=5e-3)
    print(f"\n{report}")
    assert 4.5 <= report.max_penetration_before_mm <= 5.5 and report.penetrating_vertices_before > 0
    assert report.max_penetration_after_mm <= 1.0
    assert report.mean_displacement_mm <= 3.0
    assert 0 < report.iterations <= 60  # stops once free of penetration
    assert new_pose.shape == pose.shape and new_transl.shape == transl.shape
    # the report describes the returned parameters
    verts = hand(betas[None], new_pose[None], new_transl[None]).vertices[0]
    q = ReferenceSurface.of(sphere).query(verts)
    assert q.max_depth * 1e3 == pytest.approx(report.max_penetration_after_mm, abs=1e-3)
    start = hand(betas[None], pose[None], transl[None]).vertices[0]
    assert float((verts - start).norm(dim=-1).mean()) * 1e3 == pytest.approx(report.mean_displacement_mm, abs=1e-3)


def test_resolve_collisions_pulls_a_freed_hand_back_to_the_surface(hand):
    """Adam's first free iterate overshoots; the pull-back keeps the hand free with less travel,
    and a little less of the returned deltas penetrates again (it stopped near the surface)."""
    sphere = ReferenceSurface.of(_sphere_under_index_tip(hand))
    betas, pose, transl = torch.zeros(10), torch.zeros(16, 3), torch.zeros(3)
    _, _, overshoot = resolve_collisions(hand, betas, pose, transl, sphere, iterations=60, pullback_steps=0)
    new_pose, new_transl, report = resolve_collisions(hand, betas, pose, transl, sphere, iterations=60)
    assert overshoot.max_penetration_after_mm == 0.0 and report.max_penetration_after_mm == 0.0
    assert report.mean_displacement_mm < 0.95 * overshoot.mean_displacement_mm
    shorter = hand(betas[None], (pose + 0.9 * (new_pose - pose))[None], (transl + 0.9 * (new_transl - transl))[None])
    assert sphere.query(shorter.vertices[0]).max_depth > 0


def test_resolve_collisions_removes_self_penetration(hand):
    pose = _index_into_middle()
    new_pose, _, report = resolve_collisions(hand, torch.zeros(10), pose, torch.zeros(3), None, iterations=40,
                                             self_collision=True)
    print(f"\n{report}")
    assert report.self_penetration_before_mm > 3.0
    assert report.self_penetration_after_mm <= 1.0
    assert report.self_penetration_after_mm < report.self_penetration_before_mm
