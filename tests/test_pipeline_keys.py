"""Stage keys decide what a re-run redoes: a change redoes its stage and everything downstream."""

from __future__ import annotations

from dataclasses import replace

import pytest

from flows.pipeline import STAGES, PipelineConfig, stage_keys
from storage.capture_store import CaptureStore
from tasks.icp import IcpConfig
from tasks.synth.capture import SynthConfig, write_synthetic_capture


@pytest.fixture(scope="module")
def captures(tmp_path_factory):
    store = CaptureStore(tmp_path_factory.mktemp("keys") / "captures")
    for seed in (1, 2):
        write_synthetic_capture(store, SynthConfig(views=3, frames=2, size=24, seed=seed, hands=0), f"c{seed}")
    return store


def _changed(a: dict, b: dict) -> list[str]:
    return [s for s in STAGES if a[s] != b[s]]


def test_a_change_redoes_its_stage_and_everything_after(captures) -> None:
    capture = captures.open("c1")
    base = stage_keys(capture, "file:m.pt@1", PipelineConfig())
    assert base == stage_keys(capture, "file:m.pt@1", PipelineConfig())  # deterministic
    assert _changed(base, stage_keys(capture, "file:m.pt@2", PipelineConfig())) == list(STAGES)
    assert _changed(base, stage_keys(captures.open("c2"), "file:m.pt@1", PipelineConfig())) == list(STAGES)
    icp = replace(PipelineConfig().track, icp=replace(IcpConfig(), max_iterations=IcpConfig().max_iterations + 1))
    assert _changed(base, stage_keys(capture, "file:m.pt@1", PipelineConfig(track=icp))) == \
        ["icp", "hopg", "export", "quality"]
    assert _changed(base, stage_keys(capture, "file:m.pt@1", PipelineConfig(profile="paper"))) == \
        ["hopg", "export", "quality"]
    assert _changed(base, stage_keys(capture, "file:m.pt@1", PipelineConfig(), {"min_heldout_psnr_db": 1})) == \
        ["quality"]
    # a checkpoint interval only changes how often the job saves, never its result
    assert stage_keys(capture, "file:m.pt@1", PipelineConfig(hopg_checkpoint_every=1)) == base
