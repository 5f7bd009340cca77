"""HOST chunk inference over a whole capture: sliding windows in, the ``host/`` subgroup out.

Windows of F frames (default 5) start every ``stride`` frames (default 1), plus one ending on the
last frame, so every frame is covered; they run in batches. Streaming keeps memory bounded:
each frame is read and resized once, held only while a window still needs it, and its averaged
dense maps are written as soon as no later window covers it. Per frame, outputs are averaged over
the windows that cover it: dense maps and hand shape/translation arithmetically, hand rotations by
the chordal mean (sum of rotation matrices projected back onto SO(3)). Object kinematics stay per
window in the tracking stage's form (:class:`tasks.tracking_types.WindowPredictions`), for PGO.

Besides the tracking layout (tasks/tracking_types.py), host/ holds::

    seg_prob     (N, V, 4, h, w) f2   class probabilities (bg, left, right, object), window mean
    hand_betas   (N, 2, 10)      f4   [left, right]
    hand_pose    (N, 2, 16, 3)   f4   MANO-layout axis-angle (global orientation first)
    hand_trans   (N, 2, 3)       f4   metres, world
    hand_visible (N, 2)          f4   share of views in which the hand's mask has >= 3 pixels

With ``stereo`` (the default, rigs of 6 or more views) depth is measured, not only predicted:
tasks/host_stereo.py sweeps each foreground pixel's depth around HOST's guess for the best
photo-consistency with the neighbouring views, and a geometric filter keeps the pixels on which
at least three other views agree. Then::

    depth        (N, V, h, w)    f4   the kept pixels' refined depth, 0 elsewhere (tracking's input)
    depth_dense  (N, V, h, w)    f4   refined depth at every foreground pixel, HOST's elsewhere

With ``consensus`` (rigs of 6 or more views) the class maps are fused across views in 3D before
they are written (tasks/host_consensus.py); attrs ``consensus`` and ``object_views`` (views in which
the object was found) record what was done and found.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import torch

from models.host.checkpoint import load_checkpoint
from models.host.data import resize_images
from models.host.geometry import scale_intrinsics
from models.host.network import HOST
from models.host.rotations import axis_angle_to_matrix, matrix_to_axis_angle
from storage.asset_store import AssetRun, AssetStore
from storage.capture_store import Capture, CaptureError, CaptureStore
from tasks.host_consensus import ViewConsensus
from tasks.host_stereo import StereoRefiner
from tasks.tracking_types import (HOST_STAGE, DepthCameras, TrackingInputError, WindowPredictions,
                                  create_host_group, write_host_windows)

log = logging.getLogger(__name__)
SHIPPED_MODEL = Path(__file__).resolve().parent.parent / "models" / "host" / "shipped" / "host-tiny.pt"
VISIBLE_PIXELS = 3


class InferenceError(ValueError):
    """HOST inference cannot run on this capture or model; the message says which and why."""


@dataclass(frozen=True)
class InferenceConfig:
    window: int = 5
    stride: int = 1
    batch_windows: int = 2
    """Windows per forward pass."""
    views: tuple[int, ...] | None = None
    """A subset of the cameras (evaluation of sparse rigs); None = all. The tracking stage needs all."""
    consensus: bool = False
    """Fuse the views' class maps in 3D (tasks/host_consensus.py) before they are written; skipped
    on rigs of fewer than ``consensus_min_views`` cameras. Off by default: on the shipped model's
    held-out captures it moved the mask IoUs by at most 0.015 either way (its views err together,
    not independently) for ~2 s per frame (benchmarks/host_eval.py, RESULTS.md)."""
    consensus_min_views: int = 6
    stereo: bool = True
    """Refine depth by a multi-view plane sweep around HOST's own (tasks/host_stereo.py) and keep,
    in ``depth``, only pixels several views agree on; rigs of ``stereo_min_views`` or more cameras.
    On held-out captures it took foreground depth AbsRel from 0.046 to 0.021 (RESULTS.md)."""
    stereo_min_views: int = 6
    min_object_views: int = 3
    """infer_capture fails (the HOST stage, with the count) unless the object is found in at least
    this many views: in a view, the object class covers VISIBLE_PIXELS or more in half its frames."""


def window_starts(n_frames: int, window: int, stride: int = 1) -> np.ndarray:
    """First frames of the windows: 0, stride, 2 stride, ..., and N - F so the last frame is covered."""
    if window < 1 or stride < 1:
        raise InferenceError(f"window ({window}) and stride ({stride}) must be >= 1")
    if n_frames < window:
        raise InferenceError(f"{n_frames} frames are fewer than one window of {window}")
    starts = list(range(0, n_frames - window + 1, stride))
    if starts[-1] != n_frames - window:
        starts.append(n_frames - window)
    return np.asarray(starts, dtype=np.int64)


def project_to_rotation(M: torch.Tensor) -> torch.Tensor:
    """Nearest rotation (Frobenius) to each 3x3 of [..., 3, 3]: the chordal mean of summed rotations."""
    U, _, Vh = torch.linalg.svd(M)
    d = torch.sign(torch.linalg.det(U @ Vh))
    S = torch.ones_like(M[..., 0])
    S[..., -1] = d
    return U @ (S[..., None] * Vh)


class FrameAccumulator:
    """Sums of one frame's outputs over the windows that cover it."""

    def __init__(self) -> None:
        self.count = 0
        self.sums: dict[str, torch.Tensor] = {}

    def add(self, **values: torch.Tensor) -> None:
        for k, v in values.items():
            self.sums[k] = self.sums[k] + v if k in self.sums else v.clone()
        self.count += 1

    def mean(self, key: str) -> torch.Tensor:
        return self.sums[key] / self.count


def resolve_model(model: str | Path | None) -> Path:
    path = Path(model) if model else SHIPPED_MODEL
    if not path.is_file():
        raise InferenceError(f"HOST model {path} not found" + (
            "" if model else " (the shipped checkpoint is missing from this checkout)"))
    return path


class HostRunner:
    """One capture's sliding-window inference, streamed."""

    def __init__(self, model: HOST, capture: Capture, config: InferenceConfig, device: torch.device) -> None:
        self.model, self.capture, self.config, self.device = model, capture, config, device
        self.size = model.config.image_size
        self.views = list(config.views) if config.views is not None else list(range(capture.n_views))
        bad = [v for v in self.views if not 0 <= v < capture.n_views]
        if bad or not self.views:
            raise InferenceError(f"{capture.capture_id}: views {bad or '[]'} not in 0..{capture.n_views - 1}")
        cams = capture.cameras
        K, dist, w2c = cams.K[self.views], cams.dist[self.views], cams.world_to_cam[self.views]
        self.cameras = DepthCameras.from_rig(K, dist, w2c, (capture.height, capture.width), (self.size, self.size))
        self.K = scale_intrinsics(torch.from_numpy(K).float(), self.size / capture.width,
                                  self.size / capture.height).to(device)
        self.w2c = torch.from_numpy(w2c).float().to(device)
        self._frames: dict[int, torch.Tensor] = {}
        self.peak_frames_held = 0

    def frame(self, f: int) -> torch.Tensor:
        """[V, 3, S, S] float in [0, 1], read and resized once while needed."""
        if f not in self._frames:
            raw = torch.from_numpy(self.capture.chunk(f, 1, self.views)[0]).permute(0, 3, 1, 2).float() / 255.0
            self._frames[f] = resize_images(raw, self.size).to(self.device)
            self.peak_frames_held = max(self.peak_frames_held, len(self._frames))
        return self._frames[f]

    def forget_before(self, f: int) -> None:
        for k in [k for k in self._frames if k < f]:
            del self._frames[k]

    @torch.no_grad()
    def predict(self, starts: list[int]) -> dict[str, torch.Tensor]:
        F = self.config.window
        images = torch.stack([torch.stack([self.frame(s + k) for k in range(F)]) for s in starts])
        B = len(starts)
        amp = self.device.type == "cuda"
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=amp):
            out = self.model(images, self.K.expand(B, -1, -1, -1), self.w2c.expand(B, -1, -1, -1))
        return {
            "depth": out.depth.float(), "seg": out.seg_probs().float(),
            "betas": out.hand_betas.float(), "trans": out.hand_trans.float(),
            "hand_R": torch.cat([out.hand_rotation().float()[..., None, :, :],
                                 axis_angle_to_matrix(out.hand_local_pose.float())], dim=-3),
            "obj_R": out.object_relative_rotation().float(), "obj_t": out.object_trans.float(),
        }


def _batches(items: np.ndarray, size: int) -> Iterator[list[int]]:
    for i in range(0, len(items), size):
        yield [int(x) for x in items[i:i + size]]


def run_inference(capture: Capture, model: HOST, group: Any, config: InferenceConfig = InferenceConfig(),
                  device: torch.device | str = "cpu", progress: bool = False) -> dict[str, Any]:
    """Run ``model`` over ``capture`` and write the ``host/`` layout into ``group``; returns a summary."""
    device = torch.device(device)
    model = model.to(device).eval()
    N, F = capture.n_frames, config.window
    if F > model.config.max_frames:
        raise InferenceError(f"window {F} exceeds the model's {model.config.max_frames} time tokens")
    starts = window_starts(N, F, config.stride)
    runner = HostRunner(model, capture, config, device)
    S, V = runner.size, len(runner.views)
    masks, depth = create_host_group(group, runner.cameras, N, F, config.stride)
    seg = group.create_array("seg_prob", shape=(N, V, 4, S, S), chunks=(1, V, 4, S, S), dtype="float16")
    hands = {name: np.zeros((N, 2) + shape, np.float32) for name, shape in
             (("hand_betas", (10,)), ("hand_pose", (16, 3)), ("hand_trans", (3,)), ("hand_visible", ()))}
    rotations = np.zeros((len(starts), F, 3, 3))
    translations = np.zeros((len(starts), F, 3))
    acc: dict[int, FrameAccumulator] = {}
    next_final, peak_acc = 0, 0

    consensus = ViewConsensus(runner.cameras) if config.consensus and V >= config.consensus_min_views else None
    stereo = StereoRefiner(runner.cameras) if config.stereo and V >= config.stereo_min_views else None
    dense = (group.create_array("depth_dense", shape=(N, V, S, S), chunks=(1, V, S, S), dtype="float32")
             if stereo is not None else None)
    object_frames = np.zeros(V, np.int64)

    def finalise(f: int) -> None:
        a = acc.pop(f)
        probs = a.mean("seg")  # [V, 4, S, S]
        frame_depth = a.mean("depth").cpu().numpy()
        if consensus is not None:
            probs = torch.from_numpy(consensus.fuse(probs.cpu().numpy(), frame_depth))
        masks[f] = probs[:, 3].cpu().numpy()
        if stereo is not None:
            dense[f], depth[f] = stereo.measure(runner.frame(f), frame_depth, 1.0 - probs[:, 0].cpu().numpy())
        else:
            depth[f] = frame_depth
        seg[f] = probs.cpu().numpy().astype(np.float16)
        labels = probs.argmax(dim=1)  # [V, S, S]
        object_frames[:] += ((labels == 3).flatten(1).sum(1) >= VISIBLE_PIXELS).numpy()
        for h in range(2):
            hands["hand_visible"][f, h] = float(((labels == h + 1).flatten(1).sum(1) >= VISIBLE_PIXELS).float().mean())
        hands["hand_betas"][f] = a.mean("betas").cpu().numpy()
        hands["hand_trans"][f] = a.mean("trans").cpu().numpy()
        R = project_to_rotation(a.sums["hand_R"].double())
        hands["hand_pose"][f] = matrix_to_axis_angle(R).cpu().numpy()

    bar = None
    if progress:
        from rich.progress import Progress

        bar = Progress(transient=True)
        task = bar.add_task(f"HOST {capture.capture_id}", total=len(starts))
        bar.start()
    try:
        w = 0
        for batch in _batches(starts, config.batch_windows):
            pred = runner.predict(batch)
            for b, s in enumerate(batch):
                for k in range(F):
                    acc.setdefault(s + k, FrameAccumulator()).add(
                        depth=pred["depth"][b, k], seg=pred["seg"][b, k], betas=pred["betas"][b, k],
                        trans=pred["trans"][b, k], hand_R=pred["hand_R"][b, k])
                rotations[w] = pred["obj_R"][b].double().cpu().numpy()
                translations[w] = pred["obj_t"][b].double().cpu().numpy()
                w += 1
            peak_acc = max(peak_acc, len(acc))
            # Frames before the next window's start are covered by no later window: done.
            upcoming = int(starts[w]) if w < len(starts) else N
            while next_final < upcoming:
                finalise(next_final)
                next_final += 1
            runner.forget_before(upcoming)
            if bar is not None:
                bar.update(task, advance=len(batch))
    finally:
        if bar is not None:
            bar.stop()
    for name, values in hands.items():
        group.create_array(name, data=values)
    rotations = project_to_rotation(torch.from_numpy(rotations)).numpy()  # exact SO(3) in float64
    rotations[:, 0] = np.eye(3)
    windows = WindowPredictions(starts, rotations, translations, N)
    write_host_windows(group, windows)
    object_views = int((object_frames * 2 >= N).sum())
    group.attrs.update({"source": "host", "image_size": S, "hand_order": ["left", "right"],
                        "view_ids": runner.views, "consensus": consensus is not None, "stereo": stereo is not None,
                        "object_views": object_views})
    return {"capture_id": capture.capture_id, "n_frames": N, "n_views": V, "windows": len(starts),
            "object_views": object_views, "consensus": consensus is not None, "stereo": stereo is not None,
            "window": F, "stride": config.stride, "resolution": S,
            "peak_frames_held": runner.peak_frames_held, "peak_frames_accumulated": peak_acc}


def infer_capture(capture_id: str, assets: AssetStore, captures: CaptureStore, model: str | Path | None = None,
                  config: InferenceConfig = InferenceConfig(), device: str | torch.device = "cpu",
                  run_id: str | None = None, progress: bool = False, run: AssetRun | None = None,
                  config_hash: str | None = None) -> dict[str, Any]:
    """``hostpg infer``: HOST's outputs for the capture as ``host/`` of ``run`` (default: a new run)."""
    try:
        capture = captures.open(capture_id)
    except CaptureError as exc:
        raise TrackingInputError(f"infer: capture {capture_id!r}: {exc}") from exc
    path = resolve_model(model)
    net = load_checkpoint(path)
    version = f"file:{path.name}"
    if run is None:
        run = assets.create_run(capture.capture_id, run_id, model_version=version,
                                extra_attrs={"host_model": str(path)})
    started = time.perf_counter()
    with run.write_stage(HOST_STAGE, config_hash=config_hash) as group:
        summary = run_inference(capture, net, group, config, device=device, progress=progress)
        group.attrs["model"] = str(path)
        if summary["object_views"] < config.min_object_views:
            # Raised inside the stage: nothing is committed, and the run fails here, named, instead of
            # at tracking with "no object points".
            raise InferenceError(f"HOST found the object in {summary['object_views']} of {summary['n_views']} views "
                                 f"of {capture.capture_id} (at least {config.min_object_views} needed): an empty "
                                 "rig, hands only, or an object this model does not recognise")
    summary.update(run_id=run.run_id, model=str(path), seconds=time.perf_counter() - started,
                   run_path=str(run.path))
    return summary


__all__ = ["InferenceConfig", "InferenceError", "window_starts", "project_to_rotation", "run_inference",
           "infer_capture", "resolve_model", "SHIPPED_MODEL", "FrameAccumulator"]
