import os
from pathlib import Path

import pytest
from pydantic import ValidationError

from storage.settings import get_settings


def test_defaults_put_everything_under_the_data_root(home: Path) -> None:
    s = get_settings()
    assert s.home == home.resolve()
    assert s.effective_mlflow_uri == f"sqlite:///{home.resolve() / 'mlflow.db'}"
    assert s.prefect_api_url is None and s.ray_address is None
    assert s.captures_dir == home.resolve() / "captures"


def test_toml_file_is_read_and_environment_overrides_it(home: Path, tmp_path: Path,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("HOSTPG_HOME")
    (tmp_path / "hostpg.toml").write_text('home = "from-toml"\ndevice = "cpu"\nray_address = "ray://head:10001"\n')
    s = get_settings()
    assert s.home == (tmp_path / "from-toml").resolve()
    assert s.device == "cpu" and s.ray_address == "ray://head:10001"
    monkeypatch.setenv("HOSTPG_DEVICE", "cuda")
    assert get_settings().device == "cuda"


def test_config_path_from_environment(home: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = tmp_path / "elsewhere.toml"
    cfg.write_text('mlflow_tracking_uri = "http://127.0.0.1:5000"\n')
    monkeypatch.setenv("HOSTPG_CONFIG", str(cfg))
    assert get_settings().effective_mlflow_uri == "http://127.0.0.1:5000"


def test_bad_values_are_refused_with_the_field_named(home: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HOSTPG_DEVICE", "tpu")
    with pytest.raises(ValidationError, match="device"):
        get_settings()


def test_auto_device_resolves_to_an_available_torch_device(home: Path) -> None:
    import torch

    device = get_settings(device="auto").torch_device
    assert device == ("cuda" if torch.cuda.is_available() else "cpu")
    torch.zeros(1, device=device)


def test_prefect_in_the_test_process_reads_hostpg_defaults() -> None:
    """Prefect reads its settings once, at first import (test collection); conftest sets ours before. Without
    that the demo test's ephemeral server got Prefect's 20 s start timeout and failed on a loaded machine."""
    from prefect.settings import get_current_settings

    from flows.runtime import PREFECT_DEFAULTS

    current = get_current_settings()
    timeout = PREFECT_DEFAULTS["PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS"]
    assert current.server.ephemeral.startup_timeout_seconds == int(timeout)
    assert str(current.home) == os.environ["PREFECT_HOME"]
