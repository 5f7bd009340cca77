"""Multi-view consensus of class maps on a scene with known masks, and the HOST-stage failure."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from storage.capture_store import CaptureStore
from tasks.host_consensus import ViewConsensus, project_distorted, rig_focus
from tasks.synth.capture import SynthConfig, write_synthetic_capture
from tasks.tracking_types import DepthCameras


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    store = CaptureStore(tmp_path_factory.mktemp("consensus"))
    return write_synthetic_capture(store, SynthConfig(views=12, frames=2, size=64, seed=5, supersample=1), "scene")


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def test_projection_matches_opencv_and_the_focus_is_the_rig_centre() -> None:
    import cv2

    rng = np.random.default_rng(0)
    cam = np.c_[rng.uniform(-0.2, 0.2, (50, 2)), rng.uniform(0.4, 0.8, 50)]
    K = np.array([[120.0, 0.0, 31.5], [0.0, 118.0, 30.0], [0.0, 0.0, 1.0]])
    dist = np.array([-0.12, 0.03, 0.001, -0.002, 0.01])
    ref, _ = cv2.projectPoints(cam, np.zeros(3), np.zeros(3), K, dist)
    assert np.abs(project_distorted(cam, K, dist) - ref[:, 0]).max() < 1e-9
    from tasks.synth.rig import ring_rig

    rig = ring_rig(8, radius=0.6, target=(0.05, -0.02, 0.1))
    assert np.allclose(rig_focus(rig.world_to_cam), [0.05, -0.02, 0.1], atol=1e-6)


def test_consensus_repairs_swapped_hands_and_stray_foreground(capture) -> None:
    """Exact masks stay nearly exact; left / right swapped in a quarter of the views, a missed
    object and stray foreground pixels come out closer to the truth than they went in."""
    c = capture.cameras
    cams = DepthCameras(c.K, c.dist, c.world_to_cam, capture.height, capture.width)
    fuse = ViewConsensus(cams)
    gt = capture.group["gt"]
    masks, depth = np.asarray(gt["masks"][:, 0]), np.asarray(gt["depth"][:, 0])
    exact = np.eye(4, dtype=np.float32)[masks].transpose(0, 3, 1, 2)
    noisy = exact.copy()
    for v in (1, 4, 7):  # swapped hands
        noisy[v, [1, 2]] = noisy[v, [2, 1]]
    rng = np.random.default_rng(0)
    stray = (rng.random(masks.shape) < 0.03) & (masks == 0)  # backdrop called "object"
    noisy[:, 0][stray], noisy[:, 3][stray] = 0.0, 1.0
    fused_exact, fused_noisy = fuse.fuse(exact, depth), fuse.fuse(noisy, depth)
    for k in (1, 2, 3):
        truth = masks == k
        assert _iou(fused_exact.argmax(1) == k, truth) > 0.85, k
        assert _iou(fused_noisy.argmax(1) == k, truth) > _iou(noisy.argmax(1) == k, truth), k
    # Most stray pixels away from the true outline are background again. Not all: with 12 views the
    # hull that the other views agree on is looser than the object, and a stray pixel whose ray
    # crosses that looseness keeps its label (backdrop depth is unsupervised, so depth cannot veto it).
    import cv2

    near = np.stack([cv2.dilate((m > 0).astype(np.uint8), np.ones((7, 7), np.uint8)) > 0 for m in masks])
    assert (fused_noisy.argmax(1)[stray & ~near] == 0).mean() > 0.6
    assert np.allclose(fused_noisy.sum(1), 1.0, atol=1e-5)


def test_host_stage_fails_with_the_count_when_no_object_is_found(tmp_path, capture) -> None:
    """A model that never predicts the object: the HOST stage itself says so, with the view count."""
    from models.host.checkpoint import save_checkpoint
    from models.host.testing import micro_config
    from storage.asset_store import AssetStore
    from tasks.host_inference import InferenceConfig, InferenceError, infer_capture

    torch.manual_seed(0)
    model = micro_config().setup().eval()
    with torch.no_grad():  # an injected fault: the object logit is hopeless everywhere
        out_conv = model.dense_heads.dense_head.scratch.output_conv2[2]
        out_conv.bias[6 + 3] = -1e4
    path = save_checkpoint(model, tmp_path / "blind.pt")
    store = CaptureStore(tmp_path / "captures")
    cap = write_synthetic_capture(store, SynthConfig(views=6, frames=5, size=32, seed=3, supersample=1), "blind")
    assets = AssetStore(tmp_path / "assets")
    with pytest.raises(InferenceError, match=r"HOST found the object in 0 of 6 views of blind"):
        infer_capture(cap.capture_id, assets, store, model=path, config=InferenceConfig(batch_windows=1))
    runs = assets.list_runs(cap.capture_id)
    assert len(runs) == 1 and not assets.open_run(*runs[0], mode="r").has_stage("host")  # nothing committed
