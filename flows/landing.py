"""``watch_landing``: find complete new landing folders, ingest each once, then process it.

A folder is complete when it holds a ``READY`` marker, or when its file sizes and times have
not changed between two scans at least ``stable_s`` apart (a copy still running changes them).
What was seen and done lives in ``HOSTPG_HOME/landing-state.json``: a folder is ingested once
per fingerprint (a changed folder is a new version), a failed ingest is recorded with its reason
and not retried until the folder changes. Deployed with an interval schedule (deploy/prefect.yaml).
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger

from flows.ingest import ingest_task
from flows.process import process_capture
from storage.capture_store import sanitize_capture_id
from storage.settings import get_settings

READY_MARKER = "READY"
STATE_FILE = "landing-state.json"


def folder_fingerprint(folder: Path) -> str:
    """Sizes and modification times of every file below ``folder`` (cheap; no content read)."""
    entries = []
    for path in sorted(folder.rglob("*")):
        if path.is_file():
            st = path.stat()
            entries.append(f"{path.relative_to(folder)}:{st.st_size}:{st.st_mtime_ns}")
    return hashlib.blake2b("\n".join(entries).encode(), digest_size=12).hexdigest() + f"-{len(entries)}"


def _load_state(path: Path) -> dict[str, Any]:
    if not path.is_file():
        return {"folders": {}}
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise RuntimeError(f"{path}: landing state is not valid JSON ({exc}); move it aside to rescan") from exc


def _save_state(path: Path, state: dict[str, Any]) -> None:
    tmp = path.with_name(f".tmp-{path.name}")
    tmp.write_text(json.dumps(state, indent=2, sort_keys=True))
    os.replace(tmp, path)


def complete_folders(directory: Path, state: dict[str, Any], stable_s: float, now: float) -> list[tuple[Path, str]]:
    """Folders ready to ingest now, with their fingerprints; updates the scan record in ``state``."""
    ready = []
    for folder in sorted(p for p in directory.iterdir() if p.is_dir() and not p.name.startswith(".")):
        fingerprint = folder_fingerprint(folder)
        record = state["folders"].setdefault(folder.name, {})
        if record.get("done_fingerprint") == fingerprint:
            continue
        if (folder / READY_MARKER).exists():
            ready.append((folder, fingerprint))
        elif record.get("seen_fingerprint") == fingerprint and now - record.get("seen_at", now) >= stable_s:
            ready.append((folder, fingerprint))
        elif record.get("seen_fingerprint") != fingerprint:
            record.update(seen_fingerprint=fingerprint, seen_at=now)
    return ready


@flow(name="watch-landing", log_prints=False)
def watch_landing(directory: str | None = None, stable_s: float = 30.0, process: bool = True,
                  model: str = "champion", profile: str = "cpu", predictions: str = "host") -> dict[str, Any]:
    """One scan of ``directory`` (default HOSTPG_HOME/landing): ingest complete new folders and
    process each; returns what it did. Schedule it (interval) to watch continuously."""
    settings = get_settings()
    logger = get_run_logger()
    root = Path(directory) if directory else settings.landing_dir
    if not root.is_dir():
        raise FileNotFoundError(f"landing directory {root} does not exist")
    state_path = settings.home / STATE_FILE
    state = _load_state(state_path)
    found = complete_folders(root, state, stable_s, time.time())
    _save_state(state_path, state)
    report: dict[str, Any] = {"ingested": [], "failed": {}, "processed": {}}
    for folder, fingerprint in found:
        record = state["folders"][folder.name]
        capture_id = sanitize_capture_id(folder.name)
        try:
            summary = ingest_task(str(folder), capture_id, False, False)
        except Exception as exc:  # recorded with its reason; the folder is retried only once it changes
            record.update(done_fingerprint=fingerprint, failed=f"{type(exc).__name__}: {exc}")
            report["failed"][folder.name] = record["failed"]
            logger.warning("landing %s: ingest failed: %s", folder.name, record["failed"])
            _save_state(state_path, state)
            continue
        record.update(done_fingerprint=fingerprint, failed=None, capture_id=summary["capture_id"])
        _save_state(state_path, state)
        report["ingested"].append(summary["capture_id"])
        if process:
            result = process_capture(summary["capture_id"], model=model, profile=profile, predictions=predictions)
            report["processed"][summary["capture_id"]] = {"success": result["success"],
                                                          "failure_reason": result["failure_reason"]}
    return report


__all__ = ["watch_landing", "complete_folders", "folder_fingerprint", "READY_MARKER"]
