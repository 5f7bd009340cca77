"""Captures in no batch: the ones that landed and wait, the ones ingest refused, and the ones
processed on their own (``hostpg run``), so an operator sees everything that has arrived.

They come from the capture store and the manifest's capture rows (run id ""), which ingest writes
whether it stores the capture or refuses it. A capture with a processing run gets the newest one,
shown the way a batch tile shows it, through a batch record made up for it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from datetime import datetime, timezone
from typing import Any

from flows.dashboard.data import BatchView, DashboardData, NotFound, Sequence, group_attrs
from storage.asset_store import AssetStore
from storage.batches import list_batches
from storage.capture_store import CAPTURE_ID_PATTERN, CAPTURE_SCHEMA

# "pending": ingested, never processed; "refused": ingest said no; else the newest run's state
CAPTURE_STATES = ("pending", "refused", "running", "succeeded", "failed")


@dataclass
class CaptureEntry:
    """One capture outside every batch, as the front page and its detail page show it."""

    capture_id: str
    state: str  # one of CAPTURE_STATES
    at: str | None  # ISO time of the last thing that happened to it: ingest, refusal or run
    reason: str | None = None  # why ingest refused it, or why its run failed
    source: str | None = None  # the landing folder a stored capture came from
    info: dict[str, Any] = field(default_factory=dict)  # n_views, n_frames, width, height, fps, size_bytes
    object_name: str | None = None
    problems: list[str] = field(default_factory=list)
    view: BatchView | None = None  # the newest run, as a one-sequence batch
    run: Sequence | None = None


def _iso(value: Any) -> str | None:
    if value is None:
        return None
    return value.isoformat() if isinstance(value, datetime) else str(value)


def _when(row: dict[str, Any]) -> datetime:
    return row.get("updated_at") or datetime.min.replace(tzinfo=timezone.utc)


def _stored_at(data: DashboardData, capture_id: str) -> str | None:
    try:
        stamp = os.stat(data.captures.path(capture_id) / "zarr.json").st_mtime
    except OSError:
        return None
    return datetime.fromtimestamp(stamp, timezone.utc).isoformat()


def _stored_ids(data: DashboardData) -> set[str]:
    """Ids of the complete captures in the store, from their cached attributes (``CaptureStore.list``
    opens every group through zarr: most of a front page's time with many captures)."""
    root = data.settings.captures_dir
    if not root.is_dir():
        return set()
    stored = set()
    for path in root.glob("*.zarr"):
        cid = path.name[: -len(".zarr")]
        if path.is_dir() and CAPTURE_ID_PATTERN.match(cid):
            attrs = data.capture_attrs(cid, [])
            if attrs.get("complete") and attrs.get("schema") == CAPTURE_SCHEMA:
                stored.add(cid)
    return stored


def _stored_run(data: DashboardData, capture_id: str) -> dict[str, Any] | None:
    """The newest asset run of a capture the manifest has no run of (stages run by hand: ``hostpg
    track``, ``hostpg hopg``), as a manifest row would give it."""
    store = AssetStore(data.settings.assets_dir)
    runs = store.list_runs(capture_id)
    if not runs:
        return None
    run_id = runs[-1][1]
    try:
        path = store.path(capture_id, run_id)
        attrs, stamp = group_attrs(path), os.stat(path / "zarr.json").st_mtime
    except (OSError, ValueError):
        return None
    return {"run_id": run_id, "success": attrs.get("success"),
            "failure_reason": attrs.get("failure_reason"), "updated_at": datetime.fromtimestamp(stamp, timezone.utc)}


def _in_batches(data: DashboardData) -> set[str]:
    return {cid for record in list_batches(data.settings.batches_dir) for cid in record.get("captures") or []}


def _run_record(capture_id: str, row: dict[str, Any]) -> dict[str, Any]:
    """The batch record a one-capture batch would have for this run row (``DashboardData.view_of`` reads it)."""
    at = _iso(row.get("updated_at"))
    record: dict[str, Any] = {"name": capture_id, "state": "running", "captures": [capture_id],
                              "started": {capture_id: {"run_id": row["run_id"], "at": at}}, "finished": {}}
    if row.get("success") is not None:
        record["state"] = "finished"
        record["finished"][capture_id] = {"run_id": row["run_id"], "success": row["success"],
                                          "failure_reason": row.get("failure_reason"), "at": at}
    return record


def loose_captures(data: DashboardData, detail_of: str | None = None) -> list[CaptureEntry]:
    """Every capture in no batch, newest first; ``detail_of`` also gets its run's quality checks."""
    rows = data.rows()
    stored = _stored_ids(data)
    capture_rows = {cid: row for (cid, run_id), row in rows.items() if not run_id}
    newest_run: dict[str, dict[str, Any]] = {}
    for (cid, run_id), row in sorted(rows.items(), key=lambda item: _when(item[1])):
        if run_id:
            newest_run[cid] = row
    entries = []
    for cid in sorted((stored | set(capture_rows)) - _in_batches(data)):
        run_row = (newest_run.get(cid) or _stored_run(data, cid)) if cid in stored else None
        entry = _entry(data, cid, capture_rows.get(cid), run_row, cid in stored, rows, cid == detail_of)
        if entry is not None:
            entries.append(entry)
    return sorted(entries, key=lambda e: e.at or "", reverse=True)


def _entry(data: DashboardData, cid: str, row: dict[str, Any] | None, run_row: dict[str, Any] | None,
           stored: bool, rows: dict[tuple[str, str], dict[str, Any]], with_checks: bool) -> CaptureEntry | None:
    refused = row is not None and (row.get("stage_states") or {}).get("ingest") == "failed"
    if not stored and not refused:
        return None  # a record of a capture that is gone: nothing to show or do
    entry = CaptureEntry(cid, "refused" if not stored else "pending",
                         at=_iso(row.get("updated_at")) if row else _stored_at(data, cid))
    attrs = data.capture_attrs(cid, entry.problems) if stored else {}
    for key in ("n_views", "n_frames", "width", "height", "fps", "size_bytes"):
        value = (row or {}).get(key)
        value = attrs.get(key) if value in (None, "") else value
        if value not in (None, ""):
            entry.info[key] = value
    if refused:
        entry.reason = row.get("failure_reason")
        if stored:  # a later ingest of other files under this id was refused; the stored capture stands
            entry.problems.append(f"the last ingest under this id was refused: {entry.reason}")
            entry.reason = None
    entry.object_name, entry.source = attrs.get("object_name"), attrs.get("source") or None
    if run_row is not None:
        entry.view = data.view_of(_run_record(cid, run_row), cid, rows, checks_of=(cid,) if with_checks else ())
        entry.run = entry.view.sequences[0]
        entry.state = entry.run.state
        entry.reason = entry.run.failure_reason
        entry.at = _iso(run_row.get("updated_at")) or entry.at
    return entry


def loose_capture(data: DashboardData, capture_id: str) -> CaptureEntry:
    """One capture in no batch (its detail page); NotFound for any other id."""
    for entry in loose_captures(data, detail_of=capture_id):
        if entry.capture_id == capture_id:
            return entry
    raise NotFound(f"capture {capture_id!r} is neither stored nor refused at ingest outside a batch "
                   "(captures in a batch have their page under the batch)")


__all__ = ["CaptureEntry", "CAPTURE_STATES", "loose_captures", "loose_capture"]
