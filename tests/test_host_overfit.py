"""The tiny HOST overfits one synthetic chunk: its loss falls 10x within a bounded number of steps.

The step budget is sized so this takes well under 2 minutes on 2 idle cores; wall time itself is
not asserted (timing belongs in benchmarks/host.py, not in pass/fail tests).
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F

from models.host import HOSTLoss, HOSTTargets, LossOutput
from models.host.testing import micro_config
from storage.capture_store import CaptureStore
from tasks.synth.capture import SynthConfig, write_synthetic_capture

VIEWS, FRAMES, SIZE = 2, 3, 32  # 64 px renders, learnt at 32 px
MAX_STEPS = 200


def _chunk(tmp: Path) -> tuple[dict[str, torch.Tensor], HOSTTargets]:
    cap = write_synthetic_capture(CaptureStore(tmp), SynthConfig(views=VIEWS, frames=FRAMES, size=64), "c")
    views = list(range(VIEWS))
    images = torch.from_numpy(cap.chunk(0, FRAMES, views)).permute(0, 1, 4, 2, 3)[None]  # [1, F, V, 3, 64, 64]

    def dense(name: str) -> torch.Tensor:  # gt at the network resolution (nearest keeps depth 0 = invalid)
        a = torch.from_numpy(cap.ground_truth_block(name, 0, FRAMES, views)).float()
        return F.interpolate(a.flatten(0, 1)[:, None], size=(SIZE, SIZE), mode="nearest").reshape(
            1, FRAMES, VIEWS, SIZE, SIZE)

    gt, cams = cap.group["gt"], cap.cameras
    inputs = {"images": images, "K": torch.from_numpy(cams.K[views]).float()[None],
              "world_to_cam": torch.from_numpy(cams.world_to_cam[views]).float()[None]}
    hands = gt["hands"]
    targets = HOSTTargets(
        depth=dense("depth"), world_to_cam=inputs["world_to_cam"], masks=dense("masks").long(),
        object_to_world=torch.from_numpy(gt["object_to_world"][:FRAMES]).float()[None],
        hand_betas=torch.from_numpy(hands["betas"][:]).float()[None],
        hand_pose=torch.from_numpy(hands["pose"][:FRAMES]).float()[None],
        hand_trans=torch.from_numpy(hands["trans"][:FRAMES]).float()[None],
        hand_present=torch.from_numpy(hands["present"][:FRAMES])[None])
    return inputs, targets


def _fit(loss: LossOutput) -> float:
    """The non-negative part of the objective (the confidence term -alpha log c can go below 0), with
    the mask's cross-entropy (its soft Dice, bounded by 1 and trained alongside, is not a 10x measure
    for a 32 px model whose smallest class is a few pixels)."""
    t = loss.terms
    t = {k: v.detach() for k, v in t.items()}
    return float(0.5 * (t["depth_reg"] + t["depth_grad"]) + 0.5 * (t["point_reg"] + t["point_grad"])
                 + t["mask_ce"] + t["obj"] + t["hand"])


def test_tiny_overfits_one_synthetic_chunk_10x_within_the_step_budget(tmp_path: Path) -> None:
    torch.manual_seed(0)
    inputs, targets = _chunk(tmp_path)
    model = micro_config(image_size=SIZE).setup()
    criterion = HOSTLoss()
    opt = torch.optim.AdamW(model.parameters(), lr=5e-3, weight_decay=0.0)
    first, best, steps = None, float("inf"), 0
    for steps in range(1, MAX_STEPS + 1):
        loss = criterion(model(**inputs), targets)
        value = _fit(loss)
        first = value if first is None else first
        best = min(best, value)
        if first / best >= 10.0:
            break
        opt.zero_grad()
        loss.total.backward()
        opt.step()
    assert first / best >= 10.0, f"loss {first:.3f} -> {best:.3f} only after {steps} steps"
