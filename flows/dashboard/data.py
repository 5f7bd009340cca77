"""What the dashboard shows, gathered from the stores without changing them.

A batch page joins three sources: the batch record (which captures, started/finished, the
timeline, the MLflow/Prefect ids), the manifest (stage states, timings, metrics, reasons) and
each capture's asset run (exports such as thumbnails, the quality checks). A missing or broken
source never stops the page: the sequence is shown with what is known and the problem named.

Reads are cached by file identity (name, mtime, size) so that a page refreshed every few
seconds during a 77-sequence batch re-reads only what changed: manifest fragments are
immutable once published, a Zarr group's attributes live in its ``zarr.json``.
"""

from __future__ import annotations

import json
import logging
import math
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any, Callable, Collection, TypeVar

from storage.asset_store import ASSET_SCHEMA, AssetRun
from storage.batches import BatchError, list_batches, read_batch
from storage.capture_store import CAPTURE_SCHEMA, CaptureStore
from storage.manifest import Manifest, ManifestError
from storage.settings import Settings
from tasks.hopg_progress import HopgProgress, progress_file_of, read_progress

log = logging.getLogger(__name__)

# flows.pipeline.STAGES, repeated here: importing the pipeline would load torch into the dashboard
STAGES = ("host_inference", "pose_graph", "icp", "hopg", "export", "quality")
SEQUENCE_STATES = ("queued", "running", "succeeded", "failed")
THUMBNAILS = {"thumb_input": "input view", "thumb_render": "HOPG render", "thumb_mesh": "mesh preview"}
VIDEO_KEY = "preview_mp4"
VIEWER_KEY = "viewer_rrd"  # the run's Rerun recording, once `hostpg view` wrote it
# shown on tiles, first found first; the detail view shows every metric
KEY_METRICS = (
    ("quality.heldout_psnr_db", "held-out PSNR", " dB"),
    ("quality.mask_iou", "mask IoU", ""),
    ("quality.object_rotation_err_deg", "rot. err", " deg"),
    ("quality.object_translation_err_mm", "transl. err", " mm"),
    ("quality.object_jitter_mm", "jitter", " mm"),
    ("quality.icp_fitness_median", "ICP fitness", ""),
    ("hopg.psnr", "PSNR", " dB"),
    ("track.icp_fitness_median", "ICP fitness", ""),
)
N_KEY_METRICS = 4

T = TypeVar("T")


class NotFound(LookupError):
    """A batch or capture the dashboard was asked for does not exist (HTTP 404)."""


# ---- caches keyed by file identity ----------------------------------------------------------------
class FileCache:
    """``get(path, load)``: ``load(path)`` again only when the file's (mtime, size) changed."""

    def __init__(self, max_entries: int = 4096) -> None:
        self._entries: dict[Path, tuple[tuple[int, int], Any]] = {}
        self._lock = threading.Lock()
        self.max_entries = max_entries

    def get(self, path: Path, load: Callable[[Path], T], stamp_of: Path | None = None) -> T:
        """``stamp_of``: the file whose identity decides (default ``path`` itself)."""
        st = os.stat(stamp_of or path)
        stamp = (st.st_mtime_ns, st.st_size)
        with self._lock:
            hit = self._entries.get(path)
        if hit is not None and hit[0] == stamp:
            return hit[1]
        value = load(path)
        with self._lock:
            if len(self._entries) >= self.max_entries:
                self._entries.clear()
            self._entries[path] = (stamp, value)
        return value


class ManifestReader:
    """The manifest's folded rows, re-reading only fragments published since the last call.

    Fragments are never rewritten (a compaction replaces some by a new one with a new name), so a
    fragment's name identifies its content; the fold is the manifest's own."""

    def __init__(self, root: Path, pool: ThreadPoolExecutor | None = None) -> None:
        self.manifest = Manifest(root)
        self.pool = pool
        self._fragments: dict[str, list[dict[str, Any]]] = {}
        self._names: tuple[str, ...] | None = None
        self._rows: dict[tuple[str, str], dict[str, Any]] = {}
        self._lock = threading.Lock()

    def rows(self) -> dict[tuple[str, str], dict[str, Any]]:
        """(capture_id, run_id) -> row, as ``Manifest.rows`` gives them."""
        import pyarrow.parquet as pq

        from storage.manifest import FRAGMENT_SCHEMA, MAP_FIELDS

        with self._lock:
            for _attempt in range(10):  # a concurrent compaction may delete what we listed
                names = tuple(p.name for p in self.manifest._fragment_paths())
                if names == self._names:
                    return self._rows
                def read(name: str) -> list[dict[str, Any]]:
                    # ParquetFile.read is twice as fast as read_table on small files; a fragment
                    # written under another schema goes the manifest's way (cast to the schema)
                    path = self.manifest.fragments_dir / name
                    table = pq.ParquetFile(path).read(use_threads=False)
                    if not table.schema.equals(FRAGMENT_SCHEMA, check_metadata=False):
                        table = pq.read_table(path, schema=FRAGMENT_SCHEMA, use_threads=False)
                    return table.to_pylist()

                new = [n for n in names if n not in self._fragments]
                try:  # small files: a thread pool hides each file's open and parse latency
                    loaded = list(self.pool.map(read, new)) if self.pool and len(new) > 1 else [read(n) for n in new]
                except FileNotFoundError:
                    continue
                fresh = {n: self._fragments[n] for n in names if n in self._fragments} | dict(zip(new, loaded))
                folded = Manifest._fold([row for n in names for row in fresh[n]])
                rows = {}
                for key, row in folded.items():
                    row = {k: v for k, v in row.items() if k != "_seq"}
                    for name in MAP_FIELDS:
                        row[name] = dict(row[name] or {})
                    rows[key] = row
                self._fragments, self._names, self._rows = fresh, names, rows
                return rows
        raise ManifestError(f"{self.manifest.fragments_dir}: fragments kept vanishing while reading")


# ---- what a page shows ----------------------------------------------------------------------------
@dataclass
class Sequence:
    """One capture of a batch as the dashboard shows it."""

    capture_id: str
    index: int
    state: str  # one of SEQUENCE_STATES
    stage: str | None = None  # the running stage, else the last one recorded
    run_id: str | None = None
    mlflow_run_id: str | None = None
    failure_reason: str | None = None
    object_name: str | None = None
    stage_states: dict[str, str] = field(default_factory=dict)
    stage_timings: dict[str, float] = field(default_factory=dict)
    stage_errors: dict[str, str] = field(default_factory=dict)
    metrics: dict[str, float] = field(default_factory=dict)
    thumbnails: dict[str, Path] = field(default_factory=dict)  # export key -> absolute path
    video: Path | None = None
    exports: dict[str, Path] = field(default_factory=dict)
    started_at: str | None = None
    finished_at: str | None = None
    info: dict[str, Any] = field(default_factory=dict)  # views, frames, size, model version
    problems: list[str] = field(default_factory=list)  # why something is missing
    checks: list[dict[str, Any]] | None = None  # quality checks (detail view only)
    progress: HopgProgress | None = None  # the HOPG job's live record, while it runs
    mlflow_url: str | None = None
    prefect_url: str | None = None

    def key_metrics(self) -> list[tuple[str, float, str]]:
        """(label, value, unit) of the first N_KEY_METRICS known metrics."""
        out, seen = [], set()
        for name, label, unit in KEY_METRICS:
            value = self.metrics.get(name)
            if value is not None and label not in seen:
                out.append((label, value, unit))
                seen.add(label)
            if len(out) == N_KEY_METRICS:
                break
        return out


@dataclass
class BatchView:
    """A batch with its sequences and its counts."""

    name: str
    state: str
    created_at: str
    updated_at: str
    params: dict[str, Any]
    sequences: list[Sequence]
    timeline: list[dict[str, Any]]
    prefect_flow_run_id: str | None
    prefect_url: str | None
    mlflow_run_id: str | None
    mlflow_experiment_id: str | None
    mlflow_url: str | None

    def count(self, state: str) -> int:
        return sum(s.state == state for s in self.sequences)

    @property
    def finished(self) -> int:
        return self.count("succeeded") + self.count("failed")

    @property
    def success_rate(self) -> float | None:
        """Succeeded over finished (None before the first finishes)."""
        return self.count("succeeded") / self.finished if self.finished else None

    @property
    def objects(self) -> list[str]:
        return sorted({s.object_name or "unknown" for s in self.sequences})


# ---- links ----------------------------------------------------------------------------------------
def prefect_flow_run_url(settings: Settings, flow_run_id: str | None) -> str | None:
    """The Prefect UI page of a flow run, when a Prefect server is configured (not the ephemeral API)."""
    if not flow_run_id or not settings.prefect_api_url:
        return None
    base = settings.prefect_api_url.rstrip("/")
    base = base[: -len("/api")] if base.endswith("/api") else base
    return f"{base}/runs/flow-run/{flow_run_id}"


def mlflow_run_url(settings: Settings, experiment_id: str | None, run_id: str | None) -> str | None:
    """The MLflow UI page of a run, when tracking goes to an HTTP(S) server (not the SQLite file)."""
    uri = settings.effective_mlflow_uri
    if not run_id or not experiment_id or not uri.startswith(("http://", "https://")):
        return None
    return f"{uri.rstrip('/')}/#/experiments/{experiment_id}/runs/{run_id}"


# ---- the loader -----------------------------------------------------------------------------------
class DashboardData:
    """Reads batches, manifest and runs for the pages; one per server (its caches are shared)."""

    def __init__(self, settings: Settings, read_threads: int = 8) -> None:
        self.settings = settings
        # reading is waiting on small files (Parquet fragments, zarr.json): threads overlap the waits
        self.pool = ThreadPoolExecutor(max_workers=read_threads, thread_name_prefix="hostpg-dashboard-read")
        self.manifest = ManifestReader(settings.manifest_dir, self.pool)
        self.captures = CaptureStore(settings.captures_dir)
        self._attrs = FileCache()

    def close(self) -> None:
        self.pool.shutdown(wait=False)

    # -- batches
    def batches(self) -> list[dict[str, Any]]:
        return list_batches(self.settings.batches_dir)

    def batch(self, name: str, checks_of: Collection[str] = ()) -> BatchView:
        """The batch ``name``; the captures in ``checks_of`` also get their quality checks (detail
        views: one more Zarr read each)."""
        try:
            record = read_batch(self.settings.batches_dir, name)
        except BatchError as exc:
            raise NotFound(str(exc)) from exc
        return self.view_of(record, name, self.rows(), checks_of)

    def rows(self) -> dict[tuple[str, str], dict[str, Any]]:
        """The manifest's rows, or none when it cannot be read (the pages still show what they can)."""
        try:
            return self.manifest.rows()
        except Exception as exc:
            log.warning("dashboard: manifest unreadable: %s", exc)
            return {}

    def view_of(self, record: dict[str, Any], name: str, rows: dict[tuple[str, str], dict[str, Any]],
                checks_of: Collection[str] = ()) -> BatchView:
        """A batch record (or one made up for a capture outside batches) joined with the manifest and runs."""
        exp = record.get("mlflow_experiment_id")
        sequences = list(self.pool.map(
            lambda item: self._sequence(record, item[0], item[1], rows, exp, with_checks=item[1] in checks_of),
            enumerate(record.get("captures", []))))
        return BatchView(
            name=record.get("name", name), state=record.get("state", "?"), created_at=record.get("created_at", ""),
            updated_at=record.get("updated_at", ""), params=dict(record.get("params") or {}), sequences=sequences,
            timeline=list(record.get("timeline") or []), prefect_flow_run_id=record.get("prefect_flow_run_id"),
            prefect_url=prefect_flow_run_url(self.settings, record.get("prefect_flow_run_id")),
            mlflow_run_id=record.get("mlflow_run_id"), mlflow_experiment_id=exp,
            mlflow_url=mlflow_run_url(self.settings, exp, record.get("mlflow_run_id")))

    def sequence(self, batch: BatchView, capture_id: str) -> Sequence:
        for seq in batch.sequences:
            if seq.capture_id == capture_id:
                return seq
        raise NotFound(f"capture {capture_id!r} is not in batch {batch.name!r}")

    # -- one sequence
    def _sequence(self, record: dict[str, Any], index: int, cid: str, rows: dict[tuple[str, str], dict[str, Any]],
                  experiment_id: str | None, with_checks: bool) -> Sequence:
        started = (record.get("started") or {}).get(cid)
        finished = (record.get("finished") or {}).get(cid)
        if finished is not None:
            state = "succeeded" if finished.get("success") else "failed"
        else:
            state = "running" if started is not None else "queued"
        entry = finished or started or {}
        seq = Sequence(capture_id=cid, index=index, state=state, run_id=entry.get("run_id"),
                       mlflow_run_id=entry.get("mlflow_run_id") or (started or {}).get("mlflow_run_id"),
                       started_at=(started or {}).get("at"), finished_at=(finished or {}).get("at"))
        if finished is not None:
            seq.failure_reason = finished.get("failure_reason") if state == "failed" else None
        if state == "running" and record.get("state") != "running":
            seq.problems.append(f"the batch is {record.get('state')} but this sequence never finished")
        seq.mlflow_url = mlflow_run_url(self.settings, experiment_id, seq.mlflow_run_id)
        # every sequence runs inside the batch's flow run (its stages are that run's task runs)
        seq.prefect_url = prefect_flow_run_url(self.settings, record.get("prefect_flow_run_id")) \
            if state != "queued" else None
        seq.object_name = self._object_name(cid, seq.problems)
        row = rows.get((cid, seq.run_id or ""))
        if row is not None:
            self._apply_manifest(seq, row)
        if seq.run_id:
            self._apply_run(seq, with_checks)
        elif state != "queued":
            seq.problems.append("no processing run was recorded (the capture could not be opened?)")
        seq.stage = current_stage(seq.stage_states)
        if state == "failed" and not seq.failure_reason:
            seq.failure_reason = "failed (no reason recorded)"
        return seq

    def _apply_manifest(self, seq: Sequence, row: dict[str, Any]) -> None:
        seq.stage_states.update(row["stage_states"])
        seq.stage_timings.update(row["stage_timings"])
        seq.metrics.update(finite_dict(row["metrics"]))
        if seq.state == "failed" and not seq.failure_reason:
            seq.failure_reason = row.get("failure_reason")
        for key in ("n_views", "n_frames", "width", "height", "model_version"):
            if row.get(key) not in (None, ""):
                seq.info[key] = row[key]

    def _apply_run(self, seq: Sequence, with_checks: bool) -> None:
        root = self.settings.assets_dir / seq.capture_id
        try:
            run_path = root / f"{seq.run_id}.zarr"
            attrs = self._attrs.get(run_path, group_attrs, stamp_of=run_path / "zarr.json")
        except FileNotFoundError:
            seq.problems.append(f"asset run {seq.run_id} is not in the asset store")
            return
        except (OSError, ValueError) as exc:
            seq.problems.append(f"asset run {seq.run_id} unreadable: {exc}")
            return
        if attrs.get("schema") != ASSET_SCHEMA:
            seq.problems.append(f"asset run {seq.run_id} is not a {ASSET_SCHEMA} group")
            return
        # the run's own records fill in what the manifest has not (yet)
        for stage, state in dict(attrs.get("pipeline_states") or {}).items():
            seq.stage_states.setdefault(stage, state)
        for stage, seconds in dict(attrs.get("pipeline_timings") or {}).items():
            seq.stage_timings.setdefault(stage, seconds)
        seq.stage_errors.update({k: str(v) for k, v in dict(attrs.get("pipeline_errors") or {}).items()})
        for name, value in finite_dict(attrs.get("metrics") or {}).items():
            seq.metrics.setdefault(name, value)
        if seq.state == "failed" and not seq.failure_reason:
            seq.failure_reason = attrs.get("failure_reason")
        seq.info.setdefault("model_version", attrs.get("model_version"))
        for key, rel in dict(attrs.get("exports") or {}).items():
            path = root / str(rel)
            seq.exports[key] = path
            if "thumb" in key and path.is_file():
                seq.thumbnails[key] = path
            elif key == VIDEO_KEY and path.is_file():
                seq.video = path
        seq.thumbnails = dict(sorted(seq.thumbnails.items(), key=lambda kv: (
            list(THUMBNAILS).index(kv[0]) if kv[0] in THUMBNAILS else len(THUMBNAILS), kv[0])))
        if seq.stage_states.get("hopg") == "running":
            seq.progress = read_progress(progress_file_of(run_path))
        if with_checks:
            seq.checks = self._checks(seq, run_path)

    def _checks(self, seq: Sequence, run_path: Path) -> list[dict[str, Any]] | None:
        try:
            run = AssetRun(run_path, mode="r")
            if not run.has_stage("quality"):
                return None
            return [dict(c) for c in run.read_stage("quality").attrs.get("checks", [])]
        except Exception as exc:  # a broken quality group is shown as a problem, not a 500
            seq.problems.append(f"quality checks unreadable: {exc}")
            return None

    def _object_name(self, cid: str, problems: list[str]) -> str | None:
        return self.capture_attrs(cid, problems).get("object_name")

    def capture_attrs(self, cid: str, problems: list[str]) -> dict[str, Any]:
        """The capture group's attributes (cached); {} with the problem named when it cannot be read."""
        try:
            path = self.captures.path(cid)
            attrs = self._attrs.get(path, group_attrs, stamp_of=path / "zarr.json")
        except FileNotFoundError:
            problems.append(f"capture {cid} is not in the capture store")
            return {}
        except (OSError, ValueError) as exc:
            problems.append(f"capture {cid} unreadable: {exc}")
            return {}
        if attrs.get("schema") != CAPTURE_SCHEMA or not attrs.get("complete"):
            problems.append(f"capture {cid} is not a complete {CAPTURE_SCHEMA} group")
        return attrs


def group_attrs(path: Path) -> dict[str, Any]:
    """A Zarr v3 group's attributes, read from its ``zarr.json`` (the v3 spec puts them there).

    Opening the group through zarr costs ~30x more (its event loop, a few ms per group on a busy
    machine): with two groups per sequence that is most of a cold 77-sequence page. Anything that
    is not a plain v3 group's metadata goes through zarr."""
    meta = json.loads((path / "zarr.json").read_bytes())
    if not isinstance(meta, dict) or meta.get("zarr_format") != 3 or meta.get("node_type") != "group":
        import zarr

        return dict(zarr.open_group(str(path), mode="r").attrs)
    return dict(meta.get("attributes") or {})


def current_stage(states: dict[str, str]) -> str | None:
    """The stage whose state is running; else the last pipeline stage with any state."""
    ordered = [s for s in STAGES if s in states] + [s for s in states if s not in STAGES]
    for stage in ordered:
        if states[stage] == "running":
            return stage
    for stage in ordered:
        if states[stage] == "failed":
            return stage
    return ordered[-1] if ordered else None


def finite_dict(values: dict[str, Any]) -> dict[str, float]:
    out = {}
    for name, value in values.items():
        try:
            value = float(value)
        except (TypeError, ValueError):
            continue
        if math.isfinite(value):
            out[name] = value
    return out


def parse_time(text: str | None) -> datetime | None:
    try:
        return datetime.fromisoformat(text) if text else None
    except ValueError:
        return None


__all__ = ["DashboardData", "BatchView", "Sequence", "NotFound", "STAGES", "SEQUENCE_STATES", "THUMBNAILS",
           "prefect_flow_run_url", "mlflow_run_url", "current_stage"]
