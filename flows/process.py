"""The processing flows: ``process_capture`` (one capture, every stage) and ``process_batch``.

Each stage is a Prefect task that takes and returns small dicts (ids, keys, summaries); the
arrays stay in the stores. Transient faults are retried by Prefect; bad inputs fail at once with
their reason (flows.pipeline.StageFailed). HOPG jobs run on Ray (flows.hopg_jobs), in parallel
across the captures of a batch, while the flow keeps preparing the next captures. MLflow is
written from the flow process only (flows.tracking). One failed capture never stops the others:
the batch ends with every capture either succeeded or failed with a named reason.
"""

from __future__ import annotations

import contextvars
import logging
import time
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger, task
from prefect.cache_policies import NO_CACHE
from prefect.context import get_run_context

from flows.hopg_jobs import HopgPool, JobOutcome
from flows.pipeline import (PIPELINE_STATES, CaptureJob, PipelineConfig, StageFailed, export_work, finish, host_inference_work,
                            icp_work, input_errors, pose_graph_work, prepare_job, quality_work, run_stage)
from flows.tracking import BatchTracker
from storage.capture_store import CaptureStore
from storage.manifest import Manifest
from storage.settings import Settings, get_settings

log = logging.getLogger(__name__)


def _retry_transient(task, task_run, state) -> bool:
    """Retry unless the inputs are at fault (StageFailed): those fail the same way every time."""
    try:
        state.result()
    except StageFailed:
        return False
    except Exception:
        return True
    return False


def _stage_task(name: str, work_factory):
    settings = get_settings()

    @task(name=name, retries=settings.stage_retries, retry_delay_seconds=settings.stage_retry_delay_s,
          retry_condition_fn=_retry_transient, timeout_seconds=settings.stage_timeout_s, cache_policy=NO_CACHE,
          log_prints=False)
    def stage(job_state: dict[str, Any], config: PipelineConfig) -> dict[str, Any]:
        job = job_from_state(job_state, config)
        return run_stage(job, name, work_factory(job), input_errors())

    return stage


def job_from_state(state: dict[str, Any], config: PipelineConfig) -> CaptureJob:
    from storage.registry import ModelChoice

    return CaptureJob(state["capture_id"], state["run_id"], ModelChoice(Path(state["model_path"]), state["model_version"]),
                      config, state["keys"], get_settings())


host_inference_task = _stage_task("host_inference", host_inference_work)
pose_graph_task = _stage_task("pose_graph", pose_graph_work)
icp_task = _stage_task("icp", icp_work)
export_task = _stage_task("export", export_work)
quality_task = _stage_task("quality", quality_work)
FRONT_STAGES = (host_inference_task, pose_graph_task, icp_task)  # before HOPG
BACK_STAGES = (export_task, quality_task)  # after HOPG


def _reason(exc: BaseException) -> str:
    if isinstance(exc, StageFailed):
        return str(exc)
    return f"{type(exc).__name__}: {exc}"


def _front(capture_id: str, config: PipelineConfig, model: str) -> tuple[dict[str, Any] | None, str | None]:
    """Prepare the job and run HOST + tracking: (job state, None), or (state or None, failure reason)."""
    try:
        job = prepare_job(capture_id, config, model)
    except Exception as exc:
        return None, _reason(exc) if isinstance(exc, StageFailed) else f"capture: {_reason(exc)}"
    state = job.to_dict()
    for stage_task in FRONT_STAGES:
        try:
            stage_task(state, config)
        except StageFailed as exc:
            return state, str(exc)
        except Exception as exc:
            return state, f"{stage_task.name}: {_reason(exc)}"
    return state, None


def _back(state: dict[str, Any], config: PipelineConfig) -> dict[str, Any]:
    """Export and the quality gate; the gate's verdict is the capture's outcome."""
    job = job_from_state(state, config)
    for stage_task in BACK_STAGES:
        try:
            stage_task(state, config)
        except StageFailed as exc:
            return finish(job, False, str(exc))
        except Exception as exc:
            return finish(job, False, f"{stage_task.name}: {_reason(exc)}")
    _, run = job.open()
    return finish(job, bool(run.attrs.get("success")), run.attrs.get("failure_reason"))


def _fail_capture(capture_id: str, config: PipelineConfig, model: str, reason: str,
                  state: dict[str, Any] | None) -> dict[str, Any]:
    """Record a failure before the quality gate (the manifest row says why)."""
    settings = get_settings()
    if state is not None:
        job = job_from_state(state, config)
        _, run = job.open()
        if run.attrs.get(PIPELINE_STATES, {}).get("hopg") == "running":  # a cancelled or lost job cannot say so
            run.merge_attr(PIPELINE_STATES, {"hopg": "failed"})
            run.merge_attr("pipeline_errors", {"hopg": reason})
            Manifest(settings.manifest_dir).update(capture_id, job.run_id, stage_states={"hopg": "failed"})
        return finish(job, False, reason)
    Manifest(settings.manifest_dir).update(capture_id, "", kind="capture", success=False, failure_reason=reason)
    return {"capture_id": capture_id, "run_id": None, "success": False, "failure_reason": reason,
            "stage_states": {}, "stage_timings": {}, "metrics": {}}


def _flow_run_id() -> str | None:
    try:
        return str(get_run_context().flow_run.id)
    except Exception:  # outside a flow run
        return None


def pipeline_config(profile: str, predictions: str, seed: int, hopg_steps: int | None,
                    hopg_checkpoint_every: int | None = None) -> PipelineConfig:
    from tasks.hopg import profile_named

    if predictions not in ("host", "gt-noise"):
        raise ValueError(f"predictions must be 'host' or 'gt-noise', not {predictions!r}")
    profile_named(profile)  # an unknown profile fails here, before any capture is touched
    return PipelineConfig(profile=profile, predictions=predictions, seed=seed, hopg_steps=hopg_steps,  # type: ignore[arg-type]
                          hopg_checkpoint_every=hopg_checkpoint_every)


def run_captures(capture_ids: list[str], config: PipelineConfig, model: str, settings: Settings,
                 tracker: BatchTracker) -> list[dict[str, Any]]:
    """The batch engine: fronts on a thread pool, HOPG jobs on Ray, backs in this thread."""
    logger = get_run_logger()
    pool = HopgPool(settings, jobs=len(capture_ids))
    results: dict[str, dict[str, Any]] = {}
    states: dict[str, dict[str, Any]] = {}
    tracker.start(capture_ids)

    def done(result: dict[str, Any]) -> None:
        results[result["capture_id"]] = result
        tracker.capture_finished(result)
        logger.info("%s: %s%s (%d/%d finished)", result["capture_id"],
                    "succeeded" if result["success"] else "failed",
                    "" if result["success"] else f" ({result['failure_reason']})", len(results), len(capture_ids))

    with ThreadPoolExecutor(max_workers=max(1, settings.batch_concurrency), thread_name_prefix="front") as threads:
        # each thread runs in a copy of this context, so its Prefect task runs belong to this flow run
        fronts: dict[Future, str] = {threads.submit(contextvars.copy_context().run, _front, cid, config, model): cid
                                     for cid in capture_ids}
        while fronts or len(pool):
            if fronts:
                finished, _ = wait(list(fronts), timeout=0.5 if len(pool) else None, return_when=FIRST_COMPLETED)
                for future in finished:
                    cid = fronts.pop(future)
                    state, reason = future.result()
                    if state is not None:
                        states[cid] = state
                        tracker.capture_started(cid, state)
                    if reason is not None:
                        done(_fail_capture(cid, config, model, reason, state))
                        continue
                    pool.submit(job_from_state(states[cid], config), config)
            if len(pool) and (not fronts or pool.has_finished()):
                outcome: JobOutcome = pool.next_finished(poll_s=0.5)
                state = states[outcome.capture_id]
                if outcome.error is not None:
                    done(_fail_capture(outcome.capture_id, config, model, outcome.error, state))
                else:
                    done(_back(state, config))
    return [results[cid] for cid in capture_ids]


def pending_captures(settings: Settings) -> list[str]:
    """Captures in the store without a successful run in the manifest."""
    rows = Manifest(settings.manifest_dir).rows()
    succeeded = {r["capture_id"] for r in rows if r["run_id"] and r["success"]}
    return [cid for cid in CaptureStore(settings.captures_dir).list() if cid not in succeeded]


@flow(name="process-capture", log_prints=False)
def process_capture(capture_id: str, model: str = "champion", profile: str = "cpu", predictions: str = "host",
                    seed: int = 0, hopg_steps: int | None = None,
                    hopg_checkpoint_every: int | None = None) -> dict[str, Any]:
    """HOST -> PGO -> ICP -> HOPG (on Ray) -> export -> quality for one capture; returns its summary."""
    settings = get_settings()
    config = pipeline_config(profile, predictions, seed, hopg_steps, hopg_checkpoint_every)
    started = time.perf_counter()
    with BatchTracker(settings, name=f"capture-{capture_id}", params=_params(config, model),
                      prefect_flow_run=_flow_run_id(), single=True) as tracker:
        result = run_captures([capture_id], config, model, settings, tracker)[0]
    result["wall_seconds"] = time.perf_counter() - started
    return result


@flow(name="process-batch", log_prints=False)
def process_batch(capture_ids: list[str] | str = "pending", model: str = "champion", profile: str = "cpu",
                  predictions: str = "host", seed: int = 0, hopg_steps: int | None = None,
                  hopg_checkpoint_every: int | None = None, batch_name: str | None = None) -> dict[str, Any]:
    """Every capture through the pipeline; HOPG jobs in parallel on Ray; returns the batch summary."""
    settings = get_settings()
    ids = pending_captures(settings) if capture_ids == "pending" else list(capture_ids)
    config = pipeline_config(profile, predictions, seed, hopg_steps, hopg_checkpoint_every)
    started = time.perf_counter()
    name = batch_name or time.strftime("batch-%Y%m%dT%H%M%S")
    with BatchTracker(settings, name=name, params=_params(config, model), prefect_flow_run=_flow_run_id()) as tracker:
        results = run_captures(ids, config, model, settings, tracker) if ids else []
        summary = {"batch": name, "captures": len(ids), "succeeded": sum(r["success"] for r in results),
                   "failed": {r["capture_id"]: r["failure_reason"] for r in results if not r["success"]},
                   "success_rate": (sum(r["success"] for r in results) / len(results)) if results else float("nan"),
                   "wall_seconds": time.perf_counter() - started, "mlflow_run_id": tracker.parent_id,
                   "results": results}
        tracker.batch_finished(summary)
    return summary


def _params(config: PipelineConfig, model: str) -> dict[str, Any]:
    return {"model": model, "profile": config.profile, "predictions": config.predictions, "seed": config.seed,
            "hopg_steps": config.hopg_steps}


__all__ = ["process_capture", "process_batch", "pending_captures", "run_captures", "pipeline_config"]
