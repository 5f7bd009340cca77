"""HOPG hand Gaussian field: anchoring, embedding accuracy, gradients, pose recovery, regularisers."""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from models.hand import hand_model
from models.hand.volumetric import TetProxy, canonical_tet_proxy
from models.hopg.fields import ObjectField, Splats
from models.hopg.hands import HandField, HandParameters, hand_learning_rates
from models.hopg.optim import build_optimizer
from models.hopg.render import render
from models.hopg.rigid import quat_to_matrix
from models.hopg.scene import camera_centres
from tasks.synth.rig import ring_rig

torch.set_num_threads(1)

BETAS = torch.zeros(10)


@pytest.fixture(scope="module")
def hands():
    return {"right": hand_model("right"), "left": hand_model("left")}


@pytest.fixture(scope="module")
def proxies(hands, pytestconfig) -> dict[str, TetProxy]:
    """The right hand's proxy (fTetWild, ~13 s once, then cached in .pytest_cache) and its mirror image
    for the left hand (the built-in left hand is the right one mirrored through x = 0)."""
    right = canonical_tet_proxy(hands["right"], BETAS, cache_dir=pytestconfig.cache.mkdir("hopg_tetproxy"))
    m = np.array([-1.0, 1.0, 1.0])
    left = TetProxy(side="left", betas=right.betas, tet_vertices=right.tet_vertices * m,
                    tets=right.tets[:, [0, 2, 1, 3]], rest_surface=right.rest_surface * m,
                    embed_index=right.embed_index, embed_weights=right.embed_weights,
                    embed_inside=right.embed_inside, embedding_error_max=right.embedding_error_max,
                    embedding_error_mean=right.embedding_error_mean)
    assert np.allclose(left.rest_surface, hands["left"].v_template.double().numpy(), atol=1e-7)
    return {"right": right, "left": left}


def relaxed(hand, frames: int, orient=(0.3, -0.5, 0.2)) -> torch.Tensor:
    pose = hand.pose_preset("relaxed").clone()
    pose[0] = torch.tensor(orient)
    return pose[None].repeat(frames, 1, 1)


def two_hand_field(hands, proxies, frames: int = 2, **kw) -> HandField:
    init = {"right": HandParameters(relaxed(hands["right"], frames),
                                    torch.tensor([[0.0, 0.0, 0.06]]).repeat(frames, 1), BETAS),
            "left": HandParameters(relaxed(hands["left"], frames, (0.3, 0.5, -0.2)),
                                   torch.tensor([[0.0, 0.0, -0.06]]).repeat(frames, 1), BETAS)}
    return HandField(init, proxies=proxies, **kw)


def test_gaussians_follow_a_rigid_motion_of_the_hand_exactly(hands, proxies):
    Q = Rotation.from_rotvec([0.4, -1.1, 0.7])
    s = np.array([0.05, -0.02, 0.11])
    init = {}
    for side, hand in hands.items():
        pose = relaxed(hand, 2).double()
        transl = torch.tensor([[0.01, 0.02, -0.03], [0.0, 0.0, 0.0]], dtype=torch.float64)
        j0 = hand.rest_joints()[0].double().numpy()
        # frame 1 = frame 0 moved by x -> Q x + s: the orientation rotates about the wrist joint j0.
        pose[1, 0] = torch.tensor((Q * Rotation.from_rotvec(pose[0, 0].numpy())).as_rotvec())
        transl[1] = torch.tensor(Q.apply(j0 + transl[0].numpy()) - j0 + s)
        init[side] = HandParameters(pose, transl, BETAS)
    f64 = {side: hand_model(side, dtype=torch.float64) for side in hands}  # float32 frames of mm-sized faces: ~2e-5
    field = HandField(init, proxies=proxies, hand_models=f64)
    cams = torch.tensor([[0.5, 0.0, 0.2], [0.0, -0.5, 0.3]], dtype=torch.float64)
    with torch.no_grad():
        a, b = field.splats(0, cams), field.splats(1, cams)
    Qm = torch.tensor(Q.as_matrix())
    assert a.means.shape == (field.num_gaussians, 3) and a.colors.shape == (2, field.num_gaussians, 3)
    assert set(a.labels.tolist()) == {1, 2}
    assert (a.means - b.means).norm(dim=-1).min() > 0.05  # it really moved
    assert torch.allclose(b.means, a.means @ Qm.T + torch.tensor(s), atol=1e-8, rtol=0)
    assert torch.allclose(quat_to_matrix(b.quats), Qm @ quat_to_matrix(a.quats), atol=1e-8, rtol=0)
    assert torch.equal(a.scales, b.scales) and torch.equal(a.opacities, b.opacities)


def test_baseline_sh_colour_turns_with_the_hand(hands, proxies):
    """The 3DGS-baseline colour lives in the hand's frame: moving hand and cameras together keeps it."""
    Q = Rotation.from_rotvec([-0.9, 0.3, 0.5])
    s = np.array([0.02, 0.07, -0.04])
    hand = hand_model("right", dtype=torch.float64)
    pose = relaxed(hand, 2).double()
    transl = torch.zeros(2, 3, dtype=torch.float64)
    j0 = hand.rest_joints()[0].double().numpy()
    pose[1, 0] = torch.tensor((Q * Rotation.from_rotvec(pose[0, 0].numpy())).as_rotvec())
    transl[1] = torch.tensor(Q.apply(j0) - j0 + s)
    field = HandField({"right": HandParameters(pose, transl, BETAS)}, appearance="baseline", proxies=proxies,
                      hand_models={"right": hand})
    with torch.no_grad():
        sh = field.hands["right"].appearance.sh
        sh.add_(0.3 * torch.randn(sh.shape, generator=torch.Generator().manual_seed(0), dtype=sh.dtype))
        cams = torch.tensor([[0.4, 0.1, 0.2], [-0.1, -0.5, 0.3]], dtype=torch.float64)
        a = field.splats(0, cams)
        b = field.splats(1, cams @ torch.tensor(Q.as_matrix()).T + torch.tensor(s))
        c = field.splats(1, cams)
    assert torch.allclose(a.colors, b.colors, atol=1e-8, rtol=0)
    assert (a.colors - c.colors).abs().max() > 1e-2  # the colour is view dependent
    assert torch.equal(field.reflectance_splats(0, 3).colors[0], field.hands["right"].appearance.reflectance())


def test_zero_delta_reproduces_the_hand_model_within_the_embedding_error(hands, proxies):
    torch.manual_seed(0)  # the MLP's initial offsets (up to ~0.02 mm)
    field = two_hand_field(hands, proxies, frames=2)
    posed = field.posed([1])
    for side, hand in hands.items():
        p, t, b = (torch.as_tensor(x, dtype=torch.float32) for x in field.parameters_per_frame()[side])
        plain = hand(b[None], p[1:], t[1:]).vertices
        err = (field.vertices([1])[side] - plain).norm(dim=-1).max().item()
        offset = posed[side].offsets.norm(dim=-1).max().item()
        assert offset < 5e-5  # the MLP starts near zero
        assert err < 2e-4  # 0.2 mm
        # LBS blends rotations (operator norm <= 1), so it cannot enlarge a canonical-space error.
        assert err <= proxies[side].embedding_error_max + offset + 1e-6
        assert field.faces(side).shape == hand.faces.shape


def test_image_loss_gradients_reach_pose_translation_and_mlp(hands, proxies):
    field = two_hand_field(hands, proxies, frames=2)
    rig = ring_rig(2, radius=0.4, size=(32, 32), fov_deg=50)
    w2c = torch.tensor(rig.world_to_cam, dtype=torch.float32)
    K = torch.tensor(rig.K, dtype=torch.float32)
    g = torch.Generator().manual_seed(0)
    obj = ObjectField(torch.randn(20, 3, generator=g) * 0.01, torch.randn(20, 3, generator=g),
                      torch.full((20, 3), 0.5), torch.eye(4, dtype=torch.float64)[None])
    s = Splats.cat([field.splats(0, camera_centres(w2c)), obj.splats(0, camera_centres(w2c))])
    assert s.labels.tolist().count(3) == 20
    out = render(s.means, s.quats, s.scales, s.opacities, s.colors, s.labels, w2c, K, 32, 32, backend="tile")
    assert out.label_alpha[..., 1].sum() > 1 and out.label_alpha[..., 2].sum() > 1  # both hands in view
    loss = (out.color - 0.2).abs().mean() + 0.1 * (out.label_alpha[..., 1] - 0.5).abs().mean()
    loss.backward()
    for side in ("left", "right"):
        h = field.hands[side]
        for p in (h.hand_pose, h.hand_transl):
            assert torch.isfinite(p.grad).all()
            assert p.grad[0].abs().sum() > 0 and p.grad[1].abs().sum() == 0  # only the rendered frame
        mlp = list(h.volumetric.deformation_mlp.parameters())
        assert all(torch.isfinite(p.grad).all() for p in mlp)
        assert mlp[-2].grad.abs().sum() > 0 and mlp[0].grad.abs().sum() > 0
    opt = build_optimizer({"hands": field, "object": obj}, hand_learning_rates())
    rates = {grp["name"]: (grp["lr"], len(grp["params"])) for grp in opt.param_groups}
    assert rates["deformation_mlp"] == (1e-5, 20) and rates["hand_pose"] == (2e-3, 2)
    assert rates["hand_transl"] == (3e-4, 2) and rates["log_scales"][1] == 3


def test_translation_is_recovered_from_multi_view_images(hands, proxies):
    t0 = time.perf_counter()
    right = {"right": proxies["right"]}
    pose, gt = relaxed(hands["right"], 1), torch.zeros(1, 3)
    centre = hands["right"](None, pose, gt).vertices[0].mean(0)
    rig = ring_rig(6, radius=0.35, heights=(-0.12, 0.25), size=(48, 48), fov_deg=45, target=tuple(centre.tolist()))
    w2c, K = torch.tensor(rig.world_to_cam, dtype=torch.float32), torch.tensor(rig.K, dtype=torch.float32)
    cc = camera_centres(w2c)
    kw = dict(proxies=right, with_vertices=False)  # face anchors only: 4k splats, faster
    target_field = HandField({"right": HandParameters(pose, gt, BETAS)}, **kw)
    offset = torch.tensor([[1.0, -1.0, 1.0]]) * (5e-3 / np.sqrt(3))  # 5 mm
    field = HandField({"right": HandParameters(pose, gt + offset, BETAS)}, **kw)
    h = field.hands["right"]
    h.appearance.load_state_dict(target_field.hands["right"].appearance.state_dict())
    h.volumetric.deformation_mlp.load_state_dict(target_field.hands["right"].volumetric.deformation_mlp.state_dict())

    def image(f: HandField) -> torch.Tensor:
        s = f.splats(0, cc)
        return render(s.means, s.quats, s.scales, s.opacities, s.colors, s.labels, w2c, K, 48, 48,
                      backend="tile").color

    with torch.no_grad():
        target = image(target_field)
    field.requires_grad_(False)
    h.hand_transl.requires_grad_(True)
    opt = torch.optim.Adam([h.hand_transl], lr=8e-4, eps=1e-15)
    schedule = torch.optim.lr_scheduler.ExponentialLR(opt, 0.85)
    for _ in range(12):  # measured: 0.35 mm here, 0.27-0.65 mm for other 5 mm offset directions
        loss = (image(field) - target).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        schedule.step()
    err = (torch.as_tensor(field.parameters_per_frame()["right"].transl) - gt.double()).norm().item()
    print(f"\ntranslation error 5.0 mm -> {err * 1e3:.3f} mm in {time.perf_counter() - t0:.1f} s")
    assert err < 1.5e-3


def test_regularisers_vanish_at_init_and_temporal_term_at_constant_velocity(hands, proxies):
    field = two_hand_field(hands, proxies, frames=4)
    reg = field.regularisers([0, 2])
    assert set(reg) == {"arap", "laplacian"}
    assert reg["arap"] < 1e-8 and reg["laplacian"] < 1e-13
    with torch.no_grad():
        last = field.hands["right"].volumetric.deformation_mlp.net[-1]
        last.weight.normal_(0.0, 1e-2, generator=torch.Generator().manual_seed(0))  # offsets up to ~7 mm
    reg = field.regularisers([0, 2])
    assert reg["arap"] > 1e-6 and reg["laplacian"] > 1e-10
    (reg["arap"] + reg["laplacian"]).backward()
    assert field.hands["right"].volumetric.deformation_mlp.net[-1].weight.grad.abs().sum() > 0

    velocity = torch.tensor([0.01, -0.02, 0.005])
    with torch.no_grad():
        for side in field.sides:
            field.hands[side].hand_transl.copy_(torch.arange(4.0)[:, None] * velocity)
    assert field.temporal_smoothness([0, 1, 2, 3]) < 1e-12
    assert field.temporal_smoothness([0, 1]) == 0
    accel = torch.tensor([0.002, 0.001, -0.003])
    with torch.no_grad():
        for side in field.sides:
            field.hands[side].hand_transl.copy_(torch.arange(4.0)[:, None] ** 2 * accel)
    expected = float((2 * accel).square().sum())  # every keypoint's second difference is 2 a
    assert field.temporal_smoothness([0, 1, 2, 3]).item() == pytest.approx(expected, rel=1e-3)


def test_temporal_term_leaves_out_frames_without_the_hand(hands, proxies):
    """A hand that enters in frame 2: the absent frames' parameters (parked far away) must neither
    add to the term nor pull on the present frames."""
    field = two_hand_field(hands, proxies, frames=6)
    velocity = torch.tensor([0.01, -0.02, 0.005])
    with torch.no_grad():
        for side in field.sides:
            field.hands[side].hand_transl.copy_(torch.arange(6.0)[:, None] * velocity)
        field.hands["right"].hand_transl[:2] += torch.tensor([0.3, 0.2, -0.1])  # parked off-stage
    frames = list(range(6))
    shown = np.array([False, False, True, True, True, True])
    present = {"right": shown, "left": np.ones(6, bool)}
    transl = field.hands["right"].hand_transl
    unmasked = field.temporal_smoothness(frames)
    unmasked.backward()
    assert unmasked > 1e-3 and transl.grad[2].abs().max() > 1e-3  # the jump, if absent frames counted
    transl.grad = None
    term = field.temporal_smoothness(frames, present=present)
    assert term < 1e-12  # constant velocity over the frames that show the hand
    term.backward()
    assert (transl.grad[:2] == 0).all() and transl.grad[2:].abs().max() < 1e-6  # float32 rounding only
    with pytest.raises(ValueError, match="presence covers 5 frames"):
        field.temporal_smoothness(frames, present={"right": shown[:5]})
    # a side with no triple of present frames contributes zero
    assert field.temporal_smoothness(frames, present={"right": np.zeros(6, bool), "left": np.ones(6, bool)}) < 1e-12


def test_surface_arap_regulariser_is_finite_has_mlp_gradients_and_keeps_the_state_dict(hands, proxies):
    field = two_hand_field(hands, proxies, frames=3, arap="surface")
    assert field.state_dict().keys() == two_hand_field(hands, proxies, frames=3).state_dict().keys()
    reg = field.regularisers([0, 2])
    assert set(reg) == {"arap", "laplacian"} and reg["arap"] < 1e-8  # rest = M rho_c: zero offsets cost nothing
    kept = field.volume_kept([0, 2])
    assert set(kept) == {"left", "right"} and kept["right"].shape == (2,)
    assert torch.allclose(kept["right"], torch.ones(2), atol=1e-4)
    mlp = field.hands["right"].volumetric.deformation_mlp
    with torch.no_grad():
        mlp.net[-1].weight.normal_(0.0, 1e-2, generator=torch.Generator().manual_seed(0))  # offsets up to ~7 mm
    reg = field.regularisers([0, 2])
    assert torch.isfinite(reg["arap"]) and reg["arap"] > 1e-6
    reg["arap"].backward()
    grads = [p.grad for p in mlp.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads) and mlp.net[-1].weight.grad.abs().sum() > 0
    with torch.no_grad():
        assert float(field.volume_kept([0])["right"][0]) != pytest.approx(1.0, abs=1e-6)
    with pytest.raises(ValueError, match="arap must be one of"):
        two_hand_field(hands, proxies, arap="cotangent")
