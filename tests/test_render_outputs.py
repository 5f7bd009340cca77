"""Output semantics: depths, labels, background, features, backend selection."""

from __future__ import annotations

import math

import pytest
import torch

from models.hopg.render import GsplatUnavailableError, gsplat_available, normals_to_world, render, resolve_backend
from models.hopg.render.scenes import look_at, random_scene
from models.hopg.render.types import ALPHA_MAX

W, H = 32, 24
F64 = torch.float64


def _cam(f: float = 40.0) -> tuple[torch.Tensor, torch.Tensor]:
    K = torch.tensor([[f, 0.0, 15.2], [0.0, f * 1.05, 11.7], [0.0, 0.0, 1.0]], dtype=F64)
    return torch.eye(4, dtype=F64)[None], K[None]


def _one_splat(mean, quat, scales, opacity=1.0):
    return (
        torch.tensor([mean], dtype=F64),
        torch.tensor([quat], dtype=F64),
        torch.tensor([scales], dtype=F64),
        torch.tensor([opacity], dtype=F64),
        torch.tensor([[0.2, 0.4, 0.6]], dtype=F64),
        torch.tensor([3]),
    )


@pytest.mark.parametrize("backend", ["tile", "dense"])
def test_single_opaque_facing_splat_depths(backend: str) -> None:
    w2c, K = _cam()
    out = render(*_one_splat((0.02, -0.01, 3.0), (1.0, 0.0, 0.0, 0.0), (0.4, 0.3)), w2c, K, W, H, backend=backend)
    covered = out.alpha[0] >= 0.5
    assert covered.sum() > 40
    assert abs(float(out.alpha.max()) - ALPHA_MAX) < 1e-12  # opacity 1 is clamped like 2DGS
    # PGSR depth carries its 1e-8 denominator epsilon, hence the looser bound.
    for name, tol in (("depth", 1e-9), ("median_depth", 1e-9), ("pgsr_depth", 1e-6)):
        assert (getattr(out, name)[0][covered] - 3.0).abs().max() < tol, name
    assert (out.depth[0][out.alpha[0] == 0] == 0).all()
    # Facing normal is flipped towards the camera (-z), blended by alpha.
    n = out.normals[0][covered]
    assert torch.allclose(n / out.alpha[0][covered, None], torch.tensor([0.0, 0.0, -1.0], dtype=F64))
    assert out.distortion.abs().max() < 1e-15  # one splat: no spread along the ray


@pytest.mark.parametrize("backend", ["tile", "dense"])
def test_tilted_opaque_splat_depth_is_ray_plane_hit(backend: str) -> None:
    """Expected, median and PGSR depth all equal the exact plane depth along each ray."""
    w2c, K = _cam()
    a = 0.5  # tilt 0.5 rad about x: depth varies along image rows
    mean = torch.tensor([0.0, 0.0, 2.0], dtype=F64)
    out = render(
        *_one_splat(mean.tolist(), (math.cos(a / 2), math.sin(a / 2), 0.0, 0.0), (0.5, 0.5)),
        w2c, K, W, H, backend=backend,
    )
    normal = torch.tensor([0.0, -math.sin(a), math.cos(a)], dtype=F64)
    ys, xs = torch.meshgrid(torch.arange(H, dtype=F64), torch.arange(W, dtype=F64), indexing="ij")
    rays = torch.einsum("ij,hwj->hwi", torch.linalg.inv(K[0]), torch.stack([xs, ys, torch.ones_like(xs)], -1))
    z_true = (normal @ mean) / (rays @ normal)
    covered = out.alpha[0] >= 0.5
    assert covered.sum() > 100
    assert float(z_true[covered].max() - z_true[covered].min()) > 0.3
    for name, tol in (("depth", 1e-9), ("median_depth", 1e-9), ("pgsr_depth", 1e-6)):
        assert (getattr(out, name)[0][covered] - z_true[covered]).abs().max() < tol, name


def test_median_depth_picks_the_surface_where_transmittance_crosses_half() -> None:
    w2c, K = _cam()
    args = (
        torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 2.0], [0.0, 0.0, 3.0]], dtype=F64),
        torch.tensor([[1.0, 0.0, 0.0, 0.0]] * 3, dtype=F64),
        torch.full((3, 2), 2.0, dtype=F64),
        torch.tensor([0.3, 0.4, 0.9], dtype=F64),
        torch.rand(3, 3, dtype=F64),
        torch.tensor([1, 2, 3]),
    )
    out = render(*args, w2c, K, W, H, backend="tile")
    # T: 1 -> 0.7 -> 0.42; the last splat reached with T > 0.5 is the one at z = 2.
    c = out.median_depth[0, H // 2, W // 2]
    assert abs(float(c) - 2.0) < 1e-9
    a = out.alpha[0, H // 2, W // 2]
    w = torch.tensor([0.3, 0.7 * 0.4, 0.42 * 0.9], dtype=F64)
    assert abs(float(a) - float(w.sum())) < 2e-3  # pixel is ~0.5 px off the centres
    assert abs(float(out.depth[0, H // 2, W // 2]) - float((w * torch.tensor([1.0, 2.0, 3.0], dtype=F64)).sum() / w.sum())) < 2e-3
    # 2DGS distortion: sum over pairs i > j of w_i w_j (m_i - m_j)^2 in the mapped depth.
    near, far = 0.01, 100.0
    m = far / (far - near) * (1.0 - near / torch.tensor([1.0, 2.0, 3.0], dtype=F64))
    expected = sum(w[i] * w[j] * (m[i] - m[j]) ** 2 for i in range(3) for j in range(i))
    assert abs(float(out.distortion[0, H // 2, W // 2]) / float(expected) - 1.0) < 1e-2
    far_out = render(*args, w2c, K, W, H, near=0.5, far=4.0, backend="dense")
    m = 4.0 / 3.5 * (1.0 - 0.5 / torch.tensor([1.0, 2.0, 3.0], dtype=F64))
    expected = sum(w[i] * w[j] * (m[i] - m[j]) ** 2 for i in range(3) for j in range(i))
    assert abs(float(far_out.distortion[0, H // 2, W // 2]) / float(expected) - 1.0) < 1e-2


@pytest.mark.parametrize("backend", ["tile", "dense"])
def test_label_alpha_sums_to_alpha(backend: str) -> None:
    scene = random_scene(200, num_views=2, width=W, height=H, seed=7, dtype=F64)
    out = render(*scene.args(), backend=backend)
    assert out.label_alpha.shape == (2, H, W, 4)
    assert (out.label_alpha.sum(-1) - out.alpha).abs().max() < 1e-12
    assert (out.label_alpha >= 0).all() and (out.alpha <= 1).all()
    for label in range(4):
        assert out.label_alpha[..., label].max() > 0.05, label
    # A splat labelled 2 only shows up in channel 2.
    only = render(*scene.args()[:5], torch.full_like(scene.labels, 2), *scene.args()[6:], backend=backend)
    assert (only.label_alpha[..., 2] - only.alpha).abs().max() < 1e-12


def test_background_features_and_per_view_colors() -> None:
    scene = random_scene(80, num_views=3, width=W, height=H, seed=8, dtype=F64)
    feats = torch.rand(3, 80, 5, dtype=F64)  # view-dependent, 5 channels
    bg = torch.rand(3, 5, dtype=F64)
    out = render(*scene.args()[:4], feats, *scene.args()[5:], background=bg, backend="tile")
    assert out.color.shape == (3, H, W, 5)
    empty = out.alpha == 0
    assert empty.any()
    assert torch.allclose(out.color[empty], bg[:, None, None, :].expand(3, H, W, 5)[empty])
    # Rendering one view at a time gives the same image (views are independent).
    for v in range(3):
        one = render(
            *scene.args()[:4], feats[v], scene.labels, scene.world_to_cam[v : v + 1], scene.K[v : v + 1],
            W, H, background=bg[v], backend="tile",
        )
        assert (one.color[0] - out.color[v]).abs().max() < 1e-12


def test_near_far_cull_and_visibility() -> None:
    w2c, K = _cam()
    args = (
        torch.tensor([[0.0, 0.0, 0.05], [0.0, 0.0, 2.0], [0.0, 0.0, -1.0], [50.0, 0.0, 2.0]], dtype=F64),
        torch.tensor([[1.0, 0.0, 0.0, 0.0]] * 4, dtype=F64),
        torch.full((4, 2), 0.1, dtype=F64),
        torch.full((4,), 0.9, dtype=F64),
        torch.rand(4, 3, dtype=F64),
        None,
    )
    out = render(*args, w2c, K, W, H, near=0.1, far=10.0, backend="tile")
    assert out.visible.tolist() == [[False, True, False, False]]
    assert out.depth[out.alpha > 0.5].min() > 1.99


def test_normals_to_world_inverts_camera_rotation() -> None:
    w2c = look_at(torch.tensor([1.0, 0.5, -2.0], dtype=F64), torch.zeros(3, dtype=F64))[None]
    K = _cam()[1]
    out = render(*_one_splat((0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.5, 0.5)), w2c, K, W, H, backend="tile")
    n = normals_to_world(out.normals, w2c)[0]
    hit = out.alpha[0] > 0.5
    nw = n[hit] / out.alpha[0][hit, None]
    # World normal is +-z; the camera sits at negative z, so the facing normal is -z.
    assert torch.allclose(nw, torch.tensor([0.0, 0.0, -1.0], dtype=F64), atol=1e-9)


def test_backend_selection() -> None:
    scene = random_scene(20, num_views=1, width=16, height=12, seed=1)
    auto = render(*scene.args(), backend="auto")
    picked = render(*scene.args(), backend=resolve_backend("auto", scene.means.device))
    assert torch.equal(auto.color, picked.color)
    if not gsplat_available(scene.means.device):
        with pytest.raises(GsplatUnavailableError, match="gsplat"):
            render(*scene.args(), backend="gsplat")
    with pytest.raises(ValueError, match="unknown backend"):
        render(*scene.args(), backend="nope")  # type: ignore[arg-type]


def test_input_validation() -> None:
    scene = random_scene(10, num_views=1, width=16, height=12, seed=1)
    args = list(scene.args())
    with pytest.raises(ValueError, match="scales"):
        render(*args[:2], torch.ones(10, 3), *args[3:])
    bad_labels = torch.full((10,), 4)
    with pytest.raises(ValueError, match="labels"):
        render(*args[:5], bad_labels, *args[6:])
    # Quaternions need not be normalised.
    scaled = render(*args[:1], args[1] * 3.0, *args[2:], backend="tile")
    ref = render(*args, backend="tile")
    assert (scaled.color - ref.color).abs().max() < 1e-5


@pytest.mark.parametrize("backend", ["tile", "dense"])
def test_empty_and_fully_culled_scenes_render_background(backend: str) -> None:
    scene = random_scene(6, num_views=2, width=16, height=12, seed=2, dtype=F64)
    empty = [t[:0] for t in scene.params()] + [scene.labels[:0]]
    out = render(*empty, scene.world_to_cam, scene.K, 16, 12, background=0.5, backend=backend)
    assert torch.all(out.color == 0.5) and torch.all(out.alpha == 0) and torch.all(out.depth == 0)
    assert out.visible.shape == (2, 0)
    behind = render(*scene.args()[:10], near=10.0, far=20.0, background=0.5, backend=backend)
    assert not behind.visible.any() and torch.all(behind.color == 0.5)
