"""A symmetric, textureless object (plain cylinder): spinning it about its axis changes no depth,
so ICP must flag the ambiguity and leave that rotation to PGO instead of silently picking one."""


import numpy as np
import pytest

from storage.asset_store import AssetStore
from storage.capture_store import CaptureStore
from tasks.gt_predictions import NoiseModel, align_to_first_frame
from tasks.synth.capture import SynthConfig, write_synthetic_capture
from tasks.track import track_capture
from tasks.tracking_types import FLAG_DEGENERATE


@pytest.fixture(scope="module")
def cylinder(tmp_path_factory: pytest.TempPathFactory) -> dict:
    root = tmp_path_factory.mktemp("symmetric")
    assets = AssetStore(root / "assets")
    capture = write_synthetic_capture(CaptureStore(root / "captures"),
                                      SynthConfig(views=8, frames=150, size=80, seed=3, object="cylinder",
                                                  texture="plain", hands=1), "cyl")
    assert capture.attrs["object_symmetric"]
    summary = track_capture(capture, assets, from_gt_noise=NoiseModel(seed=0))
    track = assets.open_run("cyl", summary["run_id"], mode="r").read_stage("track")
    return {"capture": capture, "summary": summary, "track": track}


def test_ambiguity_is_flagged_per_frame_and_overall(cylinder: dict) -> None:
    track, summary = cylinder["track"], cylinder["summary"]
    degenerate = (track["flags"][:] & FLAG_DEGENERATE) != 0
    assert degenerate.mean() >= 0.9, degenerate.mean()
    assert summary["ambiguous"] and track.attrs["ambiguous"]
    assert summary["degenerate_frames"] == degenerate.sum()
    # The reported symmetry axis is the cylinder's axis (canonical z of the GT mesh).
    R0 = cylinder["capture"].group["gt"]["object_to_world"][0][:3, :3]
    axis = np.asarray(track.attrs["symmetry_axis"])
    assert abs(axis @ (R0 @ np.array([0.0, 0.0, 1.0]))) > np.cos(np.radians(5))


def test_only_the_observable_rotation_is_corrected(cylinder: dict) -> None:
    """The axis direction in world (what depth constrains) is accurate after ICP; the spin about
    the axis stays PGO's (ICP moved it by ~nothing) rather than an arbitrary ICP guess."""
    track = cylinder["track"]
    gt = align_to_first_frame(cylinder["capture"].group["gt"]["object_to_world"][:])
    icp, pgo = track["object_to_world_icp"][:], track["object_to_world_pgo"][:]
    axis = np.asarray(track.attrs["symmetry_axis"])
    tilt = np.degrees(np.arccos(np.clip(np.abs(np.einsum("nij,j,nik,k->n", icp[:, :3, :3], axis,
                                                         gt[:, :3, :3], axis)), -1, 1)))
    assert np.median(tilt) <= 1.0, np.median(tilt)
    # ICP's change to the PGO rotation has (almost) no component about the symmetry axis.
    from scipy.spatial.transform import Rotation

    change = Rotation.from_matrix(np.einsum("nji,njk->nik", pgo[:, :3, :3], icp[:, :3, :3])).as_rotvec()
    pgo_tilt = np.degrees(np.arccos(np.clip(np.abs(np.einsum("nij,j,nik,k->n", pgo[:, :3, :3], axis,
                                                             gt[:, :3, :3], axis)), -1, 1)))
    assert np.median(np.degrees(np.abs(change @ axis))) < 0.25 * np.median(pgo_tilt)
