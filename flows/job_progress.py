"""Progress bars for the HOPG jobs a flow waits on: step / total, loss and time left, per job.

The jobs run in Ray workers and write their progress records (``tasks.hopg_progress``); this
module reads them from the flow's process. ``HopgPool`` reports the jobs it submits and
collects (``job_started`` / ``job_ended``). While a ``JobBars`` is active (the CLI's ``run``,
``batch`` and ``demo`` open one), a thread re-reads the records twice a second and moves the
bars. With none active, both calls do nothing, so flows started elsewhere (a Prefect
deployment, the tests) print nothing.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TaskID, TextColumn

from tasks.hopg_progress import describe, read_progress

POLL_S = 0.5
_active: "JobBars | None" = None


class JobBars:
    """One rich bar per running HOPG job; a context manager that makes itself the active one."""

    def __init__(self, console: Console | None = None, poll_s: float = POLL_S) -> None:
        self.progress = Progress(TextColumn("HOPG {task.description}"), BarColumn(), MofNCompleteColumn(),
                                 TextColumn("steps"), TextColumn("{task.fields[status]}"),
                                 console=console or Console(stderr=True), transient=False,
                                 redirect_stdout=False, redirect_stderr=False)  # other threads' streams stay theirs
        self.poll_s = poll_s
        self._jobs: dict[str, tuple[TaskID, Path, float]] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def started(self, capture_id: str, record: Path) -> None:
        with self._lock:
            task = self.progress.add_task(capture_id, total=None, status=describe(None))
            self._jobs[capture_id] = (task, Path(record), time.time())

    def ended(self, capture_id: str) -> None:
        """The job is over: one last read, then the bar stays as it ended."""
        self.refresh(only=capture_id)
        with self._lock:
            self._jobs.pop(capture_id, None)

    def refresh(self, only: str | None = None) -> None:
        with self._lock:
            jobs = [(cid, job) for cid, job in self._jobs.items() if only in (None, cid)]
        for _cid, (task, record, since) in jobs:
            state = read_progress(record)
            if state is not None and state.updated_at >= since:  # not a record left by an earlier attempt
                self.progress.update(task, completed=state.step, total=state.total, status=describe(state))

    def _poll(self) -> None:
        while not self._stop.wait(self.poll_s):
            self.refresh()

    def __enter__(self) -> "JobBars":
        global _active
        self.progress.start()
        self._thread = threading.Thread(target=self._poll, name="hostpg-job-bars", daemon=True)
        self._thread.start()
        _active = self
        return self

    def __exit__(self, *exc: Any) -> None:
        global _active
        _active = None
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        self.refresh()
        self.progress.stop()


def job_started(capture_id: str, record: Path) -> None:
    """A HOPG job of ``capture_id`` was submitted; it will write ``record``."""
    if _active is not None:
        _active.started(capture_id, record)


def job_ended(capture_id: str) -> None:
    if _active is not None:
        _active.ended(capture_id)


__all__ = ["JobBars", "job_started", "job_ended"]
