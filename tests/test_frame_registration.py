"""Object motion from registering the point maps: window rotations that carry no motion (HOST's
pose head on an unseen object) are replaced by registered ones close to the truth."""

from __future__ import annotations

import numpy as np
import pytest

from storage.capture_store import CaptureStore
from tasks.frame_registration import register_windows
from tasks.gt_predictions import GroundTruthObservations, NoiseModel, align_to_first_frame, trajectory_errors
from tasks.pose_graph import optimise_pose_graph
from tasks.synth.capture import SynthConfig, write_synthetic_capture
from tasks.track import TrackConfig
from tasks.tracking_types import WindowPredictions

DEPTH_NOISE = NoiseModel(rotation_noise_deg=0.0, translation_noise_m=0.0, outlier_fraction=0.0, depth_noise_m=0.002,
                         depth_missing_fraction=0.05, seed=0)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    store = CaptureStore(tmp_path_factory.mktemp("registration"))
    capture = write_synthetic_capture(store, SynthConfig(views=8, frames=12, size=80, seed=3, object="box",
                                                         texture="checker", hands=1, supersample=1), "box")
    gt = np.asarray(capture.group["gt"]["object_to_world"][:], np.float64)
    starts = np.arange(0, 12 - 4)
    # What HOST's pose head gives on an object it does not know: no motion at all.
    blind = WindowPredictions(starts, np.tile(np.eye(3), (len(starts), 5, 1, 1)),
                              gt[starts[:, None] + np.arange(5)[None], :3, 3], 12)
    return capture, gt, blind


def _window_errors(windows: WindowPredictions, gt: np.ndarray) -> np.ndarray:
    errs = []
    for w, s in enumerate(windows.window_starts):
        for k in range(1, windows.window_size):
            true = gt[s + k, :3, :3] @ gt[s, :3, :3].T
            cos = (np.trace(windows.rotations[w, k] @ true.T) - 1) / 2
            errs.append(np.degrees(np.arccos(np.clip(cos, -1, 1))))
    return np.asarray(errs)


def test_registration_recovers_the_window_rotations_and_pgo_follows(scene) -> None:
    capture, gt, blind = scene
    source = GroundTruthObservations(capture, DEPTH_NOISE, with_colours=False)
    windows, report = register_windows(blind, source, TrackConfig().icp)
    before, after = _window_errors(blind, gt), _window_errors(windows, gt)
    assert np.median(before) > 3.0  # the object turns: identity is wrong
    assert report.registered[:, 1:].mean() > 0.8
    assert np.median(after[report.registered[:, 1:].reshape(-1)]) < 1.0, after
    truth = align_to_first_frame(gt)
    pgo_blind = trajectory_errors(optimise_pose_graph(blind).object_to_world, truth)["rotation_deg"]
    pgo = trajectory_errors(optimise_pose_graph(windows).object_to_world, truth)["rotation_deg"]
    assert np.median(pgo) < 1.0 and np.median(pgo) < 0.25 * np.median(pgo_blind), (np.median(pgo), np.median(pgo_blind))


def test_frames_without_object_points_keep_the_predictions(scene) -> None:
    """No object in the masks (an empty rig): nothing registers, the windows come back unchanged."""
    capture, gt, blind = scene

    class NoObject:
        def __init__(self, source):
            self.source, self.cameras, self.n_frames = source, source.cameras, source.n_frames

        def frame(self, f):
            obs = self.source.frame(f)
            obs.mask_prob[:] = 0.0
            return obs

    windows, report = register_windows(blind, NoObject(GroundTruthObservations(capture, DEPTH_NOISE, False)))
    assert not report.registered.any()
    np.testing.assert_array_equal(windows.rotations, blind.rotations)
