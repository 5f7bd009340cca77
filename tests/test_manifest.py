"""Manifest: partial updates merge, concurrent writers lose nothing, compaction is lossless."""

import multiprocessing as mp
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from storage.manifest import Manifest, ManifestError


def test_partial_updates_merge_scalars_and_maps(tmp_path: Path) -> None:
    m = Manifest(tmp_path)
    m.update("cap", kind="capture", n_views=21, stage_states={"ingest": "running"})
    m.update("cap", stage_states={"ingest": "succeeded"}, stage_timings={"ingest": 1.5})
    m.update("cap", "run1", kind="run", stage_states={"host": "failed"}, success=False,
             failure_reason="host: out of memory")
    m.update("cap", "run1", stage_states={"host": "succeeded", "track": "succeeded"}, success=True,
             clear=("failure_reason",))
    cap, run = m.get("cap"), m.get("cap", "run1")
    assert cap["n_views"] == 21 and cap["stage_states"] == {"ingest": "succeeded"}
    assert cap["stage_timings"] == {"ingest": 1.5}
    assert run["stage_states"] == {"host": "succeeded", "track": "succeeded"}
    assert run["success"] is True and run["failure_reason"] is None
    assert m.table().num_rows == 2


def test_unknown_fields_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ManifestError, match="unknown manifest fields"):
        Manifest(tmp_path).update("cap", colour="red")


def _writer(root: str, worker: int, n_updates: int) -> None:
    m = Manifest(Path(root))
    for i in range(n_updates):
        # distinct rows per worker, plus every worker touching its own stage of one shared row
        m.update(f"cap{worker:02d}-{i:03d}", kind="capture", n_frames=i)
        m.update("shared", "run", stage_states={f"stage{worker}-{i}": "succeeded"},
                 metrics={f"w{worker}": float(i)})


def _compactor(root: str, rounds: int) -> None:
    m = Manifest(Path(root))
    for _ in range(rounds):
        m.compact()


def test_concurrent_writers_and_compaction_lose_no_update(tmp_path: Path) -> None:
    workers, n = 4, 25
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=_writer, args=(str(tmp_path), w, n)) for w in range(workers)]
    procs.append(ctx.Process(target=_compactor, args=(str(tmp_path), 15)))
    for p in procs:
        p.start()
    for p in procs:
        p.join(timeout=120)
        assert p.exitcode == 0
    m = Manifest(tmp_path)
    rows = {(r["capture_id"], r["run_id"]): r for r in m.rows()}
    for w in range(workers):
        for i in range(n):
            assert rows[(f"cap{w:02d}-{i:03d}", "")]["n_frames"] == i
    shared = rows[("shared", "run")]
    assert len(shared["stage_states"]) == workers * n
    assert shared["metrics"] == {f"w{w}": float(n - 1) for w in range(workers)}
    before = m.rows()
    m.compact()
    assert len(list(m.fragments_dir.glob("*.parquet"))) == 1
    assert m.rows() == before


def test_manifest_is_plain_parquet(tmp_path: Path) -> None:
    m = Manifest(tmp_path)
    m.update("cap", kind="capture", metrics={"psnr": 31.5})
    m.compact()
    table = pq.read_table(next(m.fragments_dir.glob("*.parquet")))
    assert "capture_id" in table.column_names and table.num_rows == 1
