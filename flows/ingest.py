"""``ingest_capture``: the ingest stage as a Prefect flow (validate a landing folder, store it)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from prefect import flow, task

from storage.capture_store import CaptureStore
from storage.manifest import Manifest
from storage.settings import get_settings
from tasks.ingest import ingest_capture as ingest_landing


@task(name="ingest", retries=0)
def ingest_task(path: str, capture_id: str | None, overwrite: bool, trim: bool) -> dict[str, Any]:
    settings = get_settings()
    summary = ingest_landing(Path(path), CaptureStore(settings.captures_dir), Manifest(settings.manifest_dir),
                             capture_id=capture_id, overwrite=overwrite, trim=trim)
    return {"capture_id": summary.capture_id, "n_views": summary.n_views, "n_frames": summary.n_frames,
            "width": summary.width, "height": summary.height, "fps": summary.fps,
            "content_hash": summary.content_hash, "path": str(summary.path)}


@flow(name="ingest-capture", log_prints=False)
def ingest_capture(path: str, capture_id: str | None = None, overwrite: bool = False,
                   trim: bool = False) -> dict[str, Any]:
    """Ingest one landing folder; re-ingesting unchanged inputs returns the stored capture."""
    return ingest_task(path, capture_id, overwrite, trim)


__all__ = ["ingest_capture", "ingest_task"]
