"""Live progress of a HOPG job: a small JSON record that the job rewrites, at most once a second.

The job runs in a Ray worker, in another process and perhaps on another machine that shares the
data root. The CLI's progress bars and the dashboard's tiles only read this record, so the job
never waits for them. A write is one small file written under a temporary name and renamed over
the record, so a reader never sees half of it. A step takes seconds, and writing takes well
under a millisecond, so the record costs far less than 1 % of the job
(`benchmarks/hopg_progress.py` measures it).

Only the standard library: the dashboard reads it without importing torch.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable

PROGRESS_FILE = "hopg-progress.json"
MIN_INTERVAL_S = 1.0


@dataclass(frozen=True)
class HopgProgress:
    """Where a job is: ``step`` of ``total``, the last step's loss, and the time left at the
    rate this process has stepped so far (``None`` until it has taken a step)."""

    step: int
    total: int
    loss: float | None
    seconds_left: float | None
    updated_at: float  # Unix time of the write

    @property
    def done(self) -> bool:
        return self.step >= self.total


def format_left(seconds: float | None) -> str:
    if seconds is None:
        return "time left unknown"
    seconds = int(round(seconds))
    return f"{seconds // 60} min {seconds % 60:02d} s left" if seconds >= 60 else f"{seconds} s left"


def describe(progress: HopgProgress | None) -> str:
    """The words beside a step count (the CLI's bars, the dashboard's tiles): ``loss 0.0412 · 1 min 05 s left``."""
    if progress is None:
        return "waiting for a worker"
    loss = "" if progress.loss is None else f"loss {progress.loss:.4g} · "
    return loss + ("done" if progress.done else format_left(progress.seconds_left))


def progress_file_of(run_path: Path) -> Path:
    """The record of the asset run at ``run_path`` (``<run>.zarr``): in the run's files folder
    ``<run>.files/``, beside its checkpoint (``tasks.track.files_dir``)."""
    return Path(run_path).with_suffix(".files") / PROGRESS_FILE


class ProgressWriter:
    """Writes a job's record after a step when ``min_interval_s`` has passed, and always after the
    last step. ``start_step``: the step the job resumed from (its rate counts only new steps)."""

    def __init__(self, path: Path, total: int, start_step: int = 0, min_interval_s: float = MIN_INTERVAL_S,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.path, self.total, self.min_interval_s, self.clock = Path(path), int(total), min_interval_s, clock
        self._mark = (int(start_step), clock())  # (step, time) the rate is measured from
        self._first: tuple[int, float] | None = None
        self._last_write: float | None = None
        self.writes = 0

    def update(self, step: int, loss: float | None) -> bool:
        """Record ``step`` (just taken) and its loss if it is time to; returns whether it wrote."""
        now = self.clock()
        if self._first is None:
            # the first step also pays for warming up (caches, allocations): the rate counts from after it
            self._first = (step, now)
        elif step > self._first[0]:
            self._mark = self._first
        if step < self.total and self._last_write is not None and now - self._last_write < self.min_interval_s:
            return False
        taken, elapsed = step - self._mark[0], now - self._mark[1]
        left = (self.total - step) * elapsed / taken if taken > 0 else None
        loss = float(loss) if loss is not None and math.isfinite(loss) else None
        self.write(HopgProgress(step, self.total, loss, left, time.time()))
        self._last_write = now
        return True

    def write(self, progress: HopgProgress) -> None:
        if not self.writes:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(asdict(progress)))
        os.replace(tmp, self.path)
        self.writes += 1


def read_progress(path: Path) -> HopgProgress | None:
    """The record at ``path``, or None when there is none (yet) or it is not one."""
    try:
        doc: Any = json.loads(Path(path).read_text())
        return HopgProgress(step=int(doc["step"]), total=int(doc["total"]),
                            loss=None if doc.get("loss") is None else float(doc["loss"]),
                            seconds_left=None if doc.get("seconds_left") is None else float(doc["seconds_left"]),
                            updated_at=float(doc["updated_at"]))
    except (OSError, ValueError, KeyError, TypeError):
        return None


__all__ = ["HopgProgress", "ProgressWriter", "read_progress", "progress_file_of", "describe", "format_left",
           "PROGRESS_FILE"]
