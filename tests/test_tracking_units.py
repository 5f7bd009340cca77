"""Tracking back-end pieces on small exact inputs: PGO, window contracts, cameras, unprojection,
degeneracy handling, the host/ layout and the stage's error messages."""

from pathlib import Path

import cv2
import numpy as np
import pytest
import zarr
from scipy.spatial.transform import Rotation

from storage.asset_store import AssetStore
from storage.capture_store import CaptureStore
from tasks.gt_predictions import NoiseModel, trajectory_errors, window_predictions_from_gt
from tasks.icp import IcpConfig, camera_rays, point_to_plane_hessian, remove_degenerate_motion, unproject
from tasks.pose_graph import naive_chain, optimise_pose_graph, window_pairs
from tasks.synth.capture import SynthConfig, write_synthetic_capture
from tasks.synth.motion import object_trajectory
from tasks.track import track_capture
from tasks.tracking_types import (ArrayObservations, DepthCameras, FrameObservation, TrackingInputError,
                                  WindowPredictions, read_host_predictions, write_host_predictions)


@pytest.fixture(scope="module")
def trajectory() -> np.ndarray:
    return object_trajectory(60, 30.0, seed=5)


def test_pgo_and_chain_recover_exact_predictions(trajectory: np.ndarray) -> None:
    windows, _ = window_predictions_from_gt(trajectory, NoiseModel.exact())
    result = optimise_pose_graph(windows)
    err = trajectory_errors(result.object_to_world, trajectory)
    assert err["rotation_deg"].max() < 1e-3
    assert err["translation_m"].max() < 1e-6
    assert np.allclose(result.object_to_world[0, :3, :3], np.eye(3))  # gauge: canonical = first frame
    assert trajectory_errors(naive_chain(windows), trajectory)["rotation_deg"].max() < 1e-3
    assert not result.window_outlier.any()


def test_edges_are_all_pairs_of_every_window(trajectory: np.ndarray) -> None:
    windows, _ = window_predictions_from_gt(trajectory, NoiseModel.exact(), window_size=5)
    widx, i, j, rel, _ = window_pairs(windows)
    assert len(i) == windows.n_windows * 10 and np.all(j > i) and np.all(j - i <= 4)
    R = trajectory[:, :3, :3]
    assert np.allclose(rel, R[j] @ np.transpose(R[i], (0, 2, 1)), atol=1e-9)


def test_pgo_reports_the_outlier_windows(trajectory: np.ndarray) -> None:
    windows, outlier = window_predictions_from_gt(trajectory, NoiseModel(outlier_fraction=0.2, seed=1))
    result = optimise_pose_graph(windows)
    assert outlier.sum() == round(0.2 * windows.n_windows)
    assert np.array_equal(result.window_outlier, outlier)
    assert result.window_residual_deg[outlier].min() > 4 * result.window_residual_deg[~outlier].max()


def test_window_predictions_validate_shapes_and_coverage() -> None:
    eye = np.tile(np.eye(3), (2, 5, 1, 1))
    with pytest.raises(TrackingInputError, match="translations"):
        WindowPredictions(np.array([0, 1]), eye, np.zeros((2, 4, 3)), 6)
    with pytest.raises(TrackingInputError, match="in no window"):
        WindowPredictions(np.array([0, 5]), eye, np.zeros((2, 5, 3)), 11)


def test_depth_camera_scaling_keeps_projections() -> None:
    K = np.array([[[200.0, 0, 63.5], [0, 210.0, 47.5], [0, 0, 1]]])
    cams = DepthCameras.from_rig(K, np.zeros((1, 5)), np.eye(4)[None], (96, 128), (48, 64))
    point = np.array([0.03, -0.02, 0.5])
    full = K[0] @ point / point[2]
    half = cams.K[0] @ point / point[2]
    assert np.allclose((full[:2] + 0.5) / 2 - 0.5, half[:2])  # same spot, pixel-centre convention


def test_unprojection_honours_lens_distortion() -> None:
    K = np.array([[[90.0, 0, 31.5], [0, 90.0, 23.5], [0, 0, 1]]])
    dist = np.array([[-0.25, 0.08, 0.001, -0.002, 0.0]])
    w2c = np.eye(4)
    w2c[:3, 3] = [0.01, -0.02, 0.05]
    cams = DepthCameras(K, dist, w2c[None], 48, 64)
    depth = np.full((1, 48, 64), 0.6, np.float32)
    obs = FrameObservation(np.ones((1, 48, 64), np.float32), depth)
    points = unproject(obs, cams, camera_rays(cams), IcpConfig(lone_points=False)).points
    cam = points + w2c[:3, 3]
    pix = cv2.projectPoints(cam, np.zeros(3), np.zeros(3), K[0], dist[0])[0][:, 0]
    expected = np.stack(np.meshgrid(np.arange(1, 63), np.arange(1, 47)), -1).reshape(-1, 2)
    assert len(points) == len(expected)  # the border has no four neighbours
    assert np.abs(pix - expected).max() < 1e-3
    assert np.allclose(cam[:, 2], 0.6)


def test_speckled_depth_keeps_every_masked_pixel_facing_its_camera() -> None:
    """The stereo filter leaves HOST's depth speckled: lone pixels are kept (the grid test alone
    would drop them all), at their true positions, with normals towards the camera."""
    K = np.array([[[90.0, 0, 31.5], [0, 90.0, 23.5], [0, 0, 1]]])
    w2c = np.eye(4)
    w2c[:3, 3] = [0.01, -0.02, 0.05]
    cams = DepthCameras(K, np.zeros((1, 5)), w2c[None], 48, 64)
    ys, xs = np.mgrid[:48, :64]
    depth = np.where((ys + xs) % 2 == 0, 0.6, 0.0).astype(np.float32)[None]  # a checkerboard of holes
    obs = FrameObservation(np.ones((1, 48, 64), np.float32), depth)
    assert len(unproject(obs, cams, camera_rays(cams), IcpConfig(lone_points=False)).points) == 0
    frame = unproject(obs, cams, camera_rays(cams), IcpConfig())
    assert len(frame.points) == int((depth > 0).sum())
    cam = frame.points + w2c[:3, 3]
    assert np.allclose(cam[:, 2], 0.6)
    centre = -w2c[:3, 3]
    assert np.all(np.sum(frame.normals * (centre - frame.points), axis=1) > 0)
    assert np.allclose(np.linalg.norm(frame.normals, axis=1), 1.0)


def test_degenerate_rotation_is_left_to_the_initial_pose() -> None:
    # A cylinder about z: rotation about z (and nothing else) is unobservable for point-to-plane.
    angles = np.linspace(0, 2 * np.pi, 90, endpoint=False)
    z = np.linspace(-0.05, 0.05, 21)
    a, zz = np.meshgrid(angles, z)
    normals = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], -1).reshape(-1, 3)
    points = 0.03 * normals + np.stack([np.zeros_like(zz), np.zeros_like(zz), zz], -1).reshape(-1, 3)
    H, c, L = point_to_plane_hessian(points, normals)
    init = np.eye(4)
    est = np.eye(4)
    est[:3, :3] = Rotation.from_rotvec([0.01, 0.0, 0.2]).as_matrix()
    out, ratio, weak = remove_degenerate_motion(init, est, H, c, L, 0.06, 0.3)
    assert ratio[0] < 1e-6 and abs(weak[2]) > 0.999
    kept = Rotation.from_matrix(out[:3, :3]).as_rotvec()
    assert abs(kept[2]) < 1e-9 and abs(kept[0] - 0.01) < 1e-3  # tilt kept, spin removed


def test_host_layout_round_trip(tmp_path: Path, trajectory: np.ndarray) -> None:
    windows, _ = window_predictions_from_gt(trajectory, NoiseModel(seed=2))
    windows.rotation_conf = np.full((windows.n_windows, 5), 0.5)
    cams = DepthCameras(np.tile(np.eye(3), (2, 1, 1)), np.zeros((2, 5)), np.tile(np.eye(4), (2, 1, 1)), 8, 6)
    rng = np.random.default_rng(0)
    obs = ArrayObservations(cams, rng.random((60, 2, 8, 6), dtype=np.float32),
                            rng.random((60, 2, 8, 6), dtype=np.float32))
    group = zarr.open_group(str(tmp_path / "host.zarr"), mode="w")
    write_host_predictions(group, windows, obs)
    back, back_obs = read_host_predictions(zarr.open_group(str(tmp_path / "host.zarr"), mode="r"), "test")
    assert np.array_equal(back.rotations, windows.rotations) and np.array_equal(back.translations, windows.translations)
    assert np.allclose(back.rotation_conf, 0.5) and back.translation_conf is None
    assert np.array_equal(back_obs.frame(7).depth, obs.depth[7])
    del group["depth"]
    with pytest.raises(TrackingInputError, match="host/ lacks depth"):
        read_host_predictions(group, "test")


def test_track_capture_without_host_outputs_names_the_capture(tmp_path: Path) -> None:
    captures = CaptureStore(tmp_path / "captures")
    write_synthetic_capture(captures, SynthConfig(views=2, frames=6, size=32, hands=0, object="box"), "tiny")
    with pytest.raises(TrackingInputError, match="'tiny'.*host/"):
        track_capture("tiny", AssetStore(tmp_path / "assets"), captures)
    with pytest.raises(TrackingInputError, match="'nope'"):
        track_capture("nope", AssetStore(tmp_path / "assets"), captures)


def test_a_wrong_first_window_cannot_capture_the_gauge(trajectory: np.ndarray) -> None:
    """Frame 0 is only in window 0: when that window is wrong, frame 0 is reported unsupported and
    the rest of the trajectory stays consistent (up to the canonical rotation nothing can fix)."""
    windows, _ = window_predictions_from_gt(trajectory, NoiseModel(rotation_noise_deg=0.5, outlier_fraction=0.0,
                                                                   rotation_drift_deg_per_frame=0.0, seed=3))
    windows.rotations[0, 1:] = Rotation.random(4, random_state=1).as_matrix()
    windows.rotations[1:3, 1:] = Rotation.random(8, random_state=2).as_matrix().reshape(2, 4, 3, 3)
    result = optimise_pose_graph(windows)
    assert result.window_outlier[:3].all() and not result.window_outlier[3:].any()
    assert np.flatnonzero(result.unsupported).tolist() == [0, 1, 2]
    err = trajectory_errors(result.object_to_world, trajectory, "fit", slice(3, None))["rotation_deg"]
    assert np.median(err) < 1.0


def test_confidences_weight_and_silence_predictions(trajectory: np.ndarray) -> None:
    """Zero rotation confidence silences a wrong window; frames without any translation
    confidence are interpolated instead of leaving the graph ill-posed."""
    windows, outlier = window_predictions_from_gt(trajectory, NoiseModel(outlier_fraction=0.0, seed=4))
    windows.rotations[10, 1:] = Rotation.random(4, random_state=3).as_matrix()
    windows.rotation_conf = np.ones((windows.n_windows, 5))
    windows.rotation_conf[10] = 0.0
    windows.translation_conf = np.ones((windows.n_windows, 5))
    for k, w in enumerate(windows.window_starts):
        if 0 <= 30 - w < 5:
            windows.translation_conf[k, 30 - w] = 0.0
    result = optimise_pose_graph(windows)
    assert np.median(trajectory_errors(result.object_to_world, trajectory, "fit")["rotation_deg"]) < 2.0
    assert np.linalg.norm(result.object_to_world[30, :3, 3] - trajectory[30, :3, 3]) < 0.01


def test_lone_pixels_at_a_depth_edge_are_dropped() -> None:
    """A pixel whose neighbour is a depth jump away may blend two surfaces: it is not kept alone."""
    K = np.array([[[90.0, 0, 31.5], [0, 90.0, 23.5], [0, 0, 1]]])
    cams = DepthCameras(K, np.zeros((1, 5)), np.eye(4)[None], 48, 64)
    depth = np.zeros((1, 48, 64), np.float32)
    depth[0, 10, 10], depth[0, 10, 11] = 0.6, 0.7  # two lone pixels 10 cm apart
    depth[0, 30, 30] = 0.6  # a lone pixel with no neighbour
    obs = FrameObservation(np.ones((1, 48, 64), np.float32), depth)
    frame = unproject(obs, cams, camera_rays(cams), IcpConfig())
    assert len(frame.points) == 1 and np.allclose(frame.points[0, 2], 0.6)
