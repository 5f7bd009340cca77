"""HOST training: data geometry, schedule, parameter groups, geometry warm-up, resume, MLflow, CLI."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
from typer.testing import CliRunner

from flows.cli import app
from models.host.data import CaptureTensors, ChunkSampler, SamplerConfig, TrainingDataError
from models.host.geometry import depth_to_world_points
from models.host.testing import MICRO_OVERRIDES
from models.host.train import TrainConfig, head_parameter_names, lr_factor, make_optimizer, train
from storage.capture_store import CaptureStore
from storage.cameras import CameraRig
from storage.settings import get_settings
from tasks.host_training import run_training
from tasks.synth.capture import SynthConfig, write_synthetic_capture

SMALL = dict(views=4, frames=7, size=64)


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> CaptureStore:
    store = CaptureStore(tmp_path_factory.mktemp("train") / "captures")
    for seed in (1, 2):
        write_synthetic_capture(store, SynthConfig(seed=seed, **SMALL), f"t{seed}")
    return store


@pytest.fixture(scope="module")
def tensors(store) -> list[CaptureTensors]:
    return [CaptureTensors.load(store.open(c), 32) for c in ("t1", "t2")]


def micro_train(**changes) -> TrainConfig:
    base = TrainConfig(preset="tiny", overrides=dict(MICRO_OVERRIDES), steps=4, lr=1e-3, warmup_steps=2,
                       geometry_warmup_steps=0, log_every=1, checkpoint_every=2,
                       sampler=SamplerConfig(frames=3, min_views=2, max_views=3))
    return replace(base, **changes)


def test_sampled_depth_lands_on_the_object_surface(store, tensors) -> None:
    """Depth at network resolution + scaled K + camera pose + inverse object pose = the mesh surface."""
    cap = store.open("t1")
    mesh_group = cap.group["gt"]["object_mesh"]
    mesh = trimesh.Trimesh(np.asarray(mesh_group["vertices"][:]), np.asarray(mesh_group["faces"][:]), process=False)
    sampler = ChunkSampler(tensors[:1], SamplerConfig(frames=3, min_views=4, max_views=4))
    batch = sampler.chunk(tensors[0], 2, [0, 1, 2, 3], jitter=False)
    t = batch.targets
    w2c = t.world_to_cam[:, None].expand(1, 3, 4, 4, 4)
    K = batch.K[:, None].expand(1, 3, 4, 3, 3)
    pts = depth_to_world_points(t.depth, K, w2c)[0]  # [F, V, S, S, 3]
    obj = (t.masks[0] == 3) & (t.depth[0] > 0)
    dists = []
    for f in range(3):
        pose = t.object_to_world[0, f].double().numpy()
        p = pts[f][obj[f]].double().numpy()
        local = (p - pose[:3, 3]) @ pose[:3, :3]
        dists.append(np.abs(trimesh.proximity.signed_distance(mesh, local)))
    d = np.concatenate(dists)
    assert len(d) > 100
    # A quarter-pixel error in K or in the resampling gives a median of ~0.5 mm here.
    assert np.median(d) < 3.5e-4 and np.percentile(d, 90) < 3e-3, (np.median(d), np.percentile(d, 90))
    assert 0.0 <= float(batch.images.min()) and float(batch.images.max()) <= 1.0


def test_sampler_draws_view_counts_in_range_and_is_deterministic(tensors) -> None:
    cfg = SamplerConfig(frames=3, min_views=2, max_views=4)
    a, b = ChunkSampler(tensors, cfg, seed=5), ChunkSampler(tensors, cfg, seed=5)
    counts = set()
    for _ in range(12):
        x, y = a.sample(2), b.sample(2)
        assert torch.equal(x.images, y.images) and x.images.shape[:2] == (2, 3)
        counts.add(x.images.shape[2])
    assert counts <= {2, 3, 4} and len(counts) >= 2


def test_captures_without_ground_truth_are_named(tmp_path) -> None:
    store = CaptureStore(tmp_path)
    K = np.array([[100.0, 0, 3.5], [0, 100.0, 3.5], [0, 0, 1]])
    rig = CameraRig(["a", "b"], np.stack([K, K]), np.zeros((2, 5)), np.stack([np.eye(4)] * 2), [8, 8], [8, 8])
    with store.create("plain", rig, 1, 8, 8, 30.0, source="test") as w:
        w.write_frame(0, np.zeros((2, 8, 8, 3), np.uint8))
        w.commit()
    with pytest.raises(TrainingDataError, match="'plain' has no gt/"):
        CaptureTensors.load(store.open("plain"), 8)


def test_schedule_warms_up_then_decays_like_the_paper() -> None:
    cfg = TrainConfig(steps=1000, warmup_steps=100)
    assert lr_factor(0, cfg) == pytest.approx(0.01) and lr_factor(99, cfg) == pytest.approx(1.0)
    assert [lr_factor(s, cfg) for s in (100, 299, 300, 399, 400, 599, 600, 999)] == [1, 1, .5, .5, .2, .2, .1, .1]


def test_new_heads_learn_five_times_faster() -> None:
    from models.host.config import host_config

    model = host_config("tiny", **MICRO_OVERRIDES).setup()
    opt = make_optimizer(model, TrainConfig(lr=2e-4))
    rates = {g["name"]: g["lr"] for g in opt.param_groups}
    assert rates == {"base": pytest.approx(2e-4), "heads": pytest.approx(1e-3)}
    heads = head_parameter_names(model)
    assert heads and all(n.startswith("pose_heads.") for n in heads)  # the shared DPT decoder is geometry


def test_geometry_warmup_leaves_pose_heads_untouched(tensors, tmp_path) -> None:
    cfg = micro_train(steps=2, geometry_warmup_steps=2, weight_decay=0.0)
    torch.manual_seed(cfg.seed)
    from models.host.config import host_config

    before = host_config("tiny", **MICRO_OVERRIDES).setup().state_dict()
    result = train(cfg, ChunkSampler(tensors, cfg.sampler, seed=0), tmp_path)
    after = result.model.state_dict()
    pose = [k for k in after if k.startswith("pose_heads.")]
    assert all(torch.equal(before[k], after[k]) for k in pose)
    assert not torch.equal(before["aggregator.blocks.0.spatial.attn.qkv.weight"],
                           after["aggregator.blocks.0.spatial.attn.qkv.weight"])


def test_resumed_training_equals_an_uninterrupted_run(tensors, tmp_path) -> None:
    cfg = micro_train()
    whole = train(cfg, ChunkSampler(tensors, cfg.sampler, seed=0), tmp_path / "whole")
    train(cfg, ChunkSampler(tensors, cfg.sampler, seed=0), tmp_path / "split", stop_after=2)
    assert not (tmp_path / "split" / "model.pt").exists()  # stopped early: no final model yet
    resumed = train(cfg, ChunkSampler(tensors, cfg.sampler, seed=0), tmp_path / "split")
    assert resumed.steps == 4 and (tmp_path / "split" / "model.pt").exists()
    a, b = whole.model.state_dict(), resumed.model.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    with pytest.raises(ValueError, match="another training config"):
        train(replace(cfg, lr=5e-4), ChunkSampler(tensors, cfg.sampler, seed=0), tmp_path / "split")


def test_training_logs_to_mlflow(store, tmp_path) -> None:
    import mlflow

    settings = get_settings(home=tmp_path / "home")
    cfg = micro_train(steps=3)
    run_training(cfg, ["t1"], ["t2"], tmp_path / "run", settings=settings, device="cpu", progress=False,
                 store=store)
    client = mlflow.MlflowClient(tracking_uri=settings.effective_mlflow_uri)
    exp = client.get_experiment_by_name("host-training")
    (run,) = client.search_runs([exp.experiment_id])
    history = client.get_metric_history(run.info.run_id, "total")
    assert [m.step for m in history] == [1, 2, 3] and all(np.isfinite(m.value) for m in history)
    assert run.data.params["train_captures"] == "t1"
    assert "val_total" in run.data.metrics
    assert any(a.path == "model.pt" for a in client.list_artifacts(run.info.run_id))


def test_cli_train_synthesises_and_trains(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("HOSTPG_HOME", str(tmp_path))
    result = CliRunner().invoke(app, [
        "train", "--seeds", "5", "--val-seeds", "6", "--steps", "2", "--warmup", "1", "--geometry-warmup", "1",
        "--max-views", "4", "--synth-views", "4", "--synth-frames", "6", "--synth-size", "32",
        "--out", str(tmp_path / "run")])
    assert result.exit_code == 0, result.output
    assert (tmp_path / "run" / "model.pt").exists() and "trained 2 steps" in result.output
    rows = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert rows and np.isfinite(rows[-1]["total"])
    bad = CliRunner().invoke(app, ["train", "--seeds", "9-3"])
    assert bad.exit_code == 1 and "end before start" in bad.output
