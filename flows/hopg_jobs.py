"""HOPG jobs on Ray: one remote task per sequence, a GPU each where the cluster has GPUs.

Why Ray and not a Prefect task: a job is tens of minutes of torch inside C++ kernels, which a
Prefect timeout cannot interrupt; a Ray task runs in its own worker process, so the time limit is
enforced by cancelling (killing) that process, and a worker that dies (OOM, node lost, a kill)
is retried by Ray (``max_retries``). The job checkpoints, so a retry resumes where the dead worker
stopped. Jobs never log to MLflow or write the manifest (SQLite and many writers do not mix):
they return a small summary, and the flow records it.
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass
from typing import Any

from flows.job_progress import job_ended, job_started
from storage.asset_store import AssetStore
from storage.settings import Settings
from tasks.hopg_progress import progress_file_of

log = logging.getLogger(__name__)
PID_FILE = "hopg-worker.pid"  # in the run's files dir: which process runs the job (ops, fault tests)


def _hopg_job(job_state: dict[str, Any], config, settings_state: dict[str, Any], threads: int) -> dict[str, Any]:
    """Body of the remote task: rebuild the job (config: a PipelineConfig, pickled by Ray between
    our own processes), run the hopg stage in this worker process."""
    import torch

    from flows.pipeline import CaptureJob, hopg_work, input_errors, run_stage
    from storage.registry import ModelChoice
    from storage.settings import Settings
    from tasks.track import files_dir

    torch.set_num_threads(max(1, threads))
    settings = Settings(**settings_state)
    job = CaptureJob(job_state["capture_id"], job_state["run_id"],
                     ModelChoice(job_state["model_path"], job_state["model_version"]),
                     config, job_state["keys"], settings)
    _, run = job.open()
    pid = files_dir(run) / PID_FILE
    pid.parent.mkdir(parents=True, exist_ok=True)
    pid.write_text(str(os.getpid()))
    try:
        return run_stage(job, "hopg", hopg_work(job), input_errors())
    finally:
        pid.unlink(missing_ok=True)


@dataclass
class JobOutcome:
    """What the flow learns of one job: its summary, or why it failed."""

    capture_id: str
    summary: dict[str, Any] | None
    error: str | None
    seconds: float


class HopgPool:
    """Submits HOPG jobs to Ray and collects them as they finish, enforcing the time limit."""

    def __init__(self, settings: Settings, jobs: int | None = None) -> None:
        """jobs: how many jobs will be submitted, when known; one job on a local Ray gets all its CPUs."""
        from flows.runtime import ray_init

        self.settings = settings
        self.ray = ray_init(settings)
        gpus = self.ray.cluster_resources().get("GPU", 0)
        use_gpu = gpus > 0 and settings.device != "cpu"
        options: dict[str, Any] = {"max_retries": settings.hopg_max_retries, "retry_exceptions": False}
        if use_gpu:  # one GPU per job; a fresh worker per job so no CUDA memory outlives it
            options.update(num_gpus=1, num_cpus=1, max_calls=1)
            self.threads = 1
        else:
            cpus = settings.hopg_cpus_per_job
            if jobs == 1 and not settings.ray_address:  # nothing to share the machine with
                cpus = max(cpus, int(self.ray.cluster_resources().get("CPU", 1)))
            options.update(num_cpus=cpus)
            self.threads = cpus
        self.device = "cuda" if use_gpu else "cpu"
        self._remote = self.ray.remote(**options)(_hopg_job)
        self._pending: dict[Any, tuple[str, float]] = {}

    def submit(self, job, config) -> None:
        settings_state = self.settings.model_dump(mode="json")
        settings_state["device"] = self.device
        ref = self._remote.remote(job.to_dict(), config, settings_state, self.threads)
        self._pending[ref] = (job.capture_id, time.perf_counter())
        run_path = AssetStore(self.settings.assets_dir).path(job.capture_id, job.run_id)
        job_started(job.capture_id, progress_file_of(run_path))  # the bars of `hostpg run` read it

    def __len__(self) -> int:
        return len(self._pending)

    def has_finished(self) -> bool:
        """True when a job is done (or over its time limit), so next_finished will not block."""
        ready, _ = self.ray.wait(list(self._pending), num_returns=1, timeout=0)
        limit, now = self.settings.hopg_time_limit_s, time.perf_counter()
        return bool(ready) or any(now - t > limit for _, t in self._pending.values())

    def next_finished(self, poll_s: float = 2.0) -> JobOutcome:
        """Block until one job finishes (or runs past the time limit and is cancelled)."""
        from ray.exceptions import RayTaskError

        limit = self.settings.hopg_time_limit_s
        while True:
            ready, _ = self.ray.wait(list(self._pending), num_returns=1, timeout=poll_s)
            now = time.perf_counter()
            if ready:
                ref = ready[0]
                cid, started = self._pending.pop(ref)
                job_ended(cid)
                try:
                    return JobOutcome(cid, self.ray.get(ref), None, now - started)
                except RayTaskError as exc:
                    cause = exc.cause if getattr(exc, "cause", None) is not None else exc
                    reason = getattr(cause, "reason", None)
                    text = f"hopg: {reason}" if reason else f"hopg: {type(cause).__name__}: {cause}"
                    return JobOutcome(cid, None, text, now - started)
                except Exception as exc:  # worker lost more often than max_retries, cancelled, ...
                    return JobOutcome(cid, None, f"hopg: {type(exc).__name__}: {exc}", now - started)
            for ref, (cid, started) in list(self._pending.items()):
                if now - started > limit:
                    self.ray.cancel(ref, force=True)
                    del self._pending[ref]
                    job_ended(cid)
                    return JobOutcome(cid, None, f"hopg: over the time limit of {limit:g} s (job cancelled)",
                                      now - started)


__all__ = ["HopgPool", "JobOutcome", "PID_FILE"]
