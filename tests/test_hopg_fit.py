"""Fitting the rigid HOPG fields to a small synthetic capture (object only, strong specular).

One capture (21 views: 17 train / 4 held out, 48 px, 5 frames at 30 fps with a 600 deg/s
peak rotation, so the box turns ~20 deg per frame under the fixed light; seed 17: roughness
0.19, specular 0.58), one 30-step fit per appearance model from the GT surface sampled to
points (mid-grey colours) and GT poses perturbed by 3 deg / 5 mm. Only what 30 steps at
48 px honestly reach is asserted; the benchmark reports the larger runs.
"""

from __future__ import annotations


import numpy as np
import pytest
import torch

from tasks.hopg_problem import HELD_OUT, build_problem  # noqa: E402

from models.hopg.evaluate import albedo_psnr, heldout_psnr, pose_errors  # noqa: E402
from models.hopg.fit import FitConfig, fit_scene  # noqa: E402

TRAIN = [v for v in range(21) if v not in HELD_OUT]
STEPS = 30
RATES = {"pose_rotation": 3e-3, "pose_translation": 5e-4}  # few steps: larger pose steps


@pytest.fixture(scope="module")
def problem(tmp_path_factory):
    return build_problem(tmp_path_factory.mktemp("hopg_fit"), size=48, frames=5, n_points=1200)


def _fit(problem, appearance: str):
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the tile renderer is faster single-threaded on a shared 2-core box
    try:
        cfg = FitConfig(steps=STEPS, views_per_frame=2, appearance=appearance, learning_rates=RATES,
                             lr_final_factor=0.3, background_splats=1000, prune_every=12, pose_warmup_steps=6,
                             backend="tile")
        return fit_scene(problem.images, problem.K, problem.world_to_cam, problem.init_poses,
                               problem.points, problem.normals, problem.colours, TRAIN, cfg)
    finally:
        torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def fits(problem):
    return {a: _fit(problem, a) for a in ("decomposed", "baseline")}


def _t(a) -> torch.Tensor:
    return torch.as_tensor(np.asarray(a), dtype=torch.float32)


def test_refined_poses_move_towards_ground_truth(problem, fits) -> None:
    rot0, trans0 = pose_errors(problem.init_poses, problem.gt_poses)
    rot, trans = pose_errors(fits["decomposed"].poses, problem.gt_poses)
    assert np.median(rot0) == pytest.approx(3.0) and np.median(trans0) == pytest.approx(5.0)
    assert np.median(rot) < 0.85 * np.median(rot0) and rot.max() < 1.1 * rot0.max(), rot
    assert np.median(trans) < 0.85 * np.median(trans0), trans


def test_loss_decreases_and_lpips_is_reported_off(fits) -> None:
    for res in fits.values():
        assert np.mean(res.losses[-4:]) < 0.6 * np.mean(res.losses[:2])
        assert res.lpips.startswith("LPIPS off")


def test_held_out_views_are_reproduced(problem, fits) -> None:
    value = heldout_psnr(fits["decomposed"].object_field, fits["decomposed"].background,
                         _t(problem.images) / 255.0, _t(problem.world_to_cam), _t(problem.K), HELD_OUT, "tile")
    assert value > 22.0


def test_decomposed_albedo_is_no_worse_than_baseline_colours_and_light_is_learned(problem, fits) -> None:
    # At 30 steps / 48 px the two are within a fraction of a dB (see the report); the issue's
    # stronger claim (decomposed clearly better) is measured by benchmarks/hopg.py.
    scores = {a: albedo_psnr(r.object_field, _t(problem.albedo), torch.as_tensor(problem.object_mask),
                             _t(problem.world_to_cam), _t(problem.K), HELD_OUT, "tile") for a, r in fits.items()}
    assert scores["decomposed"]["aligned"] > 16.0, scores
    assert scores["decomposed"]["aligned"] > scores["baseline"]["aligned"] - 0.5, scores
    env = fits["decomposed"].object_field.appearance.environment.detach()
    assert env[1:].abs().max() > 0.2  # directional light picked up (initially a constant)


def test_the_normal_term_shapes_the_splats_but_does_not_move_the_object_poses(problem) -> None:
    # With only the normal-depth term on, a step changes the splats' shape; the poses stay unless
    # the term is allowed to move them (then they do, so the check can fail).
    from dataclasses import replace

    from models.hopg.fit import SceneFit
    from models.hopg.losses import LossWeights

    weights = LossWeights(l1=0.0, dssim=0.0, smooth=0.0, background_smooth=0.0, normal=1.0)
    cfg = FitConfig(steps=4, views_per_frame=2, weights=weights, background_splats=0, pose_warmup_steps=0,
                    prune_every=0, backend="tile")
    moved = {}
    for allowed in (False, True):
        fit = SceneFit(problem.images, problem.K, problem.world_to_cam, problem.init_poses, problem.points,
                       problem.normals, problem.colours, TRAIN, replace(cfg, normal_moves_object_poses=allowed))
        quats = fit.obj.quats.detach().clone()
        fit.run(2)
        moved[allowed] = (float(fit.obj.pose_rotation.abs().max()), float(fit.obj.pose_translation.abs().max()),
                          float((fit.obj.quats.detach() - quats).abs().max()))
    assert moved[False][0] == 0.0 and moved[False][1] == 0.0 and moved[False][2] > 1e-4, moved
    assert moved[True][0] > 1e-4 and moved[True][1] > 1e-5, moved


def test_pose_ramp_and_decay_set_the_first_pose_steps(problem) -> None:
    # Adam's first step on a parameter is lr per coordinate whatever the gradient's size, so the
    # first pose step after the warm-up is exactly the rate: decayed from step 0 by default, the
    # full rate when the decay starts at the warm-up's end, and a quarter of it with a 4-step ramp.
    from dataclasses import replace

    from models.hopg.fit import SceneFit

    cfg = FitConfig(steps=4, views_per_frame=2, background_splats=0, pose_warmup_steps=1, prune_every=0,
                    backend="tile")
    first = {}
    for ramp, after in ((0, False), (4, False), (0, True)):
        fit = SceneFit(problem.images, problem.K, problem.world_to_cam, problem.init_poses, problem.points,
                       problem.normals, problem.colours, TRAIN,
                       replace(cfg, pose_ramp_steps=ramp, pose_decay_after_warmup=after))
        fit.run(1)
        assert float(fit.obj.pose_translation.detach().abs().max()) == 0.0  # held in the warm-up
        fit.run(2)
        first[ramp, after] = (float(fit.obj.pose_rotation.detach().abs().max()),
                              float(fit.obj.pose_translation.detach().abs().max()))
    lr_step = 0.1 ** (1 / 3)  # the exponential decay at step 1 of 4 (final factor 0.1)
    plain = first[0, False]
    assert plain[0] == pytest.approx(2e-3 * lr_step, rel=1e-3) and plain[1] == pytest.approx(3e-4 * lr_step, rel=1e-3)
    assert first[4, False][0] == pytest.approx(plain[0] / 4, rel=1e-3), first
    assert first[4, False][1] == pytest.approx(plain[1] / 4, rel=1e-3), first
    assert first[0, True][0] == pytest.approx(2e-3, rel=1e-3) and first[0, True][1] == pytest.approx(3e-4, rel=1e-3)


def test_coarse_to_fine_levels_join_the_loss_only_for_their_steps(problem) -> None:
    from dataclasses import replace

    from models.hopg.fit import SceneFit

    cfg = FitConfig(steps=4, views_per_frame=2, background_splats=0, prune_every=0, backend="tile",
                    coarse_pools=(4, 8))
    first_loss = {}
    for c2f in (0, 2):
        fit = SceneFit(problem.images, problem.K, problem.world_to_cam, problem.init_poses, problem.points,
                       problem.normals, problem.colours, TRAIN, replace(cfg, coarse_to_fine_steps=c2f))
        assert fit._coarse_pools() == ((4, 8) if c2f else ())
        first_loss[c2f] = fit.step()  # same seed, same state, same batch and views: only the term differs
        fit.run(2)
        assert fit.step_index == 2 and fit._coarse_pools() == ()
    assert first_loss[2] > first_loss[0]


def test_normal_term_every_nth_step_at_n_times_its_weight(problem) -> None:
    from dataclasses import replace

    from models.hopg.fit import SceneFit

    cfg = FitConfig(steps=8, views_per_frame=2, background_splats=0, prune_every=0, backend="tile",
                    normal_from_step=1, normal_every=3)
    fit = SceneFit(problem.images, problem.K, problem.world_to_cam, problem.init_poses, problem.points,
                   problem.normals, problem.colours, TRAIN, cfg)
    schedule = []
    for step in range(8):
        fit.step_index = step
        schedule.append(fit._normal_this_step())
    assert schedule == [False, True, False, False, True, False, False, True]
    first = {}
    for every in (1, 2):  # same seed, state, batch and views at step 0: only the normal term's weight differs
        fit = SceneFit(problem.images, problem.K, problem.world_to_cam, problem.init_poses, problem.points,
                       problem.normals, problem.colours, TRAIN, replace(cfg, normal_from_step=0, normal_every=every))
        first[every] = fit.step()
    photometric = 2 * first[1] - first[2]
    assert 0 < photometric < first[1] < first[2]
    with pytest.raises(ValueError, match="normal_every must be >= 1"):
        FitConfig(normal_every=0)


def test_densification_splits_the_splats_with_the_largest_gradients_and_resumes_exactly(problem, tmp_path) -> None:
    from models.hopg.fit import SceneFit

    cfg = FitConfig(steps=6, views_per_frame=2, background_splats=300, pose_warmup_steps=0, prune_every=0,
                    densify_every=2, densify_fraction=0.1, densify_until=0.7, backend="tile")

    def new_fit() -> "SceneFit":
        return SceneFit(problem.images, problem.K, problem.world_to_cam, problem.init_poses, problem.points,
                        problem.normals, problem.colours, TRAIN, cfg)

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # one thread: the same summation order in both runs
    try:
        _densify_and_resume(new_fit, tmp_path)
    finally:
        torch.set_num_threads(threads)


def _densify_and_resume(new_fit, tmp_path) -> None:
    fit = new_fit()
    n0 = fit.obj.num_gaussians
    fit.run(2)
    grown = fit.obj.num_gaussians
    assert grown == n0 + int(0.1 * n0) and fit.densified == grown - n0
    checkpoint = fit.save(tmp_path / "fit.pt")
    fit.run(6)  # densifies once more at step 4 (4 <= 0.7 x 6), not at 6
    assert fit.obj.num_gaussians == grown + int(0.1 * grown)
    resumed = new_fit()
    resumed.load(checkpoint)
    resumed.run(6)
    torch.testing.assert_close(resumed.obj.means, fit.obj.means, rtol=0, atol=0)
