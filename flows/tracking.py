"""MLflow records of processing: a parent run per batch, one nested run per capture run.

Written only from the flow's process (SQLite serialises writers; Ray jobs return metrics instead
of logging them). Captures finish in any order, so runs are driven through ``MlflowClient`` by
id rather than through mlflow's one-active-run API. The parent's ``success_rate`` is logged each
time a capture finishes, with step = the number finished so far.
"""

from __future__ import annotations

import json
import logging
import tempfile
from pathlib import Path
from typing import Any

from storage.settings import Settings

log = logging.getLogger(__name__)
EXPERIMENT = "hostpg-processing"


class BatchTracker:
    """Context manager around one batch (or, with ``single``, one capture without a parent)."""

    def __init__(self, settings: Settings, name: str, params: dict[str, Any], prefect_flow_run: str | None = None,
                 single: bool = False) -> None:
        self.settings, self.name, self.params, self.single = settings, name, params, single
        self.prefect_flow_run = prefect_flow_run
        self.parent_id: str | None = None
        self.children: dict[str, str] = {}
        self.finished = 0
        self.succeeded = 0
        self.record = None  # storage.batches.BatchRecord, for batches (dashboards read it)

    # ---- lifecycle ------------------------------------------------------------------------------
    def __enter__(self) -> "BatchTracker":
        from mlflow.tracking import MlflowClient

        self.settings.home.mkdir(parents=True, exist_ok=True)
        uri = self.settings.effective_mlflow_uri
        self.client = MlflowClient(tracking_uri=uri, registry_uri=uri)
        experiment = self.client.get_experiment_by_name(EXPERIMENT)
        self.experiment_id = experiment.experiment_id if experiment else self.client.create_experiment(EXPERIMENT)
        if not self.single:
            run = self.client.create_run(self.experiment_id, run_name=self.name, tags=self._tags({"kind": "batch"}))
            self.parent_id = run.info.run_id
            for key, value in self.params.items():
                self.client.log_param(self.parent_id, key, str(value))
        return self


    def __exit__(self, exc_type, exc, tb) -> None:
        status = "FAILED" if exc_type is not None else "FINISHED"
        for run_id in self.children.values():  # a capture left open by a crash of the flow itself
            if self.client.get_run(run_id).info.status == "RUNNING":
                self.client.set_terminated(run_id, "KILLED")
        if self.parent_id:
            self.client.set_terminated(self.parent_id, status)
        if self.record is not None:
            self.record.close("failed" if exc_type is not None else "finished")

    def _tags(self, extra: dict[str, Any]) -> dict[str, str]:
        tags = {"hostpg.batch": self.name, **{f"hostpg.{k}": str(v) for k, v in extra.items()}}
        if self.prefect_flow_run:
            tags["prefect.flow_run_id"] = self.prefect_flow_run
        return tags

    # ---- captures -------------------------------------------------------------------------------
    def start(self, capture_ids: list[str]) -> None:
        if self.parent_id:
            from storage.batches import BatchRecord

            self.client.log_metric(self.parent_id, "captures", len(capture_ids))
            self.record = BatchRecord.create(self.settings.batches_dir, self.name, capture_ids, self.params,
                                             self.prefect_flow_run, self.parent_id, self.experiment_id)

    def capture_started(self, capture_id: str, state: dict[str, Any]) -> str:
        """The capture's run (nested under the batch): params model version and stage keys."""
        if capture_id in self.children:
            return self.children[capture_id]
        tags = self._tags({"kind": "capture", "capture_id": capture_id, "asset_run": state.get("run_id")})
        if self.parent_id:
            tags["mlflow.parentRunId"] = self.parent_id
        run = self.client.create_run(self.experiment_id, run_name=capture_id, tags=tags)
        run_id = run.info.run_id
        self.children[capture_id] = run_id
        params = {**{k: str(v) for k, v in self.params.items()},
                  "model_version": state.get("model_version", ""),
                  "config_hash": (state.get("keys") or {}).get("quality", "")}
        for key, value in params.items():
            self.client.log_param(run_id, key, value)
        if self.record is not None:
            self.record.capture_started(capture_id, state.get("run_id"), run_id)
        return run_id

    def capture_finished(self, result: dict[str, Any]) -> None:
        cid = result["capture_id"]
        run_id = self.capture_started(cid, {"run_id": result.get("run_id"), "model_version": result.get("model_version", "")})
        metrics = {f"time.{k}": float(v) for k, v in result.get("stage_timings", {}).items()}
        metrics.update({k: float(v) for k, v in result.get("metrics", {}).items()})
        metrics["success"] = float(bool(result["success"]))
        for key, value in metrics.items():
            self.client.log_metric(run_id, _metric_name(key), value)
        self.client.set_tag(run_id, "hostpg.success", str(bool(result["success"])))
        if result.get("failure_reason"):
            self.client.set_tag(run_id, "hostpg.failure_reason", str(result["failure_reason"])[:5000])
        self._log_files(run_id, result)
        self.client.set_terminated(run_id, "FINISHED" if result["success"] else "FAILED")
        self.finished += 1
        self.succeeded += int(bool(result["success"]))
        if self.parent_id:
            self.client.log_metric(self.parent_id, "success_rate", self.succeeded / self.finished, step=self.finished)
            self.client.log_metric(self.parent_id, "finished", self.finished, step=self.finished)
        if self.record is not None:
            self.record.capture_finished(cid, result.get("run_id"), bool(result["success"]),
                                         result.get("failure_reason"), run_id)

    def _log_files(self, run_id: str, result: dict[str, Any]) -> None:
        """Thumbnails and the capture's summary as artifacts (small files only)."""
        files = Path(result["files"]) if result.get("files") else None
        if files is not None and files.is_dir():
            for png in sorted(files.rglob("thumb*.png"))[:8]:
                self.client.log_artifact(run_id, str(png), artifact_path="thumbnails")
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "summary.json"
            path.write_text(json.dumps(result, indent=2, default=str))
            self.client.log_artifact(run_id, str(path))

    def batch_finished(self, summary: dict[str, Any]) -> None:
        if not self.parent_id:
            return
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "batch_summary.json"
            path.write_text(json.dumps({k: v for k, v in summary.items() if k != "results"}, indent=2, default=str))
            self.client.log_artifact(self.parent_id, str(path))
        self.client.log_metric(self.parent_id, "wall_seconds", float(summary["wall_seconds"]))


def _metric_name(key: str) -> str:
    """MLflow metric names allow letters, digits, _ - . / and spaces."""
    return "".join(c if c.isalnum() or c in "_-./ " else "_" for c in key)


__all__ = ["BatchTracker", "EXPERIMENT"]
