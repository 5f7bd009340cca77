"""The per-capture pipeline without the orchestrator: stage keys, the run to work in, and one
function per stage that skips itself when its key is unchanged.

A stage's key hashes its own config with its upstream stage's key; the capture's content hash
and the HOST model version sit at the root. A committed stage whose recorded key equals the
new one is skipped, so a re-run redoes only what changed and everything downstream of it. The
run itself is identified by the root key (capture content, model version, prediction source):
another model gets another run, and its results never overwrite the first model's.

Prefect (flows/process.py) wraps each ``run_<stage>`` in a task; tests call them directly.
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Literal

from storage.asset_store import AssetRun, AssetStore
from storage.capture_store import Capture, CaptureStore
from storage.manifest import Manifest
from storage.registry import CHAMPION, ModelChoice, champion, file_version
from storage.settings import Settings, get_settings
from tasks.gt_predictions import NoiseModel
from tasks.host_inference import SHIPPED_MODEL, InferenceConfig, infer_capture, resolve_model
from tasks.track import TrackConfig, files_dir, icp_stage, pose_graph_stage, write_gt_noise_host

log = logging.getLogger(__name__)

Predictions = Literal["host", "gt-noise"]
STAGES = ("host_inference", "pose_graph", "icp", "hopg", "export", "quality")
# the asset-store subgroup each stage commits (quality writes quality/)
STAGE_GROUP = {"host_inference": "host", "pose_graph": "pgo", "icp": "track", "hopg": "hopg",
               "export": "export", "quality": "quality"}
# The run's own stage_states/stage_timings are the asset store's, per subgroup (host, pgo, ...);
# the pipeline keeps its stages' states and timings (skips included) beside them.
PIPELINE_STATES, PIPELINE_TIMINGS = "pipeline_states", "pipeline_timings"
PIPELINE_VERSION = 1  # bump when a stage's outputs change meaning, so every cache misses once


class StageFailed(RuntimeError):
    """A stage failed for a reason that a retry cannot fix; ``reason`` names the stage."""

    def __init__(self, stage: str, reason: str) -> None:
        super().__init__(f"{stage}: {reason}")
        self.stage, self.reason = stage, reason

    def __reduce__(self):  # Ray and Prefect move exceptions between processes by pickling
        return (StageFailed, (self.stage, self.reason))


@dataclass(frozen=True)
class PipelineConfig:
    """Everything that decides a capture's outputs.

    predictions: ``host`` runs the HOST network; ``gt-noise`` (synthetic captures only) writes
    ground truth plus tracking noise as host/ instead, so every later stage runs for real on
    known inputs (the tests, and the batch figures while the shipped HOST is weak).
    """

    profile: str = "cpu"
    predictions: Predictions = "host"
    seed: int = 0
    hopg_steps: int | None = None
    hopg_checkpoint_every: int | None = None
    inference: InferenceConfig = field(default_factory=InferenceConfig)
    track: TrackConfig = field(default_factory=TrackConfig)
    noise: NoiseModel = field(default_factory=NoiseModel)


def _hash(*parts: Any) -> str:
    blob = json.dumps(parts, sort_keys=True, default=str).encode()
    return "blake2b:" + hashlib.blake2b(blob, digest_size=16).hexdigest()


def resolve_host_model(model: str | Path | None, settings: Settings) -> ModelChoice:
    """``champion`` (the registry's, else the shipped checkpoint), ``shipped``, or a path."""
    if model in (None, "", CHAMPION):
        chosen = champion(settings)
        if chosen is not None:
            return chosen
        log.info("the model registry has no champion; using the shipped checkpoint")
        model = SHIPPED_MODEL
    elif model == "shipped":
        model = SHIPPED_MODEL
    path = resolve_model(model)
    return ModelChoice(path, file_version(path))


def stage_keys(capture: Capture, model_version: str, config: PipelineConfig,
               quality: dict[str, Any] | None = None) -> dict[str, str]:
    """The chained cache key of every stage (module docstring)."""
    host_part = asdict(config.noise) if config.predictions == "gt-noise" else \
        {"model": model_version, "inference": asdict(config.inference)}
    keys = {"host_inference": _hash(PIPELINE_VERSION, capture.content_hash, config.predictions, host_part,
                                    config.track.window_size, config.track.stride)}
    keys["pose_graph"] = _hash(keys["host_inference"], asdict(config.track.pose_graph))
    keys["icp"] = _hash(keys["pose_graph"], asdict(config.track.icp), asdict(config.track.tsdf),
                        config.track.ambiguous_fraction)
    keys["hopg"] = _hash(keys["icp"], config.profile, config.seed, config.hopg_steps)  # checkpoints change nothing
    keys["export"] = _hash(keys["hopg"])
    keys["quality"] = _hash(keys["export"], quality or {})
    return keys


@dataclass
class CaptureJob:
    """One capture's pipeline state: where it works and what each stage's key is."""

    capture_id: str
    run_id: str
    model: ModelChoice
    config: PipelineConfig
    keys: dict[str, str]
    settings: Settings

    def stores(self) -> tuple[CaptureStore, AssetStore, Manifest]:
        s = self.settings
        return CaptureStore(s.captures_dir), AssetStore(s.assets_dir), Manifest(s.manifest_dir)

    def open(self) -> tuple[Capture, AssetRun]:
        captures, assets, _ = self.stores()
        return captures.open(self.capture_id), assets.open_run(self.capture_id, self.run_id)

    def to_dict(self) -> dict[str, Any]:
        """Small and JSON-able: what travels between Prefect tasks and to Ray workers."""
        return {"capture_id": self.capture_id, "run_id": self.run_id, "model_path": str(self.model.path),
                "model_version": self.model.version, "keys": self.keys}


def prepare_job(capture_id: str, config: PipelineConfig, model: str | Path | None = CHAMPION,
                settings: Settings | None = None) -> CaptureJob:
    """Open the capture, pick the model, compute the keys and find (or create) the run.

    Raises StageFailed("capture", ...) when the capture cannot be opened."""
    from storage.capture_store import CaptureError

    settings = settings or get_settings()
    captures, assets, manifest = CaptureStore(settings.captures_dir), AssetStore(settings.assets_dir), \
        Manifest(settings.manifest_dir)
    try:
        capture = captures.open(capture_id)
    except CaptureError as exc:
        raise StageFailed("capture", str(exc)) from exc
    if config.predictions == "gt-noise" and not capture.has_ground_truth:
        raise StageFailed("capture", f"capture {capture_id!r} has no gt/; --predictions gt-noise needs a "
                                     "synthetic capture")
    chosen = resolve_host_model(model, settings) if config.predictions == "host" else ModelChoice(Path("-"), "gt-noise")
    keys = stage_keys(capture, chosen.version, config, settings.quality.model_dump())
    run = None
    for cid, run_id in reversed(assets.list_runs(capture_id)):
        candidate = assets.open_run(cid, run_id)
        if candidate.attrs.get("pipeline_key") == keys["host_inference"]:
            run = candidate
            break
    if run is None:
        run = assets.create_run(capture_id, model_version=chosen.version, config_hash=keys["host_inference"],
                                extra_attrs={"pipeline_key": keys["host_inference"], "stage_keys": {},
                                             "predictions": config.predictions, "profile": config.profile})
    manifest.update(capture_id, run.run_id, kind="run", asset_path=str(run.path), model_version=chosen.version,
                    capture_path=str(capture.path), n_views=capture.n_views, n_frames=capture.n_frames,
                    height=capture.height, width=capture.width, content_hash=capture.content_hash)
    return CaptureJob(capture_id, run.run_id, chosen, config, keys, settings)


def is_done(run: AssetRun, stage: str, key: str) -> bool:
    """True when the stage is committed with this very key (then it is skipped)."""
    return run.has_stage(STAGE_GROUP[stage]) and run.attrs.get("stage_keys", {}).get(stage) == key


def run_stage(job: CaptureJob, stage: str, work: Callable[[Capture, AssetRun], dict[str, Any]],
              input_errors: tuple[type[BaseException], ...] = ()) -> dict[str, Any]:
    """Run one stage unless its key is unchanged; record its state and timing as they happen.

    ``input_errors``: exceptions that mean the inputs are wrong, re-raised as StageFailed (no retry).
    Other exceptions propagate unchanged, so the orchestrator may retry them.
    """
    capture, run = job.open()
    _, _, manifest = job.stores()
    key = job.keys[stage]
    if is_done(run, stage, key):
        run.merge_attr(PIPELINE_STATES, {stage: "skipped"})
        manifest.update(job.capture_id, job.run_id, stage_states={stage: "skipped"})
        return {"stage": stage, "skipped": True}
    run.merge_attr(PIPELINE_STATES, {stage: "running"})
    manifest.update(job.capture_id, job.run_id, stage_states={stage: "running"})
    started = time.perf_counter()
    try:
        summary = work(capture, run)
    except input_errors as exc:
        _record_failure(job, run, manifest, stage, str(exc))
        raise StageFailed(stage, str(exc)) from exc
    except BaseException as exc:
        _record_failure(job, run, manifest, stage, f"{type(exc).__name__}: {exc}")
        raise
    seconds = time.perf_counter() - started
    run.merge_attr("stage_keys", {stage: key})
    run.merge_attr(PIPELINE_TIMINGS, {stage: seconds})
    run.merge_attr(PIPELINE_STATES, {stage: "succeeded"})
    manifest.update(job.capture_id, job.run_id, stage_states={stage: "succeeded"},
                    stage_timings={stage: seconds})
    return {"stage": stage, "skipped": False, "seconds": seconds,
            **{k: v for k, v in summary.items() if isinstance(v, (int, float, str, bool)) or v is None}}


def _record_failure(job: CaptureJob, run: AssetRun, manifest: Manifest, stage: str, reason: str) -> None:
    run.merge_attr(PIPELINE_STATES, {stage: "failed"})
    run.merge_attr("pipeline_errors", {stage: reason})
    run.merge_attr("stage_keys", {stage: None})
    manifest.update(job.capture_id, job.run_id, stage_states={stage: "failed"})


# ---- the stages' work -----------------------------------------------------------------------------
def host_inference_work(job: CaptureJob) -> Callable[[Capture, AssetRun], dict[str, Any]]:
    def work(capture: Capture, run: AssetRun) -> dict[str, Any]:
        if job.config.predictions == "gt-noise":
            return write_gt_noise_host(run, capture, job.config.noise, job.config.track, job.keys["host_inference"])
        captures, assets, _ = job.stores()
        out = infer_capture(job.capture_id, assets, captures, model=job.model.path, config=job.config.inference,
                            device=job.settings.torch_device, run=run, config_hash=job.keys["host_inference"])
        return {"windows": out["windows"], "seconds": out["seconds"]}
    return work


def pose_graph_work(job: CaptureJob) -> Callable[[Capture, AssetRun], dict[str, Any]]:
    return lambda capture, run: pose_graph_stage(run, capture, job.config.track, config_hash=job.keys["pose_graph"])


def icp_work(job: CaptureJob) -> Callable[[Capture, AssetRun], dict[str, Any]]:
    return lambda capture, run: icp_stage(run, capture, job.config.track, config_hash=job.keys["icp"])


def hopg_work(job: CaptureJob, device: str | None = None, stop_after: int | None = None
              ) -> Callable[[Capture, AssetRun], dict[str, Any]]:
    def work(capture: Capture, run: AssetRun) -> dict[str, Any]:
        from dataclasses import replace

        from tasks.hopg import profile_named, run_hopg

        _, assets, _ = job.stores()
        profile = profile_named(job.config.profile)
        if job.config.hopg_checkpoint_every:
            profile = replace(profile, checkpoint_every=job.config.hopg_checkpoint_every)
        out = run_hopg(capture, assets, profile=profile, seed=job.config.seed, steps=job.config.hopg_steps,
                       device=device or job.settings.torch_device, run=run, stop_after=stop_after)
        if "stopped_at_step" in out:
            raise RuntimeError(f"hopg stopped at step {out['stopped_at_step']} (checkpoint kept)")
        return out
    return work


def export_work(job: CaptureJob) -> Callable[[Capture, AssetRun], dict[str, Any]]:
    def work(capture: Capture, run: AssetRun) -> dict[str, Any]:
        from tasks.export import export_stage

        return export_stage(run, capture)
    return work


def quality_work(job: CaptureJob) -> Callable[[Capture, AssetRun], dict[str, Any]]:
    def work(capture: Capture, run: AssetRun) -> dict[str, Any]:
        from tasks.quality import quality_stage

        return quality_stage(run, capture, job.settings.quality)
    return work


def input_errors() -> tuple[type[BaseException], ...]:
    """Errors that mean bad inputs: recorded and final, never retried."""
    from tasks.hopg_inputs import HopgInputError
    from tasks.host_inference import InferenceError
    from tasks.tracking_types import TrackingInputError

    from storage.capture_store import CaptureError
    from storage.chunk_io import ChunkError
    from tasks.export import ExportError

    return (HopgInputError, InferenceError, TrackingInputError, CaptureError, ChunkError, ExportError)


def finish(job: CaptureJob, success: bool, reason: str | None) -> dict[str, Any]:
    """Record the capture's outcome in the run and the manifest; returns the run's summary."""
    _, run = job.open()
    _, _, manifest = job.stores()
    run.set_outcome(success, reason)
    attrs = run.attrs
    metrics = {k: float(v) for k, v in attrs.get("metrics", {}).items() if v is not None}
    manifest.update(job.capture_id, job.run_id, success=success, failure_reason=reason, metrics=metrics,
                    size_bytes=run.size_bytes(), **({"clear": ("failure_reason",)} if success else {}))
    return {"capture_id": job.capture_id, "run_id": job.run_id, "success": success, "failure_reason": reason,
            "model_version": job.model.version, "stage_states": attrs.get(PIPELINE_STATES, {}),
            "stage_timings": attrs.get(PIPELINE_TIMINGS, {}), "metrics": metrics,
            "asset_path": str(run.path), "files": str(files_dir(run))}


__all__ = ["PipelineConfig", "CaptureJob", "StageFailed", "STAGES", "prepare_job", "run_stage", "stage_keys",
           "resolve_host_model", "finish", "is_done", "input_errors"]
