"""Point Prefect, Ray and MLflow at the services named in settings, before they are imported.

Prefect reads its API URL and home from the environment when it is first imported, so the CLI
and the tests call :func:`configure` before importing any flow module. Embedded default: the
ephemeral Prefect API with its database under HOSTPG_HOME/prefect, a local Ray started on
demand, MLflow on HOSTPG_HOME/mlflow.db. Scale-out: the same code with URLs in settings.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any

from storage.settings import Settings, get_settings


# Prefect settings hostpg changes from Prefect's defaults. The ephemeral API server runs its database
# migrations before it answers: 4-8 s on an idle machine, over 20 s (Prefect's default timeout) for a fresh
# database on a loaded 2-core one.
PREFECT_DEFAULTS = {
    "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
    "PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS": "120",
}


def set_prefect_environment(prefect_home: Path) -> None:
    """Prefect's home and ``PREFECT_DEFAULTS``, unless the environment already names them."""
    os.environ.setdefault("PREFECT_HOME", str(prefect_home))
    for name, value in PREFECT_DEFAULTS.items():
        os.environ.setdefault(name, value)


def configure(settings: Settings | None = None) -> Settings:
    """Set the environment Prefect reads at import (API URL, home, quiet logs); returns settings.

    Prefect reads these once, when it is first imported: a process that imported it earlier (a test
    session collecting its modules) must set them before that, as tests/conftest.py does.
    """
    settings = settings or get_settings()
    settings.home.mkdir(parents=True, exist_ok=True)
    set_prefect_environment(settings.home / "prefect")
    os.environ.setdefault("PREFECT_LOGGING_LEVEL", settings.log_level)
    if settings.prefect_api_url:
        os.environ["PREFECT_API_URL"] = settings.prefect_api_url
    os.environ["HOSTPG_HOME"] = str(settings.home)  # Ray workers and subprocesses see the same root
    os.environ.setdefault("MLFLOW_LOGGING_LEVEL", "WARNING")  # no "Creating initial MLflow database tables"
    for name in ("mlflow", "alembic"):
        logging.getLogger(name).setLevel(max(logging.WARNING, logging.getLevelName(settings.log_level)))
    return settings


def ray_init(settings: Settings, num_cpus: int | None = None) -> Any:
    """Connect to the configured Ray cluster, or start a local one (once per process)."""
    import ray

    if ray.is_initialized():
        return ray
    env = {"env_vars": {"HOSTPG_HOME": str(settings.home), "HOSTPG_DEVICE": settings.device,
                        "HOSTPG_LOG_LEVEL": settings.log_level}}
    if settings.ray_address:
        ray.init(address=settings.ray_address, runtime_env=env, log_to_driver=False,
                 logging_level=settings.log_level)
    else:
        ray.init(num_cpus=num_cpus, include_dashboard=False, runtime_env=env, log_to_driver=False,
                 logging_level=settings.log_level, _temp_dir=str(_ray_temp_dir(settings)))
    return ray


def _ray_temp_dir(settings: Settings):
    # Ray's socket paths must stay under 107 bytes, so a deep HOSTPG_HOME cannot hold them.
    import tempfile

    candidate = settings.home / "ray"
    if len(str(candidate)) > 40:
        candidate = Path(tempfile.gettempdir()) / f"hostpg-ray-{os.getuid()}"
    candidate.mkdir(parents=True, exist_ok=True)
    return candidate


__all__ = ["PREFECT_DEFAULTS", "configure", "ray_init", "set_prefect_environment"]
