"""``hostpg report``: a batch page as one self-contained HTML file (no server, no network).

Thumbnails are embedded as data: URIs; each sequence's details (stages, checks, metrics) are
sections of the same file, which the tiles link to. Videos are named, not embedded.
"""

from __future__ import annotations

import os
from pathlib import Path

from flows.dashboard.data import DashboardData
from flows.dashboard.render import Links, render_batch, report_details
from storage.batches import read_batch
from storage.settings import Settings


def render_report(settings: Settings, batch_name: str) -> str:
    """The report's HTML (raises flows.dashboard.data.NotFound for an unknown batch)."""
    data = DashboardData(settings)
    try:
        captures = read_batch(settings.batches_dir, batch_name).get("captures", [])
    except Exception:
        captures = []  # data.batch raises the proper NotFound below
    view = data.batch(batch_name, checks_of=set(captures))
    links = Links(settings.home, static=True)
    return render_batch(view, links, details=report_details(view, links))


def write_report(settings: Settings, batch_name: str, out_path: Path | str) -> Path:
    """Write the report of ``batch_name`` to ``out_path`` (atomically); returns the path."""
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    tmp.write_text(render_report(settings, batch_name), encoding="utf-8")
    os.replace(tmp, out)
    return out


__all__ = ["render_report", "write_report"]
