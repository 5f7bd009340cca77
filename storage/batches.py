"""Batch records: which captures a batch holds and how far it is, for dashboards and reports.

One JSON file per batch under ``HOSTPG_HOME/batches/<name>.json``, rewritten atomically by the
batch's flow (its only writer) whenever a capture starts or finishes. Per-capture details (stage
states, metrics, reasons) live in the manifest and the asset runs; this file adds the grouping,
the links (Prefect flow run, MLflow runs) and the timeline of the success rate.
"""

from __future__ import annotations

import json
import os
import re
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

BATCH_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")


class BatchError(ValueError):
    pass


def _now() -> str:
    return datetime.now(timezone.utc).isoformat()


class BatchRecord:
    """The record of one batch; ``save`` after each change (atomic rename)."""

    def __init__(self, root: Path, name: str, data: dict[str, Any]) -> None:
        self.root, self.name, self.data = root, name, data

    @property
    def path(self) -> Path:
        return self.root / f"{self.name}.json"

    @classmethod
    def create(cls, root: Path, name: str, capture_ids: list[str], params: dict[str, Any],
               prefect_flow_run_id: str | None, mlflow_run_id: str | None,
               mlflow_experiment_id: str | None) -> "BatchRecord":
        if not BATCH_NAME.match(name):
            raise BatchError(f"invalid batch name {name!r} (letters, digits, . _ -)")
        record = cls(Path(root), name, {
            "name": name, "created_at": _now(), "updated_at": _now(), "state": "running",
            "captures": list(capture_ids), "params": params, "prefect_flow_run_id": prefect_flow_run_id,
            "mlflow_run_id": mlflow_run_id, "mlflow_experiment_id": mlflow_experiment_id,
            "started": {}, "finished": {}, "timeline": []})
        record.save()
        return record

    def capture_started(self, capture_id: str, run_id: str | None, mlflow_run_id: str | None) -> None:
        self.data["started"][capture_id] = {"run_id": run_id, "mlflow_run_id": mlflow_run_id, "at": _now()}
        self.save()

    def capture_finished(self, capture_id: str, run_id: str | None, success: bool, reason: str | None,
                         mlflow_run_id: str | None) -> None:
        self.data["finished"][capture_id] = {"run_id": run_id, "success": bool(success), "failure_reason": reason,
                                             "mlflow_run_id": mlflow_run_id, "at": _now()}
        done = self.data["finished"].values()
        self.data["timeline"].append({"at": _now(), "finished": len(done),
                                      "success_rate": sum(d["success"] for d in done) / len(done)})
        self.save()

    def close(self, state: str = "finished") -> None:
        self.data["state"] = state
        self.save()

    def save(self) -> None:
        self.root.mkdir(parents=True, exist_ok=True)
        self.data["updated_at"] = _now()
        tmp = self.root / f".tmp-{self.name}.json"
        tmp.write_text(json.dumps(self.data, indent=1, sort_keys=True, default=str))
        os.replace(tmp, self.path)


def list_batches(root: Path) -> list[dict[str, Any]]:
    """Every batch record, newest first; unreadable files are skipped (named in the log)."""
    import logging

    out = []
    for path in Path(root).glob("*.json"):
        if path.name.startswith("."):
            continue
        try:
            out.append(json.loads(path.read_text()))
        except (OSError, json.JSONDecodeError) as exc:
            logging.getLogger(__name__).warning("batch record %s unreadable: %s", path, exc)
    return sorted(out, key=lambda d: d.get("created_at", ""), reverse=True)


def read_batch(root: Path, name: str) -> dict[str, Any]:
    if not BATCH_NAME.match(name):
        raise BatchError(f"invalid batch name {name!r}")
    path = Path(root) / f"{name}.json"
    if not path.is_file():
        raise BatchError(f"no batch {name!r} under {root}")
    return json.loads(path.read_text())


__all__ = ["BatchRecord", "BatchError", "list_batches", "read_batch"]
