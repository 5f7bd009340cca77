"""HOPG never leaves the object worse than its input: per frame, keep the better object pose.

Why: the photometric fit can pull a frame's object pose away from a good tracked pose (a hard
shadow, a hand hiding most of the object, a symmetry). Ground truth is not there on a real
capture, so the judge is the held-out views, which the fit never saw: in each frame the scene is
rendered once with the refined object pose and once with the input (tracked) pose, everything
else as fitted, and the pose whose renders are closer to the captured images stays. A frame
that goes back to its input pose has its pose delta set to zero (``ObjectField.poses`` is the
input pose times exp(delta)).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .scene import render_frame


@dataclass
class PoseChoice:
    """What :func:`keep_better_object_poses` decided.

    Attributes:
        kept_input: Frames whose input pose was kept. [K] int
        refined_mse: Held-out mean squared error per frame with the refined poses. [F]
        input_mse: The same with the input poses. [F]
        renders: The held-out display renders of the poses kept, clamped to [0, 1] (what the job's
            evaluation would render again). [F, V, H, W, 3]
    """

    kept_input: np.ndarray
    refined_mse: np.ndarray
    input_mse: np.ndarray
    renders: torch.Tensor | None = None

    def metrics(self) -> dict[str, float]:
        """The job's metrics: how many frames kept their input pose, and the held-out error of the
        poses the job ends with against the input poses' (so "no worse" is visible)."""
        final = np.minimum(self.refined_mse, self.input_mse)
        return {"object_frames_kept_from_input": float(len(self.kept_input)),
                "object_pose_heldout_mse_refined": float(self.refined_mse.mean()),
                "object_pose_heldout_mse_input": float(self.input_mse.mean()),
                "object_pose_heldout_mse_final": float(final.mean())}

    def summary(self) -> str:
        n = len(self.refined_mse)
        if len(self.kept_input) == 0:
            return f"refined object poses kept in all {n} frames (held-out error lower than the input poses')"
        return (f"input object poses kept in {len(self.kept_input)} of {n} frames (frames "
                f"{self.kept_input.tolist()}): their held-out error was lower than the refined poses'")


@torch.no_grad()
def heldout_renders(fit, views: list[int]) -> tuple[torch.Tensor, np.ndarray]:
    """The fitted scene's display renders in ``views``, clamped to [0, 1], [F, V, H, W, 3], and
    their mean squared error per frame against the captured images, [F] (``fit``: a
    :class:`~models.hopg.fit.SceneFit`)."""
    errors = np.zeros(fit.n_frames)
    images = []
    for f in range(fit.n_frames):
        r = render_frame(fit.obj, fit.background, f, fit.w2c[views], fit.K[views], fit.width, fit.height,
                         fit.config.backend, hands=fit.hands, hand_sides=fit.sides_in(f),
                         antialias=fit.config.antialias, sun=fit.sun)
        images.append(r.image.clamp(0, 1))
        errors[f] = float(((images[-1] - fit.target[f, views]) ** 2).mean())
    return torch.stack(images), errors


@torch.no_grad()
def keep_better_object_poses(fit, views: list[int]) -> PoseChoice:
    """Per frame, keep the refined object pose or go back to the input one, whichever renders the
    held-out ``views`` closer to the images (ties keep the refined pose); updates ``fit`` in place."""
    if not views:
        raise ValueError("keep_better_object_poses needs held-out views to judge the poses by")
    obj = fit.obj
    refined_images, refined = heldout_renders(fit, views)
    rotation, translation = obj.pose_rotation.detach().clone(), obj.pose_translation.detach().clone()
    obj.pose_rotation.zero_()
    obj.pose_translation.zero_()
    initial_images, initial = heldout_renders(fit, views)
    keep = torch.as_tensor(refined <= initial, device=rotation.device)
    obj.pose_rotation.copy_(torch.where(keep[:, None], rotation, torch.zeros_like(rotation)))
    obj.pose_translation.copy_(torch.where(keep[:, None], translation, torch.zeros_like(translation)))
    renders = torch.where(keep.to(refined_images.device)[:, None, None, None, None], refined_images, initial_images)
    return PoseChoice(np.nonzero(~keep.cpu().numpy())[0], refined, initial, renders)


__all__ = ["PoseChoice", "heldout_renders", "keep_better_object_poses"]
