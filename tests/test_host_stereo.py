"""Multi-view stereo refinement of depth on a synthetic scene with known depth."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from storage.capture_store import CaptureStore
from tasks.host_stereo import StereoRefiner, choose_neighbours
from tasks.synth.capture import SynthConfig, write_synthetic_capture
from tasks.tracking_types import DepthCameras


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    store = CaptureStore(tmp_path_factory.mktemp("stereo"))
    capture = write_synthetic_capture(store, SynthConfig(views=12, frames=1, size=64, seed=3, supersample=1), "scene")
    c = capture.cameras
    cams = DepthCameras(c.K, c.dist, c.world_to_cam, capture.height, capture.width)
    gt = capture.group["gt"]
    images = torch.from_numpy(capture.chunk(0, 1, list(range(capture.n_views)))[0]).permute(0, 3, 1, 2).float() / 255
    return cams, images, np.asarray(gt["depth"][:, 0], np.float32), np.asarray(gt["masks"][:, 0])


def _perturbed(depth: np.ndarray, masks: np.ndarray, seed: int = 0) -> np.ndarray:
    """The true depth with a different offset per view (HOST's error is mostly such a bias), 2-5 cm."""
    rng = np.random.default_rng(seed)
    offsets = rng.choice([-1, 1], depth.shape[0]) * rng.uniform(0.02, 0.05, depth.shape[0])
    return np.where(masks > 0, depth + offsets[:, None, None], depth).astype(np.float32)


def test_neighbours_lie_in_the_angle_band(scene) -> None:
    cams = scene[0]
    axes = cams.world_to_cam[:, :3, :3][:, 2]
    for v, ns in enumerate(choose_neighbours(cams.world_to_cam, 4, 15.0, 60.0)):
        assert ns and v not in ns
        angles = np.degrees(np.arccos(np.clip(axes[ns] @ axes[v], -1, 1)))
        assert np.all((angles >= 15) & (angles <= 60)), angles


def test_sweep_recovers_depth_from_biased_guesses(scene) -> None:
    """Guesses 2-5 cm off come back to a few millimetres where the views see texture."""
    cams, images, depth, masks = scene
    guess = _perturbed(depth, masks)
    fg = (masks > 0) & (depth > 0)
    refined, moved = StereoRefiner(cams).refine(images, guess, (masks > 0).astype(np.float32))
    before = np.median(np.abs(guess - depth)[fg])
    after = np.median(np.abs(refined - depth)[fg])
    assert before > 0.02
    assert after < 0.006, after
    assert moved[fg].mean() > 0.5
    assert np.array_equal(refined[~(masks > 0)], guess[~(masks > 0)])  # background untouched


def test_geometric_filter_keeps_agreeing_pixels_and_drops_biased_ones(scene) -> None:
    cams, images, depth, masks = scene
    stereo = StereoRefiner(cams)
    fg = (masks > 0) & (depth > 0)
    exact = stereo.agreeing_views(np.where(masks > 0, depth, 0))
    biased = stereo.agreeing_views(np.where(masks > 0, _perturbed(depth, masks), 0))
    assert (exact[fg] >= 3).mean() > 0.4  # 12 views: a point is seen by few; edges blur in sampling
    assert (biased[fg] >= 3).mean() < 0.1
    dense, kept = stereo.measure(images, _perturbed(depth, masks, seed=1), (masks > 0).astype(np.float32))
    assert np.all(kept[masks == 0] == 0)
    good = kept > 0
    assert good[fg].mean() > 0.2  # about half the ceiling of the exact depth's 0.5
    kept_err, dense_err = np.median(np.abs(kept - depth)[good & fg]), np.median(np.abs(dense - depth)[fg])
    assert kept_err < 0.003 and kept_err < dense_err, (kept_err, dense_err)


def test_inference_writes_the_filtered_and_the_dense_depth(tmp_path) -> None:
    """In host/, ``depth`` (tracking's input) is the dense refined map where the filter kept a
    pixel and 0 elsewhere; background keeps HOST's depth in ``depth_dense``; off, no dense map."""
    import zarr

    from models.host.checkpoint import load_checkpoint
    from tasks.host_inference import SHIPPED_MODEL, InferenceConfig, run_inference

    capture = write_synthetic_capture(CaptureStore(tmp_path), SynthConfig(views=8, frames=3, size=48, seed=4), "c")
    model = load_checkpoint(SHIPPED_MODEL)  # a model that finds foreground, so both branches are tested
    groups = {}
    for stereo in (True, False):
        groups[stereo] = zarr.open_group(zarr.storage.MemoryStore(), mode="w", zarr_format=3)
        run_inference(capture, model, groups[stereo], InferenceConfig(window=3, stereo=stereo, min_object_views=0))
    on, off = groups[True], groups[False]
    assert on.attrs["stereo"] and not off.attrs["stereo"] and "depth_dense" not in off
    dense, kept, raw = (np.asarray(g[k][:]) for g, k in ((on, "depth_dense"), (on, "depth"), (off, "depth")))
    background = np.asarray(on["seg_prob"][:], np.float32)[:, :, 0] > 0.5
    assert background.any() and (~background).any()
    np.testing.assert_allclose(dense[background], raw[background], rtol=1e-6)
    assert np.all(kept[background] == 0)
    np.testing.assert_array_equal(kept[kept > 0], dense[kept > 0])
