"""The per-sequence HOPG job on a tiny synthetic capture with a hand (8 views, 6 frames, 40 px).

Checks what the job promises at any size: the hopg/ and export/ layouts, metrics against ground
truth, the hand moved no worse and collision-free after the offline phase, exact resume from a
checkpoint, and clear errors for missing inputs. The acceptance figures at the issue's size are
measured by benchmarks/hopg.py.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from models.hopg.fit import STATE_VERSION as FIT_STATE_VERSION
from models.hopg.ply import load_gaussian_columns
from storage.asset_store import AssetStore
from storage.capture_store import CaptureStore
from tasks.hopg import HOPG_STAGE, HopgProfile, run_hopg
from tasks.hopg_inputs import GtNoise, HopgInputError
from tasks.hopg_progress import progress_file_of, read_progress
from tasks.synth.capture import SynthConfig, write_synthetic_capture
from tasks.tracking_types import EXPORT_STAGE

PROFILE = HopgProfile("test", steps=6, views_per_frame=2, max_size=None, pose_warmup_steps=2, prune_every=0,
                      background_splats=300, collision_iterations=60, checkpoint_every=2, tsdf_voxel_m=0.004,
                      tsdf_frame_stride=2, backend="tile", sun_light=True)
NOISE = GtNoise(points=600, seed=1)


@pytest.fixture(scope="module")
def stores(tmp_path_factory):
    root = tmp_path_factory.mktemp("hopg_job")
    captures, assets = CaptureStore(root / "captures"), AssetStore(root / "assets")
    write_synthetic_capture(captures, SynthConfig(views=8, frames=6, size=40, hands=1, seed=4, object="box"), "cap")
    return captures, assets


@pytest.fixture(scope="module")
def cache(pytestconfig) -> Path:
    return pytestconfig.cache.mkdir("hopg_tetproxy")


def _run(stores, cache, profile: HopgProfile = PROFILE, **kw):
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # one thread: the same summation order in every run (and fastest here)
    try:
        return run_hopg("cap", stores[1], stores[0], profile=profile, from_gt_noise=NOISE, cache_dir=cache, **kw)
    finally:
        torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def job(stores, cache):
    return _run(stores, cache)


def test_job_commits_hopg_and_export_layouts(stores, job) -> None:
    run = stores[1].open_run("cap", job["run_id"])
    hopg = run.read_stage(HOPG_STAGE)
    assert hopg["object_to_world"].shape == (6, 4, 4)
    assert set(hopg["hands"].group_keys()) == {"right"}
    right = hopg["hands/right"]
    assert right["pose"].shape == (6, 16, 3) and right["vertices"].shape[0] == 6
    assert hopg["heldout_renders"].shape == (6, 4, 40, 40, 3) and hopg["heldout_renders"].attrs["views"] == [0, 2, 4, 6]
    assert "means" in hopg["fields/object"] and "colour_logit" in hopg["fields/background"]
    assert np.all(np.diff(hopg["losses"][:]) < 1.0)  # finite history
    live = read_progress(progress_file_of(run.path))  # the live record the CLI's bars and the dashboard read
    assert live is not None and live.step == live.total == 6 and live.loss == pytest.approx(hopg["losses"][-1])
    export = run.read_stage(EXPORT_STAGE)
    assert export["hand_meshes/right/vertices"].shape == right["vertices"].shape
    assert export["object_mesh/vertices"].shape[0] > 0
    ply = Path(job["object_gaussians_ply"])
    columns = load_gaussian_columns(ply)
    np.testing.assert_allclose(columns["x"], hopg["fields/object/means"][:, 0], atol=1e-6)
    assert Path(job["object_mesh_ply"]).is_file()
    import cv2

    preview = cv2.imread(job["preview_png"])
    assert preview is not None and preview.shape[0] >= 2 * 192  # scene row + hand overlay row
    assert run.stage_states[HOPG_STAGE] == "succeeded"
    assert run.attrs["metrics"]["hopg.heldout_psnr_db"] == pytest.approx(job["heldout_psnr_db"])


def test_job_metrics_against_ground_truth(job) -> None:
    for key in ("heldout_psnr_db", "heldout_ssim", "object_rotation_err_deg_after", "hand_mpvpe_mm_before",
                "hand_mpvpe_mm_after", "surface_accuracy_mm_median", "max_penetration_mm", "hand_jitter_mm"):
        assert np.isfinite(job[key]), key
    assert job["object_rotation_err_deg_before"] == pytest.approx(3.0)
    assert job["object_translation_err_mm_before"] == pytest.approx(5.0)
    assert job["heldout_psnr_db"] > 15.0
    assert job["max_penetration_mm"] <= 1.0  # the last offline collision phase
    # Six steps move the hand little; the offline phase may move it out of the object: never far.
    assert job["hand_mpvpe_mm_after"] < job["hand_mpvpe_mm_before"] + 2.0
    assert job["surface_accuracy_mm_median"] < 10.0


def test_job_ends_no_worse_on_held_out_views_than_its_input_object_poses(stores, job) -> None:
    assert job["object_pose_heldout_mse_final"] <= job["object_pose_heldout_mse_input"]
    assert job["object_pose_heldout_mse_final"] <= job["object_pose_heldout_mse_refined"]
    kept = job["object_frames_kept_from_input"]
    assert kept in range(7)
    run = stores[1].open_run("cap", job["run_id"])
    hopg = run.read_stage(HOPG_STAGE)
    choice = hopg.attrs["object_pose_choice"]
    assert ("all 6 frames" in choice) if kept == 0 else (f"{int(kept)} of 6 frames" in choice)
    # Each frame ends at the fit's own pose or at its input pose, and the record keeps both.
    final, refined, initial = (hopg[k][:] for k in ("object_to_world", "object_to_world_refined", "object_to_world_initial"))
    at_input = np.all(np.isclose(final, initial, atol=1e-6), axis=(1, 2))
    assert at_input.sum() == kept and np.allclose(final[~at_input], refined[~at_input], atol=1e-6)


def test_job_resumes_exactly_from_its_checkpoint(stores, cache, job) -> None:
    first = _run(stores, cache, seed=7, stop_after=3, collisions=False)
    assert first["stopped_at_step"] == 3 and Path(first["checkpoint"]).is_file()
    run = stores[1].open_run("cap", first["run_id"])
    assert not run.has_stage(HOPG_STAGE)
    resumed = _run(stores, cache, seed=7, collisions=False)
    assert resumed["run_id"] == first["run_id"] and resumed["resumed_from_step"] == 3
    assert not Path(first["checkpoint"]).exists()
    assert np.isfinite(resumed["max_penetration_mm"])  # measured even with the collision phase off
    straight = _run(stores, cache, replace(PROFILE, checkpoint_every=1000), seed=7, collisions=False)
    assert straight["run_id"] != resumed["run_id"] and straight["resumed_from_step"] == 0
    a = stores[1].open_run("cap", resumed["run_id"]).read_stage(HOPG_STAGE)
    b = stores[1].open_run("cap", straight["run_id"]).read_stage(HOPG_STAGE)
    for name in ("object_to_world", "hands/right/pose", "losses", "fields/object/appearance.albedo_logit"):
        np.testing.assert_array_equal(a[name][:], b[name][:], err_msg=name)  # bit for bit


def test_checkpoint_of_an_older_layout_is_refused_with_its_version(stores, cache) -> None:
    first = _run(stores, cache, seed=11, stop_after=1, collisions=False)
    ckpt = Path(first["checkpoint"])
    state = torch.load(ckpt, weights_only=True)
    del state["version"]  # what a checkpoint written before the epoch batch sampler looks like
    torch.save(state, ckpt)
    with pytest.raises(ValueError, match=rf"checkpoint layout version 1, this code writes {FIT_STATE_VERSION}"):
        _run(stores, cache, seed=11, collisions=False)
    run = stores[1].open_run("cap", first["run_id"])
    assert run.stage_states[HOPG_STAGE] == "failed"
    ckpt.unlink()


def test_job_without_tracking_outputs_names_the_missing_stage(stores, cache) -> None:
    with pytest.raises(HopgInputError, match=r"capture 'cap'.*track/"):
        run_hopg("cap", stores[1], stores[0], profile=PROFILE, cache_dir=cache)
    with pytest.raises(HopgInputError, match="nope"):
        run_hopg("nope", stores[1], stores[0], profile=PROFILE, cache_dir=cache)


def test_profile_learning_rates_reach_the_optimiser_and_explicit_rates_win(stores, cache) -> None:
    from tasks.hopg import PROFILES, build_fit
    from tasks.hopg_inputs import inputs_from_gt_noise

    capture = stores[0].open("cap")
    train = list(range(capture.n_views))
    inputs = inputs_from_gt_noise(capture, NOISE, None, train)
    prof = replace(PROFILE, learning_rates=dict(PROFILES["cpu"].learning_rates))
    lrs = lambda fit: {g["name"]: g["lr"] for g in fit.opt.param_groups}  # noqa: E731
    from_profile = lrs(build_fit(inputs, prof, 0, None, "decomposed", False, train, cache_dir=cache))
    assert from_profile["pose_rotation"] == prof.learning_rates["pose_rotation"]
    assert from_profile["pose_translation"] == prof.learning_rates["pose_translation"]
    override = lrs(build_fit(inputs, prof, 0, None, "decomposed", False, train, cache_dir=cache,
                             learning_rates={"pose_rotation": 1e-4}))
    assert override["pose_rotation"] == 1e-4
    assert override["pose_translation"] == prof.learning_rates["pose_translation"]


def test_fewer_steps_keep_the_schedule_phases_share() -> None:
    # The demo runs the cpu profile for 60 steps: with the full profile's 60-step warm-up its
    # poses would never move.
    from tasks.hopg import PROFILES

    cpu = PROFILES["cpu"]
    short = cpu.with_steps(cpu.steps // 5)
    assert short.steps == cpu.steps // 5
    assert short.pose_warmup_steps == round(cpu.pose_warmup_steps / 5) < short.steps
    assert short.coarse_to_fine_steps == round(cpu.coarse_to_fine_steps / 5)
    assert short.fit_config(0).pose_warmup_steps == short.pose_warmup_steps
    with pytest.raises(ValueError, match="steps must be >= 1"):
        cpu.with_steps(0)


def test_the_normal_term_does_not_move_the_hands_unless_allowed(stores, cache) -> None:
    # Only the normal-depth term on: the hand poses and the pose MLP stay put unless the term may
    # move them (then they do, so the check can fail).
    from models.hopg.losses import LossWeights
    from tasks.hopg import build_fit
    from tasks.hopg_inputs import inputs_from_gt_noise

    capture = stores[0].open("cap")
    train = list(range(capture.n_views))
    inputs = inputs_from_gt_noise(capture, NOISE, None, train)
    weights = LossWeights(l1=0.0, dssim=0.0, smooth=0.0, background_smooth=0.0, arap=0.0, laplacian=0.0, normal=1.0)
    moved = {}
    for allowed in (False, True):
        fit = build_fit(inputs, replace(PROFILE, pose_warmup_steps=0), 0, weights, "decomposed", False, train,
                        cache_dir=cache)
        fit.config = replace(fit.config, normal_moves_hands=allowed)
        side = fit.hands.hands[fit.hands.sides[0]]
        mlp = [p.detach().clone() for p in side.volumetric.deformation_mlp.parameters()]
        fit.run(2)
        mlp_moved = max(float((p.detach() - q).abs().max())
                        for p, q in zip(side.volumetric.deformation_mlp.parameters(), mlp))
        moved[allowed] = (float(side.hand_pose.detach().abs().max()), float(side.hand_transl.detach().abs().max()),
                          mlp_moved)
    assert moved[False] == (0.0, 0.0, 0.0), moved
    assert min(moved[True]) > 0.0, moved
