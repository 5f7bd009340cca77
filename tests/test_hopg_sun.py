"""The key light with ray-cast shadows (models/hopg/sun.py): visibility, shading, recovery."""

from __future__ import annotations

import math

import pytest
import torch

from models.hopg.fields import OBJECT_LABEL, Splats, frame_from_normals
from models.hopg.fit import FitConfig
from models.hopg.render import render
from models.hopg.rigid import matrix_to_quat
from models.hopg.sun import SunLight, light_visibility, rig_up
from tasks.synth.rig import ring_rig

N = 1500
RADIUS, HEIGHT = 0.02, 0.05


def _ball_over_floor(n: int = N) -> Splats:
    """A ball of splats (radius 2 cm, centre 5 cm up) over a 20 cm floor of splats, normals out/up."""
    g = torch.Generator().manual_seed(0)
    d = torch.randn(n, 3, generator=g, dtype=torch.float64)
    d = d / d.norm(dim=1, keepdim=True)
    ball = d * RADIUS + torch.tensor([0.0, 0.0, HEIGHT], dtype=torch.float64)
    floor = torch.cat([(torch.rand(n, 2, generator=g, dtype=torch.float64) - 0.5) * 0.2,
                       torch.zeros(n, 1, dtype=torch.float64)], 1)
    normals = torch.cat([d, torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).expand(n, 3)])
    means = torch.cat([ball, floor])
    albedo = torch.cat([torch.full((n, 3), 0.6), torch.tensor([0.3, 0.5, 0.7]).expand(n, 3)]).double()
    return Splats(means, matrix_to_quat(frame_from_normals(normals)), torch.full((2 * n, 2), 0.002, dtype=torch.float64),
                  torch.full((2 * n,), 0.95, dtype=torch.float64), torch.zeros(1, 2 * n, 3, dtype=torch.float64),
                  torch.full((2 * n,), OBJECT_LABEL), albedo)


def _direction(deg_from_up: float, azimuth_deg: float = 30.0) -> torch.Tensor:
    a, b = math.radians(deg_from_up), math.radians(azimuth_deg)
    return torch.tensor([math.sin(a) * math.cos(b), math.sin(a) * math.sin(b), math.cos(a)], dtype=torch.float64)


def test_the_ball_shadows_the_floor_under_it_and_lights_its_own_top() -> None:
    s = _ball_over_floor()
    vis = light_visibility(s, _direction(0.0))
    floor_r = s.means[N:, :2].norm(dim=1)
    normals_z = (s.means[:N, 2] - HEIGHT) / RADIUS
    assert vis[N:][floor_r < 0.9 * RADIUS].max() < 1e-3  # the umbra
    assert vis[N:][floor_r > 1.1 * RADIUS].min() > 0.999
    assert vis[:N][normals_z > 0.1].min() > 0.999  # its neighbours do not shadow a convex surface
    assert vis[:N][normals_z < 0].max() == 0  # facing away from the light


def test_a_slanted_light_moves_the_shadow_along_the_floor() -> None:
    s = _ball_over_floor()
    l = _direction(40.0, 0.0)
    vis = light_visibility(s, l)
    offset = HEIGHT * math.tan(math.radians(40.0))  # where the ball's centre projects to, -x
    floor = s.means[N:, :2]
    under_shadow = (floor - torch.tensor([-offset, 0.0], dtype=torch.float64)).norm(dim=1) < 0.7 * RADIUS
    assert under_shadow.sum() > 10 and vis[N:][under_shadow].max() < 1e-3
    assert vis[N:][floor.norm(dim=1) < 0.3 * RADIUS].min() > 0.999  # straight under the ball is lit now


def test_the_light_visibility_gradient_matches_finite_differences_at_a_shadow_edge() -> None:
    s = _ball_over_floor()
    l = _direction(30.0, 0.0)
    floor = s.means[N:, :2]
    edge = torch.nonzero(((floor - torch.tensor([-HEIGHT * math.tan(math.radians(30.0)), 0.0], dtype=torch.float64))
                          .norm(dim=1) - RADIUS / math.cos(math.radians(30.0))).abs() < 2e-3)[:, 0] + N
    weights = torch.zeros(2 * N, dtype=torch.float64)
    weights[edge] = 1.0
    x = l.clone().requires_grad_(True)
    (light_visibility(s, x) * weights).sum().backward()
    step = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64) * 1e-5  # tilt the light towards +x (a step small
    # enough that no ray leaves or enters a caster's square: those jumps are what the gradient leaves out)
    numeric = float((light_visibility(s, l + step) - light_visibility(s, l - step)) @ weights) / 2e-5
    assert len(edge) > 10 and abs(numeric) > 1.0
    assert float(x.grad[0]) == pytest.approx(numeric, rel=0.01)


def test_shade_adds_albedo_times_visible_cosine_times_strength_and_skips_parts_without_albedo() -> None:
    s = _ball_over_floor(400)
    plain = Splats(s.means[:5] + 1.0, s.quats[:5], s.scales[:5], s.opacities[:5], torch.full((1, 5, 3), 0.25,
                   dtype=torch.float64), torch.zeros(5, dtype=torch.int64))  # a background-like part, no albedo
    both = Splats.cat([s, plain])
    sun = SunLight(_direction(20.0), strength=0.8).double()
    out = sun.shade(both)
    l = sun.direction().detach()
    normals = torch.cat([(s.means[:400] - torch.tensor([0, 0, HEIGHT], dtype=torch.float64)) / RADIUS,
                         torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).expand(400, 3)])
    vis = light_visibility(both, l)[:800]
    expected = s.albedo * (vis * (normals @ l).clamp_min(0))[:, None] * 0.8
    assert torch.allclose(out.colors[0, :800], expected, atol=1e-6)
    assert torch.equal(out.colors[0, 800:], plain.colors[0])


def test_light_direction_and_strength_are_recovered_from_images() -> None:
    """Images of the ball and floor under a slanted light; the light, started from the rig's up, is fitted."""
    rig = ring_rig(4, radius=0.35, size=(32, 32), heights=(0.1, 0.3), target=(0.0, 0.0, 0.03))
    w2c = torch.as_tensor(rig.world_to_cam, dtype=torch.float32)
    K = torch.as_tensor(rig.K, dtype=torch.float32)
    scene = _ball_over_floor(600)
    ambient = 0.3 * scene.albedo[None].expand(len(w2c), -1, -1)
    base = Splats(scene.means.float(), scene.quats.float(), scene.scales.float(), scene.opacities.float(),
                  ambient.float(), scene.labels, scene.albedo.float())

    def images(sun: SunLight) -> torch.Tensor:
        s = sun.shade(base)
        return render(s.means, s.quats, s.scales, s.opacities, s.colors, s.labels, w2c, K, 32, 32,
                      backend="tile").color

    truth = SunLight(_direction(25.0, 60.0), strength=0.9)
    with torch.no_grad():
        target = images(truth)
    sun = SunLight(rig_up(w2c), strength=0.5)
    assert math.degrees(math.acos(float(sun.direction().detach() @ truth.direction().detach()))) > 20
    opt = torch.optim.Adam([{"params": [sun.sun_direction], "lr": 2e-2}, {"params": [sun.sun_log_strength], "lr": 5e-2}])
    for _ in range(60):
        opt.zero_grad()
        (images(sun) - target).abs().mean().backward()
        opt.step()
    err = math.degrees(math.acos(min(1.0, float(sun.direction().detach() @ truth.direction().detach()))))
    assert err < 2.0
    assert torch.allclose(sun.strength(), truth.strength(), rtol=0.05)


def test_the_rig_up_is_the_mean_camera_up() -> None:
    rig = ring_rig(8, heights=(-0.1, 0.3))
    up = rig_up(torch.as_tensor(rig.world_to_cam))
    assert float(up @ torch.tensor([0.0, 0.0, 1.0], dtype=up.dtype)) > 0.99


def test_the_key_light_needs_the_decomposed_appearance() -> None:
    with pytest.raises(ValueError, match="sun_light needs the decomposed appearance"):
        FitConfig(sun_light=True, appearance="baseline")
