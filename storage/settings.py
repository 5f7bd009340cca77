"""One settings object for the whole factory.

Values come, highest priority first, from: explicit keyword arguments, environment variables
(``HOSTPG_HOME``, ``HOSTPG_DEVICE``, ...), a TOML file (``$HOSTPG_CONFIG`` or ``./hostpg.toml``),
then the defaults below. The defaults are the embedded mode: everything lives under one data
root and nothing has to be started by hand.
"""

from __future__ import annotations

import os
from functools import cached_property
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, field_validator
from pydantic_settings import (
    BaseSettings,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
    TomlConfigSettingsSource,
)

Device = Literal["cpu", "cuda", "auto"]


def config_file_path() -> Path:
    """The TOML file read for settings: ``$HOSTPG_CONFIG`` or ``hostpg.toml`` in the cwd."""
    return Path(os.environ.get("HOSTPG_CONFIG", "hostpg.toml"))


class Settings(BaseSettings):
    """Effective configuration of hostpg (see module docstring for the precedence)."""

    model_config = SettingsConfigDict(env_prefix="HOSTPG_", extra="forbid", frozen=True)

    home: Path = Field(Path(".hostpg"), description="Data root: captures, assets, manifest, MLflow.")
    device: Device = Field("auto", description="Torch device: cpu, cuda, or auto (cuda when present).")
    mlflow_tracking_uri: str | None = Field(
        None, description="MLflow tracking URI; unset = SQLite file under the data root."
    )
    prefect_api_url: str | None = Field(
        None, description="Prefect API URL; unset = Prefect's ephemeral in-process API."
    )
    ray_address: str | None = Field(None, description="Ray cluster address; unset = a local Ray.")
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = Field(
        "WARNING", description="Log level of hostpg's structured logs (quiet by default)."
    )

    @field_validator("home", mode="after")
    @classmethod
    def _absolute_home(cls, value: Path) -> Path:
        return value.expanduser().resolve()

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        toml = TomlConfigSettingsSource(settings_cls, toml_file=config_file_path())
        return (init_settings, env_settings, toml)

    # ---- derived locations -------------------------------------------------------------
    @property
    def captures_dir(self) -> Path:
        return self.home / "captures"

    @property
    def assets_dir(self) -> Path:
        return self.home / "assets"

    @property
    def manifest_dir(self) -> Path:
        return self.home / "manifest"

    @property
    def landing_dir(self) -> Path:
        return self.home / "landing"

    @property
    def effective_mlflow_uri(self) -> str:
        return self.mlflow_tracking_uri or f"sqlite:///{self.home / 'mlflow.db'}"

    @cached_property
    def torch_device(self) -> str:
        """Resolve ``auto`` to ``cuda`` when torch sees a GPU; importing torch only when asked."""
        if self.device != "auto":
            return self.device
        import torch

        return "cuda" if torch.cuda.is_available() else "cpu"

    def describe(self) -> dict[str, Any]:
        """The effective settings with their sources resolved, for ``hostpg config``."""
        return {
            "config_file": f"{config_file_path()} ({'found' if config_file_path().exists() else 'absent'})",
            "home": str(self.home),
            "device": self.device,
            "mlflow_tracking_uri": self.effective_mlflow_uri,
            "prefect_api_url": self.prefect_api_url or "(ephemeral)",
            "ray_address": self.ray_address or "(local)",
            "log_level": self.log_level,
        }


def get_settings(**overrides: Any) -> Settings:
    """Read settings now (environment and TOML are read at each call, never cached globally)."""
    return Settings(**overrides)
