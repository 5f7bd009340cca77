"""HTML for the dashboard's pages and the static report: plain strings, every value escaped.

No template engine and no external asset: the CSS and the few lines of JavaScript are inline, so
the pages work offline and the report is one file. ``Links`` decides where a page points: the
live server links files under ``/files/`` and captures to their detail pages; the report embeds
images as data: URIs and links captures to sections of itself.
"""

from __future__ import annotations

import base64
import hashlib
import html
import json
import math
import os
from dataclasses import asdict
from datetime import datetime, timezone
from pathlib import Path
from typing import Any
from urllib.parse import quote

from flows.dashboard.data import SEQUENCE_STATES, STAGES, THUMBNAILS, VIEWER_KEY, BatchView, Sequence, parse_time
from tasks.hopg_progress import describe

REFRESH_S = 5
IMAGE_TYPES = {".png": "image/png", ".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".gif": "image/gif",
               ".webp": "image/webp"}
MAX_EMBED_BYTES = 2 * 2**20  # larger images are left out of a report (named instead)


def esc(value: Any) -> str:
    """Text or attribute value, HTML-escaped (reasons and messages may hold < > & and quotes)."""
    return html.escape("" if value is None else str(value), quote=True)


class Links:
    """Where pages point. ``static``: a self-contained report (data: URIs, in-page anchors)."""

    def __init__(self, home: Path, static: bool = False) -> None:
        self.home = Path(os.path.abspath(home))
        self.static = static

    def file(self, path: Path) -> str | None:
        """URL of a file under the data root (None: outside it, or too big to embed)."""
        path = Path(path)
        if self.static:
            mime = IMAGE_TYPES.get(path.suffix.lower())
            try:
                if mime is None or path.stat().st_size > MAX_EMBED_BYTES:
                    return None
                return f"data:{mime};base64," + base64.b64encode(path.read_bytes()).decode("ascii")
            except OSError:
                return None
        try:  # not resolved: a symlinked assets folder still lies under the data root's name
            rel = Path(os.path.abspath(path)).relative_to(self.home)
        except ValueError:
            return None
        return "/files/" + quote(rel.as_posix())

    def batch(self, name: str) -> str:
        return "#top" if self.static else f"/batch/{quote(name)}"

    def capture(self, batch: str, capture_id: str) -> str:
        return f"#seq-{quote(capture_id)}" if self.static else f"/batch/{quote(batch)}/capture/{quote(capture_id)}"

    def api(self, batch: str) -> str:
        return f"/api/batch/{quote(batch)}"

    def loose(self, capture_id: str) -> str:
        """The detail page of a capture in no batch."""
        return f"/capture/{quote(capture_id)}"


# ---- formatting -----------------------------------------------------------------------------------
def fmt_num(value: float | None) -> str:
    if value is None or not math.isfinite(value):
        return "–"
    if value == int(value) and abs(value) < 1e6:
        return str(int(value))
    if abs(value) >= 100:
        return f"{value:.0f}"
    return f"{value:.1f}" if abs(value) >= 10 else f"{value:.3g}"


def fmt_seconds(value: float | None) -> str:
    if value is None or not math.isfinite(value):
        return "–"
    if value < 60:
        return f"{value:.1f} s"
    if value < 3600:
        return f"{int(value // 60)} min {int(value % 60):02d} s"
    return f"{int(value // 3600)} h {int(value % 3600 // 60):02d} min"


def fmt_time(text: str | None) -> str:
    moment = parse_time(text)
    if moment is None:
        return text or "–"
    if moment.tzinfo is not None:
        moment = moment.astimezone(timezone.utc)
    return moment.strftime("%Y-%m-%d %H:%M:%S") + (" UTC" if moment.tzinfo is not None else "")


def fmt_rate(succeeded: int, finished: int) -> str:
    if not finished:
        return "– (none finished)"
    return f"{succeeded}/{finished} ({100 * succeeded / finished:.1f} %)"


def link_or_id(url: str | None, ident: str | None, label: str) -> str:
    """A link where a UI exists for the id, else the id as text (or nothing)."""
    if url:
        return f'<a href="{esc(url)}" target="_blank" rel="noopener">{esc(label)}</a>'
    return f'<code title="{esc(label)}">{esc(ident)}</code>' if ident else '<span class="muted">–</span>'


def prefect_link(view: BatchView, seq: Sequence) -> str:
    """A sequence runs inside its batch's flow run (its stages are that run's task runs)."""
    return link_or_id(seq.prefect_url, None if seq.state == "queued" else view.prefect_flow_run_id, "flow run")


def badge(state: str) -> str:
    return f'<span class="badge {esc(state)}">{esc(state)}</span>'


# ---- the page frame -------------------------------------------------------------------------------
CSS = """
:root{--ok:#1a7f37;--bad:#cf222e;--run:#0969da;--q:#6e7781;--bg:#f6f8fa;--line:#d0d7de}
*{box-sizing:border-box}body{font:14px/1.4 system-ui,sans-serif;margin:0;background:var(--bg);color:#1f2328}
header.top{background:#24292f;color:#fff;padding:10px 20px}header.top a{color:#fff;text-decoration:none}
main{padding:16px 20px;max-width:1600px}h1{font-size:22px;margin:8px 0}h2{font-size:17px;margin:18px 0 8px}
a{color:var(--run)}.muted{color:#6e7781}code{font-size:12px;background:#eaeef2;padding:1px 4px;border-radius:4px}
table{border-collapse:collapse;background:#fff}td,th{border:1px solid var(--line);padding:4px 8px;text-align:left;vertical-align:top}
th{background:#eaeef2}td.num{text-align:right;font-variant-numeric:tabular-nums}
.badge{display:inline-block;padding:1px 8px;border-radius:10px;font-size:12px;color:#fff;background:var(--q)}
.badge.succeeded,.badge.passed,.badge.finished{background:var(--ok)}.badge.failed{background:var(--bad)}
.badge.running{background:var(--run)}.badge.skipped{background:#8c959f}
.summary{display:flex;flex-wrap:wrap;gap:10px;margin:8px 0}.card{background:#fff;border:1px solid var(--line);border-radius:6px;padding:8px 12px}
.card b{display:block;font-size:20px}.bar{height:8px;background:#eaeef2;border-radius:4px;overflow:hidden;width:100%;min-width:120px}
.bar span{display:block;height:100%;background:var(--run)}
.filters{margin:10px 0;display:flex;gap:14px;align-items:center;flex-wrap:wrap}
.grid{display:grid;grid-template-columns:repeat(auto-fill,minmax(330px,1fr));gap:10px}
.tile{background:#fff;border:1px solid var(--line);border-left:5px solid var(--q);border-radius:6px;padding:8px 10px;cursor:pointer}
.tile.succeeded{border-left-color:var(--ok)}.tile.failed{border-left-color:var(--bad)}.tile.running{border-left-color:var(--run)}
.tile:hover{box-shadow:0 1px 6px rgba(0,0,0,.15)}.tile[hidden]{display:none}
.tile .head{display:flex;justify-content:space-between;align-items:center;gap:6px}.tile .cid{font-weight:600}
.stages{display:flex;gap:2px;margin:6px 0}.stages span{flex:1;height:6px;border-radius:2px;background:#eaeef2}
.stages .succeeded{background:var(--ok)}.stages .failed{background:var(--bad)}.stages .running{background:var(--run)}.stages .skipped{background:#8c959f}
.thumbs{display:flex;gap:4px;min-height:96px}.thumbs figure{margin:0;flex:1;text-align:center}
.thumbs img,.thumbs .none{width:100%;height:96px;object-fit:contain;background:#eaeef2;border-radius:3px;display:block}
.thumbs .none{display:flex;align-items:center;justify-content:center;color:#8c959f;font-size:11px}
.thumbs figcaption{font-size:11px;color:#6e7781}
.reason{color:var(--bad);background:#ffebe9;border-radius:4px;padding:4px 6px;margin:6px 0;word-break:break-word}
.problems{color:#9a6700;font-size:12px;margin:4px 0}
dl.metrics{display:grid;grid-template-columns:auto auto auto auto;gap:1px 8px;margin:6px 0;font-size:12px}
dl.metrics dt{color:#6e7781}dl.metrics dd{margin:0;font-variant-numeric:tabular-nums}
.links{font-size:12px;color:#6e7781}.big img{max-width:320px;max-height:320px;background:#eaeef2}
.big{display:flex;gap:10px;flex-wrap:wrap}.big figure{margin:0}.big figure img{width:240px;height:auto}
tr.failed td{background:#ffebe9}svg text{font-size:11px;fill:#57606a}
.progress{font-size:12px;margin:4px 0;color:var(--run)}.badge.refused{background:var(--bad)}
#captures td:first-child,#captures td.when{white-space:nowrap}
details.seq{background:#fff;border:1px solid var(--line);border-radius:6px;padding:6px 10px;margin:6px 0}
"""


def page(title: str, body: str, script: str = "", refresh: bool = False, static: bool = False) -> str:
    """A whole document; ``static`` (the report) links nowhere outside itself."""
    noscript = f'<noscript><meta http-equiv="refresh" content="{REFRESH_S}"></noscript>' if refresh else ""
    brand = "hostpg report" if static else '<a href="/">hostpg dashboard</a>'
    return (f'<!doctype html><html lang="en"><head><meta charset="utf-8">'
            f'<meta name="viewport" content="width=device-width,initial-scale=1">{noscript}'
            f"<title>{esc(title)}</title><style>{CSS}</style></head><body id=\"top\">"
            f'<header class="top">{brand}</header><main>{body}</main>{script}</body></html>')


def json_script(element_id: str, value: Any) -> str:
    """Data for the page's script; '<' escaped so no string in it can close the script element."""
    text = json.dumps(value).replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026")
    return f'<script type="application/json" id="{esc(element_id)}">{text}</script>'


# ---- the batch list -------------------------------------------------------------------------------
def render_index(records: list[dict[str, Any]], links: Links, captures: str = "", captures_move: bool = False) -> str:
    """Every batch, newest first, with its counts (from the records alone: cheap), then ``captures``
    (the section of captures in no batch); ``captures_move``: one of them is running."""
    refresh = any(r.get("state") == "running" for r in records) or captures_move
    script = f"<script>setTimeout(() => location.reload(), {REFRESH_S * 1000:.0f});</script>" if refresh else ""
    return page("hostpg batches", batches_table(records, links) + captures, script, refresh=refresh)


def batches_table(records: list[dict[str, Any]], links: Links) -> str:
    if not records:
        return ('<h1>Batches</h1><p class="muted">No batch yet. Start one with '
                '<code>hostpg batch pending</code>; its record appears here.</p>')
    rows = []
    for rec in records:
        total = len(rec.get("captures") or [])
        done = rec.get("finished") or {}
        ok = sum(bool(d.get("success")) for d in done.values())
        running = len(set(rec.get("started") or {}) - set(done))
        pct = 100 * len(done) / total if total else 0
        rows.append(
            f'<tr><td><a href="{esc(links.batch(rec.get("name", "")))}">{esc(rec.get("name"))}</a></td>'
            f'<td>{badge(rec.get("state", "?"))}</td><td>{esc(fmt_time(rec.get("created_at")))}</td>'
            f'<td>{esc(fmt_time(rec.get("updated_at")))}</td><td class="num">{total}</td><td class="num">{running}</td>'
            f'<td class="num">{len(done)}</td><td class="num">{len(done) - ok}</td><td>{fmt_rate(ok, len(done))}</td>'
            f'<td><div class="bar" title="{pct:.0f} % finished"><span style="width:{pct:.1f}%"></span></div></td></tr>')
    return ("<h1>Batches</h1><table><tr><th>batch</th><th>state</th><th>created</th><th>updated</th>"
            "<th>sequences</th><th>running</th><th>finished</th><th>failed</th><th>success rate</th>"
            "<th>progress</th></tr>" + "".join(rows) + "</table>")


# ---- the batch page -------------------------------------------------------------------------------
def timeline_svg(view: BatchView, width: int = 640, height: int = 170) -> str:
    """Progress (finished / total) and success rate over time, from the record's timeline."""
    points = [(parse_time(p.get("at")), p.get("finished", 0), p.get("success_rate")) for p in view.timeline]
    points = [(t, n, r) for t, n, r in points if t is not None and r is not None]
    if not points:
        return '<p class="muted">No sequence has finished yet: the chart starts with the first.</p>'
    t0 = parse_time(view.created_at) or points[0][0]
    if t0.tzinfo is None and points[0][0].tzinfo is not None:
        t0 = t0.replace(tzinfo=points[0][0].tzinfo)
    t0 = min(t0, points[0][0])
    span = max((points[-1][0] - t0).total_seconds(), 1.0)
    left, right, top, bottom = 44, 12, 10, 34
    total = max(len(view.sequences), 1)

    def xy(t: datetime, v: float) -> str:
        x = left + (t - t0).total_seconds() / span * (width - left - right)
        return f"{x:.1f},{top + (1 - v) * (height - top - bottom):.1f}"

    progress = [xy(t0, 0.0)] + [xy(t, n / total) for t, n, _ in points]
    success = [xy(t, r) for t, _, r in points]
    def gridline(v: float) -> str:
        y = top + (1 - v) * (height - top - bottom)
        return (f'<line x1="{left}" x2="{width - right}" y1="{y:.1f}" y2="{y:.1f}" stroke="#d0d7de"/>'
                f'<text x="{left - 6}" y="{y + 4:.1f}" text-anchor="end">{int(v * 100)} %</text>')

    grid = "".join(gridline(v) for v in (0.0, 0.5, 1.0))
    dots = "".join(
        f'<circle cx="{xy(t, r).split(",")[0]}" cy="{xy(t, r).split(",")[1]}" r="2.5" fill="#1a7f37">'
        f"<title>{esc(fmt_time(t.isoformat()))}: {n} finished, success rate {100 * r:.1f} %</title></circle>"
        for t, n, r in points)
    return (f'<svg class="chart" viewBox="0 0 {width} {height}" width="{width}" height="{height}" role="img" '
            f'aria-label="progress and success rate over time">{grid}'
            f'<polyline fill="none" stroke="#0969da" stroke-width="2" points="{" ".join(progress)}"/>'
            f'<polyline fill="none" stroke="#1a7f37" stroke-width="2" points="{" ".join(success)}"/>{dots}'
            f'<text x="{left}" y="{height - 18}">{esc(fmt_time(t0.isoformat()))}</text>'
            f'<text x="{width - right}" y="{height - 18}" text-anchor="end">+{esc(fmt_seconds(span))}</text>'
            f'<text x="{left}" y="{height - 3}" fill="#0969da">— progress (finished / {total})</text>'
            f'<text x="{left + 220}" y="{height - 3}" fill="#1a7f37">— success rate (succeeded / finished)</text>'
            "</svg>")


def stage_strip(seq: Sequence) -> str:
    cells = [f'<span class="{esc(seq.stage_states.get(s, "pending"))}" '
             f'title="{esc(s)}: {esc(seq.stage_states.get(s, "pending"))}"></span>' for s in STAGES]
    return f'<div class="stages">{"".join(cells)}</div>'


def thumbs(seq: Sequence, links: Links, wait_text: str) -> str:
    figures = []
    names = list(THUMBNAILS) + [k for k in seq.thumbnails if k not in THUMBNAILS]
    for key in names:
        label = THUMBNAILS.get(key, key)
        url = links.file(seq.thumbnails[key]) if key in seq.thumbnails else None
        inner = (f'<img src="{esc(url)}" alt="{esc(label)} of {esc(seq.capture_id)}" loading="lazy">' if url
                 else f'<div class="none">{esc(wait_text)}</div>')
        figures.append(f"<figure>{inner}<figcaption>{esc(label)}</figcaption></figure>")
    return f'<div class="thumbs">{"".join(figures)}</div>'


def stage_text(seq: Sequence) -> str:
    """Where the sequence is, in words (HTML)."""
    if seq.state == "succeeded":
        return "all stages done"
    if seq.state == "failed":
        return f"failed at <b>{esc(seq.stage)}</b>" if seq.stage else "failed before any stage"
    if seq.state == "running":
        return f"stage <b>{esc(seq.stage)}</b>" if seq.stage else "starting"
    return "waiting for its turn"


def hopg_progress(seq: Sequence) -> str:
    """The running HOPG job's step count, loss and time left (its live record), with a bar."""
    p = seq.progress
    if p is None or seq.state != "running":
        return ""
    pct = 100 * min(p.step / p.total, 1.0) if p.total else 0
    return (f'<div class="progress" id="progress-{esc(seq.capture_id)}">HOPG step <b>{p.step}/{p.total}</b> · '
            f'{esc(describe(p))}<div class="bar"><span style="width:{pct:.1f}%"></span></div></div>')


def tile(view: BatchView, seq: Sequence, links: Links, hidden: bool) -> str:
    wait = {"queued": "queued", "running": "not yet"}.get(seq.state, "none")
    stage = stage_text(seq)
    metrics = "".join(f"<dt>{esc(label)}</dt><dd>{esc(fmt_num(value))}{esc(unit)}</dd>"
                      for label, value, unit in seq.key_metrics())
    reason = f'<p class="reason">{esc(seq.failure_reason)}</p>' if seq.failure_reason else ""
    problems = "".join(f'<p class="problems">{esc(p)}</p>' for p in seq.problems)
    href = links.capture(view.name, seq.capture_id)
    return (f'<article class="tile {esc(seq.state)}" id="tile-{esc(seq.capture_id)}" data-state="{esc(seq.state)}" '
            f'data-object="{esc(seq.object_name or "unknown")}" data-href="{esc(href)}"{" hidden" if hidden else ""}>'
            f'<div class="head"><a class="cid" href="{esc(href)}">{esc(seq.capture_id)}</a>{badge(seq.state)}</div>'
            f'<div class="muted">{esc(seq.object_name or "unknown object")} · {stage}</div>{stage_strip(seq)}'
            f"{hopg_progress(seq)}{thumbs(seq, links, wait)}{reason}{problems}"
            + (f'<dl class="metrics">{metrics}</dl>' if metrics else "")
            + f'<div class="links">Prefect {prefect_link(view, seq)}'
            f' · MLflow {link_or_id(seq.mlflow_url, seq.mlflow_run_id, "run")}</div></article>')


def matches(seq: Sequence, state: str | None, obj: str | None) -> bool:
    return (not state or seq.state == state) and (not obj or (seq.object_name or "unknown") == obj)


def batch_header(view: BatchView) -> str:
    total = len(view.sequences)
    counts = "".join(f'<div class="card">{esc(s)}<b id="count-{s}">{view.count(s)}</b></div>' for s in SEQUENCE_STATES)
    pct = 100 * view.finished / total if total else 0
    params = " · ".join(f"{esc(k)}={esc(v)}" for k, v in sorted(view.params.items()) if v not in (None, "", {}, []))
    return (f'<h1>Batch {esc(view.name)} {badge(view.state)}</h1>'
            f'<div class="muted">created {esc(fmt_time(view.created_at))} · updated {esc(fmt_time(view.updated_at))} · '
            f'Prefect flow run {link_or_id(view.prefect_url, view.prefect_flow_run_id, "flow run")} · '
            f'MLflow {link_or_id(view.mlflow_url, view.mlflow_run_id, "batch run")}</div>'
            + (f'<div class="muted">parameters: {params}</div>' if params else "") +
            f'<div class="summary"><div class="card">sequences<b>{total}</b></div>{counts}'
            f'<div class="card">success rate<b id="success-rate">'
            f'{esc(fmt_rate(view.count("succeeded"), view.finished))}</b></div>'
            f'<div class="card">progress<b>{view.finished}/{total} finished</b>'
            f'<div class="bar"><span style="width:{pct:.1f}%"></span></div></div></div>'
            f"<h2>Progress over time</h2>{timeline_svg(view)}")


FILTER_JS = """
<script>(function(){
const cfg=JSON.parse(document.getElementById('cfg').textContent);
const form=document.getElementById('filters'),tiles=[...document.querySelectorAll('.tile')];
function apply(){const st=form.state.value,ob=form.object.value;let n=0;
 for(const t of tiles){const ok=(!st||t.dataset.state===st)&&(!ob||t.dataset.object===ob);t.hidden=!ok;n+=ok;}
 document.getElementById('shown').textContent=n+' of '+tiles.length+' shown';
 if(!cfg.static){const q=new URLSearchParams();if(st)q.set('state',st);if(ob)q.set('object',ob);
  history.replaceState(null,'',q.toString()?'?'+q:location.pathname);}}
form.addEventListener('change',apply);form.addEventListener('submit',e=>{e.preventDefault();apply();});
function openDetails(href){if(!href.startsWith('#'))return;
 const d=document.getElementById(decodeURIComponent(href.slice(1)));if(d)d.open=true;}
for(const t of tiles)t.addEventListener('click',e=>{if(e.target.closest('a'))return;
 openDetails(t.dataset.href);location.href=t.dataset.href;});
for(const a of document.querySelectorAll('a.cid'))a.addEventListener('click',()=>openDetails(a.getAttribute('href')));
if(cfg.refresh)setInterval(async()=>{try{const r=await fetch(cfg.api,{cache:'no-store'});
 if((await r.json()).version!==cfg.version)location.reload();}catch(e){}},cfg.refresh_s*1000);
})();</script>"""

REFRESH_JS = """
<script>(function(){const cfg=JSON.parse(document.getElementById('cfg').textContent);
if(cfg.refresh)setInterval(async()=>{try{const r=await fetch(cfg.api,{cache:'no-store'});
 if((await r.json()).version!==cfg.version)location.reload();}catch(e){}},cfg.refresh_s*1000);})();</script>"""


def render_batch(view: BatchView, links: Links, state: str | None = None, obj: str | None = None,
                 details: str = "") -> str:
    """The batch page: header, chart, filters and one tile per sequence.

    ``state``/``obj`` pre-filter (the query string); ``details`` is appended (the report's
    per-sequence sections)."""
    state = state if state in SEQUENCE_STATES else None
    state_opts = "".join(f'<option value="{s}"{" selected" if s == state else ""}>{s} only</option>'
                         for s in SEQUENCE_STATES)
    object_opts = "".join(f'<option value="{esc(o)}"{" selected" if o == obj else ""}>{esc(o)}</option>'
                          for o in view.objects)
    tiles = [tile(view, s, links, hidden=not matches(s, state, obj)) for s in view.sequences]
    shown = sum(matches(s, state, obj) for s in view.sequences)
    filters = (f'<form class="filters" id="filters" method="get"><label>state <select name="state">'
               f'<option value="">all</option>{state_opts}</select></label>'
               f'<label>object <select name="object"><option value="">all</option>{object_opts}</select></label>'
               f'<noscript><button>apply</button></noscript>'
               f'<span class="muted" id="shown">{shown} of {len(tiles)} shown</span></form>')
    refresh = view.state == "running" and not links.static
    cfg = {"static": links.static, "refresh": refresh, "refresh_s": REFRESH_S, "api": links.api(view.name),
           "version": batch_version(view)}
    body = (batch_header(view) + "<h2>Sequences</h2>" + filters
            + f'<div class="grid" id="tiles">{"".join(tiles)}</div>' + details)
    return page(f"hostpg batch {view.name}", body, json_script("cfg", cfg) + FILTER_JS, refresh=refresh,
                static=links.static)


# ---- one sequence ---------------------------------------------------------------------------------
def stage_table(seq: Sequence) -> str:
    stages = list(STAGES) + [s for s in seq.stage_states if s not in STAGES]
    rows = "".join(
        f'<tr class="{esc(seq.stage_states.get(s, ""))}"><td>{esc(s)}</td>'
        f'<td>{badge(seq.stage_states.get(s, "pending"))}</td>'
        f'<td class="num">{esc(fmt_seconds(seq.stage_timings.get(s)))}</td>'
        f'<td>{esc(seq.stage_errors.get(s, ""))}</td></tr>' for s in stages)
    total = sum(v for k, v in seq.stage_timings.items() if k in STAGES)
    return ('<table id="stages"><tr><th>stage</th><th>state</th><th>time</th><th>error</th></tr>' + rows
            + f'<tr><th>total</th><td></td><td class="num">{esc(fmt_seconds(total))}</td><td></td></tr></table>')


def checks_table(seq: Sequence) -> str:
    if not seq.checks:
        why = "not run yet" if seq.state in ("queued", "running") else "no quality/ group was committed"
        return f'<p class="muted" id="checks">No quality checks ({esc(why)}).</p>'
    rows = []
    for c in seq.checks:
        passed = bool(c.get("passed"))
        rows.append(
            f'<tr class="{"passed" if passed else "failed"}"><td>{esc(c.get("name"))}</td><td>{esc(c.get("kind"))}</td>'
            f'<td class="num">{esc(fmt_num(c.get("value")))}</td><td>{esc(c.get("comparison", ""))} '
            f'{esc(fmt_num(c.get("threshold")))}</td><td>{badge("passed" if passed else "failed")}</td>'
            f'<td>{esc(c.get("message"))}</td></tr>')
    return ('<table id="checks"><tr><th>check</th><th>kind</th><th>value</th><th>limit</th><th>result</th>'
            "<th>message</th></tr>" + "".join(rows) + "</table>")


def metrics_table(seq: Sequence) -> str:
    if not seq.metrics:
        return '<p class="muted">No metrics recorded yet.</p>'
    rows = "".join(f'<tr><td>{esc(k)}</td><td class="num">{esc(fmt_num(v))}</td></tr>'
                   for k, v in sorted(seq.metrics.items()))
    return f'<table id="metrics"><tr><th>metric</th><th>value</th></tr>{rows}</table>'


def info_table(view: BatchView, seq: Sequence) -> str:
    size = f'{seq.info["width"]}×{seq.info["height"]}' if "width" in seq.info and "height" in seq.info else None
    items = [("object", seq.object_name), ("run", seq.run_id), ("model version", seq.info.get("model_version")),
             ("views", seq.info.get("n_views")), ("frames", seq.info.get("n_frames")), ("image size", size),
             ("started", fmt_time(seq.started_at) if seq.started_at else None),
             ("finished", fmt_time(seq.finished_at) if seq.finished_at else None)]
    rows = "".join(f"<tr><th>{esc(k)}</th><td>{esc(v if v not in (None, '') else '–')}</td></tr>" for k, v in items)
    rows += (f'<tr><th>Prefect</th><td>{prefect_link(view, seq)}</td></tr>'
             f'<tr><th>MLflow</th><td>{link_or_id(seq.mlflow_url, seq.mlflow_run_id, "run")}</td></tr>')
    return f"<table>{rows}</table>"


def media_section(seq: Sequence, links: Links) -> str:
    labelled = ((THUMBNAILS.get(k, k), links.file(p)) for k, p in seq.thumbnails.items())
    figures = "".join(f'<figure><img src="{esc(url)}" alt="{esc(label)}"><figcaption>{esc(label)}</figcaption></figure>'
                      for label, url in labelled if url)
    out = f'<div class="big">{figures}</div>' if figures else '<p class="muted">No thumbnails yet.</p>'
    if seq.video is not None:
        url = links.file(seq.video)
        if url and not links.static:
            out += (f'<h2>Preview video</h2><video controls muted loop preload="metadata" width="640" src="{esc(url)}">'
                    f"</video><p><a href=\"{esc(url)}\" download>download preview.mp4</a> "
                    '<span class="muted">(H.264 4:4:4: browsers that cannot play it still download it; '
                    "VLC or ffplay play it)</span></p>")
        else:
            out += f'<p class="muted">Preview video: <code>{esc(seq.video)}</code></p>'
    return out


def viewer_section(seq: Sequence, links: Links) -> str:
    """The run's Rerun recording (``hostpg view``) for download, or the command that writes it."""
    path = seq.exports.get(VIEWER_KEY)
    url = links.file(path) if path is not None and path.is_file() and not links.static else None
    if url:
        return (f'<p id="viewer"><a href="{esc(url)}" download>download {esc(path.name)}</a> '
                '<span class="muted">(a Rerun recording: cameras, images, HOST masks and depth, object and '
                f"hands per frame; open it with <code>rerun {esc(path.name)}</code>, rerun-sdk 0.41)</span></p>")
    if not seq.run_id:
        return '<p class="muted" id="viewer">No run yet.</p>'
    return (f'<p class="muted" id="viewer">No recording yet: <code>hostpg view {esc(seq.capture_id)} --run '
            f"{esc(seq.run_id)}</code> writes one here.</p>")


def exports_list(seq: Sequence, links: Links) -> str:
    if not seq.exports:
        return '<p class="muted">No exported files yet.</p>'
    items = []
    for key, path in sorted(seq.exports.items()):
        url = None if links.static else (links.file(path) if path.is_file() else None)
        target = f'<a href="{esc(url)}">{esc(path.name)}</a>' if url else f"<code>{esc(path)}</code>"
        items.append(f"<li>{esc(key)}: {target}</li>")
    return f'<ul id="exports">{"".join(items)}</ul>'


def sequence_body(view: BatchView, seq: Sequence, links: Links, media: bool = True) -> str:
    reason = f'<p class="reason" id="reason">{esc(seq.failure_reason)}</p>' if seq.failure_reason else ""
    problems = "".join(f'<p class="problems">{esc(p)}</p>' for p in seq.problems)
    return (f'{reason}{problems}{hopg_progress(seq)}<div class="big"><div>{info_table(view, seq)}</div>'
            f"<div><h2>Stages</h2>{stage_table(seq)}</div></div>"
            + (f"<h2>Thumbnails</h2>{media_section(seq, links)}" if media else "")
            + f"<h2>Quality checks</h2>{checks_table(seq)}<h2>Metrics</h2>{metrics_table(seq)}"
            + (f"<h2>4D viewer</h2>{viewer_section(seq, links)}<h2>Exported files</h2>{exports_list(seq, links)}"
               if media else ""))


def render_capture(view: BatchView, seq: Sequence, links: Links) -> str:
    """The detail page of one sequence of a batch."""
    stage = f" · {stage_text(seq)}"
    body = (f'<div class="muted"><a href="/">batches</a> / <a href="{esc(links.batch(view.name))}">{esc(view.name)}</a>'
            f" / {esc(seq.capture_id)}</div><h1>{esc(seq.capture_id)} {badge(seq.state)}</h1>"
            f'<div class="muted">{esc(seq.object_name or "unknown object")}{stage} · sequence {seq.index + 1} of '
            f"{len(view.sequences)}</div>" + sequence_body(view, seq, links))
    refresh = view.state == "running" and seq.state in ("queued", "running")
    cfg = {"refresh": refresh, "refresh_s": REFRESH_S, "api": links.api(view.name), "version": batch_version(view)}
    return page(f"{seq.capture_id} — {view.name}", body, json_script("cfg", cfg) + REFRESH_JS, refresh=refresh)


def report_details(view: BatchView, links: Links) -> str:
    """The report's per-sequence sections (the live server's detail pages, without media)."""
    sections = "".join(
        f'<details class="seq" id="seq-{esc(s.capture_id)}"><summary><b>{esc(s.capture_id)}</b> {badge(s.state)} '
        f'<span class="muted">{esc(s.object_name or "unknown object")}</span></summary>'
        f"{sequence_body(view, s, links, media=False)}</details>" for s in view.sequences)
    return f"<h2>Sequence details</h2>{sections}"


# ---- JSON -----------------------------------------------------------------------------------------
def _clean(value: Any) -> Any:
    """JSON has no NaN or infinity."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    return value


def sequence_json(view: BatchView, seq: Sequence, links: Links) -> dict[str, Any]:
    return _clean({
        "capture_id": seq.capture_id, "index": seq.index, "state": seq.state, "stage": seq.stage,
        "object_name": seq.object_name, "run_id": seq.run_id, "failure_reason": seq.failure_reason,
        "stage_states": seq.stage_states, "stage_timings": seq.stage_timings, "metrics": seq.metrics,
        "key_metrics": {label: value for label, value, _ in seq.key_metrics()},
        "thumbnails": {k: links.file(p) for k, p in seq.thumbnails.items()},
        "video": links.file(seq.video) if seq.video else None, "problems": seq.problems,
        "mlflow_run_id": seq.mlflow_run_id, "mlflow_url": seq.mlflow_url, "prefect_url": seq.prefect_url,
        "started_at": seq.started_at, "finished_at": seq.finished_at,
        "progress": asdict(seq.progress) if seq.progress else None,
        "detail_url": links.capture(view.name, seq.capture_id)})


def batch_version(view: BatchView) -> str:
    """Changes whenever anything a page shows changes (the pages reload when it does)."""
    parts = [view.state, view.updated_at] + [
        (s.state, s.stage, sorted(s.stage_states.items()), s.failure_reason, sorted(s.thumbnails), len(s.metrics),
         s.progress.step if s.progress else None) for s in view.sequences]
    return hashlib.blake2b(json.dumps(parts, default=str).encode(), digest_size=8).hexdigest()


def batch_json(view: BatchView, links: Links) -> dict[str, Any]:
    """The batch as JSON (``/api/batch/<name>``): counts, timeline and every sequence."""
    return _clean({
        "name": view.name, "state": view.state, "created_at": view.created_at, "updated_at": view.updated_at,
        "total": len(view.sequences), "counts": {s: view.count(s) for s in SEQUENCE_STATES},
        "finished": view.finished, "success_rate": view.success_rate, "timeline": view.timeline,
        "params": view.params, "prefect_flow_run_id": view.prefect_flow_run_id, "prefect_url": view.prefect_url,
        "mlflow_run_id": view.mlflow_run_id, "mlflow_experiment_id": view.mlflow_experiment_id,
        "mlflow_url": view.mlflow_url, "version": batch_version(view),
        "sequences": [sequence_json(view, s, links) for s in view.sequences]})


def render_error(status: int, message: str) -> str:
    return page(f"{status}", f'<h1>{status}</h1><p>{esc(message)}</p><p><a href="/">all batches</a></p>')


__all__ = ["Links", "esc", "render_index", "render_batch", "render_capture", "report_details", "batch_json",
           "timeline_svg", "render_error"]
