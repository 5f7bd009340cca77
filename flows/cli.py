"""The ``hostpg`` command line. Heavy libraries are imported inside commands so ``--help`` is instant."""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

app = typer.Typer(
    name="hostpg", no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False,
    help="Template-free 4D hand-object capture: multi-view video in, 4D assets out.")


def _settings():
    from storage.settings import get_settings

    settings = get_settings()
    logging.basicConfig(level=settings.log_level, stream=sys.stderr,
                        format='{"t":"%(asctime)s","level":"%(levelname)s","logger":"%(name)s","msg":"%(message)s"}')
    return settings


def _fail(message: str, code: int = 1) -> None:
    typer.secho(f"error: {message}", fg=typer.colors.RED, err=True)
    raise typer.Exit(code)


@app.command()
def config(as_json: Annotated[bool, typer.Option("--json", help="Print as JSON.")] = False) -> None:
    """Print the effective settings (environment HOSTPG_*, hostpg.toml, defaults)."""
    described = _settings().describe()
    if as_json:
        typer.echo(json.dumps(described, indent=2))
        return
    from rich.console import Console
    from rich.table import Table

    table = Table("setting", "value", title="hostpg settings")
    for key, value in described.items():
        table.add_row(key, str(value))
    Console().print(table)


@app.command()
def ingest(
    path: Annotated[Path, typer.Argument(help="Landing folder: videos/<cam>.mp4 or frames/<cam>/*.png, plus calibration.")],
    capture_id: Annotated[Optional[str], typer.Option("--id", help="Capture id (default: the folder name).")] = None,
    trim: Annotated[bool, typer.Option(help="Cut all cameras to the shortest frame count.")] = False,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing capture with the same id.")] = False,
    fps: Annotated[Optional[float], typer.Option(help="Frame rate, if neither calibration nor videos say.")] = None,
) -> None:
    """Validate a landing folder and stream it into the capture store."""
    from storage.capture_store import CaptureStore
    from storage.manifest import Manifest
    from tasks.ingest import IngestError, ingest_capture

    settings = _settings()
    try:
        summary = ingest_capture(path, CaptureStore(settings.captures_dir), Manifest(settings.manifest_dir),
                                 capture_id=capture_id, trim=trim, overwrite=overwrite, fps=fps,
                                 progress=sys.stderr.isatty())
    except IngestError as exc:
        _fail(f"ingest refused: {exc}")
    typer.echo(f"ingested {summary.capture_id}: {summary.n_views} views x {summary.n_frames} frames "
               f"at {summary.width}x{summary.height}, {summary.fps:g} fps -> {summary.path}")


def print_capture_info(capture_id: str) -> None:
    from rich.console import Console
    from rich.table import Table

    from storage.capture_store import CaptureError, CaptureStore

    settings = _settings()
    try:
        capture = CaptureStore(settings.captures_dir).open(capture_id)
    except CaptureError as exc:
        _fail(str(exc))
    layout = capture.cameras.layout()
    size = capture.size_bytes()
    raw = capture.n_views * capture.n_frames * capture.height * capture.width * 3
    table = Table(show_header=False, title=f"capture {capture_id}")
    rows = [
        ("path", str(capture.path)),
        ("views", str(capture.n_views)),
        ("frames", f"{capture.n_frames} ({capture.n_frames / capture.fps:.2f} s at {capture.fps:g} fps)"),
        ("resolution", f"{capture.width}x{capture.height}"),
        ("cameras", ", ".join(capture.cameras.names)),
        ("layout", _describe_layout(layout)),
        ("size on disk", f"{size / 1e6:.1f} MB ({size / raw:.0%} of raw)"),
        ("content hash", capture.content_hash),
        ("source", f"{capture.attrs.get('source', '')} ({capture.attrs.get('calibration_format', '?')})"),
        ("ground truth", "yes" if capture.has_ground_truth else "no"),
    ]
    for note in capture.attrs.get("ingest_notes", []):
        rows.append(("note", note))
    for key, value in rows:
        table.add_row(key, value)
    Console().print(table)


def _describe_layout(layout: dict) -> str:
    if "coverage_deg" not in layout:
        return layout["kind"]
    return (f"{layout['kind']}, largest gap between cameras {layout['max_gap_deg']:.0f} deg, radius "
            f"{layout['ring_radius_m']:.3f} m (spread {layout['ring_radius_spread_m'] * 100:.1f} cm), "
            f"height spread {layout['height_spread_m']:.3f} m, cameras aim within "
            f"{layout['max_aim_error_deg']:.1f} deg of a common focus")


@app.command()
def info(capture_id: Annotated[str, typer.Argument(help="Capture id (see `hostpg ls`).")]) -> None:
    """Views, frames, resolution, fps, camera layout and size of one capture."""
    print_capture_info(capture_id)


@app.command("ls")
def list_manifest(
    failed: Annotated[bool, typer.Option("--failed", help="Only rows that failed.")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print rows as JSON lines.")] = False,
) -> None:
    """Print the manifest: one row per capture and processing run."""
    from storage.manifest import Manifest

    rows = Manifest(_settings().manifest_dir).rows()
    if failed:
        rows = [r for r in rows if r["success"] is False]
    if as_json:
        for row in rows:
            typer.echo(json.dumps(row, default=str))
        return
    from rich.console import Console
    from rich.table import Table

    table = Table("capture", "run", "views", "frames", "size", "stages", "ok", "reason", "updated",
                  title=f"manifest ({len(rows)} rows)")
    for r in rows:
        res = f"{r['width']}x{r['height']}" if r["width"] else ""
        stages = " ".join(f"{k}:{v}" for k, v in r["stage_states"].items())
        ok = {True: "[green]yes[/]", False: "[red]no[/]", None: ""}[r["success"]]
        table.add_row(r["capture_id"], r["run_id"] or "-", str(r["n_views"] or ""),
                      str(r["n_frames"] or ""), res, stages, ok, r["failure_reason"] or "",
                      r["updated_at"].strftime("%Y-%m-%d %H:%M:%S") if r["updated_at"] else "")
    Console(width=200).print(table)


@app.command()
def compact() -> None:
    """Fold the manifest's update fragments into one file (safe while others write)."""
    from storage.manifest import Manifest

    merged = Manifest(_settings().manifest_dir).compact()
    typer.echo(f"compacted {merged} fragments")


@app.command()
def demo(
    views: Annotated[int, typer.Option(help="Cameras on the ring.")] = 8,
    frames: Annotated[int, typer.Option(help="Frames to render.")] = 30,
    size: Annotated[int, typer.Option(help="Image width and height in pixels.")] = 128,
) -> None:
    """Render a small multi-camera landing folder, ingest it and print its summary."""
    import shutil

    from storage.capture_store import CaptureStore
    from storage.manifest import Manifest
    from tasks.ingest import ingest_capture
    from tasks.landing import write_landing
    from tasks.synth.rig import ring_rig
    from tasks.synth.toy_scene import render_box_frames

    settings = _settings()
    landing = settings.landing_dir / "demo"
    shutil.rmtree(landing, ignore_errors=True)
    rig = ring_rig(views, size=(size, size))
    typer.echo(f"writing landing folder {landing} ({views} cameras x {frames} frames, mp4)")
    write_landing(landing, rig, render_box_frames(rig, frames), fps=30.0, media="video")
    summary = ingest_capture(landing, CaptureStore(settings.captures_dir), Manifest(settings.manifest_dir),
                             capture_id="demo", overwrite=True, progress=sys.stderr.isatty())
    typer.echo(f"ingested {summary.capture_id} -> {summary.path}")
    print_capture_info("demo")
    typer.echo("next: `hostpg ls` lists the manifest; `hostpg info demo` prints this summary again")


if __name__ == "__main__":
    app()
