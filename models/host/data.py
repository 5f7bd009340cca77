"""Training chunks for HOST from synthetic captures: images, cameras and exact targets.

Each capture is read once and held at the network resolution (a 21 x 30 capture at 64 px is
~8 MB of images plus its depth and masks), so a training step costs no disk reads. A sample is a
random window of F consecutive frames seen by a random subset of 4..V views, with per-view colour
jitter; targets follow :class:`models.host.losses.HOSTTargets`.

Resizing matches :meth:`HOST.prepare_inputs` (bilinear with antialiasing), so the images a model
trains on equal those it sees at inference on full-resolution frames. Depth is block-averaged
where the block is one smooth surface and sampled nearest across edges (an average across an
occluding edge would be a depth that exists nowhere); masks are sampled nearest.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
import zarr

from storage.capture_store import Capture

from .geometry import scale_intrinsics
from .losses import HOSTTargets


class TrainingDataError(ValueError):
    """A capture that cannot serve as training data; the message names it."""


def resize_images(images: torch.Tensor, size: int) -> torch.Tensor:
    """[N, 3, H, W] float in [0, 1] -> [N, 3, size, size] (bilinear, antialiased: as HOST resizes)."""
    if images.shape[-2:] == (size, size):
        return images
    return F.interpolate(images, size=(size, size), mode="bilinear", align_corners=False, antialias=True)


def resize_depth(depth: torch.Tensor, size: int, tolerance_m: float = 0.01) -> torch.Tensor:
    """[N, H, W] metres (0 = none) -> [N, size, size].

    For an integer factor k, a network pixel's centre is the centre of a k x k block, which no
    source pixel hits; the block mean is exact there on smooth surfaces. Blocks that straddle an
    edge (a missing pixel, or a depth spread over ``tolerance_m``) take their nearest depth
    instead of a mix that lies on no surface. Other factors fall back to nearest sampling.
    """
    H, W = depth.shape[-2:]
    if (H, W) == (size, size):
        return depth
    if H % size or W % size or H // size != W // size:
        return resize_nearest(depth, size)
    k = H // size
    blocks = depth.reshape(-1, size, k, size, k).permute(0, 1, 3, 2, 4).flatten(-2)  # [N, S, S, k*k]
    smooth = (blocks.min(-1).values > 0) & (blocks.max(-1).values - blocks.min(-1).values <= tolerance_m)
    return torch.where(smooth, blocks.mean(-1), resize_nearest(depth, size)).reshape(depth.shape[:-2] + (size, size))


def resize_nearest(maps: torch.Tensor, size: int) -> torch.Tensor:
    """[N, H, W] -> [N, size, size], nearest (keeps depth 0 = none and class ids exact)."""
    if maps.shape[-2:] == (size, size):
        return maps
    return F.interpolate(maps[:, None].float(), size=(size, size), mode="nearest")[:, 0].to(maps.dtype)


def ground_truth_maps(capture: Capture, size: int, views: list[int] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """gt/ depth and class masks of ``views`` (default all) at ``size``: [V, N, S, S] f32 and u8."""
    views = list(range(capture.n_views)) if views is None else views
    N = capture.n_frames
    block = lambda name, v: torch.from_numpy(capture.ground_truth_block(name, 0, N, [v])[:, 0])  # noqa: E731
    depth = torch.stack([resize_depth(block("depth", v).float(), size) for v in views])
    masks = torch.stack([resize_nearest(block("masks", v), size) for v in views])
    return depth, masks


def evenly_spaced_views(n_views: int, count: int) -> list[int]:
    """``count`` cameras spread evenly around a ring of ``n_views`` (all of them if count >= n_views)."""
    count = min(count, n_views)
    return [round(i * n_views / count) % n_views for i in range(count)]


@dataclass
class CaptureTensors:
    """One capture at network resolution. images [V, N, 3, S, S] u8; depth [V, N, S, S] f32;
    masks [V, N, S, S] u8; K [V, 3, 3] at S; world_to_cam [V, 4, 4]; object_to_world [N, 4, 4];
    hand_betas [2, 10]; hand_pose [N, 2, 16, 3]; hand_trans [N, 2, 3]; hand_present [N, 2]."""

    capture_id: str
    images: torch.Tensor
    depth: torch.Tensor
    masks: torch.Tensor
    K: torch.Tensor
    world_to_cam: torch.Tensor
    object_to_world: torch.Tensor
    hand_betas: torch.Tensor
    hand_pose: torch.Tensor
    hand_trans: torch.Tensor
    hand_present: torch.Tensor

    @property
    def n_views(self) -> int:
        return int(self.images.shape[0])

    @property
    def n_frames(self) -> int:
        return int(self.images.shape[1])

    frame_valid: torch.Tensor | None = None
    """[N] bool: frames whose labels may be trained on (None: all). Pseudo-labels keep only the
    frames that passed their quality filter; a training window never spans a dropped frame."""

    def valid_starts(self, frames: int) -> list[int]:
        """First frames f such that f..f+frames-1 are all valid."""
        N = self.n_frames
        if self.frame_valid is None:
            return list(range(N - frames + 1))
        ok = self.frame_valid.bool().tolist()
        return [f for f in range(N - frames + 1) if all(ok[f:f + frames])]

    @classmethod
    def load(cls, capture: Capture, size: int, labels: zarr.Group | None = None,
             name: str | None = None) -> "CaptureTensors":
        """Read a capture's frames and its labels, resized to ``size`` x ``size``.

        labels: a group in the layout of a synthetic capture's ``gt/`` (depth and masks [V, N, H, W],
        object_to_world [N, 4, 4], hands/{betas [2, 10], pose [N, 2, 16, 3], trans [N, 2, 3],
        present [N, 2]}, optionally frame_valid [N]); default: the capture's own ``gt/``. Pseudo-labels
        (tasks/pseudo_labels.py) use this layout, possibly at a lower resolution than the frames.
        name: the id shown in errors and logs (default: the capture id).
        """
        cid = name or capture.capture_id
        if labels is None:
            if not capture.has_ground_truth:
                raise TrainingDataError(f"capture {cid!r} has no gt/ group: only synthetic (or pseudo-labelled) "
                                        "captures can train HOST")
            labels = capture.group["gt"]
        missing = [k for k in ("depth", "masks", "object_to_world", "hands") if k not in labels]
        if missing:
            raise TrainingDataError(f"capture {cid!r}: labels {labels.path or labels.store} lack {', '.join(missing)}")
        V, N, H, W = capture.n_views, capture.n_frames, capture.height, capture.width
        if tuple(labels["depth"].shape[:2]) != (V, N) or tuple(labels["masks"].shape[:2]) != (V, N):
            raise TrainingDataError(f"capture {cid!r}: label maps cover {tuple(labels['depth'].shape[:2])} "
                                    f"(views, frames), the capture {(V, N)}")
        images = []
        for v in range(V):
            frames = torch.from_numpy(capture.chunk(0, N, [v])[:, 0]).permute(0, 3, 1, 2)  # [N, 3, H, W]
            small = resize_images(frames.float() / 255.0, size)
            images.append((small * 255.0).round().clamp(0, 255).to(torch.uint8))
        depth = torch.stack([resize_depth(torch.from_numpy(np.asarray(labels["depth"][v], np.float32)), size)
                             for v in range(V)])
        masks = torch.stack([resize_nearest(torch.from_numpy(np.asarray(labels["masks"][v], np.uint8)), size)
                             for v in range(V)])
        cams = capture.cameras
        hands = labels["hands"]
        valid = torch.from_numpy(np.asarray(labels["frame_valid"][:], bool)) if "frame_valid" in labels else None
        return cls(
            capture_id=cid, images=torch.stack(images), depth=depth, masks=masks,
            K=scale_intrinsics(torch.from_numpy(cams.K).float(), size / W, size / H),
            world_to_cam=torch.from_numpy(cams.world_to_cam).float(),
            object_to_world=torch.from_numpy(np.asarray(labels["object_to_world"][:], np.float32)),
            hand_betas=torch.from_numpy(np.asarray(hands["betas"][:], np.float32)),
            hand_pose=torch.from_numpy(np.asarray(hands["pose"][:], np.float32)),
            hand_trans=torch.from_numpy(np.asarray(hands["trans"][:], np.float32)),
            hand_present=torch.from_numpy(np.asarray(hands["present"][:], bool)),
            frame_valid=valid,
        )


@dataclass(frozen=True)
class SamplerConfig:
    frames: int = 5
    """Frames per chunk (the inference window)."""
    min_views: int = 4
    max_views: int = 6
    """Views per chunk are drawn uniformly from [min_views, max_views] (capped at the rig's V)."""
    color_jitter: float = 0.15
    """Per-view brightness and contrast factors in 1 +- this, per-channel gains in 1 +- a third of it."""


@dataclass
class Batch:
    """Model inputs and targets of one batch (all chunks share V and F)."""

    images: torch.Tensor  # [B, F, V, 3, S, S] float in [0, 1]
    K: torch.Tensor  # [B, V, 3, 3]
    world_to_cam: torch.Tensor  # [B, V, 4, 4]
    frame_ids: torch.Tensor  # [B, F]
    targets: HOSTTargets

    def inputs(self) -> dict[str, torch.Tensor]:
        return {"images": self.images, "K": self.K, "world_to_cam": self.world_to_cam, "frame_ids": self.frame_ids}

    def to(self, device: torch.device | str) -> "Batch":
        t = self.targets
        moved = HOSTTargets(**{k: (getattr(t, k).to(device) if getattr(t, k) is not None else None)
                               for k in t.__dataclass_fields__})
        return Batch(self.images.to(device), self.K.to(device), self.world_to_cam.to(device),
                     self.frame_ids.to(device), moved)


def color_jitter(images: torch.Tensor, strength: float, generator: torch.Generator) -> torch.Tensor:
    """Per-view photometric jitter. images [F, V, 3, S, S] in [0, 1] -> same (one draw per view,
    shared by its frames, as a camera's exposure and white balance are)."""
    if strength <= 0:
        return images
    V = images.shape[1]
    u = lambda *shape: torch.rand(*shape, generator=generator) * 2 - 1  # noqa: E731
    brightness = 1 + strength * u(V)
    contrast = 1 + strength * u(V)
    gains = 1 + strength / 3 * u(V, 3)
    mean = images.mean(dim=(0, 2, 3, 4), keepdim=True)
    out = (images - mean) * contrast.view(1, V, 1, 1, 1) + mean
    out = out * brightness.view(1, V, 1, 1, 1) * gains.view(1, V, 3, 1, 1)
    return out.clamp(0.0, 1.0)


class ChunkSampler:
    """Random training chunks over a set of loaded captures (deterministic given the seed)."""

    def __init__(self, captures: list[CaptureTensors], config: SamplerConfig = SamplerConfig(), seed: int = 0,
                 weights: list[float] | None = None):
        """weights: relative sampling weight of each capture (default uniform); the retraining mixture
        of synthetic and pseudo-labelled captures sets them."""
        if not captures:
            raise TrainingDataError("no training captures")
        self.starts = [c.valid_starts(config.frames) for c in captures]
        short = [c.capture_id for c, s in zip(captures, self.starts) if not s]
        if short:
            raise TrainingDataError(f"captures without {config.frames} consecutive (valid) frames: {short}")
        few = [c.capture_id for c in captures if c.n_views < config.min_views]
        if few:
            raise TrainingDataError(f"captures with fewer than {config.min_views} views: {few}")
        if weights is not None and (len(weights) != len(captures) or min(weights) < 0 or sum(weights) <= 0):
            raise TrainingDataError(f"sampling weights {weights} do not fit {len(captures)} captures")
        self.captures = captures
        self.config = config
        self.weights = None if weights is None else torch.tensor(weights, dtype=torch.float64)
        self.generator = torch.Generator().manual_seed(seed)

    def _randint(self, low: int, high: int) -> int:
        """Uniform integer in [low, high]."""
        return int(torch.randint(low, high + 1, (1,), generator=self.generator))

    def chunk(self, capture: CaptureTensors, start: int, views: list[int], jitter: bool = True) -> Batch:
        """One chunk (batch of 1): frames start..start+F-1 of ``views``."""
        Fn = self.config.frames
        sl = slice(start, start + Fn)
        idx = torch.tensor(views)
        images = capture.images[idx, sl].float().div(255.0).transpose(0, 1)  # [F, V, 3, S, S]
        if jitter:
            images = color_jitter(images, self.config.color_jitter, self.generator)
        targets = HOSTTargets(
            depth=capture.depth[idx, sl].transpose(0, 1)[None],
            masks=capture.masks[idx, sl].transpose(0, 1).long()[None],
            world_to_cam=capture.world_to_cam[idx][None],
            object_to_world=capture.object_to_world[sl][None],
            hand_betas=capture.hand_betas[None], hand_pose=capture.hand_pose[sl][None],
            hand_trans=capture.hand_trans[sl][None], hand_present=capture.hand_present[sl][None])
        return Batch(images[None], capture.K[idx][None], capture.world_to_cam[idx][None],
                     torch.arange(Fn)[None], targets)

    def sample(self, batch_size: int = 1) -> Batch:
        """``batch_size`` random chunks with one shared view count."""
        cfg = self.config
        max_views = min(cfg.max_views, min(c.n_views for c in self.captures))
        n_views = self._randint(cfg.min_views, max_views)
        chunks = []
        for _ in range(batch_size):
            if self.weights is None:
                index = self._randint(0, len(self.captures) - 1)
            else:
                index = int(torch.multinomial(self.weights, 1, generator=self.generator))
            cap, starts = self.captures[index], self.starts[index]
            start = starts[self._randint(0, len(starts) - 1)]
            views = torch.randperm(cap.n_views, generator=self.generator)[:n_views].tolist()
            chunks.append(self.chunk(cap, start, views))
        return collate(chunks)


def collate(chunks: list[Batch]) -> Batch:
    """Concatenate batches of equal V and F along the batch axis."""
    if len(chunks) == 1:
        return chunks[0]
    cat = lambda xs: torch.cat(xs, dim=0)  # noqa: E731
    fields = chunks[0].targets.__dataclass_fields__
    targets = HOSTTargets(**{k: (cat([getattr(c.targets, k) for c in chunks])
                                 if getattr(chunks[0].targets, k) is not None else None) for k in fields})
    return Batch(cat([c.images for c in chunks]), cat([c.K for c in chunks]), cat([c.world_to_cam for c in chunks]),
                 cat([c.frame_ids for c in chunks]), targets)


__all__ = ["CaptureTensors", "SamplerConfig", "ChunkSampler", "Batch", "collate", "color_jitter",
           "resize_images", "resize_depth", "resize_nearest", "ground_truth_maps", "evenly_spaced_views", "TrainingDataError"]
