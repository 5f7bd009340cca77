"""Small pieces of HOPG: rigid maps, losses, fields, optimiser, appearance shapes."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from models.hopg.appearance import DecomposedAppearance, SHColourAppearance, ShadingInputs, reflect
from models.hopg.evaluate import common_pose_offset, pose_errors
from models.hopg.fields import BackgroundField, ObjectField
from models.hopg.losses import (dssim_loss, depth_normals, l1_loss, lpips_status, normal_depth_consistency,
                                pose_smoothness, pyramid_l1, ssim)
from models.hopg.optim import TemporalBatches, build_optimizer, default_learning_rates
from models.hopg.rigid import matrix_to_quat, quat_multiply, quat_to_matrix, rotation_angle, se3_exp, so3_exp
from models.hopg.sh import fibonacci_sphere

F64 = torch.float64


def test_quaternion_matrix_round_trip_and_product() -> None:
    g = torch.Generator().manual_seed(0)
    q = torch.nn.functional.normalize(torch.randn(50, 4, generator=g, dtype=F64), dim=-1)
    q = torch.where(q[:, :1] < 0, -q, q)
    torch.testing.assert_close(matrix_to_quat(quat_to_matrix(q)), q)
    a, b = q[:25], q[25:]
    torch.testing.assert_close(quat_to_matrix(quat_multiply(a, b)), quat_to_matrix(a) @ quat_to_matrix(b))


def test_se3_exp_matches_matrix_exponential_and_is_smooth_at_zero() -> None:
    g = torch.Generator().manual_seed(1)
    xi = torch.randn(10, 6, generator=g, dtype=F64) * 0.7
    twist = torch.zeros(10, 4, 4, dtype=F64)
    twist[:, :3, :3] = so3_exp(xi[:, :3]).new_zeros(10, 3, 3)
    w = xi[:, :3]
    twist[:, :3, :3] = torch.stack([torch.zeros_like(w[:, 0]), -w[:, 2], w[:, 1], w[:, 2], torch.zeros_like(w[:, 0]),
                                    -w[:, 0], -w[:, 1], w[:, 0], torch.zeros_like(w[:, 0])], -1).reshape(10, 3, 3)
    twist[:, :3, 3] = xi[:, 3:]
    torch.testing.assert_close(se3_exp(xi), torch.linalg.matrix_exp(twist))
    zero = torch.zeros(1, 6, dtype=F64, requires_grad=True)
    se3_exp(zero).sum().backward()
    assert torch.isfinite(zero.grad).all()
    assert rotation_angle(so3_exp(torch.tensor([0.0, 0.0, 0.5], dtype=F64))).item() == pytest.approx(0.5)


def test_pose_smoothness_is_zero_for_constant_velocity_and_positive_otherwise() -> None:
    # Centre moving on a line while spinning at a constant body angular velocity.
    spin = so3_exp(torch.tensor([0.05, -0.02, 0.1], dtype=F64))
    poses = torch.eye(4, dtype=F64).repeat(5, 1, 1)
    for f in range(5):
        poses[f, :3, :3] = torch.linalg.matrix_power(spin, f)
        poses[f, :3, 3] = torch.tensor([0.1, 0.0, 0.5], dtype=F64) + f * torch.tensor([0.003, 0.0, -0.002], dtype=F64)
    points = torch.randn(50, 3, dtype=F64) * 0.03
    assert pose_smoothness(poses, points).item() < 1e-20
    jolted = poses.clone()
    jolted[2] = jolted[2] @ se3_exp(torch.tensor([[0.0, 0, 0, 0.001, 0, 0]], dtype=F64))[0]
    # A 1 mm jolt of the middle frame: residuals of 2 mm (frame 3 vs 1-2) and 1 mm (frame 4 vs 2-3)
    # at every point, (4e-6 + 1e-6 + 1e-6) / 3 m^2 on average.
    assert pose_smoothness(jolted, points).item() == pytest.approx(2e-6, rel=1e-6)
    spun = poses.clone()
    spun[2] = spun[2] @ se3_exp(torch.tensor([[0.02, 0, 0, 0, 0, 0]], dtype=F64))[0]
    assert pose_smoothness(spun, points).item() > pose_smoothness(spun, points * 0.5).item() > 0  # lever arm


def test_ssim_is_one_for_identical_images_and_dssim_grows_with_noise() -> None:
    g = torch.Generator().manual_seed(2)
    img = torch.rand(2, 24, 24, 3, generator=g)
    assert ssim(img, img).item() == pytest.approx(1.0, abs=1e-5)
    small = dssim_loss(img + 0.02 * torch.randn(img.shape, generator=g), img)
    large = dssim_loss(img + 0.2 * torch.randn(img.shape, generator=g), img)
    assert 0 < small < large


def _checkered_disc(disc_shift: int, texture_shift: int, size: int = 64) -> torch.Tensor:
    """[1, H, W, 3]: a disc with a 2-px checker on a dark background, disc and checker shifted along x."""
    y, x = torch.meshgrid(torch.arange(size), torch.arange(size), indexing="ij")
    inside = ((x - size / 2 - disc_shift) ** 2 + (y - size / 2) ** 2) < (size / 4) ** 2
    checker = (((x - texture_shift) // 2 + y // 2) % 2).float()
    img = torch.where(inside, 0.2 + 0.6 * checker, torch.full_like(checker, 0.1))
    return img[None, ..., None].expand(1, size, size, 3)


def test_pyramid_l1_weighs_the_outline_more_than_the_texture() -> None:
    still = _checkered_disc(0, 0)
    texture_slid = _checkered_disc(0, 3)  # the checker moves inside the disc, the outline stays
    moved = _checkered_disc(3, 3)  # disc and checker move together
    pools = (4, 8, 16)
    assert pyramid_l1(still, still, pools).item() == 0.0
    # At full resolution the slid texture costs almost what the moving object costs (the
    # texture's edges dominate) ...
    assert l1_loss(texture_slid, still) > 0.8 * l1_loss(moved, still)
    # ... on the coarse levels the checker averages out and mostly the outline counts (0.13).
    assert pyramid_l1(texture_slid, still, pools) < 0.25 * pyramid_l1(moved, still, pools)


def test_depth_normals_of_a_plane_and_consistency_loss_zero_for_matching_normals() -> None:
    H = W = 16
    K = torch.tensor([[[20.0, 0, 8], [0, 20.0, 8], [0, 0, 1]]], dtype=F64)
    n_true = torch.nn.functional.normalize(torch.tensor([0.3, -0.2, -1.0], dtype=F64), dim=0)
    # Plane n.X = -0.5: depth along each pixel ray.
    v, u = torch.meshgrid(torch.arange(H, dtype=F64), torch.arange(W, dtype=F64), indexing="ij")
    rays = torch.stack([(u - 8) / 20, (v - 8) / 20, torch.ones_like(u)], -1)
    depth = (-0.5 / (rays @ n_true))[None]
    n, valid = depth_normals(depth, K)
    assert valid[0, 1:-1, 1:-1].all()
    torch.testing.assert_close(n[0][valid[0]], n_true.expand(int(valid.sum()), 3), atol=1e-9, rtol=0)
    rendered = n_true.expand(1, H, W, 3) * 0.7  # not renormalised, like the renderer's
    alpha = torch.ones(1, H, W, dtype=F64)
    assert normal_depth_consistency(rendered, depth, alpha, K).item() < 1e-12
    tilted = torch.nn.functional.normalize(n_true + torch.tensor([0.3, 0, 0], dtype=F64), dim=0).expand(1, H, W, 3)
    assert normal_depth_consistency(tilted, depth, alpha, K).item() > 0.01


def test_lpips_is_reported_off_without_local_weights(tmp_path: Path) -> None:
    loss, report = lpips_status(None)
    assert loss is None and report.startswith("LPIPS off")
    loss, report = lpips_status(tmp_path / "missing.pth")
    assert loss is None and "not found" in report


def test_reflection_about_camera_facing_normal() -> None:
    w = torch.nn.functional.normalize(torch.tensor([[[1.0, 0.0, 1.0]]]), dim=-1)
    for n in (torch.tensor([[0.0, 0.0, 1.0]]), torch.tensor([[0.0, 0.0, -1.0]])):
        r = reflect(w, n)
        torch.testing.assert_close(r, torch.nn.functional.normalize(torch.tensor([[[-1.0, 0.0, 1.0]]]), dim=-1))


def test_appearance_models_give_per_view_colours() -> None:
    n, v = 30, 4
    means = 0.05 * fibonacci_sphere(n, torch.float32)
    rot = quat_to_matrix(torch.nn.functional.normalize(torch.randn(n, 4), dim=-1))
    inputs = ShadingInputs(means, rot, torch.eye(3), torch.tensor([[0.0, 0, 1], [1, 0, 0], [0, 1, 0], [0, 0, -1]]))
    for app in (DecomposedAppearance(torch.full((n, 3), 0.5)), SHColourAppearance(torch.full((n, 3), 0.5))):
        c = app(inputs)
        assert c.shape == (v, n, 3) and (c >= 0).all()
        c.sum().backward()
    base = SHColourAppearance(torch.full((n, 3), 0.4))
    torch.testing.assert_close(base(inputs), torch.full((v, n, 3), 0.4))


def test_object_field_pose_refinement_and_pruning() -> None:
    n = 100
    normals = fibonacci_sphere(n, torch.float32)
    base = torch.eye(4, dtype=F64).repeat(3, 1, 1)
    base[:, 0, 3] = torch.tensor([0.0, 0.1, 0.2], dtype=F64)
    obj = ObjectField(0.05 * normals, normals, torch.full((n, 3), 0.5), base)
    torch.testing.assert_close(obj.poses().double(), base)
    s = obj.splats(1, torch.tensor([[0.0, 0.0, 1.0]]))
    torch.testing.assert_close(s.means, 0.05 * normals + torch.tensor([0.1, 0, 0]))
    # Surfel z axis = the given normal.
    torch.testing.assert_close(quat_to_matrix(s.quats)[..., 2], normals, atol=1e-6, rtol=0)
    with torch.no_grad():
        obj.pose_rotation[2] = torch.tensor([0.0, 0.0, math.pi / 2])
        obj.opacity_logit[:10] = -10.0
    R = obj.poses()[2, :3, :3]
    torch.testing.assert_close(R, torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]), atol=1e-6, rtol=0)
    assert obj.prune(0.05) == 10 and obj.num_gaussians == 90
    assert obj.appearance.num_gaussians == 90


@pytest.mark.parametrize("appearance", ["decomposed", "baseline"])
def test_split_replaces_each_chosen_surfel_by_two_smaller_children_on_its_plane(appearance) -> None:
    n = 60
    normals = fibonacci_sphere(n, dtype=torch.float32)
    colours = torch.rand(n, 3, generator=torch.Generator().manual_seed(3)) * 0.8 + 0.1
    obj = ObjectField(0.05 * normals, normals, colours, torch.eye(4, dtype=F64)[None], appearance=appearance)
    means, scales, quats = obj.means.detach().clone(), obj.scales().detach().clone(), obj.quats.detach().clone()
    reflect0 = obj.appearance.reflectance().detach().clone()
    chosen = torch.tensor([3, 17, 42])
    assert obj.split(chosen, torch.Generator().manual_seed(0)) == 3
    assert obj.num_gaussians == n + 3 and obj.appearance.num_gaussians == n + 3
    kept = [i for i in range(n) if i not in chosen.tolist()]
    torch.testing.assert_close(obj.means[:n - 3].detach(), means[kept])  # the others are untouched
    children = torch.cat([chosen, chosen])
    offsets = obj.means[n - 3:].detach() - means[children]
    assert (offsets.norm(dim=-1) > 0).all()
    assert ((offsets * normals[children]).sum(-1).abs() < 1e-6).all()  # on the parent's tangent plane
    assert (offsets.norm(dim=-1) < 4 * scales[children].max(-1).values).all()
    torch.testing.assert_close(obj.scales()[n - 3:].detach(), scales[children] / 1.6)
    torch.testing.assert_close(obj.quats[n - 3:].detach(), quats[children])
    torch.testing.assert_close(obj.appearance.reflectance()[n - 3:].detach(), reflect0[children])


def test_background_sphere_faces_inward_and_is_label_zero() -> None:
    bg = BackgroundField(torch.zeros(3), radius=5.0, count=300)
    s = bg.splats(2)
    assert s.colors.shape == (2, 300, 3) and (s.labels == 0).all()
    torch.testing.assert_close(s.means.norm(dim=-1), torch.full((300,), 5.0))
    inward = -(s.means / 5.0)
    torch.testing.assert_close(quat_to_matrix(s.quats)[..., 2], inward, atol=1e-6, rtol=0)


def test_optimizer_has_one_group_per_parameter_kind_with_its_rate() -> None:
    normals = fibonacci_sphere(20, torch.float32)
    obj = ObjectField(normals, normals, torch.full((20, 3), 0.5), torch.eye(4, dtype=F64)[None])
    opt = build_optimizer({"object": obj, "bg": BackgroundField(torch.zeros(3), count=10)}, {"means": 1e-6})
    rates = {g["name"]: g["lr"] for g in opt.param_groups}
    assert rates["means"] == 1e-6
    assert rates["pose_rotation"] == default_learning_rates()["pose_rotation"]
    assert {"specular_mlp", "environment", "transfer", "colour_logit", "pose_translation"} <= set(rates)
    n_params = sum(len(g["params"]) for g in opt.param_groups)
    assert n_params == len(list(obj.parameters())) + 1  # a static background learns its colours only
    learnt = build_optimizer({"bg": BackgroundField(torch.zeros(3), count=10, learn_scales=True)})
    assert {g["name"] for g in learnt.param_groups} == {"log_scales", "colour_logit"}
    frozen = build_optimizer({"object": obj}, frozen=("pose_rotation", "pose_translation"))
    assert "pose_rotation" not in {g["name"] for g in frozen.param_groups}


def test_temporal_batches_are_five_consecutive_frames() -> None:
    batches = TemporalBatches(12, 5, seed=0)
    seen = set()
    for _ in range(50):
        b = batches.sample()
        assert len(b) == 5 and b == list(range(b[0], b[0] + 5)) and 0 <= b[0] <= 7
        seen.add(b[0])
    assert len(seen) > 3
    assert TemporalBatches(3, 5).sample() == [0, 1, 2]


def test_temporal_batches_cover_every_frame_evenly_and_resume_from_their_position() -> None:
    batches = TemporalBatches(30, 5, seed=3)
    drawn = [batches.sample() for _ in range(300)]
    counts = np.bincount(np.concatenate(drawn), minlength=30)
    assert counts.min() >= 0.8 * 300 * 5 / 30, counts  # uniform starts: the end frames ~1/26 of that
    resumed = TemporalBatches(30, 5, seed=3)
    resumed.position = 123
    assert [resumed.sample() for _ in range(5)] == drawn[123:128]


def test_surface_displacement_of_a_rod_is_its_shift_and_small_for_a_roll() -> None:
    import trimesh

    from models.hopg.evaluate import surface_displacement_mm

    rod = trimesh.sample.sample_surface(trimesh.creation.cylinder(radius=0.007, height=0.13, sections=64), 4000,
                                        seed=0)[0]
    truth = np.eye(4)[None].repeat(2, 0)
    shifted = truth.copy()
    shifted[:, :3, 3] = [0.0, 6e-4, 8e-4]  # 1 mm
    assert surface_displacement_mm(shifted, truth, rod) == pytest.approx([1.0, 1.0], rel=1e-9)
    turned = truth.copy()
    turned[0, :3, :3] = so3_exp(torch.tensor([0.0, 0.0, math.radians(1.0)], dtype=torch.float64)).numpy()  # roll
    turned[1, :3, :3] = so3_exp(torch.tensor([math.radians(1.0), 0.0, 0.0], dtype=torch.float64)).numpy()  # pitch
    roll, pitch = surface_displacement_mm(turned, truth, rod)
    assert 0.9 * 7 * math.radians(1.0) < roll <= 7 * math.radians(1.0) + 1e-9  # r theta on its side, less on the caps
    assert pitch > 5 * roll


def test_near_symmetry_axis_finds_the_axis_of_revolution_and_none_for_a_box() -> None:
    import trimesh

    from models.hopg.evaluate import near_symmetry_axis

    def axis_of(mesh: trimesh.Trimesh) -> np.ndarray | None:
        return near_symmetry_axis(mesh.vertices, mesh.faces, trimesh.sample.sample_surface(mesh, 4000, seed=0)[0])

    tilt = so3_exp(torch.tensor([0.3, -0.2, 0.5], dtype=F64)).numpy()
    torus = trimesh.creation.torus(0.04, 0.01)
    torus.vertices = torus.vertices @ tilt.T  # axis: z turned by tilt
    assert abs(axis_of(torus) @ tilt[:, 2]) > 0.999
    assert abs(axis_of(trimesh.creation.cylinder(radius=0.007, height=0.13))[2]) > 0.999
    assert axis_of(trimesh.creation.box([0.04, 0.07, 0.11])) is None  # every turn moves faces off themselves
    # A thin square plate turned about its normal slides its faces in their plane: only the outline moves.
    assert abs(axis_of(trimesh.creation.box([0.004, 0.1, 0.104]))[0]) > 0.999


def test_rotation_error_about_axis_splits_twist_and_swing() -> None:
    from models.hopg.evaluate import rotation_error_about_axis

    rng = np.random.default_rng(1)
    truth = se3_exp(torch.as_tensor(rng.normal(size=(6, 6)), dtype=F64)).numpy()
    axis = np.array([1.0, 2.0, -2.0]) / 3
    side = np.cross(axis, [1.0, 0.0, 0.0])
    side /= np.linalg.norm(side)  # perpendicular to the axis
    twists, swings = np.radians([0.0, 0.4, 1.0, 0.0, 2.0, 30.0]), np.radians([0.0, 0.0, 0.0, 0.7, 1.5, 10.0])
    err = np.stack([so3_exp(torch.as_tensor(s * side, dtype=F64)).numpy() @ so3_exp(torch.as_tensor(t * axis, dtype=F64)).numpy()
                    for t, s in zip(twists, swings)])  # swing after twist, object frame
    estimated = truth.copy()
    estimated[:, :3, :3] = truth[:, :3, :3] @ err
    twist, swing = rotation_error_about_axis(estimated, truth, axis)
    np.testing.assert_allclose(twist, np.degrees(twists), atol=1e-6)
    np.testing.assert_allclose(swing, np.degrees(swings), atol=1e-6)
    total, _ = pose_errors(estimated, truth)
    assert np.all(total <= twist + swing + 1e-9) and np.all(total >= np.maximum(twist, swing) - 1e-9)


def test_common_pose_offset_recovers_a_shared_offset_and_leaves_the_rest() -> None:
    rng = np.random.default_rng(0)
    truth = se3_exp(torch.as_tensor(rng.normal(size=(8, 6)), dtype=F64)).numpy()
    G = se3_exp(torch.tensor([0.02, -0.01, 0.03, 0.002, -0.001, 0.003], dtype=F64)).numpy()
    noise = se3_exp(torch.as_tensor(rng.normal(scale=1e-3, size=(8, 6)), dtype=F64)).numpy()
    estimated = truth @ G @ noise
    found = common_pose_offset(estimated, truth)
    np.testing.assert_allclose(found, G, atol=2e-3)
    rot, trans = pose_errors(estimated @ np.linalg.inv(found), truth)
    rot0, trans0 = pose_errors(estimated, truth)
    assert np.median(rot) < 0.15 * np.median(rot0) and np.median(trans) < 0.5 * np.median(trans0)


def test_error_by_region_splits_the_error_by_class_and_keeps_boundaries_apart() -> None:
    from models.hopg.evaluate import error_by_region

    labels = torch.zeros(2, 20, 20, dtype=torch.int64)
    labels[:, 5:15, 5:15] = 3  # an object square
    labels[:, 8:12, 2:8] = 1  # a hand overlapping its left side
    target = torch.full((2, 20, 20, 3), 0.5)
    pred = target.clone()
    pred[labels == 3] += 0.1  # only object pixels are wrong
    out = error_by_region(pred, target, labels)
    assert set(out) == {"background", "hands", "object", "edges"}
    assert out["background"]["error_share"] == 0.0 and out["hands"]["error_share"] == 0.0
    assert out["object"]["psnr_db"] == pytest.approx(20.0, abs=1e-4)  # 10 log10(1 / 0.01)
    assert out["object"]["error_share"] + out["edges"]["error_share"] == pytest.approx(1.0)
    assert sum(r["pixel_share"] for r in out.values()) == pytest.approx(1.0)
    # Object pixels away from every boundary: rows/cols 6-13 (64), less the 6 x 3 beside the hand.
    assert out["object"]["pixel_share"] == pytest.approx(46 / 400)


def test_a_large_tracking_cloud_is_thinned_evenly_to_the_splat_budget() -> None:
    """20k points on a 5 cm sphere -> at most 3000 voxel averages that still cover the whole sphere
    (no hole wider than a few voxels), stay on it, and keep unit outward normals; small clouds pass."""
    from scipy.spatial import cKDTree

    from tasks.hopg_inputs import thin_cloud

    rng = np.random.default_rng(0)
    normals = rng.normal(size=(20000, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    points, colours = 0.05 * normals, rng.uniform(size=(20000, 3))
    thin, thin_normals, thin_colours = thin_cloud(points, normals, colours, 3000)
    assert 1500 <= len(thin) <= 3000 and thin_colours.shape == (len(thin), 3)
    assert np.abs(np.linalg.norm(thin, axis=1) - 0.05).max() < 0.002  # averages of a small patch
    assert np.allclose(np.linalg.norm(thin_normals, axis=1), 1.0)
    assert np.all(np.sum(thin_normals * thin, axis=1) > 0)
    spacing = np.sqrt(4 * np.pi * 0.05 ** 2 / len(thin))
    assert cKDTree(thin).query(points)[0].max() < 2 * spacing
    small = (points[:100], normals[:100], colours[:100])
    assert all(a is b for a, b in zip(thin_cloud(*small, 3000), small))
