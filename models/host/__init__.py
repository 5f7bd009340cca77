"""HOST: Hand-Object Spatiotemporal Transformer (paper section 3.1 and supplementary).

Quick use::

    from models.host import host_config, HOSTLoss, HOSTTargets, load_vggt, save_checkpoint
    model = host_config("tiny").setup()                 # or host_config("paper", attention="global")
    out = model(images, K, world_to_cam, frame_ids)     # [B,F,V,3,H,W], [B,V,3,3], [B,V,4,4], [B,F]
    loss = HOSTLoss()(out, HOSTTargets(depth=..., masks=..., object_to_world=..., hand_pose=...))
    model, report = load_vggt("/weights/vggt/model.pt") # paper preset initialised from VGGT-1B

Modules: ``config`` (presets), ``network`` (HOST, HOSTOutput), ``aggregator`` (factorized /
global attention), ``embeddings`` and ``dinov2`` (patch, camera-ray and time tokens), ``layers``,
``heads`` (DPT, pose), ``losses``, ``rotations``, ``geometry``, ``vggt`` (weight mapping),
``checkpoint``.
"""

from .checkpoint import load_checkpoint, read_checkpoint, save_checkpoint
from .config import PRESETS, HOSTConfig, host_config
from .losses import HOSTLoss, HOSTTargets, LossOutput, LossWeights
from .network import HAND_ORDER, HOST, HOSTOutput, count_parameters
from .vggt import VGGTLoadReport, load_vggt, map_vggt_state_dict

__all__ = [
    "HOST", "HOSTOutput", "HOSTConfig", "PRESETS", "host_config", "HAND_ORDER", "count_parameters",
    "HOSTLoss", "HOSTTargets", "LossOutput", "LossWeights",
    "load_vggt", "map_vggt_state_dict", "VGGTLoadReport",
    "save_checkpoint", "load_checkpoint", "read_checkpoint",
]
