"""HOPG keeps, per frame, the object pose whose held-out renders match the images better."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from models.hopg.fit import FitConfig, SceneFit
from models.hopg.pose_choice import keep_better_object_poses
from models.hopg.rigid import se3_exp
from tasks.hopg_inputs import project_colours
from tasks.hopg_problem import HELD_OUT, build_problem

TRAIN = [v for v in range(21) if v not in HELD_OUT]


@pytest.fixture(scope="module")
def problem(tmp_path_factory):
    return build_problem(tmp_path_factory.mktemp("pose_choice"), size=48, frames=4, n_points=1200)


def test_each_frame_keeps_the_pose_closer_to_the_truth_judged_by_held_out_views_alone(problem) -> None:
    gt = torch.as_tensor(problem.gt_poses)
    gen = torch.Generator().manual_seed(0)
    axis = torch.nn.functional.normalize(torch.randn(4, 3, generator=gen, dtype=torch.float64), dim=-1)
    move = torch.nn.functional.normalize(torch.randn(4, 3, generator=gen, dtype=torch.float64), dim=-1)
    xi = torch.cat([np.deg2rad(12.0) * axis, 0.015 * move], dim=-1)  # 12 deg, 15 mm per frame
    better = torch.tensor([True, False, True, False])  # refining frames 0 and 2 reaches the truth
    # Input poses: off the truth by exp(-xi) where refining helps, exact where it hurts; the
    # "refined" deltas are xi everywhere, so the refined poses are exact at 0, 2 and off at 1, 3.
    initial = torch.where(better[:, None, None], gt @ se3_exp(-xi), gt)
    # A scene the model explains, standing in for a fitted one: the capture on black (the model has
    # no background field) and the 3DGS colour model, its DC from the images at the true poses.
    images = problem.images * problem.object_mask[..., None]
    colours = project_colours(problem.points, problem.normals, problem.gt_poses, images, problem.K,
                              problem.world_to_cam, TRAIN)
    fit = SceneFit(images, problem.K, problem.world_to_cam, initial.numpy(), problem.points, problem.normals,
                   colours, TRAIN, FitConfig(steps=1, appearance="baseline", background_splats=0, backend="tile"))
    with torch.no_grad():
        fit.obj.pose_rotation.copy_(xi[:, :3])
        fit.obj.pose_translation.copy_(xi[:, 3:])
    choice = keep_better_object_poses(fit, list(HELD_OUT))
    assert choice.kept_input.tolist() == [1, 3]
    assert (choice.refined_mse[[0, 2]] < choice.input_mse[[0, 2]]).all()
    final = fit.obj.poses().detach().double()
    assert torch.allclose(final, gt, atol=1e-5)  # every frame ends at the truth
    m = choice.metrics()
    assert m["object_frames_kept_from_input"] == 2
    assert m["object_pose_heldout_mse_final"] < min(m["object_pose_heldout_mse_refined"], m["object_pose_heldout_mse_input"])
    # The renders it hands on to the job's evaluation are those of the poses it kept.
    from models.hopg.pose_choice import heldout_renders

    again, mse = heldout_renders(fit, list(HELD_OUT))
    torch.testing.assert_close(choice.renders, again)
    np.testing.assert_allclose(mse, np.minimum(choice.refined_mse, choice.input_mse), rtol=1e-6)
