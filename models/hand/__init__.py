"""MANO-layout hand model: built-in procedural hand (default) or official MANO pickles.

Quick use::

    from models.hand import hand_model
    hand = hand_model("right")                     # built-in, no data files
    hand = hand_model("left", source="/data/mano") # MANO_LEFT.pkl from a folder (or a file path)
    out = hand(betas, pose, transl)                # [B,10], [B,16,3] (or [B,48]), [B,3]
    out.vertices, out.joints, out.keypoints        # [B,V,3], [B,16,3], [B,21,3], metres
    hand.pose_preset("fist")                       # [16,3] axis-angle for this hand
    hand.faces, hand.part_labels, hand.parents     # [F,3] int64, [V] int64, list of 16

Conventions
-----------
* Parameters per hand (MANO layout): ``betas`` 10 shape coefficients, ``pose``
  16 x 3 axis-angle in MANO joint order (0 wrist = global orientation, 1-3
  index, 4-6 middle, 7-9 pinky, 10-12 ring, 13-15 thumb), ``transl`` 3. The
  global orientation rotates about the wrist joint, then ``transl`` is added.
  Zero pose = flat hand (MANO's ``flat_hand_mean=True``); there is no PCA pose
  space here.
* Rest frame of the built-in right hand (MANO-like): fingers along -x, back of
  the hand +y, thumb on +z, wrist joint at the origin. The left hand is the
  mirror through x = 0; mirror a right pose for the left hand with
  ``(x, y, z) -> (x, -y, -z)`` per joint.
* 21 keypoints (``KEYPOINT_NAMES``): the 16 joints in MANO order, then the
  fingertip vertices thumb, index, middle, ring, pinky (16-20).
  ``OPENPOSE_ORDER`` re-indexes them to the OpenPose/FreiHAND order.
* ``part_labels[v]`` is the joint whose segment skins vertex ``v`` the most
  (0 palm, 1 index proximal, ... 15 thumb distal); ``non_adjacent_part_pairs``
  lists the segment pairs to test for self-collision. In every preset those
  pairs keep > 1 mm vertex clearance at zero shape.
* Built-in shape components (``SHAPE_COMPONENTS``, beta = 1 is about one
  standard deviation): overall size, palm width, finger length, finger
  thickness, palm length, palm thickness, thumb length, thumb thickness,
  index-vs-ring length, little-finger length.
* Pose presets (``PRESET_NAMES``): flat, relaxed, fist, power_grasp, pinch,
  written as anatomical angles in :mod:`models.hand.poses` and converted with
  axes derived from the model's own rest joints.

Modules: ``lbs`` (forward pass), ``procedural`` (built-in hand),
``subdivision`` (cage/mesh utilities), ``mano_pickle`` (safe MANO reader),
``poses`` (presets), ``model`` (torch module), ``viz`` (CPU preview renderer).
"""

from .mano_pickle import ManoPickleError, load_mano_dict, load_mano_template
from .model import KEYPOINT_NAMES, OPENPOSE_ORDER, HandModel, HandOutput, hand_model, non_adjacent_part_pairs
from .poses import PRESET_NAMES, interpolate_pose, pose_preset
from .procedural import PARENTS, SHAPE_COMPONENTS, HandTemplate, procedural_hand

__all__ = [
    "HandModel", "HandOutput", "HandTemplate", "hand_model", "procedural_hand", "non_adjacent_part_pairs",
    "load_mano_template", "load_mano_dict", "ManoPickleError",
    "pose_preset", "interpolate_pose", "PRESET_NAMES",
    "KEYPOINT_NAMES", "OPENPOSE_ORDER", "PARENTS", "SHAPE_COMPONENTS",
]
