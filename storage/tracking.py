"""MLflow run tracking for every hostpg job (one helper, so all runs land in one backend).

The tracking URI comes from settings (default: a SQLite file under HOSTPG_HOME), never from a
stray ``./mlruns``. SQLite serialises writers, so callers log from one process (a training loop,
or the flow that collects Ray job results), never from many workers at once.
"""

from __future__ import annotations

import contextlib
import logging
from pathlib import Path
from typing import Any, Iterator

from storage.settings import Settings, get_settings

log = logging.getLogger(__name__)


def _flatten(values: dict[str, Any], prefix: str = "") -> dict[str, str]:
    out: dict[str, str] = {}
    for key, value in values.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(_flatten(value, name + "."))
        else:
            out[name] = str(value)[:6000]  # MLflow's parameter value limit
    return out


class Tracker:
    """A thin handle on one active MLflow run: metrics, params, artifacts."""

    def __init__(self, mlflow_module: Any, run: Any) -> None:
        self._mlflow = mlflow_module
        self.run = run

    @property
    def run_id(self) -> str:
        return self.run.info.run_id

    def log_metrics(self, metrics: dict[str, float], step: int | None = None) -> None:
        clean = {k: float(v) for k, v in metrics.items() if v is not None}
        self._mlflow.log_metrics(clean, step=step)

    def log_params(self, params: dict[str, Any]) -> None:
        self._mlflow.log_params(_flatten(params))

    def log_artifact(self, path: str | Path, artifact_path: str | None = None) -> None:
        self._mlflow.log_artifact(str(path), artifact_path=artifact_path)

    def set_tags(self, tags: dict[str, Any]) -> None:
        self._mlflow.set_tags({k: str(v) for k, v in tags.items()})


@contextlib.contextmanager
def mlflow_run(experiment: str, run_name: str | None = None, params: dict[str, Any] | None = None,
               tags: dict[str, Any] | None = None, settings: Settings | None = None,
               run_id: str | None = None) -> Iterator[Tracker]:
    """Start (or, with ``run_id``, resume) an MLflow run in the configured backend."""
    import mlflow

    settings = settings or get_settings()
    settings.home.mkdir(parents=True, exist_ok=True)
    mlflow.set_tracking_uri(settings.effective_mlflow_uri)
    mlflow.set_experiment(experiment)
    with mlflow.start_run(run_name=run_name if run_id is None else None, run_id=run_id) as run:
        tracker = Tracker(mlflow, run)
        if params and run_id is None:
            tracker.log_params(params)
        if tags:
            tracker.set_tags(tags)
        log.info("mlflow run %s in %s", run.info.run_id, settings.effective_mlflow_uri)
        yield tracker


__all__ = ["Tracker", "mlflow_run"]
