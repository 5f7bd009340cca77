"""HOST heads, one per file: dense DPT decoders (``dpt``) and kinematic pose heads (``pose``)."""

from .dpt import DPTHead, DenseHeads
from .pose import EntityPoseHead, HandHead, ObjectHead, PoseHeads

__all__ = ["DPTHead", "DenseHeads", "EntityPoseHead", "HandHead", "ObjectHead", "PoseHeads"]
