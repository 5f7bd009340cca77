"""The Parquet manifest: one row per capture and per processing run.

Writers never rewrite a shared file. Each update is a small append-only Parquet fragment
holding only the fields it sets; the manifest's state is the fold of all fragments in write
order: for each (capture_id, run_id), scalars take their last set value and the map columns
(stage states, timings, metrics) merge key by key. So two processes that update different
fields or stages of one row at the same time both keep their update.

Writers hold a shared ``flock`` while they stamp and publish a fragment; :meth:`compact`
holds it exclusively, so no fragment can appear behind a compaction's back with an older
stamp. (flock needs a local or POSIX-locking file system; the manifest lives on local disk.)
"""

from __future__ import annotations

import fcntl
import os
import time
import uuid
from contextlib import contextmanager
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterator

import pyarrow as pa
import pyarrow.parquet as pq

KEY_FIELDS = ("capture_id", "run_id")
MAP_FIELDS = ("stage_states", "stage_timings", "metrics")
SCHEMA = pa.schema([
    ("capture_id", pa.string()),
    ("run_id", pa.string()),  # "" for the capture's own row (ingest)
    ("kind", pa.string()),  # "capture" or "run"
    ("capture_path", pa.string()),
    ("asset_path", pa.string()),
    ("n_views", pa.int32()),
    ("n_frames", pa.int32()),
    ("height", pa.int32()),
    ("width", pa.int32()),
    ("fps", pa.float64()),
    ("size_bytes", pa.int64()),
    ("content_hash", pa.string()),
    ("model_version", pa.string()),
    ("stage_states", pa.map_(pa.string(), pa.string())),
    ("stage_timings", pa.map_(pa.string(), pa.float64())),  # seconds
    ("metrics", pa.map_(pa.string(), pa.float64())),
    ("success", pa.bool_()),
    ("failure_reason", pa.string()),
    ("updated_at", pa.timestamp("us", tz="UTC")),
])
FRAGMENT_SCHEMA = SCHEMA.append(pa.field("_seq", pa.int64())).append(
    pa.field("_cleared", pa.list_(pa.string())))
VALUE_FIELDS = tuple(n for n in SCHEMA.names if n not in KEY_FIELDS and n != "updated_at")
AUTO_COMPACT_FRAGMENTS = 512


class ManifestError(ValueError):
    pass


class Manifest:
    """The manifest under ``<home>/manifest``."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.fragments_dir = self.root / "fragments"

    # ---- writing ----------------------------------------------------------------------
    def update(self, capture_id: str, run_id: str = "", *, clear: tuple[str, ...] = (),
               **fields: Any) -> None:
        """Set some fields of one row; map fields merge into the row's maps.

        ``clear`` names fields to reset to null (e.g. a failure reason after a good re-run).
        """
        self.update_many([{"capture_id": capture_id, "run_id": run_id, "_cleared": list(clear),
                           **fields}])

    def update_many(self, updates: list[dict[str, Any]]) -> None:
        for row in updates:
            unknown = set(row) - set(FRAGMENT_SCHEMA.names)
            if unknown:
                raise ManifestError(f"unknown manifest fields {sorted(unknown)}")
            if not row.get("capture_id"):
                raise ManifestError("manifest update without capture_id")
        self.fragments_dir.mkdir(parents=True, exist_ok=True)
        with self._lock(fcntl.LOCK_SH):
            seq = time.time_ns()
            now = datetime.now(timezone.utc)
            rows = []
            for row in updates:
                full = {name: None for name in FRAGMENT_SCHEMA.names}
                full.update(row)
                full["run_id"] = full["run_id"] or ""
                full["_cleared"] = list(full["_cleared"] or [])
                full["_seq"] = seq
                full["updated_at"] = now
                for name in MAP_FIELDS:
                    if full[name] is not None:
                        full[name] = list(dict(full[name]).items())
                rows.append(full)
            table = pa.Table.from_pylist(rows, schema=FRAGMENT_SCHEMA)
            self._publish(table, f"{seq:020d}-{os.getpid()}-{uuid.uuid4().hex[:8]}.parquet")
        if len(self._fragment_paths()) > AUTO_COMPACT_FRAGMENTS:
            self.compact()

    def _publish(self, table: pa.Table, name: str) -> None:
        tmp = self.fragments_dir / f".{name}.tmp"
        pq.write_table(table, tmp)
        os.replace(tmp, self.fragments_dir / name)

    @contextmanager
    def _lock(self, mode: int) -> Iterator[None]:
        self.root.mkdir(parents=True, exist_ok=True)
        with open(self.root / ".lock", "a+") as handle:
            fcntl.flock(handle, mode)
            try:
                yield
            finally:
                fcntl.flock(handle, fcntl.LOCK_UN)

    # ---- reading ----------------------------------------------------------------------
    def _fragment_paths(self) -> list[Path]:
        if not self.fragments_dir.is_dir():
            return []
        return sorted(p for p in self.fragments_dir.glob("*.parquet"))

    def _read_fragments(self) -> tuple[list[Path], list[dict[str, Any]]]:
        for _attempt in range(10):  # a concurrent compaction may delete files we listed
            paths = self._fragment_paths()
            try:
                rows = []
                for path in paths:
                    rows.extend(pq.read_table(path, schema=FRAGMENT_SCHEMA).to_pylist())
                return paths, rows
            except FileNotFoundError:
                continue
        raise ManifestError(f"{self.fragments_dir}: fragments kept vanishing while reading")

    @staticmethod
    def _fold(rows: list[dict[str, Any]]) -> dict[tuple[str, str], dict[str, Any]]:
        state: dict[tuple[str, str], dict[str, Any]] = {}
        rows = sorted(rows, key=lambda r: r["_seq"])  # stable: keeps file and row order on ties
        for row in rows:
            key = (row["capture_id"], row["run_id"])
            cur = state.setdefault(key, {"capture_id": key[0], "run_id": key[1],
                                         **{n: None for n in VALUE_FIELDS}, "updated_at": None,
                                         "_seq": 0})
            for name in VALUE_FIELDS:
                value = row[name]
                if value is None:
                    continue
                if name in MAP_FIELDS:
                    merged = dict(cur[name] or {})
                    merged.update(dict(value))
                    cur[name] = merged
                else:
                    cur[name] = value
            for name in row["_cleared"] or []:
                cur[name] = None
            cur["updated_at"] = row["updated_at"]
            cur["_seq"] = row["_seq"]
        return state

    def rows(self) -> list[dict[str, Any]]:
        """The current state: one dict per (capture_id, run_id), maps as dicts, sorted by key."""
        _paths, raw = self._read_fragments()
        state = self._fold(raw)
        out = []
        for key in sorted(state):
            row = dict(state[key])
            row.pop("_seq")
            for name in MAP_FIELDS:
                row[name] = dict(row[name] or {})
            out.append(row)
        return out

    def get(self, capture_id: str, run_id: str = "") -> dict[str, Any] | None:
        for row in self.rows():
            if row["capture_id"] == capture_id and row["run_id"] == run_id:
                return row
        return None

    def table(self) -> pa.Table:
        rows = self.rows()
        for row in rows:
            for name in MAP_FIELDS:
                row[name] = list(row[name].items())
        return pa.Table.from_pylist(rows, schema=SCHEMA)

    # ---- maintenance ------------------------------------------------------------------
    def compact(self) -> int:
        """Fold all fragments into one; returns how many fragments it replaced."""
        with self._lock(fcntl.LOCK_EX):
            paths, raw = self._read_fragments()
            if len(paths) <= 1:
                return 0
            state = self._fold(raw)
            rows = []
            for cur in state.values():
                row = dict(cur)
                row["_cleared"] = []
                for name in MAP_FIELDS:
                    row[name] = list(row[name].items()) if row[name] is not None else None
                rows.append(row)
            table = pa.Table.from_pylist(rows, schema=FRAGMENT_SCHEMA)
            top = max(r["_seq"] for r in raw)
            self._publish(table, f"{top:020d}-compacted-{uuid.uuid4().hex[:8]}.parquet")
            for path in paths:
                path.unlink(missing_ok=True)
            return len(paths)
