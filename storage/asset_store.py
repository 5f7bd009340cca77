"""The asset store: one Zarr v3 group per (capture, run), one subgroup per pipeline stage.

A stage writes into a hidden temporary subgroup; only when its writer finishes without error
is the subgroup marked complete and renamed to the stage's name, so a killed or failed stage
never leaves a subgroup that :meth:`AssetRun.read_stage` accepts. Stage states, metrics and
the run's success live in the run group's attributes (one writer per run: the flow).
"""

from __future__ import annotations

import os
import re
import shutil
import time
import uuid
from contextlib import contextmanager
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterator, Literal

import zarr

from storage.capture_store import CAPTURE_ID_PATTERN, check_capture_id, directory_size

ASSET_SCHEMA = "hostpg.asset/1"
STAGE_NAME = re.compile(r"^[a-z][a-z0-9_]{0,63}$")
StageState = Literal["pending", "running", "succeeded", "failed", "skipped"]


class AssetError(Exception):
    pass


def new_run_id() -> str:
    """Sortable, unique run id: UTC time plus a random suffix."""
    return datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%SZ") + "-" + uuid.uuid4().hex[:6]


class AssetRun:
    """One processing run of one capture."""

    def __init__(self, path: Path, mode: Literal["r", "r+"] = "r+") -> None:
        self.path = path
        try:
            self.group = zarr.open_group(str(path), mode=mode)
        except (FileNotFoundError, zarr.errors.GroupNotFoundError) as exc:
            raise AssetError(f"{path}: no such run") from exc
        if self.group.attrs.get("schema") != ASSET_SCHEMA:
            raise AssetError(f"{path}: not a {ASSET_SCHEMA} group")

    @property
    def capture_id(self) -> str:
        return self.group.attrs["capture_id"]

    @property
    def run_id(self) -> str:
        return self.group.attrs["run_id"]

    @property
    def attrs(self) -> dict[str, Any]:
        return dict(self.group.attrs)

    @property
    def stage_states(self) -> dict[str, str]:
        return dict(self.group.attrs.get("stage_states", {}))

    def merge_attr(self, name: str, values: dict[str, Any]) -> None:
        """Merge ``values`` into the dict attribute ``name`` (one writer per run: the flow)."""
        merged = dict(self.group.attrs.get(name, {}))
        merged.update(values)
        self.group.attrs[name] = merged

    def set_stage_state(self, stage: str, state: StageState, reason: str | None = None) -> None:
        self.merge_attr("stage_states", {stage: state})
        if reason is not None:
            self.merge_attr("stage_errors", {stage: reason})

    def set_metrics(self, metrics: dict[str, float]) -> None:
        self.merge_attr("metrics", {k: float(v) for k, v in metrics.items()})

    def set_outcome(self, success: bool, failure_reason: str | None = None) -> None:
        self.group.attrs.update({"success": bool(success), "failure_reason": failure_reason})

    # ---- stages -----------------------------------------------------------------------
    def has_stage(self, stage: str) -> bool:
        path = self.path / stage
        if not (path / "zarr.json").is_file():
            return False
        return bool(zarr.open_group(str(path), mode="r").attrs.get("complete"))

    def read_stage(self, stage: str) -> zarr.Group:
        if not self.has_stage(stage):
            raise AssetError(f"{self.path}: stage {stage!r} has no committed output "
                             f"(state: {self.stage_states.get(stage, 'never run')})")
        return zarr.open_group(str(self.path / stage), mode="r")

    @contextmanager
    def write_stage(self, stage: str, config_hash: str | None = None) -> Iterator[zarr.Group]:
        """Yield an empty group for the stage's outputs; commit it if the block succeeds.

        On an exception the partial output is deleted, the stage is marked failed with the
        error as its reason, and the exception propagates.
        """
        if not STAGE_NAME.match(stage):
            raise AssetError(f"invalid stage name {stage!r}")
        tmp = self.path / f".tmp-{stage}-{uuid.uuid4().hex[:10]}"
        group = zarr.open_group(str(tmp), mode="w", zarr_format=3)
        self.set_stage_state(stage, "running")
        started = time.perf_counter()
        try:
            yield group
        except BaseException as exc:
            shutil.rmtree(tmp, ignore_errors=True)
            self.set_stage_state(stage, "failed", reason=f"{type(exc).__name__}: {exc}")
            raise
        seconds = time.perf_counter() - started
        group.attrs.update({"complete": True, "stage": stage, "config_hash": config_hash,
                            "seconds": seconds,
                            "finished_at": datetime.now(timezone.utc).isoformat()})
        final = self.path / stage
        old = None
        if final.exists():
            old = self.path / f".old-{stage}-{uuid.uuid4().hex[:10]}"
            os.replace(final, old)
        os.replace(tmp, final)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        self.set_stage_state(stage, "succeeded")
        self.merge_attr("stage_timings", {stage: seconds})
        self.merge_attr("stage_config_hashes", {stage: config_hash})

    def size_bytes(self) -> int:
        return directory_size(self.path)


class AssetStore:
    """All runs under ``<home>/assets/<capture_id>/<run_id>.zarr``."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)

    def path(self, capture_id: str, run_id: str) -> Path:
        check_capture_id(capture_id)
        if not CAPTURE_ID_PATTERN.match(run_id) or run_id.endswith(".zarr"):
            raise AssetError(f"invalid run id {run_id!r}")
        return self.root / capture_id / f"{run_id}.zarr"

    def create_run(self, capture_id: str, run_id: str | None = None, *, model_version: str = "",
                   config_hash: str = "", extra_attrs: dict[str, Any] | None = None) -> AssetRun:
        run_id = run_id or new_run_id()
        path = self.path(capture_id, run_id)
        if path.exists():
            raise AssetError(f"{path}: run already exists")
        path.parent.mkdir(parents=True, exist_ok=True)
        group = zarr.open_group(str(path), mode="w", zarr_format=3)
        group.attrs.update({
            "schema": ASSET_SCHEMA, "capture_id": capture_id, "run_id": run_id,
            "model_version": model_version, "config_hash": config_hash, "stage_states": {},
            "stage_timings": {}, "metrics": {}, "success": None, "failure_reason": None,
            "created_at": datetime.now(timezone.utc).isoformat(), **(extra_attrs or {})})
        return AssetRun(path)

    def open_run(self, capture_id: str, run_id: str, mode: Literal["r", "r+"] = "r+") -> AssetRun:
        return AssetRun(self.path(capture_id, run_id), mode=mode)

    def list_runs(self, capture_id: str | None = None) -> list[tuple[str, str]]:
        if not self.root.is_dir():
            return []
        captures = [capture_id] if capture_id else sorted(p.name for p in self.root.iterdir() if p.is_dir())
        out = []
        for cid in captures:
            for run in sorted((self.root / cid).glob("*.zarr")):
                out.append((cid, run.name[:-5]))
        return out
