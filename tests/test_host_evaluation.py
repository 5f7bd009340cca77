"""Held-out HOST metrics: exact outputs score perfectly, perturbed ones by the amount perturbed."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import zarr

from models.host.data import CaptureTensors
from storage.capture_store import CaptureStore
from tasks.host_evaluation import TrainingPrior, markdown_table, score_host_outputs, summarise
from tasks.host_inference import window_starts
from tasks.synth.capture import SynthConfig, write_synthetic_capture
from tasks.tracking_types import DepthCameras, WindowPredictions, create_host_group, write_host_windows



@pytest.fixture(scope="module")
def captures(tmp_path_factory):
    store = CaptureStore(tmp_path_factory.mktemp("eval"))
    held_out = write_synthetic_capture(store, SynthConfig(views=3, frames=7, size=64, seed=11), "held")
    train = write_synthetic_capture(store, SynthConfig(views=3, frames=7, size=64, seed=12), "train")
    return held_out, train


def exact_outputs(capture, rot_offset_deg: float = 0.0, trans_offset_m: float = 0.0, size: int | None = None) -> zarr.Group:
    """A host/ group holding the ground truth itself (optionally perturbed), at ``size`` (default: the capture's)."""
    size = size or capture.height
    gt = CaptureTensors.load(capture, size)
    group = zarr.open_group(zarr.storage.MemoryStore(), mode="w", zarr_format=3)
    cams = capture.cameras
    dc = DepthCameras.from_rig(cams.K, cams.dist, cams.world_to_cam, (capture.height, capture.width), (size, size))
    N, V = capture.n_frames, capture.n_views
    masks, depth = create_host_group(group, dc, N, 5)
    seg = group.create_array("seg_prob", shape=(N, V, 4, size, size), dtype="float16")
    labels = gt.masks.transpose(0, 1).long()  # [N, V, S, S]
    onehot = torch.nn.functional.one_hot(labels, 4).permute(0, 1, 4, 2, 3).numpy()
    seg[:] = onehot.astype(np.float16)
    masks[:] = onehot[:, :, 3].astype(np.float32)
    depth[:] = gt.depth.transpose(0, 1).numpy()
    poses = np.asarray(capture.group["gt"]["object_to_world"][:], np.float64)
    starts = window_starts(N, 5)
    c, s = np.cos(np.radians(rot_offset_deg)), np.sin(np.radians(rot_offset_deg))
    Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    rots = np.stack([[(Rz if k else np.eye(3)) @ poses[w + k, :3, :3] @ poses[w, :3, :3].T for k in range(5)]
                     for w in starts])
    trans = np.stack([[poses[w + k, :3, 3] + [trans_offset_m, 0, 0] for k in range(5)] for w in starts])
    write_host_windows(group, WindowPredictions(starts, rots, trans, N))
    group.create_array("hand_betas", data=np.repeat(gt.hand_betas.numpy()[None], N, 0))
    group.create_array("hand_pose", data=gt.hand_pose.numpy())
    group.create_array("hand_trans", data=gt.hand_trans.numpy() + [trans_offset_m, 0, 0])
    return group


def test_exact_outputs_score_perfectly_and_baselines_do_not(captures) -> None:
    held_out, train = captures
    prior = TrainingPrior.from_captures([train])
    m = score_host_outputs(exact_outputs(held_out), held_out, prior)
    assert m.values["object_iou"] == pytest.approx(1.0) and m.values["hand_iou"] == pytest.approx(1.0)
    # Masks are scored at the capture's resolution: exact labels at half of it lose their outlines.
    coarse = score_host_outputs(exact_outputs(held_out, size=held_out.height // 2), held_out, prior)
    assert 0.5 < coarse.values["object_iou"] < 0.95 and 0.5 < coarse.values["hand_iou"] < 0.95
    assert m.values["depth_absrel"] < 1e-6
    assert m.values["rotation_err_deg"] < 1e-3 and m.values["translation_err_mm"] < 1e-6
    assert m.values["mpjpe_mm"] < 1e-3 and m.values["mpjpe_rr_mm"] < 1e-3
    assert m.baselines["translation_err_mm"] > 1 and m.baselines["mpjpe_mm"] > 5
    assert m.baselines["rotation_err_deg"] > 0.5 and m.baselines["depth_absrel"] > 0.01


def test_perturbations_show_up_by_their_size(captures) -> None:
    held_out, train = captures
    prior = TrainingPrior.from_captures([train])
    m = score_host_outputs(exact_outputs(held_out, rot_offset_deg=3.0, trans_offset_m=0.007), held_out, prior)
    assert m.values["rotation_err_deg"] == pytest.approx(3.0, abs=1e-3)
    assert m.values["translation_err_mm"] == pytest.approx(7.0, abs=1e-3)
    assert m.values["mpjpe_mm"] == pytest.approx(7.0, abs=1e-2)  # every keypoint shifted by 7 mm
    assert m.values["mpjpe_rr_mm"] < 1e-3  # root-relative error ignores a global shift
    table = markdown_table(summarise([m]))
    assert "| object rotation err, deg (in window) | 3.000 |" in table
