"""The shipped HOST model: small, safe to load, documented, and it learned something real."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import torch
import zarr
from typer.testing import CliRunner

from flows.cli import app
from models.host.checkpoint import load_checkpoint, read_checkpoint
from models.host.config import host_config
from models.host.data import CaptureTensors
from storage.capture_store import CaptureStore
from tasks.host_evaluation import score_host_outputs
from tasks.host_inference import SHIPPED_MODEL, InferenceConfig, run_inference
from tasks.synth.capture import SynthConfig, write_synthetic_capture

CARD = SHIPPED_MODEL.parent / "MODEL_CARD.md"
HAND_IOU_FLOOR = 0.1  # the shipped model scores 0.17 on this capture (left / right apart); all background scores 0
OBJECT_IOU_FLOOR = 0.2  # the shipped model: 0.33 (the model before it: 0, it never predicted the object)
DEPTH_VS_CONSTANT = 0.95  # the shipped model: 0.94 of the constant on this capture


def test_shipped_checkpoint_is_small_plain_and_the_tiny_preset() -> None:
    assert SHIPPED_MODEL.stat().st_size <= 20 * 2**20
    config, state, meta = read_checkpoint(SHIPPED_MODEL)  # weights_only load: tensors and strings only
    assert config == host_config("tiny")
    assert all(torch.isfinite(v).all() for v in state.values())
    assert meta["steps"] > 1000
    card = CARD.read_text()
    assert "hostpg train" in card and "Held-out metrics" in card
    assert f'"image_size": {config.image_size}' in card and f'"width": {config.width}' in card


@pytest.fixture(scope="module")
def scored(tmp_path_factory):
    """The shipped model on an unseen synthetic capture (seed outside the training range)."""
    store = CaptureStore(tmp_path_factory.mktemp("shipped"))
    capture = write_synthetic_capture(store, SynthConfig(views=6, frames=6, size=96, seed=777), "unseen")
    group = zarr.open_group(zarr.storage.MemoryStore(), mode="w", zarr_format=3)
    run_inference(capture, load_checkpoint(SHIPPED_MODEL), group, InferenceConfig(window=5, batch_windows=2))
    return capture, group, score_host_outputs(group, capture)


def test_shipped_model_finds_the_object_and_measures_depth_better_than_trivial_answers(scored) -> None:
    capture, group, metrics = scored
    labels = np.asarray(group["seg_prob"][:], np.float32).argmax(axis=2)
    background_share = float((labels == 0).mean())
    assert 0.5 < background_share < 0.99  # neither all background nor all foreground
    assert metrics.values["hand_iou"] > HAND_IOU_FLOOR, metrics.values  # all-background scores 0
    assert metrics.values["object_iou"] > OBJECT_IOU_FLOOR, metrics.values
    # Against the best constant depth for this very capture (its own median foreground depth).
    gt = CaptureTensors.load(capture, host_config("tiny").image_size)
    fg = (gt.masks > 0) & (gt.depth > 0)
    d = gt.depth[fg]
    constant = float(((d - d.median()).abs() / d).mean())
    assert metrics.values["depth_absrel"] < DEPTH_VS_CONSTANT * constant, (metrics.values, constant)


def test_demo_runs_the_pipeline_on_host_predictions_and_scores_it(tmp_path: Path, monkeypatch) -> None:
    """The default demo: the ingested capture (no gt/) through the whole flow on HOST's outputs,
    then scored against the synthetic copy. The run may fail at a later stage on such a small
    capture; if it does, the failure names the stage and its reason, and HOST's figures still print."""
    monkeypatch.setenv("HOSTPG_HOME", str(tmp_path))
    result = CliRunner().invoke(app, ["demo", "--views", "6", "--frames", "6", "--size", "96", "--hands", "1",
                                      "--hopg-steps", "2"])
    assert result.exit_code == 0, result.output
    assert "3/4 process_capture demo: HOST" in result.output and "no gt/" in result.output
    assert re.search(r"host_inference\s+.\s+succeeded", result.output), result.output
    assert "4/4 scores of run" in result.output and "HOST object mask IoU" in result.output
    assert "HOST depth AbsRel (fg)" in result.output
    done = re.search(r"done in [\d.]+ s: (succeeded|failed \((\w+): .+\))", result.output.replace("\n", " "))
    assert done, result.output
    if done.group(1) == "succeeded":
        assert "object_rotation_err_deg" in result.output and "quality.heldout_psnr_db" in result.output
    else:
        assert done.group(2) in ("pose_graph", "icp", "hopg", "export", "quality"), result.output
