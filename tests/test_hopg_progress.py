"""The HOPG job's live progress record and the CLI's bars that read it (no job runs here: the job's
own record is checked in test_hopg_job.py, the bars of a real Ray job in test_flows.py)."""

from __future__ import annotations

import io
import json
from pathlib import Path

import pytest
from rich.console import Console

from flows.job_progress import JobBars, job_ended, job_started
from tasks.hopg_progress import HopgProgress, ProgressWriter, describe, progress_file_of, read_progress


class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_the_record_is_written_at_most_once_a_second_and_always_at_the_end(tmp_path: Path) -> None:
    clock = FakeClock()
    writer = ProgressWriter(tmp_path / "p.json", total=50, start_step=0, clock=clock)
    written = []
    for step in range(1, 51):
        clock.now += 0.25  # four steps a second
        written.append(writer.update(step, loss=1.0 / step))
    assert written[0] and written[-1]
    assert sum(written) == writer.writes <= 50 * 0.25 / 1.0 + 2  # one per second of job, plus first and last
    assert all(not w for w in written[1:4])  # the three steps inside the first second are not written
    record = read_progress(tmp_path / "p.json")
    assert record is not None and record.step == record.total == 50 and record.done
    assert record.loss == pytest.approx(1 / 50) and record.seconds_left == pytest.approx(0.0)
    assert [p.name for p in tmp_path.iterdir()] == ["p.json"]  # no temporary left behind


def test_time_left_counts_only_the_steps_this_process_took_after_its_first(tmp_path: Path) -> None:
    clock = FakeClock()
    writer = ProgressWriter(tmp_path / "p.json", total=100, start_step=40, clock=clock)  # resumed at 40
    clock.now += 30.0  # the first step warms up: 30 s
    writer.update(41, loss=0.5)
    assert read_progress(tmp_path / "p.json").seconds_left == pytest.approx(59 * 30.0)  # all it knows yet
    for step in range(42, 52):
        clock.now += 2.0  # then 2 s a step
        writer.update(step, loss=0.5)
    assert read_progress(tmp_path / "p.json").seconds_left == pytest.approx(49 * 2.0)


def test_a_missing_or_torn_record_reads_as_none(tmp_path: Path) -> None:
    assert read_progress(tmp_path / "none.json") is None
    (tmp_path / "torn.json").write_text('{"step": 3, "tot')
    assert read_progress(tmp_path / "torn.json") is None
    (tmp_path / "other.json").write_text(json.dumps({"step": "x"}))
    assert read_progress(tmp_path / "other.json") is None


def test_the_record_lives_beside_the_runs_checkpoint() -> None:
    run = Path("/data/assets/cap-1/20261223T101010Z-abc123.zarr")
    assert progress_file_of(run) == Path("/data/assets/cap-1/20261223T101010Z-abc123.files/hopg-progress.json")


def test_bars_show_step_total_loss_and_time_left(tmp_path: Path) -> None:
    out = io.StringIO()
    record = tmp_path / "cap-7.files" / "hopg-progress.json"
    with JobBars(console=Console(file=out, force_terminal=True, width=140), poll_s=0.05) as bars:
        job_started("cap-7", record)
        bars.refresh()
        assert bars.progress.tasks[0].total is None  # no record yet: an open-ended bar
        ProgressWriter(record, total=60, start_step=0).write(
            HopgProgress(step=12, total=60, loss=0.0412, seconds_left=65.0, updated_at=2e9))
        bars.refresh()
        task = bars.progress.tasks[0]
        assert (task.completed, task.total) == (12, 60)
        assert task.fields["status"] == "loss 0.0412 · 1 min 05 s left"
        job_ended("cap-7")
    text = out.getvalue()
    assert "HOPG cap-7" in text and "12/60" in text and "1 min 05 s left" in text
    job_started("cap-8", record)  # with no bars active: nothing happens, nothing raises


def test_a_record_older_than_the_job_is_not_shown(tmp_path: Path) -> None:
    record = tmp_path / "hopg-progress.json"
    ProgressWriter(record, total=60).write(HopgProgress(step=59, total=60, loss=0.1, seconds_left=1.0, updated_at=1.0))
    with JobBars(console=Console(file=io.StringIO(), force_terminal=True)) as bars:
        job_started("cap", record)
        bars.refresh()
        assert bars.progress.tasks[0].completed == 0 and bars.progress.tasks[0].total is None
    assert describe(None) == "waiting for a worker"
