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
    from flows.runtime import configure
    from storage.settings import get_settings

    settings = configure(get_settings())  # before any flow module imports prefect
    logging.basicConfig(level=settings.log_level, stream=sys.stderr,
                        format='{"t":"%(asctime)s","level":"%(levelname)s","logger":"%(name)s","msg":"%(message)s"}')
    return settings


def _job_bars():
    """Progress bars of the HOPG jobs a flow waits on, on a terminal (flows.job_progress)."""
    from contextlib import nullcontext

    from flows.job_progress import JobBars

    return JobBars() if sys.stderr.isatty() else nullcontext()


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
        ("source", capture.attrs.get("source", "") + (f" ({capture.attrs['calibration_format']})"
                                                      if "calibration_format" in capture.attrs else "")),
        ("ground truth", "yes" if capture.has_ground_truth else "no"),
    ]
    if "synthetic" in capture.attrs:
        cfg = capture.attrs["synthetic"]
        rows.append(("synthetic", f"{capture.attrs.get('object_name')} ({capture.attrs.get('object_texture')}"
                                  f"{', symmetric' if capture.attrs.get('object_symmetric') else ''}), "
                                  f"{cfg['hands']} hand(s), seed {cfg['seed']}, peak rotation "
                                  f"{cfg['max_rotation_speed_deg']:g} deg/s"))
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
def track(
    capture_id: Annotated[str, typer.Argument(help="Capture id (see `hostpg ls`).")],
    from_gt_noise: Annotated[bool, typer.Option("--from-gt-noise", help="Make window predictions from the capture's ground truth plus noise instead of reading HOST outputs.")] = False,
    rotation_noise: Annotated[float, typer.Option(help="GT noise: RMS rotation noise per window, deg.")] = 2.0,
    noise_per: Annotated[str, typer.Option(help="GT noise: rotation noise per 'window' or per 'prediction'.")] = "window",
    drift: Annotated[float, typer.Option(help="GT noise: rotation bias per frame of window offset, deg.")] = 0.1,
    translation_noise: Annotated[float, typer.Option(help="GT noise: translation std per axis, m.")] = 0.005,
    outliers: Annotated[float, typer.Option(help="GT noise: share of windows replaced by random rotations.")] = 0.1,
    depth_noise: Annotated[float, typer.Option(help="GT noise: depth std, m.")] = 0.002,
    depth_missing: Annotated[float, typer.Option(help="GT noise: share of object pixels without depth.")] = 0.05,
    seed: Annotated[int, typer.Option(help="GT noise: seed.")] = 0,
) -> None:
    """Object tracking: PGO over window predictions, frame-to-model ICP, canonical fusion, TSDF mesh."""
    from storage.asset_store import AssetStore
    from storage.capture_store import CaptureStore
    from tasks.gt_predictions import NoiseModel
    from tasks.track import track_capture
    from tasks.tracking_types import TrackingInputError

    settings = _settings()
    noise = None
    if from_gt_noise:
        if noise_per not in ("window", "prediction"):
            _fail(f"--noise-per must be 'window' or 'prediction', not {noise_per!r}")
        noise = NoiseModel(rotation_noise_deg=rotation_noise, rotation_noise_per=noise_per,
                           rotation_drift_deg_per_frame=drift, translation_noise_m=translation_noise,
                           outlier_fraction=outliers, depth_noise_m=depth_noise,
                           depth_missing_fraction=depth_missing, seed=seed)
    try:
        summary = track_capture(capture_id, AssetStore(settings.assets_dir), CaptureStore(settings.captures_dir),
                                from_gt_noise=noise, progress=sys.stderr.isatty())
    except TrackingInputError as exc:
        _fail(str(exc))
    from rich.console import Console
    from rich.table import Table

    table = Table(show_header=False, title=f"track {capture_id} -> run {summary['run_id']}")
    for key, value in summary.items():
        table.add_row(key, f"{value:.4g}" if isinstance(value, float) else str(value))
    Console().print(table)


@app.command()
def hopg(
    capture_id: Annotated[str, typer.Argument(help="Capture id (see `hostpg ls`).")],
    profile: Annotated[str, typer.Option(help="Schedule: cpu (minutes here) | paper (30k steps, for a GPU).")] = "cpu",
    from_gt_noise: Annotated[bool, typer.Option("--from-gt-noise", help="Start from the capture's ground truth perturbed (object 3 deg / 5 mm, hand joints 10 deg, hand 5 mm) instead of track/ + host/.")] = False,
    steps: Annotated[Optional[int], typer.Option(help="Override the profile's steps (its pose warm-up and coarse-to-fine phases keep their share).")] = None,
    appearance: Annotated[str, typer.Option(help="decomposed (HOPG) | baseline (3DGS SH colour).")] = "decomposed",
    no_collisions: Annotated[bool, typer.Option("--no-collisions", help="Skip the offline collision phases.")] = False,
    arap: Annotated[str, typer.Option(help="tet (HOPG Tet-ARAP) | surface (ablation: surface ARAP of the hand skin).")] = "tet",
    seed: Annotated[int, typer.Option(help="Seed of the fit (and of the GT noise).")] = 0,
    device: Annotated[Optional[str], typer.Option(help="cpu | cuda (default: settings).")] = None,
) -> None:
    """HOPG: fit object, hands and background as 2D Gaussians; writes hopg/ and export/ (resumes a killed run)."""
    from storage.asset_store import AssetStore
    from storage.capture_store import CaptureStore
    from tasks.hopg import run_hopg
    from tasks.hopg_inputs import GtNoise, HopgInputError
    from tasks.tracking_types import TrackingInputError

    settings = _settings()
    try:
        summary = run_hopg(capture_id, AssetStore(settings.assets_dir), CaptureStore(settings.captures_dir),
                           profile=profile, from_gt_noise=GtNoise(seed=seed) if from_gt_noise else None, seed=seed,
                           steps=steps, appearance=appearance, collisions=not no_collisions, arap=arap,
                           device=device or settings.torch_device, progress=sys.stderr.isatty())
    except (HopgInputError, TrackingInputError, ValueError) as exc:
        _fail(str(exc))
    from rich.console import Console
    from rich.table import Table

    table = Table(show_header=False, title=f"hopg {capture_id} -> run {summary['run_id']}")
    for key, value in summary.items():
        table.add_row(key, f"{value:.4g}" if isinstance(value, float) else str(value))
    Console().print(table)


def _print_capture_result(result: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    ok = "[green]succeeded[/]" if result["success"] else f"[red]failed[/]: {result['failure_reason']}"
    table = Table("stage", "state", "seconds", title=f"{result['capture_id']} run {result.get('run_id') or '-'}: {ok}")
    for stage, state in result.get("stage_states", {}).items():
        seconds = result.get("stage_timings", {}).get(stage)
        table.add_row(stage, state, f"{seconds:.1f}" if seconds is not None else "")
    Console(width=160).print(table)
    if result.get("asset_path"):
        typer.echo(f"assets: {result['asset_path']}\nfiles:  {result['files']}")


_PREDICTIONS_HELP = "host (run the HOST network) | gt-noise (synthetic captures: GT + tracking noise as HOST's outputs)."


@app.command()
def run(
    capture_id: Annotated[str, typer.Argument(help="Capture id (see `hostpg ls`).")],
    model: Annotated[str, typer.Option(help="champion (registry, else shipped) | shipped | a checkpoint path.")] = "champion",
    profile: Annotated[str, typer.Option(help="HOPG schedule: cpu | paper.")] = "cpu",
    predictions: Annotated[str, typer.Option(help=_PREDICTIONS_HELP)] = "host",
    hopg_steps: Annotated[Optional[int], typer.Option(help="Override the profile's HOPG steps (its phases keep their share).")] = None,
    seed: Annotated[int, typer.Option(help="Seed of HOPG.")] = 0,
) -> None:
    """Process one capture: HOST -> PGO -> ICP -> HOPG -> export -> quality (a Prefect flow; re-runs skip finished stages)."""
    _settings()
    from flows.process import pipeline_config, process_capture

    try:
        pipeline_config(profile, predictions, seed, hopg_steps)  # refuse bad options before starting Prefect
        with _job_bars():
            result = process_capture(capture_id, model=model, profile=profile, predictions=predictions, seed=seed,
                                     hopg_steps=hopg_steps)
    except ValueError as exc:
        _fail(str(exc))
    _print_capture_result(result)
    if not result["success"]:
        raise typer.Exit(2)


@app.command()
def batch(
    capture_ids: Annotated[list[str], typer.Argument(help="Capture ids, or 'pending' (every capture without a successful run).")],
    model: Annotated[str, typer.Option(help="champion | shipped | a checkpoint path.")] = "champion",
    profile: Annotated[str, typer.Option(help="HOPG schedule: cpu | paper.")] = "cpu",
    predictions: Annotated[str, typer.Option(help=_PREDICTIONS_HELP)] = "host",
    hopg_steps: Annotated[Optional[int], typer.Option(help="Override the profile's HOPG steps (its phases keep their share).")] = None,
    name: Annotated[Optional[str], typer.Option(help="Batch name (the MLflow parent run).")] = None,
) -> None:
    """Process many captures: HOST + tracking per capture, HOPG jobs in parallel on Ray; failures are recorded, never fatal."""
    _settings()
    from flows.process import pipeline_config, process_batch

    ids: list[str] | str = "pending" if capture_ids == ["pending"] else capture_ids
    try:
        pipeline_config(profile, predictions, 0, hopg_steps)  # refuse bad options before starting Prefect
        with _job_bars():
            summary = process_batch(ids, model=model, profile=profile, predictions=predictions, hopg_steps=hopg_steps,
                                    batch_name=name)
    except ValueError as exc:
        _fail(str(exc))
    from rich.console import Console
    from rich.table import Table

    table = Table("capture", "run", "result", "hopg s", title=f"{summary['batch']}: {summary['succeeded']}/"
                  f"{summary['captures']} succeeded in {summary['wall_seconds']:.0f} s")
    for r in summary["results"]:
        hopg_s = r.get("stage_timings", {}).get("hopg")
        table.add_row(r["capture_id"], r.get("run_id") or "-", "[green]ok[/]" if r["success"] else
                      f"[red]{r['failure_reason']}[/]", f"{hopg_s:.0f}" if hopg_s else "")
    Console(width=200).print(table)
    typer.echo(f"MLflow parent run {summary['mlflow_run_id']} (experiment hostpg-processing)")


@app.command()
def retrain(
    steps: Annotated[Optional[int], typer.Option(help="Fine-tuning steps (default: settings retrain.steps).")] = None,
    pseudo_fraction: Annotated[Optional[float], typer.Option(help="Share of chunks from pseudo-labelled captures (default: settings).")] = None,
    no_pseudo: Annotated[bool, typer.Option("--no-pseudo", help="Synthetic captures only (the ablation).")] = False,
    no_promote: Annotated[bool, typer.Option("--no-promote", help="Register the candidate, never move the champion alias.")] = False,
    seed: Annotated[int, typer.Option(help="Seed of the fine-tuning.")] = 0,
    name: Annotated[Optional[str], typer.Option(help="Run name (MLflow, and HOSTPG_HOME/retrain/<name>).")] = None,
) -> None:
    """Fine-tune the champion HOST on HOPG pseudo-labels + synthetic captures; promote it only if its held-out figures improve."""
    _settings()
    from flows.retrain import PRIMARY, retrain_host

    try:
        summary = retrain_host(steps=steps, pseudo_fraction=pseudo_fraction, use_pseudo=not no_pseudo,
                               promote=not no_promote, seed=seed, name=name)
    except ValueError as exc:
        _fail(str(exc))
    typer.echo(f"pseudo-labelled captures: {len(summary['pseudo_train'])} train, {len(summary['pseudo_val'])} validation"
               + (f"; left out: {summary['pseudo_skipped']}" if summary["pseudo_skipped"] else ""))
    typer.echo(f"{PRIMARY}: champion {summary['champion_metrics'][PRIMARY]:.4f} ({summary['champion']}), candidate "
               f"{summary['candidate_metrics'][PRIMARY]:.4f} (host version {summary['candidate_version']})")
    typer.echo(summary["decision"])  # figure by figure: the promotion rule's own words
    typer.echo(f"MLflow run {summary['mlflow_run_id']} (experiment host-retraining)")


@app.command()
def watch(
    directory: Annotated[Optional[Path], typer.Argument(help="Landing directory (default: HOSTPG_HOME/landing).")] = None,
    interval: Annotated[float, typer.Option(help="Seconds between scans.")] = 60.0,
    once: Annotated[bool, typer.Option("--once", help="Scan once and exit.")] = False,
    stable: Annotated[float, typer.Option(help="Seconds a folder without READY must stay unchanged.")] = 30.0,
    predictions: Annotated[str, typer.Option(help=_PREDICTIONS_HELP)] = "host",
) -> None:
    """Watch a landing directory: ingest each complete new folder once (READY marker or stable size), then process it."""
    import time

    settings = _settings()
    from flows.landing import watch_landing

    root = directory or settings.landing_dir
    if not root.is_dir():
        _fail(f"landing directory {root} does not exist")
    while True:
        report = watch_landing(str(root), stable_s=stable, predictions=predictions)
        for cid in report["ingested"]:
            outcome = report["processed"].get(cid)
            typer.echo(f"{cid}: ingested" + ("" if outcome is None else
                                              f", {'succeeded' if outcome['success'] else 'failed: ' + str(outcome['failure_reason'])}"))
        for folder, reason in report["failed"].items():
            typer.echo(f"{folder}: ingest failed: {reason}")
        if once:
            return
        time.sleep(interval)


@app.command()
def dashboard(
    host: Annotated[str, typer.Option(help="Interface to listen on (loopback by default; there is no login).")] = "127.0.0.1",
    port: Annotated[int, typer.Option(help="Port.")] = 8765,
) -> None:
    """Serve the read-only operators' dashboard: batches, sequences, stages, reasons, metrics, thumbnails."""
    from flows.dashboard import serve

    serve(_settings(), host, port)


@app.command()
def view(
    capture_id: Annotated[str, typer.Argument(help="Capture id (see `hostpg ls`).")],
    run_id: Annotated[Optional[str], typer.Option("--run", help="Run id (default: the newest run with hopg/, else the newest).")] = None,
    out: Annotated[Optional[Path], typer.Option("-o", "--out", help="Recording to write (default: the run's files folder, which the dashboard links).")] = None,
    open_viewer: Annotated[bool, typer.Option("--open/--no-open", help="Open Rerun's viewer on it where a display exists.")] = True,
    max_image_side: Annotated[int, typer.Option(help="Longest image side in the recording, pixels (intrinsics follow).")] = 640,
) -> None:
    """Write one run as a Rerun recording (.rrd) to scrub in 4D: cameras, images, HOST's masks and depth,
    the object's trajectory, mesh and Gaussians, both hands, the quality checks."""
    import os
    import subprocess

    from flows.dashboard.data import VIEWER_KEY
    from storage.asset_store import AssetStore
    from storage.capture_store import CaptureError, CaptureStore
    from tasks.quality import HOPG_STAGE
    from tasks.viewer import VIEW_FILE, write_recording

    settings = _settings()
    try:
        capture = CaptureStore(settings.captures_dir).open(capture_id)
    except CaptureError as exc:
        _fail(str(exc))
    assets = AssetStore(settings.assets_dir)
    runs = [r for _, r in assets.list_runs(capture_id)]
    if run_id is not None and run_id not in runs:
        _fail(f"no run {run_id!r} of capture {capture_id!r} (runs: {', '.join(runs) or 'none'})")
    if not runs:
        _fail(f"capture {capture_id!r} has no processing run yet: `hostpg run {capture_id}` makes one")
    if run_id is None:
        finished = [r for r in runs if assets.open_run(capture_id, r, mode="r").has_stage(HOPG_STAGE)]
        run_id = (finished or runs)[-1]
    run = assets.open_run(capture_id, run_id)
    path = out or run.path.with_suffix(".files") / VIEW_FILE
    summary = write_recording(capture, run, path, max_image_side=max_image_side)
    if out is None:  # where the dashboard's detail view finds it
        run.merge_attr("exports", {VIEWER_KEY: str(path.relative_to(run.path.parent))})
    typer.echo(f"recording of {capture_id} run {run_id}: {path} ({summary.frames} frames, "
               f"{len(summary.cameras)} cameras, {path.stat().st_size / 1e6:.1f} MB)")
    if summary.missing:
        typer.echo(f"left out (the run has none yet): {', '.join(summary.missing)}")
    if open_viewer and (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        subprocess.Popen([sys.executable, "-m", "rerun", str(path)], start_new_session=True,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        typer.echo("opened in Rerun's viewer")
    else:
        typer.echo(f"no display here: open it where there is one with `rerun {path}` (rerun-sdk 0.41)")


@app.command()
def report(
    batch: Annotated[str, typer.Argument(help="Batch name (see the dashboard's batch list).")],
    out: Annotated[Path, typer.Option("-o", "--out", help="HTML file to write.")] = Path("report.html"),
) -> None:
    """Write one batch's dashboard page as a single self-contained HTML file to share."""
    from flows.dashboard import NotFound, write_report

    try:
        typer.echo(write_report(_settings(), batch, out))
    except NotFound as exc:
        _fail(str(exc))


@app.command()
def train(
    preset: Annotated[str, typer.Option("--config", help="HOST preset (tiny | paper).")] = "tiny",
    seeds: Annotated[str, typer.Option(help="Training capture seeds, e.g. 1000-1039 (synthesised if missing).")] = "1000-1039",
    val_seeds: Annotated[str, typer.Option(help="Validation capture seeds (never trained on).")] = "9000-9001",
    prefix: Annotated[str, typer.Option(help="Training capture ids are <prefix>-s<seed>.")] = "synth-train",
    val_prefix: Annotated[str, typer.Option(help="Validation capture ids are <val-prefix>-s<seed>.")] = "synth-val",
    steps: Annotated[int, typer.Option(help="Optimiser steps.")] = 4000,
    lr: Annotated[float, typer.Option(help="Base learning rate (heads x5).")] = 1e-3,
    warmup: Annotated[int, typer.Option(help="Linear warm-up steps.")] = 200,
    geometry_warmup: Annotated[int, typer.Option(help="Steps with lambda_obj = lambda_hand = 0.")] = 300,
    batch_size: Annotated[int, typer.Option(help="Chunks per step.")] = 1,
    max_views: Annotated[int, typer.Option(help="Views per chunk are drawn from 4..max-views.")] = 6,
    seed: Annotated[int, typer.Option(help="Seed of initialisation and sampling.")] = 0,
    out: Annotated[Optional[Path], typer.Option(help="Run folder (default: HOSTPG_HOME/training/<preset>).")] = None,
    init: Annotated[Optional[Path], typer.Option(help="Start from this checkpoint (fine-tuning).")] = None,
    device: Annotated[Optional[str], typer.Option(help="cpu | cuda (default: settings).")] = None,
    synth_views: Annotated[int, typer.Option(help="Cameras of captures synthesised for training.")] = 21,
    synth_frames: Annotated[int, typer.Option(help="Frames of captures synthesised for training.")] = 30,
    synth_size: Annotated[int, typer.Option(help="Image side of captures synthesised for training.")] = 128,
) -> None:
    """Train HOST on synthetic captures; resumes from OUT/last.pt; writes OUT/model.pt; logs to MLflow."""
    from models.host.data import SamplerConfig
    from models.host.train import TrainConfig
    from storage.capture_store import CaptureStore
    from tasks.host_training import SynthSpec, parse_seeds, run_training, synthetic_captures

    settings = _settings()
    try:
        train_seeds, valid_seeds = parse_seeds(seeds), parse_seeds(val_seeds)
    except ValueError as exc:
        _fail(str(exc))
    overlap = sorted(set(train_seeds) & set(valid_seeds)) if prefix == val_prefix else []
    if overlap:
        _fail(f"validation seeds {overlap} are also training seeds")
    store = CaptureStore(settings.captures_dir)
    spec = SynthSpec(views=synth_views, frames=synth_frames, size=synth_size)
    train_ids = synthetic_captures(store, train_seeds, prefix, spec)
    val_ids = synthetic_captures(store, valid_seeds, val_prefix, spec)
    config = TrainConfig(preset=preset, steps=steps, lr=lr, warmup_steps=warmup, geometry_warmup_steps=geometry_warmup,
                         batch_size=batch_size, seed=seed, sampler=SamplerConfig(max_views=max_views))
    out = out or settings.home / "training" / preset
    result = run_training(config, train_ids, val_ids, out, settings=settings, device=device,
                          progress=sys.stderr.isatty(), init_checkpoint=init)
    last = result.history[-1] if result.history else {}
    typer.echo(f"trained {result.steps} steps in {result.wall_s / 60:.1f} min -> {out / 'model.pt'}; "
               f"last loss {last.get('total', float('nan')):.4f}, val {last.get('val_total', float('nan')):.4f}")


@app.command()
def infer(
    capture_id: Annotated[str, typer.Argument(help="Capture id (see `hostpg ls`).")],
    model: Annotated[Optional[Path], typer.Option(help="HOST checkpoint (default: the shipped tiny model).")] = None,
    window: Annotated[int, typer.Option(help="Frames per window.")] = 5,
    stride: Annotated[int, typer.Option(help="Frames between window starts.")] = 1,
    batch: Annotated[int, typer.Option(help="Windows per forward pass.")] = 2,
    device: Annotated[Optional[str], typer.Option(help="cpu | cuda (default: settings).")] = None,
    min_object_views: Annotated[int, typer.Option(help="Fail unless HOST finds the object in this many views "
                                                  "(0: write host/ whatever it finds).")] = 3,
) -> None:
    """HOST over the whole capture in sliding windows; writes host/ of a new asset run."""
    from storage.asset_store import AssetStore
    from storage.capture_store import CaptureStore
    from tasks.host_inference import InferenceConfig, InferenceError, infer_capture
    from tasks.tracking_types import TrackingInputError

    settings = _settings()
    try:
        summary = infer_capture(capture_id, AssetStore(settings.assets_dir), CaptureStore(settings.captures_dir),
                                model=model, config=InferenceConfig(window=window, stride=stride, batch_windows=batch,
                                                       min_object_views=min_object_views),
                                device=device or settings.torch_device, progress=sys.stderr.isatty())
    except (InferenceError, TrackingInputError) as exc:
        _fail(str(exc))
    typer.echo(f"host {capture_id}: {summary['windows']} windows of {summary['window']} frames over "
               f"{summary['n_frames']} frames x {summary['n_views']} views in {summary['seconds']:.1f} s "
               f"-> {summary['run_path']}/host")


@app.command("host-eval")
def host_eval(
    model: Annotated[Optional[Path], typer.Option(help="HOST checkpoint (default: the shipped tiny model).")] = None,
    seeds: Annotated[str, typer.Option(help="Held-out capture seeds (synthesised if missing).")] = "9003-9005",
    prefix: Annotated[str, typer.Option(help="Held-out capture ids are <prefix>-s<seed>.")] = "synth-val",
    train_seeds: Annotated[str, typer.Option(help="Training seeds, for the baselines' priors.")] = "1000-1039",
    train_prefix: Annotated[str, typer.Option(help="Training capture ids are <train-prefix>-s<seed>.")] = "synth-train",
    views: Annotated[int, typer.Option(help="Evenly spaced cameras to use (0 = all).")] = 0,
    out: Annotated[Optional[Path], typer.Option(help="Also write the results as JSON here.")] = None,
    device: Annotated[Optional[str], typer.Option(help="cpu | cuda (default: settings).")] = None,
) -> None:
    """Held-out HOST metrics (mask IoU, depth AbsRel, object pose, hand MPJPE) next to trivial baselines."""
    from models.host.data import evenly_spaced_views
    from storage.capture_store import CaptureStore
    from tasks.host_evaluation import evaluate_model, markdown_table
    from tasks.host_inference import InferenceError, resolve_model
    from tasks.host_training import parse_seeds, synthetic_captures

    settings = _settings()
    store = CaptureStore(settings.captures_dir)
    try:
        path = resolve_model(model)
        eval_ids = synthetic_captures(store, parse_seeds(seeds), prefix)
        train_ids = [f"{train_prefix}-s{s}" for s in parse_seeds(train_seeds)]
    except (InferenceError, ValueError) as exc:
        _fail(str(exc))
    missing = [c for c in train_ids if not store.exists(c)]
    if missing:
        _fail(f"training captures for the baselines are missing: {missing[:5]}{' ...' if len(missing) > 5 else ''}")
    n_views = store.open(eval_ids[0]).n_views
    view_ids = None if views in (0, n_views) else evenly_spaced_views(n_views, views)
    results, summary = evaluate_model(path, store, eval_ids, train_ids, views=view_ids,
                                      device=device or settings.torch_device)
    typer.echo(f"{path.name} on {', '.join(eval_ids)} ({views or n_views} views)\n")
    typer.echo(markdown_table(summary))
    if out is not None:
        out.write_text(json.dumps({"model": str(path), "captures": eval_ids, "views": views or n_views,
                                   "summary": summary,
                                   "per_capture": [{"capture": r.capture_id, **r.values} for r in results]}, indent=2))


@app.command()
def synth(
    capture_id: Annotated[Optional[str], typer.Option("--id", help="Capture id (default: synth-<object>-s<seed>).")] = None,
    views: Annotated[int, typer.Option(help="Cameras on the 360-degree ring.")] = 21,
    frames: Annotated[int, typer.Option(help="Frames at 30 fps.")] = 30,
    size: Annotated[int, typer.Option(help="Image width and height in pixels.")] = 128,
    seed: Annotated[int, typer.Option(help="Same seed, same capture, bit for bit.")] = 0,
    obj: Annotated[str, typer.Option("--object", help="box|cylinder|bottle|mug|torus|blob|tool|random, or a mesh file.")] = "random",
    texture: Annotated[Optional[str], typer.Option(help="checker|stripes|noise|plain (default: by seed).")] = None,
    texture_image: Annotated[Optional[Path], typer.Option(help="Image file mapped onto the object.")] = None,
    hands: Annotated[int, typer.Option(help="Hands grasping the object: 0, 1 or 2.")] = 2,
    noise: Annotated[float, typer.Option(help="Sensor noise, grey levels (sigma).")] = 1.0,
    distortion: Annotated[float, typer.Option(help="Radial lens distortion k1 (0 = pinhole).")] = 0.0,
    max_speed: Annotated[float, typer.Option(help="Peak object rotation speed, deg/s.")] = 150.0,
    mano_dir: Annotated[Optional[Path], typer.Option(help="Folder with MANO_RIGHT.pkl/MANO_LEFT.pkl (default: built-in hand).")] = None,
    landing: Annotated[Optional[Path], typer.Option(help="Also write a landing folder (videos + calibration.json).")] = None,
    preview: Annotated[Optional[Path], typer.Option(help="Write a contact sheet PNG (views x frames, with masks).")] = None,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing capture with the same id.")] = False,
) -> None:
    """Render a synthetic capture of hands and an object, with exact ground truth, into the store."""
    from storage.capture_store import CaptureError, CaptureStore
    from tasks.synth.capture import SynthConfig, write_synthetic_capture

    settings = _settings()
    config = SynthConfig(views=views, frames=frames, size=size, seed=seed, object=str(obj), texture=texture,
                         texture_image=str(texture_image) if texture_image else None, hands=hands,
                         noise_sigma=noise, distortion_k1=distortion, max_rotation_speed_deg=max_speed,
                         mano_dir=str(mano_dir) if mano_dir else None)
    name = capture_id or f"synth-{Path(str(obj)).stem}-s{seed}"
    try:
        capture = write_synthetic_capture(CaptureStore(settings.captures_dir), config, name, landing=landing,
                                          overwrite=overwrite, progress=sys.stderr.isatty())
    except (ValueError, CaptureError) as exc:
        _fail(str(exc))
    typer.echo(f"synthesized {name}: {capture.attrs['object_name']} ({capture.attrs['object_texture']}), "
               f"{hands} hand(s), {views} views x {frames} frames at {size}x{size} -> {capture.path}")
    if landing:
        typer.echo(f"landing folder: {landing} (ingest it with `hostpg ingest {landing}`)")
    if preview:
        from tasks.synth.preview import write_contact_sheet

        typer.echo(f"contact sheet: {write_contact_sheet(capture, preview)}")


def _print_journey_scores(settings, capture_id: str, run_id: str, truth, step: str = "") -> None:
    """HOST's figures and the assets' accuracy of a run on a truth-less capture, against ``truth``'s gt/."""
    from storage.asset_store import AssetStore
    from storage.capture_store import CaptureStore
    from tasks.host_evaluation import LABELS, score_host_outputs
    from tasks.journey import score_run
    from tasks.tracking_types import HOST_STAGE

    run = AssetStore(settings.assets_dir).open_run(capture_id, run_id, mode="r")
    capture = CaptureStore(settings.captures_dir).open(capture_id)
    typer.echo(f"{step}scores of run {run_id} against the ground truth of {truth.capture_id} (kept aside)")
    if run.has_stage(HOST_STAGE):
        for key, value in score_host_outputs(run.read_stage(HOST_STAGE), truth).values.items():
            typer.echo(f"    HOST {LABELS[key]:<40} {value:8.3f}")
    for key, value in score_run(run, capture, truth).items():
        typer.echo(f"    {key:<45} {value:8.3f}")


@app.command()
def score(
    capture_id: Annotated[str, typer.Argument(help="The ingested (truth-less) capture that was processed.")],
    truth: Annotated[str, typer.Option("--truth", help="The synthetic capture it was made from (`hostpg synth --landing`).")],
    run_id: Annotated[Optional[str], typer.Option("--run", help="Asset run (default: the capture's latest).")] = None,
) -> None:
    """Score a processed capture's assets against a synthetic copy's ground truth, kept aside (the journey)."""
    from storage.asset_store import AssetStore
    from storage.capture_store import CaptureError, CaptureStore
    from tasks.journey import JourneyScoreError

    settings = _settings()
    store = CaptureStore(settings.captures_dir)
    runs = [r for _, r in AssetStore(settings.assets_dir).list_runs(capture_id)]
    if not runs:
        _fail(f"capture {capture_id!r} has no asset runs (process it with `hostpg run {capture_id}`)")
    if run_id is not None and run_id not in runs:
        _fail(f"capture {capture_id!r} has no run {run_id!r}; runs: {', '.join(sorted(runs))}")
    try:
        _print_journey_scores(settings, capture_id, run_id or sorted(runs)[-1], store.open(truth))
    except (CaptureError, JourneyScoreError) as exc:
        _fail(str(exc))


@app.command()
def demo(
    views: Annotated[int, typer.Option(help="Cameras on the ring.")] = 21,
    frames: Annotated[int, typer.Option(help="Frames to render.")] = 12,
    size: Annotated[int, typer.Option(help="Image width and height in pixels.")] = 96,
    seed: Annotated[int, typer.Option(help="Scene seed.")] = 0,
    hands: Annotated[int, typer.Option(help="Hands holding the object: 0, 1 or 2.")] = 2,
    hopg_steps: Annotated[int, typer.Option(help="HOPG steps (the cpu profile has 300; fewer keep the demo short).")] = 60,
    predictions: Annotated[str, typer.Option(help="What the pipeline tracks from: host (default: the HOST model's own "
                                             "outputs, on the ingested capture) | gt-noise (GT + noise as HOST's "
                                             "outputs, on the synthetic copy).")] = "host",
) -> None:
    """Synthesize a 21-camera capture with ground truth as a landing folder, ingest it as a user
    would, run the whole pipeline on it (process_capture: it cannot see the truth), then score HOST
    and the assets against the synthetic copy's ground truth."""
    import shutil
    import time

    import numpy as np

    from storage.asset_store import AssetStore
    from storage.capture_store import CaptureStore
    from storage.manifest import Manifest
    from tasks.ingest import ingest_capture
    from tasks.synth.capture import SynthConfig, write_synthetic_capture

    settings = _settings()
    store = CaptureStore(settings.captures_dir)
    landing = settings.landing_dir / "demo"
    shutil.rmtree(landing, ignore_errors=True)
    started = time.perf_counter()
    typer.echo(f"1/4 synthesizing {views} cameras x {frames} frames at {size}x{size} (seed {seed}) "
               f"-> capture demo-synthetic (with ground truth) + landing folder {landing}")
    truth = write_synthetic_capture(store, SynthConfig(views=views, frames=frames, size=size, seed=seed, hands=hands),
                                    "demo-synthetic", landing=landing, overwrite=True,
                                    progress=sys.stderr.isatty())
    held = {0: "no hands", 1: "one hand", 2: "two hands"}.get(hands, f"{hands} hands")
    typer.echo(f"    {truth.attrs['object_name']} ({truth.attrs['object_texture']}) held by {held}, "
               f"{time.perf_counter() - started:.1f} s")
    typer.echo("2/4 ingesting the landing folder as a user's capture would be -> capture demo")
    summary = ingest_capture(landing, store, Manifest(settings.manifest_dir), capture_id="demo",
                             overwrite=True, progress=sys.stderr.isatty())
    a = store.open("demo").chunk(0, summary.n_frames).astype(np.float64)
    b = truth.chunk(0, summary.n_frames).astype(np.float64)
    psnr = 10 * np.log10(255.0**2 / max(np.mean((a - b) ** 2), 1e-12))
    typer.echo(f"    {summary.n_views} views x {summary.n_frames} frames; video round trip PSNR {psnr:.1f} dB")
    from flows.process import pipeline_config, process_capture

    try:
        pipeline_config("cpu", predictions, 0, hopg_steps)
    except ValueError as exc:
        _fail(str(exc))
    target = "demo" if predictions == "host" else "demo-synthetic"
    source = "HOST (the champion, else the shipped tiny model)" if predictions == "host" else "GT + noise stand-in"
    typer.echo(f"3/4 process_capture {target}: {source} -> PGO -> ICP -> HOPG ({hopg_steps} steps, a Ray job) "
               "-> export -> quality" + (" (the capture has no gt/: GT-free checks only)" if target == "demo" else ""))
    with _job_bars():
        result = process_capture(target, model="champion", predictions=predictions, hopg_steps=hopg_steps)
    _print_capture_result(result)
    for key, value in sorted(result.get("metrics", {}).items()):
        if key.startswith("quality."):
            typer.echo(f"    {key:<48} {value:10.3f}")
    if predictions == "host":
        _print_journey_scores(settings, "demo", result["run_id"], truth, step="4/4 ")
    typer.echo(f"done in {time.perf_counter() - started:.1f} s: "
               + ("succeeded" if result["success"] else f"failed ({result['failure_reason']})"))
    typer.echo(f"next: `hostpg ls`; MLflow: `.venv/bin/mlflow ui --backend-store-uri {settings.effective_mlflow_uri}`; "
               f"Prefect: `PREFECT_HOME={settings.home / 'prefect'} .venv/bin/prefect server start`; "
               "the whole journey: README.md")


if __name__ == "__main__":
    app()
