"""Shared fixtures: an isolated data root and small synthetic landing folders."""

from __future__ import annotations

import atexit
import logging
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest

from flows.runtime import set_prefect_environment

# Before any test module imports Prefect (collection does), which reads its settings once: without this the
# in-process ephemeral server got Prefect's 20 s start timeout, and a fresh database's migrations on a
# loaded CI machine took longer. One Prefect home for the session, outside the users' homes.
_PREFECT_HOME = tempfile.mkdtemp(prefix="hostpg-tests-prefect-")
atexit.register(shutil.rmtree, _PREFECT_HOME, ignore_errors=True)  # runs after Prefect's own atexit hooks
set_prefect_environment(Path(_PREFECT_HOME))

from storage.cameras import CameraRig  # noqa: E402
from storage.settings import get_settings  # noqa: E402
from tasks.landing import write_landing  # noqa: E402
from tasks.synth.rig import ring_rig  # noqa: E402
from tasks.synth.toy_scene import render_box_frames  # noqa: E402


def pytest_unconfigure(config: pytest.Config) -> None:
    """Silence Prefect's loggers before the interpreter exits: its ephemeral API server logs
    "Stopping temporary server" from an atexit hook, after pytest has closed the captured stream
    its console handler writes to, which printed a "--- Logging error ---" traceback."""
    logging.getLogger("prefect").setLevel(logging.CRITICAL + 1)


@pytest.fixture
def home(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """HOSTPG_HOME pointing at a fresh folder; settings read from it."""
    root = tmp_path / "home"
    monkeypatch.setenv("HOSTPG_HOME", str(root))
    monkeypatch.delenv("HOSTPG_CONFIG", raising=False)
    monkeypatch.chdir(tmp_path)
    return root


@pytest.fixture
def settings(home: Path):
    return get_settings()


def small_rig(n_views: int = 4, size: tuple[int, int] = (64, 48)) -> CameraRig:
    return ring_rig(n_views, size=size)


def make_landing(folder: Path, n_views: int = 4, n_frames: int = 6, size: tuple[int, int] = (64, 48),
                 media: str = "frames", calibration: str = "hostpg-json") -> tuple[Path, CameraRig, np.ndarray]:
    """Write a landing folder of the tumbling-box scene; returns (folder, rig, frames [F, V, H, W, 3])."""
    rig = small_rig(n_views, size)
    frames = np.stack(list(render_box_frames(rig, n_frames)))
    write_landing(folder, rig, iter(frames), fps=30.0, media=media, calibration=calibration)
    return folder, rig, frames
