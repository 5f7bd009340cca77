"""HandModel: MANO-layout hand as a torch module (built-in hand or MANO pickles)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .lbs import lbs
from .mano_pickle import load_mano_template
from .poses import PRESET_NAMES, pose_preset
from .procedural import NUM_BETAS, NUM_JOINTS, HandTemplate, procedural_hand

# 21 keypoints: the 16 MANO joints in MANO order, then the fingertips.
KEYPOINT_NAMES: tuple[str, ...] = (
    "wrist",
    "index_mcp", "index_pip", "index_dip",
    "middle_mcp", "middle_pip", "middle_dip",
    "pinky_mcp", "pinky_pip", "pinky_dip",
    "ring_mcp", "ring_pip", "ring_dip",
    "thumb_cmc", "thumb_mcp", "thumb_ip",
    "thumb_tip", "index_tip", "middle_tip", "ring_tip", "pinky_tip",
)
# Indices into the 21 keypoints giving the OpenPose / FreiHAND order
# (wrist, thumb 1-4, index 1-4, middle 1-4, ring 1-4, pinky 1-4).
OPENPOSE_ORDER: tuple[int, ...] = (0, 13, 14, 15, 16, 1, 2, 3, 17, 4, 5, 6, 18, 10, 11, 12, 19, 7, 8, 9, 20)


@dataclass
class HandOutput:
    """vertices: [B, V, 3]; joints: [B, 16, 3]; keypoints: [B, 21, 3] (metres)."""

    vertices: torch.Tensor
    joints: torch.Tensor
    keypoints: torch.Tensor


class HandModel(torch.nn.Module):
    """MANO forward pass over a :class:`HandTemplate`.

    Parameters per hand: betas [B, 10], pose [B, 16, 3] axis-angle (joint 0 is
    the global orientation, applied about the wrist joint; MANO joint order),
    transl [B, 3] added last. Zero pose is the flat template (MANO with
    ``flat_hand_mean=True``).
    """

    def __init__(self, template: HandTemplate, device: torch.device | str | None = None,
                 dtype: torch.dtype = torch.float32) -> None:
        super().__init__()
        self.side = template.side
        self.parents: list[int] = [int(p) for p in template.parents]
        kw = dict(device=device, dtype=dtype)
        self.register_buffer("v_template", torch.tensor(template.v_template, **kw))
        self.register_buffer("shapedirs", torch.tensor(template.shapedirs, **kw))
        self.register_buffer("j_regressor", torch.tensor(template.j_regressor, **kw))
        self.register_buffer("weights", torch.tensor(template.weights, **kw))
        self.register_buffer("faces", torch.tensor(template.faces, dtype=torch.int64, device=device))
        self.register_buffer("tip_ids", torch.tensor(template.tip_ids, dtype=torch.int64, device=device))
        self.register_buffer(
            "part_labels", torch.tensor(template.weights.argmax(axis=1), dtype=torch.int64, device=device)
        )
        posedirs = None if template.posedirs is None else torch.tensor(template.posedirs, **kw)
        self.register_buffer("posedirs", posedirs)  # None for the built-in hand

    # ---- construction -------------------------------------------------------
    @classmethod
    def procedural(cls, side: str = "right", device=None, dtype: torch.dtype = torch.float32) -> "HandModel":
        """The built-in hand (cached template, no data files)."""
        return cls(procedural_hand(side), device=device, dtype=dtype)

    @classmethod
    def from_mano(cls, path: str | Path, side: str | None = None, device=None,
                  dtype: torch.dtype = torch.float32) -> "HandModel":
        """Official MANO pickle (``MANO_RIGHT.pkl`` / ``MANO_LEFT.pkl``), read safely."""
        return cls(load_mano_template(path, side), device=device, dtype=dtype)

    # ---- info ----------------------------------------------------------------
    @property
    def num_vertices(self) -> int:
        return int(self.v_template.shape[0])

    @property
    def parents_array(self) -> np.ndarray:
        """[16] int64 parent of each joint (-1 for the wrist)."""
        return np.array(self.parents, dtype=np.int64)

    def rest_joints(self, betas: torch.Tensor | None = None) -> torch.Tensor:
        """Rest-pose joints [B, 16, 3] (or [16, 3] when betas is None)."""
        if betas is None:
            return self.j_regressor @ self.v_template
        v = self.v_template + torch.einsum("bs,vcs->bvc", betas, self.shapedirs)
        return torch.einsum("jv,bvc->bjc", self.j_regressor, v)

    def pose_preset(self, name: str) -> torch.Tensor:
        """Named pose (one of ``PRESET_NAMES``) as a [16, 3] tensor for this model."""
        joints = self.rest_joints().detach().cpu().double().numpy()
        pose = pose_preset(name, joints, self.side)
        return torch.tensor(pose, dtype=self.v_template.dtype, device=self.v_template.device)

    # ---- forward ---------------------------------------------------------------
    def forward(self, betas: torch.Tensor | None = None, pose: torch.Tensor | None = None,
                transl: torch.Tensor | None = None, pose_blendshapes: bool = True) -> HandOutput:
        """Pose the hand. Any argument may be None (zeros); pose may be [B, 48].

        Returns :class:`HandOutput` with vertices [B, V, 3], joints [B, 16, 3]
        and keypoints [B, 21, 3] (see ``KEYPOINT_NAMES``).
        """
        given = [t for t in (pose, betas, transl) if t is not None]
        B = given[0].shape[0] if given else 1
        dt, dev = self.v_template.dtype, self.v_template.device
        if pose is None:
            pose = torch.zeros(B, NUM_JOINTS, 3, dtype=dt, device=dev)
        pose = pose.reshape(pose.shape[0], NUM_JOINTS, 3)
        if betas is None:
            betas = torch.zeros(B, NUM_BETAS, dtype=dt, device=dev)
        if transl is None:
            transl = torch.zeros(B, 3, dtype=dt, device=dev)
        nb = betas.shape[1]
        verts, joints = lbs(
            betas, pose, transl, self.v_template, self.shapedirs[..., :nb], self.j_regressor,
            self.weights, self.parents, self.posedirs if pose_blendshapes else None,
        )
        keypoints = torch.cat([joints, verts[:, self.tip_ids]], dim=1)
        return HandOutput(vertices=verts, joints=joints, keypoints=keypoints)


def non_adjacent_part_pairs(parents: list[int] | np.ndarray) -> list[tuple[int, int]]:
    """Segment pairs (a, b), a < b, that are not parent and child.

    With ``HandModel.part_labels`` these are the pairs to test for
    self-collision (e.g. fingertip vs palm, neighbouring fingers).
    """
    p = [int(x) for x in parents]
    return [(a, b) for a in range(len(p)) for b in range(a + 1, len(p)) if p[b] != a and p[a] != b]


def hand_model(side: str = "right", source: str | Path | None = None, device=None,
               dtype: torch.dtype = torch.float32) -> HandModel:
    """Hand model for ``side``; ``source`` None = built-in hand, else a MANO pickle path.

    ``source`` may be the pickle file itself or a folder containing
    ``MANO_RIGHT.pkl`` / ``MANO_LEFT.pkl``.
    """
    if source is None:
        return HandModel.procedural(side, device=device, dtype=dtype)
    p = Path(source)
    if p.is_dir():
        p = p / f"MANO_{side.upper()}.pkl"
    return HandModel.from_mano(p, side=side, device=device, dtype=dtype)


__all__ = ["HandModel", "HandOutput", "hand_model", "non_adjacent_part_pairs", "KEYPOINT_NAMES", "OPENPOSE_ORDER",
           "PRESET_NAMES"]
