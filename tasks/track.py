"""The tracking stage: window predictions + dense maps -> PGO -> ICP + fusion -> TSDF mesh.

``run_tracking`` is the pure computation (arrays in, dataclasses out). The pipeline runs it as two
stages on one asset run: ``pose_graph_stage`` (host/ -> pgo/) and ``icp_stage`` (host/ + pgo/ ->
track/ and export/). ``track_capture`` (the ``hostpg track`` command) is both on a new run: it
reads HOST's ``host/`` outputs from the capture's latest asset run that has them (or, with
``from_gt_noise``, makes them from a synthetic capture's ground truth and stores them as that
run's ``host/``). Each returns a small summary dict.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import zarr

from storage.asset_store import AssetRun, AssetStore
from storage.capture_store import Capture, CaptureError, CaptureStore
from tasks.frame_registration import RegistrationConfig, register_windows
from tasks.gt_predictions import (GroundTruthObservations, NoiseModel, canonical_gt_mesh, gt_hand_predictions,
                                  surface_accuracy_m, trajectory_errors, window_predictions_from_gt)
from tasks.icp import IcpConfig, icp_refine
from tasks.pose_graph import PoseGraphConfig, optimise_pose_graph
from tasks.tracking_types import (EXPORT_STAGE, FLAG_DEGENERATE, FLAG_NAMES, FLAG_REJECTED, HOST_STAGE,
                                  PGO_STAGE, TRACK_STAGE, FrameObservation, IcpResult, ObjectMesh, ObservationSource,
                                  PoseGraphResult, TrackingInputError, WindowPredictions,
                                  read_host_predictions, write_host_predictions)
from tasks.tsdf import TsdfConfig, integrate_tsdf, write_ply

MESH_PLY = "object_mesh.ply"  # in files_dir(run)


@dataclass(frozen=True)
class TrackConfig:
    """All settings of the stage. window_size / stride only matter for GT-noise predictions;
    ambiguous_fraction: share of degenerate frames above which the whole track is called ambiguous;
    frame_registration: when PGO's window rotations come from registering the object's point maps
    (tasks/frame_registration.py) instead of HOST's pose head: "host" (predictions of the HOST
    network; on held-out captures PGO went from 25-34 deg to 0.8-2.6 deg median), "always" (also
    the GT + noise stand-in, whose rotations are noisy truth) or "never"."""

    pose_graph: PoseGraphConfig = field(default_factory=PoseGraphConfig)
    icp: IcpConfig = field(default_factory=IcpConfig)
    tsdf: TsdfConfig = field(default_factory=TsdfConfig)
    window_size: int = 5
    stride: int = 1
    ambiguous_fraction: float = 0.5
    frame_registration: str = "host"
    registration: RegistrationConfig = field(default_factory=RegistrationConfig)

    def __post_init__(self) -> None:
        if self.frame_registration not in ("host", "always", "never"):
            raise ValueError(f"frame_registration must be host, always or never, not {self.frame_registration!r}")

    def to_attrs(self) -> dict:
        return asdict(self)

    def hash(self, *extra: Any) -> str:
        blob = json.dumps([self.to_attrs(), *extra], sort_keys=True, default=str).encode()
        return "blake2b:" + hashlib.blake2b(blob, digest_size=16).hexdigest()


@dataclass
class TrackingOutputs:
    """Everything the stage computes (see the result types for shapes)."""

    pgo: PoseGraphResult
    icp: IcpResult
    mesh: ObjectMesh
    ambiguous: bool
    symmetry_axis: np.ndarray  # [3] canonical, zeros unless ambiguous

    @property
    def frames_per_second(self) -> float:
        """PGO + ICP throughput (the paper's ~1 frame/s figure); TSDF is not included."""
        return len(self.icp.flags) / max(self.pgo.seconds + self.icp.seconds, 1e-9)


class ImageColours:
    """Adds capture colours (resized to the depth resolution) to a source that has none."""

    def __init__(self, source: ObservationSource, capture: Capture) -> None:
        self.source, self.capture = source, capture
        self.cameras, self.n_frames = source.cameras, source.n_frames

    def frame(self, f: int) -> FrameObservation:
        obs = self.source.frame(f)
        if obs.colours is None:
            images = self.capture.chunk(f, 1)[0]
            h, w = self.cameras.height, self.cameras.width
            if images.shape[1:3] != (h, w):
                images = np.stack([cv2.resize(im, (w, h), interpolation=cv2.INTER_AREA) for im in images])
            obs.colours = images
        return obs


def symmetry_axis(icp: IcpResult) -> np.ndarray:
    """Mean weak rotation axis [3] of the degenerate frames (sign-aligned), canonical frame."""
    axes = icp.weak_axis[icp.flagged(FLAG_DEGENERATE)]
    if len(axes) == 0:
        return np.zeros(3)
    axes = np.where((axes @ axes[0] < 0)[:, None], -axes, axes)
    mean = axes.mean(axis=0)
    return mean / max(np.linalg.norm(mean), 1e-12)


def run_tracking(windows: WindowPredictions, source: ObservationSource, config: TrackConfig = TrackConfig(),
                 progress: bool = False) -> TrackingOutputs:
    """PGO on the windows, ICP + fusion on the dense maps, TSDF mesh of the accepted frames."""
    if source.n_frames != windows.n_frames:
        raise TrackingInputError(f"{windows.n_frames} frames of window predictions but {source.n_frames} "
                                 "frames of dense maps")
    return run_icp_fusion(optimise_pose_graph(windows, config.pose_graph), source, config, progress)


def run_icp_fusion(pgo: PoseGraphResult, source: ObservationSource, config: TrackConfig = TrackConfig(),
                   progress: bool = False) -> TrackingOutputs:
    """ICP + fusion from the PGO poses, then the TSDF mesh of the accepted frames."""
    if progress:
        from rich.progress import Progress

        with Progress(transient=True) as bar:
            task = bar.add_task("ICP + fusion", total=source.n_frames)
            icp = icp_refine(source, pgo.object_to_world, config.icp, on_frame=lambda f: bar.advance(task))
    else:
        icp = icp_refine(source, pgo.object_to_world, config.icp)
    good = np.flatnonzero((icp.flags & FLAG_REJECTED) == 0)
    stride = max(1, config.tsdf.frame_stride)
    frames = good[::stride] if len(good) else np.arange(0, source.n_frames, stride)
    mesh = integrate_tsdf(source, icp.object_to_world, config.tsdf, frames=frames)
    ambiguous = bool(icp.flagged(FLAG_DEGENERATE).mean() >= config.ambiguous_fraction)
    return TrackingOutputs(pgo, icp, mesh, ambiguous, symmetry_axis(icp) if ambiguous else np.zeros(3))


# ---- asset store I/O ------------------------------------------------------------------------


def latest_host_run(assets: AssetStore, capture_id: str) -> AssetRun:
    """The newest run of the capture with a committed ``host/`` stage."""
    for cid, run_id in reversed(assets.list_runs(capture_id)):
        run = assets.open_run(cid, run_id, mode="r")
        if run.has_stage(HOST_STAGE):
            return run
    raise TrackingInputError(f"capture {capture_id!r}: no asset run under {assets.root / capture_id} has HOST "
                             "outputs (host/); run HOST inference first, or pass from_gt_noise for a "
                             "synthetic capture")


def files_dir(run: AssetRun) -> Path:
    """Where a run's exported files go: ``assets/<capture_id>/<run_id>.files/`` (beside the Zarr
    group, not inside it, so Zarr never meets foreign files; ``list_runs`` ignores it)."""
    return run.path.parent / f"{run.run_id}.files"


def write_track_group(group: zarr.Group, out: TrackingOutputs, windows: WindowPredictions) -> None:
    """The ``track/`` layout: poses after PGO and ICP, per-frame ICP quality and flags, per-window
    PGO residuals, the canonical cloud and the TSDF mesh."""
    pgo, icp = out.pgo, out.icp
    arrays = {
        "object_to_world_pgo": pgo.object_to_world, "object_to_world_icp": icp.object_to_world,
        "object_to_world": icp.object_to_world, "icp_fitness": icp.fitness, "icp_rmse": icp.rmse,
        "icp_degeneracy": icp.degeneracy, "icp_weak_axis": icp.weak_axis, "flags": icp.flags,
        "window_starts": windows.window_starts, "window_residual_deg": pgo.window_residual_deg,
        "window_max_residual_deg": pgo.window_max_residual_deg, "window_outlier": pgo.window_outlier,
        "canonical_offset": icp.canonical_offset,
    }
    for name, value in arrays.items():
        group.create_array(name, data=np.asarray(value))
    cloud = group.create_group("canonical")
    for name in ("points", "normals", "colours", "counts"):
        cloud.create_array(name, data=getattr(icp.cloud, name))
    _write_mesh(group.create_group("mesh"), out.mesh)
    group.attrs.update({"flag_bits": {str(b): n for b, n in FLAG_NAMES.items()}, "ambiguous": out.ambiguous,
                        "symmetry_axis": out.symmetry_axis.tolist(),
                        "pgo": {"initial_error": pgo.initial_error, "final_error": pgo.final_error,
                                "iterations": pgo.iterations, "seconds": pgo.seconds},
                        "icp_seconds": icp.seconds})


def _write_mesh(group: zarr.Group, mesh: ObjectMesh) -> None:
    group.create_array("vertices", data=mesh.vertices)
    group.create_array("faces", data=mesh.faces)
    group.create_array("vertex_normals", data=mesh.vertex_normals)
    group.attrs.update({"frame": "canonical", **mesh.meta})


def _evaluate(capture: Capture, out: TrackingOutputs) -> dict[str, float]:
    gt = capture.group["gt"]["object_to_world"][:]
    metrics: dict[str, float] = {}
    for name, poses in (("pgo", out.pgo.object_to_world), ("icp", out.icp.object_to_world)):
        err = trajectory_errors(poses, gt)
        metrics[f"{name}_rotation_err_deg_median"] = float(np.median(err["rotation_deg"]))
        metrics[f"{name}_translation_err_mm_median"] = float(1000 * np.median(err["translation_m"]))
    if len(out.icp.cloud):
        sa = surface_accuracy_m(out.icp.cloud.points, canonical_gt_mesh(capture))
        metrics["surface_accuracy_mm_median"] = float(1000 * np.median(sa))
    return metrics


def track_capture(capture: str | Capture, assets: AssetStore, captures: CaptureStore | None = None, *,
                  from_gt_noise: NoiseModel | None = None, config: TrackConfig | None = None,
                  run_id: str | None = None, progress: bool = False) -> dict[str, Any]:
    """Run the tracking stage on one capture; results land in a new asset run.

    capture: a capture id (then ``captures`` is required) or an opened Capture. from_gt_noise:
    None = read HOST outputs from the latest run with host/; a NoiseModel = synthesise them from
    the capture's ground truth with that noise (written as the new run's host/ too).
    """
    config = config or TrackConfig()
    capture = open_capture(capture, captures, "track")
    cid = capture.capture_id
    if from_gt_noise is not None:
        source_label, source_attrs = "gt_noise", {"noise": from_gt_noise.to_attrs()}
        host_run = None
    else:
        host_run = latest_host_run(assets, cid)
        source_label, source_attrs = "host", {"host_run": host_run.run_id}
    config_hash = config.hash(capture.content_hash, source_label, source_attrs)
    if host_run is not None:  # check before creating a run, so a bad host/ leaves nothing behind
        _read_host(host_run, capture)
    run = assets.create_run(cid, run_id, config_hash=config_hash,
                            extra_attrs={"track_source": source_label, **source_attrs})
    if from_gt_noise is not None:
        write_gt_noise_host(run, capture, from_gt_noise, config, config_hash)
    pose_graph_stage(run, capture, config, host_run=host_run, config_hash=config_hash)
    return icp_stage(run, capture, config, host_run=host_run, config_hash=config_hash, progress=progress)


def open_capture(capture: str | Capture, captures: CaptureStore | None, stage: str) -> Capture:
    """An opened Capture from an id or a Capture; errors name the stage and the capture."""
    if not isinstance(capture, str):
        return capture
    if captures is None:
        raise TrackingInputError(f"capture {capture!r}: pass the CaptureStore to open it by id")
    try:
        return captures.open(capture)
    except CaptureError as exc:
        raise TrackingInputError(f"{stage}: capture {capture!r}: {exc}") from exc


def write_gt_noise_host(run: AssetRun, capture: Capture, noise: NoiseModel, config: TrackConfig,
                        config_hash: str | None = None) -> dict[str, Any]:
    """Stand-in HOST outputs from a synthetic capture's ground truth plus noise, as the run's host/.

    Streamed frame by frame in HOST's layout, so tracking reads them through the same path as real
    HOST outputs, with nothing big in memory."""
    windows, _ = window_predictions_from_gt(_gt_poses(capture), noise, config.window_size, config.stride)
    with run.write_stage(HOST_STAGE, config_hash=config_hash) as group:
        write_host_predictions(group, windows, GroundTruthObservations(capture, noise, with_colours=False),
                               stride=config.stride)
        if "hands" in capture.group["gt"]:
            for name, value in gt_hand_predictions(capture, noise).items():
                group.create_array(name, data=value)
        group.attrs.update({"source": "gt_noise", "noise": noise.to_attrs()})
    return {"source": "gt_noise", "windows": int(len(windows.window_starts))}


def _read_host(run: AssetRun, capture: Capture) -> tuple[WindowPredictions, ObservationSource]:
    where = f"capture {capture.capture_id!r} run {run.run_id!r} host/"
    windows, dense = read_host_predictions(run.read_stage(HOST_STAGE), where)
    if windows.n_frames != capture.n_frames:
        raise TrackingInputError(f"{where}: predictions cover {windows.n_frames} frames, the capture "
                                 f"has {capture.n_frames}")
    return windows, dense


def pose_graph_stage(run: AssetRun, capture: Capture, config: TrackConfig | None = None, *,
                     host_run: AssetRun | None = None, config_hash: str | None = None) -> dict[str, Any]:
    """PGO over the window predictions of ``host_run`` (default: ``run``) -> ``pgo/`` of ``run``."""
    config = config or TrackConfig()
    source_run = host_run or run
    windows, dense = _read_host(source_run, capture)
    source = source_run.read_stage(HOST_STAGE).attrs.get("source", "host")
    report = None
    if config.frame_registration == "always" or (config.frame_registration == "host" and source == "host"):
        windows, report = register_windows(windows, dense, config.icp, config.registration)
    pgo = optimise_pose_graph(windows, config.pose_graph)
    with run.write_stage(PGO_STAGE, config_hash=config_hash) as group:
        arrays = {"object_to_world": pgo.object_to_world, "window_starts": windows.window_starts,
                  "window_residual_deg": pgo.window_residual_deg,
                  "window_max_residual_deg": pgo.window_max_residual_deg, "window_outlier": pgo.window_outlier}
        if pgo.unsupported is not None:
            arrays["unsupported"] = pgo.unsupported
        for name, value in arrays.items():
            group.create_array(name, data=np.asarray(value))
        if report is not None:
            group.create_array("window_registered", data=report.registered)
        group.attrs.update({"initial_error": pgo.initial_error, "final_error": pgo.final_error,
                            "iterations": pgo.iterations, "seconds": pgo.seconds,
                            "config": asdict(config.pose_graph), "frame_registration": report is not None})
    summary = {"pgo_outlier_windows": int(pgo.window_outlier.sum()), "pgo_seconds": pgo.seconds}
    if report is not None:
        summary.update({f"registration_{k}": v for k, v in report.summary().items()})
    if capture.has_ground_truth:
        err = trajectory_errors(pgo.object_to_world, _gt_poses(capture))
        summary["pgo_rotation_err_deg_median"] = float(np.median(err["rotation_deg"]))
        summary["pgo_translation_err_mm_median"] = float(1000 * np.median(err["translation_m"]))
    run.set_metrics({f"track.{k}": v for k, v in summary.items()})
    return summary


def read_pose_graph(run: AssetRun) -> PoseGraphResult:
    """The committed ``pgo/`` stage of a run as a PoseGraphResult."""
    g = run.read_stage(PGO_STAGE)
    a = dict(g.attrs)
    return PoseGraphResult(g["object_to_world"][:], g["window_residual_deg"][:], g["window_max_residual_deg"][:],
                           g["window_outlier"][:], a["initial_error"], a["final_error"], a["iterations"],
                           a["seconds"], g["unsupported"][:] if "unsupported" in g else None)


def icp_stage(run: AssetRun, capture: Capture, config: TrackConfig | None = None, *,
              host_run: AssetRun | None = None, config_hash: str | None = None,
              progress: bool = False) -> dict[str, Any]:
    """ICP + fusion + TSDF from ``pgo/`` and the dense maps -> ``track/`` and ``export/`` of ``run``."""
    config = config or TrackConfig()
    cid = capture.capture_id
    windows, dense = _read_host(host_run or run, capture)
    outputs = run_icp_fusion(read_pose_graph(run), ImageColours(dense, capture), config, progress=progress)
    # "gt_noise" only for stand-in predictions made in this very run; another run's host/ is HOST's
    own = host_run is None or host_run.path == run.path
    source_label = "gt_noise" if own and run.read_stage(HOST_STAGE).attrs.get("source") == "gt_noise" else "host"
    with run.write_stage(TRACK_STAGE, config_hash=config_hash) as group:
        write_track_group(group, outputs, windows)
        group.attrs.update({"config": config.to_attrs(), "source": source_label})
    with run.write_stage(EXPORT_STAGE, config_hash=config_hash) as group:
        _write_mesh(group.create_group("object_mesh"), outputs.mesh)
        ply = None
        if len(outputs.mesh.vertices):  # an empty TSDF (too few observations) has no PLY to write
            tmp = write_ply(outputs.mesh, files_dir(run) / f".tmp-{MESH_PLY}")
            ply = tmp.replace(tmp.with_name(MESH_PLY))
            group.attrs["files"] = {"object_mesh": str(ply.relative_to(run.path.parent))}
        else:
            group.attrs["empty_reason"] = outputs.mesh.meta.get("empty_reason", "no vertices")
    icp = outputs.icp
    summary: dict[str, Any] = {
        "capture_id": cid, "run_id": run.run_id, "source": source_label, "n_frames": int(windows.n_frames),
        "frames_per_second": outputs.frames_per_second,
        "pgo_outlier_windows": int(outputs.pgo.window_outlier.sum()),
        "icp_rejected_frames": int(icp.flagged(FLAG_REJECTED).sum()),
        "degenerate_frames": int(icp.flagged(FLAG_DEGENERATE).sum()),
        "ambiguous": outputs.ambiguous, "icp_fitness_median": float(np.nanmedian(icp.fitness)) if np.isfinite(icp.fitness).any() else float("nan"),
        "cloud_points": len(icp.cloud), "mesh_vertices": int(len(outputs.mesh.vertices)),
        "mesh_faces": int(len(outputs.mesh.faces)), "mesh_ply": str(ply) if ply else "(empty mesh)",
    }
    metrics = {k: v for k, v in summary.items() if isinstance(v, (int, float)) and not isinstance(v, bool)}
    if capture.has_ground_truth:
        evaluation = _evaluate(capture, outputs)
        summary.update(evaluation)
        metrics.update(evaluation)
    run.set_metrics({f"track.{k}": v for k, v in metrics.items()})
    return summary


def _gt_poses(capture: Capture) -> np.ndarray:
    if not capture.has_ground_truth or "object_to_world" not in capture.group["gt"]:
        raise TrackingInputError(f"capture {capture.capture_id!r}: from_gt_noise needs gt/object_to_world "
                                 "(a synthetic capture)")
    return capture.group["gt"]["object_to_world"][:]
