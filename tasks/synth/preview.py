"""Contact sheets: a grid of views x frames of a capture, with the class mask blended in."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from storage.capture_store import Capture

# background, left hand, right hand, object (RGB)
CLASS_COLOURS = np.array([[0, 0, 0], [255, 80, 40], [40, 120, 255], [60, 220, 90]], np.float64)


def contact_sheet(capture: Capture, frames: Sequence[int], views: Sequence[int], with_masks: bool = True,
                  mask_alpha: float = 0.45) -> np.ndarray:
    """[rows * H, cols * W, 3] uint8 RGB: one row per frame (pairs of rows with masks if present)."""
    rows = []
    for f in frames:
        images = capture.chunk(f, 1, views)[0]
        rows.append(np.concatenate(list(images), axis=1))
        if with_masks and capture.has_ground_truth and "masks" in capture.group["gt"]:
            masks = capture.ground_truth_block("masks", f, 1, views)[0]
            tinted = images * (1 - mask_alpha) + CLASS_COLOURS[masks] * mask_alpha
            tinted[masks == 0] = images[masks == 0] * 0.35
            rows.append(np.concatenate(list(tinted.astype(np.uint8)), axis=1))
    return np.concatenate(rows, axis=0)


def write_contact_sheet(capture: Capture, path: Path, n_frames: int = 3, n_views: int = 6,
                        scale: int = 2) -> Path:
    """Evenly spaced frames and views, upscaled ``scale`` x for a readable picture."""
    frames = np.linspace(0, capture.n_frames - 1, n_frames).round().astype(int)
    views = np.linspace(0, capture.n_views - 1, n_views, endpoint=False).round().astype(int)
    sheet = contact_sheet(capture, frames, views)
    sheet = cv2.resize(sheet, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
    return path
