"""The static background as a precomputed backdrop equals rendering it jointly with the object."""

from __future__ import annotations

import math

import pytest
import torch

from models.hopg.fields import BackgroundField, ObjectField
from models.hopg.render import render
from models.hopg.render.tile import static_backdrop
from models.hopg.render.types import prepare_inputs
from models.hopg.scene import camera_centres, render_frame
from models.hopg.sh import fibonacci_sphere
from models.host.testing import ring_cameras

SIZE = 32
EXACT = ("color", "alpha", "depth", "pgsr_depth", "normals", "label_alpha")


def scene(learn_scales: bool):
    torch.manual_seed(0)
    K, w2c = ring_cameras(3, SIZE, radius=0.6)
    dirs = fibonacci_sphere(200, torch.float32)
    obj = ObjectField(0.05 * dirs, dirs, torch.rand(200, 3) * 0.8 + 0.1, torch.eye(4, dtype=torch.float64)[None],
                      appearance="baseline")
    # The joint render composites, so the backdrop it must equal is the composited one.
    bg = BackgroundField(camera_centres(w2c).mean(0), radius=5.0, count=400, learn_scales=learn_scales,
                         blend="composited")
    with torch.no_grad():
        bg.colour_logit.copy_(torch.randn_like(bg.colour_logit))
    return obj, bg, K, w2c


def test_static_backdrop_reproduces_the_background_render() -> None:
    _, bg, K, w2c = scene(False)
    s = bg.splats(3)
    out = render(s.means, s.quats, s.scales, s.opacities, s.colors, s.labels, w2c, K, SIZE, SIZE, backend="tile")
    pixel, splat, weight, constant = static_backdrop(
        prepare_inputs(s.means, s.quats, s.scales, s.opacities, s.colors, s.labels, w2c, K, SIZE, SIZE))
    colour = torch.zeros(3 * SIZE * SIZE, 3).index_add(0, pixel, weight[:, None] * bg.colours()[splat])
    torch.testing.assert_close(colour.reshape(3, SIZE, SIZE, 3), out.color.detach(), atol=2e-6, rtol=1e-5)
    torch.testing.assert_close(constant[..., :3], out.normals.detach(), atol=2e-6, rtol=1e-5)
    torch.testing.assert_close(constant[..., 3:7], out.label_alpha.detach(), atol=2e-6, rtol=1e-5)


def test_backdrop_equals_joint_rendering_in_every_map_and_gradient() -> None:
    obj, bg_fast, K, w2c = scene(False)
    _, bg_joint, _, _ = scene(True)
    fast = render_frame(obj, bg_fast, 0, w2c, K, SIZE, SIZE, backend="tile").output
    joint = render_frame(obj, bg_joint, 0, w2c, K, SIZE, SIZE, backend="tile").output
    assert bg_fast.static and not bg_joint.static
    for name in EXACT:
        torch.testing.assert_close(getattr(fast, name), getattr(joint, name), atol=2e-5, rtol=1e-5, msg=name)
    assert joint.alpha.min() > 0.9 and joint.label_alpha[..., 3].max() > 0.5  # sphere behind, object in front
    # The median depth is exact wherever the object stops most of the light.
    solid = (1 - fast.label_alpha[..., 3]) < 0.5
    assert solid.any()
    torch.testing.assert_close(fast.median_depth[solid], joint.median_depth[solid])
    target = torch.rand_like(fast.color)
    losses = [((o.color - target).abs().mean() + o.pgsr_depth.mean() + o.normals.abs().mean()) for o in (fast, joint)]
    g_fast = torch.autograd.grad(losses[0], [bg_fast.colour_logit, obj.pose_translation, obj.pose_rotation])
    g_joint = torch.autograd.grad(losses[1], [bg_joint.colour_logit, obj.pose_translation, obj.pose_rotation])
    for a, b in zip(g_fast, g_joint):
        torch.testing.assert_close(a, b, atol=1e-6, rtol=1e-4)
    # Backdrops are built once per camera and reused.
    render_frame(obj, bg_fast, 0, w2c[:2], K[:2], SIZE, SIZE, backend="tile")
    assert len(bg_fast._backdrops) == 3


def _sky(world_to_cam: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """A smooth backdrop at infinity: linear colour by ray direction (brighter upwards). [V, S, S, 3]"""
    ys, xs = torch.meshgrid(torch.arange(SIZE, dtype=torch.float32), torch.arange(SIZE, dtype=torch.float32), indexing="ij")
    pix = torch.stack([xs, ys, torch.ones_like(xs)], -1)
    rays = torch.einsum("vij,hwj->vhwi", torch.linalg.inv(K), pix)
    dirs = torch.einsum("vji,vhwj->vhwi", world_to_cam[:, :3, :3], rays)
    dirs = dirs / dirs.norm(dim=-1, keepdim=True)
    return (0.45 + 0.3 * dirs[..., 2:3] + 0.1 * dirs[..., :1]).expand(-1, -1, -1, 3) * torch.tensor([1.0, 0.9, 0.8])


def test_background_smoothness_fills_in_the_sphere_no_training_view_sees() -> None:
    # Six level cameras; training pixels are the lower halves only, so no pixel shows the upper
    # sphere, and the upper halves (the held-out pixels) need the prior. Composited, narrow
    # splats: the normalised blend's wide kernels reach into the unseen half by themselves.
    K, w2c = ring_cameras(6, SIZE, radius=0.6)
    target = _sky(w2c, K)
    seen = torch.zeros(SIZE, SIZE, dtype=torch.bool)
    seen[SIZE // 2 + 2:] = True
    unseen = torch.zeros_like(seen)
    unseen[: SIZE // 2 - 2] = True
    errors = {}
    for weight in (0.0, 0.1):
        bg = BackgroundField(camera_centres(w2c).mean(0), radius=5.0, count=600, blend="composited")
        opt = torch.optim.Adam(bg.parameters(), lr=0.05)
        for _ in range(150):
            opt.zero_grad()
            colour = bg.backdrop(w2c, K, SIZE, SIZE)[..., :3]
            loss = (colour - target).abs()[:, seen].mean() + weight * bg.smoothness()
            loss.backward()
            opt.step()
        with torch.no_grad():
            colour = bg.backdrop(w2c, K, SIZE, SIZE)[..., :3]
            errors[weight] = float(((colour - target) ** 2)[:, unseen].mean())
            assert float((colour - target).abs()[:, seen].mean()) < 0.02  # the seen half is fitted either way
    assert errors[0.1] < 0.25 * errors[0.0], errors  # measured: 0.0021 vs 0.0146


def test_background_smoothness_is_zero_for_one_colour_and_ties_neighbours_only() -> None:
    bg = BackgroundField(torch.zeros(3), radius=5.0, count=300)
    assert float(bg.smoothness()) == 0.0
    assert bg.neighbours.shape == (300, 6) and "neighbours" not in bg.state_dict()
    dirs = bg.means / 5.0
    angles = torch.acos((dirs[:, None] * dirs[bg.neighbours]).sum(-1).clamp(-1, 1))
    assert float(angles.max()) < 3 * math.sqrt(4 * math.pi / 300)  # a few spacings at most
    with torch.no_grad():
        bg.colour_logit[0] += 2.0
    assert float(bg.smoothness()) > 0.0


def test_normalised_blend_weights_are_a_partition_of_the_opacity() -> None:
    K, w2c = ring_cameras(3, SIZE, radius=0.6)
    bg = BackgroundField(camera_centres(w2c).mean(0), radius=5.0, count=400)
    assert bg.blend == "normalised"
    for v in range(3):
        pixel, splat, weight, constant, step = bg._view_backdrop(w2c[v], K[v], SIZE, SIZE, 4)
        assert step == 1  # 32 px: splats ~10 px wide, every pixel evaluated
        total = torch.zeros(SIZE * SIZE).index_add(0, pixel, weight).reshape(SIZE, SIZE)
        opacity = constant[0, ..., 3:7].sum(-1)  # the label alphas sum to the backdrop's opacity
        torch.testing.assert_close(total, opacity, atol=1e-5, rtol=1e-5)
        assert float(opacity.min()) > 0.99
        assert float(torch.bincount(pixel, minlength=SIZE * SIZE).float().mean()) > 4  # several splats per pixel


def test_normalised_blend_generalises_to_held_out_views_better_than_compositing() -> None:
    """Splats at one depth have no meaningful order: composited, a held-out camera sees the splats
    the training cameras had behind others; the normalised blend shows every view the same mean."""
    K, w2c = ring_cameras(8, SIZE, radius=0.6)
    target = _sky(w2c, K)
    train, held = [0, 1, 2, 4, 5, 6], [3, 7]
    errors = {}
    for blend in ("composited", "normalised"):
        bg = BackgroundField(camera_centres(w2c).mean(0), radius=5.0, count=600, blend=blend)
        opt = torch.optim.Adam(bg.parameters(), lr=0.05)
        for _ in range(150):
            opt.zero_grad()
            colour = bg.backdrop(w2c[train], K[train], SIZE, SIZE)[..., :3]
            ((colour - target[train]).abs().mean() + 0.1 * bg.smoothness()).backward()
            opt.step()
        with torch.no_grad():
            errors[blend] = float(((bg.backdrop(w2c[held], K[held], SIZE, SIZE)[..., :3] - target[held]) ** 2).mean())
    assert errors["normalised"] < 0.5 * errors["composited"], errors


def test_a_normalised_background_refuses_learnt_sizes_and_the_gsplat_path() -> None:
    with pytest.raises(ValueError, match="fixed splat sizes"):
        BackgroundField(torch.zeros(3), count=10, learn_scales=True, blend="normalised")
    with pytest.raises(ValueError, match="'normalised' or 'composited'"):
        BackgroundField(torch.zeros(3), count=10, blend="sorted")
    assert BackgroundField(torch.zeros(3), count=10, learn_scales=True).blend == "composited"


def test_normalised_blend_on_a_coarse_grid_matches_every_pixel() -> None:
    """The grid the wide kernels are evaluated on changes the image by far less than 8-bit steps."""
    K, w2c = ring_cameras(2, 128, radius=0.6)
    grads, images = [], []
    for grid_step in (None, 1):
        torch.manual_seed(0)
        bg = BackgroundField(camera_centres(w2c).mean(0), radius=10.0, count=1000, grid_step=grid_step)
        with torch.no_grad():
            bg.colour_logit.copy_(torch.randn_like(bg.colour_logit))
        raw = bg.backdrop(w2c, K, 128, 128)
        (raw[..., :3] * torch.linspace(0, 1, 128)[:, None, None]).sum().backward()
        images.append(raw.detach())
        grads.append(bg.colour_logit.grad)
    assert bg.grid_step_for(K[0]) == 1 and BackgroundField(torch.zeros(3), 10.0, 1000).grid_step_for(K[0]) == 4
    assert images[0].shape == images[1].shape == (2, 128, 128, images[1].shape[-1])
    diff = (images[0][..., :3] - images[1][..., :3]).abs()
    assert float(diff.max()) < 4e-3 and float(diff.mean()) < 5e-4  # random colours, linear; 8 bits: 1/255
    # Label alphas and opacity (channels 6-9, 11). The geometry channels (normals, depths) stay
    # composited per splat, a patchwork that only the normal term sees, under the foreground.
    assert float((images[0][..., [6, 7, 8, 9, 11]] - images[1][..., [6, 7, 8, 9, 11]]).abs().max()) < 1e-3
    torch.testing.assert_close(grads[0], grads[1], atol=1e-2 * float(grads[1].abs().max()), rtol=0)
