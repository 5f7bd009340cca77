"""HTML for the captures in no batch: the front page's table, and each one's detail page.

A capture with a processing run shows that run with the batch detail view's own sections
(``render.sequence_body``). A pending or refused capture has no run, so its page shows what
ingest recorded: the capture's shape and source, or the refusal's reason and time.
"""

from __future__ import annotations

from flows.dashboard.captures import CAPTURE_STATES, CaptureEntry
from flows.dashboard import render
from flows.dashboard.render import Links, badge, esc, fmt_time, hopg_progress, page, sequence_body

WHEN = {"pending": "ingested", "refused": "refused", "running": "updated", "succeeded": "finished",
        "failed": "finished"}


def shape(entry: CaptureEntry) -> str:
    """``21 views × 12 frames · 96×96 · 30 fps`` from what is known."""
    info = entry.info
    parts = []
    if "n_views" in info and "n_frames" in info:
        parts.append(f"{info['n_views']} views × {info['n_frames']} frames")
    if "width" in info and "height" in info:
        parts.append(f"{info['width']}×{info['height']}")
    if "fps" in info:
        parts.append(f"{float(info['fps']):g} fps")
    return " · ".join(parts) or "–"


def captures_section(entries: list[CaptureEntry], links: Links) -> str:
    """The front page's table of captures in no batch, with a count per state."""
    if not entries:
        return ('<h1>Captures in no batch</h1><p class="muted">None: every capture ingested so far is in a batch. '
                'Captures that <code>hostpg ingest</code> stores or refuses appear here until a batch takes them.</p>')
    counts = " · ".join(f'{n} {state}' for state in CAPTURE_STATES
                        if (n := sum(e.state == state for e in entries)))
    rows = []
    for e in entries:
        reason = f'<span class="reason">{esc(e.reason)}</span>' if e.reason else ""
        reason += hopg_progress(e.run) if e.run is not None else ""
        rows.append(
            f'<tr class="{esc(e.state)}" id="capture-{esc(e.capture_id)}" data-state="{esc(e.state)}">'
            f'<td><a href="{esc(links.loose(e.capture_id))}">{esc(e.capture_id)}</a></td><td>{badge(e.state)}</td>'
            f'<td class="when">{esc(WHEN.get(e.state, ""))} {esc(fmt_time(e.at))}</td><td>{esc(shape(e))}</td>'
            f'<td>{esc(e.object_name or "–")}</td><td class="why">{reason}</td></tr>')
    return (f'<h1>Captures in no batch</h1><p class="muted">{esc(counts)}. <code>hostpg batch pending</code> '
            'processes every capture without a successful run.</p><table id="captures"><tr><th>capture</th>'
            '<th>state</th><th>time</th><th>shape</th><th>object</th><th>reason or progress</th></tr>' + "".join(rows) + "</table>")


def next_step(entry: CaptureEntry) -> str:
    """What an operator can do next, in one line of HTML."""
    cid = esc(entry.capture_id)
    if entry.state == "refused":
        return ("Fix what the reason names and ingest the folder again (<code>hostpg ingest FOLDER</code>); "
                "<code>docs/own-capture.md</code> explains every refusal.")
    if entry.state == "pending":
        return f"Waiting to be processed: <code>hostpg run {cid}</code>, or <code>hostpg batch pending</code>."
    return ""


def render_loose_capture(entry: CaptureEntry, links: Links) -> str:
    """The detail page of a capture in no batch."""
    reason = f'<p class="reason" id="reason">{esc(entry.reason)}</p>' if entry.reason and entry.run is None else ""
    problems = "".join(f'<p class="problems">{esc(p)}</p>' for p in entry.problems)
    items = [("state", badge(entry.state)), (WHEN.get(entry.state, "time"), esc(fmt_time(entry.at))),
             ("shape", esc(shape(entry))), ("object", esc(entry.object_name or "–")),
             ("landing folder", f"<code>{esc(entry.source)}</code>" if entry.source else "–")]
    if "size_bytes" in entry.info:
        items.append(("size on disk", esc(f"{entry.info['size_bytes'] / 1e6:.1f} MB")))
    info = "".join(f"<tr><th>{esc(k)}</th><td>{v}</td></tr>" for k, v in items)
    body = (f'<div class="muted"><a href="/">batches and captures</a> / {esc(entry.capture_id)}</div>'
            f"<h1>{esc(entry.capture_id)} {badge(entry.state)}</h1>{reason}{problems}"
            f'<table id="capture-info">{info}</table><p id="next">{next_step(entry)}</p>')
    if entry.run is not None and entry.view is not None:
        body += f"<h2>Newest run {esc(entry.run.run_id)}</h2>" + sequence_body(entry.view, entry.run, links)
    refresh = entry.state == "running"  # its stages and HOPG steps move: reload as a batch page does
    script = f"<script>setTimeout(() => location.reload(), {render.REFRESH_S * 1000:.0f});</script>" if refresh else ""
    return page(f"{entry.capture_id} — hostpg", body, script, refresh=refresh)


def captures_json(entry: CaptureEntry, links: Links) -> dict:
    """One capture in no batch as JSON (``/api/captures``)."""
    return {"capture_id": entry.capture_id, "state": entry.state, "at": entry.at, "reason": entry.reason,
            "source": entry.source, "object_name": entry.object_name, "problems": entry.problems,
            **{k: v for k, v in entry.info.items()}, "run_id": entry.run.run_id if entry.run else None,
            "detail_url": links.loose(entry.capture_id)}


__all__ = ["captures_section", "render_loose_capture", "captures_json"]
