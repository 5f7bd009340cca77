"""HOST sliding-window inference: coverage, exact averaging, bounded memory, the host/ contract."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from flows.cli import app
from models.host.checkpoint import save_checkpoint
from models.host.data import resize_images
from models.host.geometry import scale_intrinsics
from models.host.testing import micro_config
from storage.asset_store import AssetStore
from storage.capture_store import CaptureStore
from tasks.host_inference import (InferenceConfig, InferenceError, infer_capture, project_to_rotation,
                                  window_starts)
from tasks.synth.capture import SynthConfig, write_synthetic_capture
from tasks.tracking_types import HOST_STAGE, read_host_predictions

FRAMES, VIEWS = 8, 3


@pytest.mark.parametrize("n,window,stride", [(8, 5, 1), (30, 5, 1), (30, 5, 3), (7, 5, 4), (5, 5, 1), (31, 4, 2)])
def test_windows_cover_every_frame_and_end_on_the_last(n: int, window: int, stride: int) -> None:
    starts = window_starts(n, window, stride)
    covered = np.zeros(n, int)
    for s in starts:
        covered[s:s + window] += 1
    assert covered.min() >= 1 and starts[0] == 0 and starts[-1] == n - window
    assert np.all(np.diff(starts) > 0) and np.all(np.diff(starts) <= stride)


def test_too_short_sequences_are_refused_clearly() -> None:
    with pytest.raises(InferenceError, match="fewer than one window"):
        window_starts(3, 5)


def test_chordal_mean_projection_recovers_a_rotation() -> None:
    R = torch.linalg.matrix_exp(torch.tensor([[0.0, -0.4, 0.2], [0.4, 0.0, -0.1], [-0.2, 0.1, 0.0]], dtype=torch.float64))
    got = project_to_rotation(3.0 * R)
    torch.testing.assert_close(got, R)
    assert torch.det(project_to_rotation(-R)).item() == pytest.approx(1.0)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("infer")
    captures = CaptureStore(root / "captures")
    capture = write_synthetic_capture(captures, SynthConfig(views=VIEWS, frames=FRAMES, size=48, seed=3), "c")
    torch.manual_seed(0)
    model = micro_config(image_size=32).setup().eval()
    # Perturb the zero-initialised regressors so averaged outputs differ from window to window.
    with torch.no_grad():
        for p in model.pose_heads.parameters():
            p.add_(0.05 * torch.randn_like(p))
    path = save_checkpoint(model, root / "micro.pt")
    return root, captures, capture, model, path


def _direct(model, capture, start: int, window: int):
    """The model on one window, inputs prepared as inference prepares them."""
    cams = capture.cameras
    S = model.config.image_size
    raw = torch.from_numpy(capture.chunk(start, window)).permute(0, 1, 4, 2, 3).float() / 255.0
    images = resize_images(raw.flatten(0, 1), S).reshape(window, VIEWS, 3, S, S)[None]
    K = scale_intrinsics(torch.from_numpy(cams.K).float(), S / capture.width, S / capture.height)[None]
    with torch.no_grad():
        return model(images, K, torch.from_numpy(cams.world_to_cam).float()[None])


def test_inference_averages_overlapping_windows_exactly_and_streams(setup) -> None:
    root, captures, capture, model, path = setup
    assets = AssetStore(root / "assets")
    # An untrained model finds no object: the gate is off here, this test is about the averaging.
    config = InferenceConfig(window=5, stride=1, batch_windows=2, min_object_views=0)
    summary = infer_capture("c", assets, captures, model=path, config=config)
    run = assets.open_run("c", summary["run_id"], mode="r")
    host = run.read_stage(HOST_STAGE)
    starts = window_starts(FRAMES, 5, 1)
    outs = {int(s): _direct(model, capture, int(s), 5) for s in starts}
    for f in (0, 3, FRAMES - 1):
        covering = [(s, f - s) for s in outs if s <= f < s + 5]
        depth = torch.stack([outs[s].depth[0, k] for s, k in covering]).mean(0)
        np.testing.assert_allclose(host["depth"][f], depth.numpy(), rtol=1e-5, atol=1e-6)
        obj = torch.stack([outs[s].seg_probs()[0, k, :, 3] for s, k in covering]).mean(0)
        np.testing.assert_allclose(host["object_mask_prob"][f], obj.numpy(), rtol=1e-5, atol=1e-6)
        trans = torch.stack([outs[s].hand_trans[0, k] for s, k in covering]).mean(0)
        np.testing.assert_allclose(host["hand_trans"][f], trans.numpy(), rtol=1e-5, atol=1e-6)
        R = project_to_rotation(sum(outs[s].hand_rotation()[0, k].double() for s, k in covering))
        from models.host.rotations import axis_angle_to_matrix

        got = axis_angle_to_matrix(torch.from_numpy(host["hand_pose"][f][:, 0]).double())
        torch.testing.assert_close(got, R, atol=1e-4, rtol=1e-4)
    # Object kinematics stay per window, in the tracking convention.
    windows, dense = read_host_predictions(host, "test")
    assert windows.window_starts.tolist() == starts.tolist() and dense.n_frames == FRAMES
    w = 2
    np.testing.assert_allclose(windows.translations[w], outs[int(starts[w])].object_trans[0].numpy(), atol=1e-5)
    np.testing.assert_allclose(windows.rotations[w, 1:], outs[int(starts[w])].object_relative_rotation()[0, 1:].numpy(),
                               atol=1e-4)
    np.testing.assert_allclose(windows.rotations[:, 0], np.broadcast_to(np.eye(3), (len(starts), 3, 3)))
    # Streaming: never more frames held than one batch of windows spans.
    assert summary["peak_frames_held"] <= 5 + config.batch_windows - 1
    assert summary["peak_frames_accumulated"] <= 5 + config.batch_windows - 1


def test_cli_infer_writes_host_and_names_a_missing_model(setup, monkeypatch) -> None:
    root, captures, capture, model, path = setup
    monkeypatch.setenv("HOSTPG_HOME", str(root))
    runner = CliRunner()
    result = runner.invoke(app, ["infer", "c", "--model", str(path), "--stride", "2", "--batch", "3",
                                 "--min-object-views", "0"])
    assert result.exit_code == 0, result.output
    gated = runner.invoke(app, ["infer", "c", "--model", str(path)])  # the untrained model finds no object
    assert gated.exit_code == 1 and "HOST found the object in 0 of 3 views" in gated.output, gated.output
    assert "windows of 5 frames" in result.output
    missing = runner.invoke(app, ["infer", "c", "--model", str(root / "nope.pt")])
    assert missing.exit_code == 1 and "nope.pt not found" in missing.output
    unknown = runner.invoke(app, ["infer", "no-such-capture", "--model", str(path)])
    assert unknown.exit_code == 1 and "no-such-capture" in unknown.output
