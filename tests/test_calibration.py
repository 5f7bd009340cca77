"""Calibration formats: exact round trips, the COLMAP models, and clear refusals."""

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from storage.calibration import read_calibration, read_colmap, write_calibration
from storage.cameras import CalibrationError, CameraRig


def random_rig(n: int = 5, seed: int = 0) -> CameraRig:
    rng = np.random.default_rng(seed)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.random(n, random_state=seed).as_matrix()
    T[:, :3, 3] = rng.normal(scale=0.5, size=(n, 3))
    K = np.zeros((n, 3, 3))
    K[:, 0, 0] = rng.uniform(300, 900, n)
    K[:, 1, 1] = K[:, 0, 0] * rng.uniform(0.98, 1.02, n)
    K[:, 0, 2] = rng.uniform(300, 340, n)
    K[:, 1, 2] = rng.uniform(230, 250, n)
    K[:, 2, 2] = 1.0
    dist = rng.normal(scale=0.02, size=(n, 5))
    dist[0] = 0.0  # a camera without distortion (COLMAP PINHOLE)
    dist[1, 4] = 0.0  # k3 = 0 (COLMAP OPENCV)
    names = ["01", "02", "cam_left", "cam-right", "7"][:n]
    return CameraRig(names, K, dist, T, [640] * n, [480] * n, fps=30.0)


@pytest.mark.parametrize("fmt", ["hostpg-json", "easymocap-yaml", "colmap-text"])
def test_round_trip_preserves_cameras_to_1e9(tmp_path: Path, fmt: str) -> None:
    rig = random_rig()
    write_calibration(rig, tmp_path, fmt)
    back, detected = read_calibration(tmp_path)
    assert detected == fmt
    assert back.names == rig.names
    np.testing.assert_allclose(back.K, rig.K, atol=1e-9, rtol=0)
    np.testing.assert_allclose(back.dist, rig.dist, atol=1e-9, rtol=0)
    np.testing.assert_allclose(back.world_to_cam, rig.world_to_cam, atol=1e-9, rtol=0)
    assert list(back.width) == [640] * 5 and list(back.height) == [480] * 5


def test_colmap_models_map_onto_opencv_conventions(tmp_path: Path) -> None:
    (tmp_path / "cameras.txt").write_text(
        "# comment\n1 SIMPLE_RADIAL 640 480 500 320.5 240.5 0.1\n2 PINHOLE 640 480 510 520 300 200\n"
        "3 RADIAL 640 480 400 320 240 0.1 -0.05\n")
    (tmp_path / "images.txt").write_text(
        "# comment\n1 1 0 0 0 0.1 0.2 0.3 1 camA/000000.png\n\n"
        "2 0.7071067811865476 0 0.7071067811865476 0 0 0 1 2 camB.jpg\n1.0 2.0 -1\n"
        "3 1 0 0 0 0 0 0 3 camC/000000.png\n\n4 1 0 0 0 0 0 0 1 camA/000001.png\n\n")
    rig = read_colmap(tmp_path)
    assert rig.names == ["camA", "camB", "camC"]  # later frames of camA do not add a camera
    np.testing.assert_allclose(rig.K[0], [[500, 0, 320], [0, 500, 240], [0, 0, 1]])  # 0.5 px shift
    np.testing.assert_allclose(rig.dist[0], [0.1, 0, 0, 0, 0])
    np.testing.assert_allclose(rig.dist[2], [0.1, -0.05, 0, 0, 0])
    np.testing.assert_allclose(rig.world_to_cam[0, :3, 3], [0.1, 0.2, 0.3])
    np.testing.assert_allclose(rig.world_to_cam[1, :3, :3], Rotation.from_euler("y", 90, degrees=True).as_matrix(), atol=1e-12)


def test_colmap_unsupported_model_is_named(tmp_path: Path) -> None:
    (tmp_path / "cameras.txt").write_text("1 FOV 640 480 500 500 320 240 0.9\n")
    (tmp_path / "images.txt").write_text("1 1 0 0 0 0 0 0 1 a.png\n\n")
    with pytest.raises(CalibrationError, match=r"cameras.txt:1: unsupported camera model 'FOV'"):
        read_colmap(tmp_path)


def test_no_or_several_calibrations_are_refused(tmp_path: Path) -> None:
    with pytest.raises(CalibrationError, match="no calibration found"):
        read_calibration(tmp_path)
    rig = random_rig()
    write_calibration(rig, tmp_path, "hostpg-json")
    write_calibration(rig, tmp_path, "colmap-text")
    with pytest.raises(CalibrationError, match="several calibrations"):
        read_calibration(tmp_path)


def test_easymocap_rodrigues_only_extrinsics_are_read(tmp_path: Path) -> None:
    """Older EasyMocap files carry only the Rodrigues vector R_<name>, no Rot_<name>."""
    import cv2

    rig = random_rig(3)
    write_calibration(rig, tmp_path, "easymocap-yaml")
    fs = cv2.FileStorage(str(tmp_path / "extri.yml"), cv2.FILE_STORAGE_WRITE)
    fs.startWriteStruct("names", cv2.FileNode_SEQ)
    for name in rig.names:
        fs.write("", name)
    fs.endWriteStruct()
    for i, name in enumerate(rig.names):
        fs.write(f"R_{name}", cv2.Rodrigues(rig.world_to_cam[i, :3, :3])[0])
        fs.write(f"T_{name}", rig.world_to_cam[i, :3, 3].reshape(3, 1))
    fs.release()
    assert "Rot_" not in (tmp_path / "extri.yml").read_text()
    back, _ = read_calibration(tmp_path)
    np.testing.assert_allclose(back.world_to_cam, rig.world_to_cam, atol=1e-9)


def test_malformed_yaml_is_refused_with_the_file_named(tmp_path: Path) -> None:
    write_calibration(random_rig(2), tmp_path, "easymocap-yaml")
    (tmp_path / "extri.yml").write_text("%YAML:1.0\n---\nnames: [unclosed\n")
    with pytest.raises(CalibrationError, match="extri.yml: not a readable OpenCV YAML"):
        read_calibration(tmp_path)


@pytest.mark.parametrize("corrupt, message", [
    (lambda r: r.world_to_cam.__setitem__((1, 0, 3), np.nan), "camera '02': world_to_cam has non-finite"),
    (lambda r: r.world_to_cam.__setitem__((2, 0, 0), 1.3), "camera 'cam_left': world_to_cam is not rigid"),
    (lambda r: r.world_to_cam.__setitem__((0, slice(0, 3), 0), -r.world_to_cam[0, :3, 0]), "not rigid .*det R = -1"),
    (lambda r: r.K.__setitem__((3, 0, 0), -500.0), "camera 'cam-right': K has non-positive focal length"),
    (lambda r: r.K.__setitem__((0, 1, 1), 0.0), "K has non-positive focal length"),
    (lambda r: r.K.__setitem__((0, 2, 0), 0.3), "K is not an upper-triangular pinhole"),
])
def test_validation_names_camera_and_problem(corrupt, message: str) -> None:
    rig = random_rig()
    corrupt(rig)
    with pytest.raises(CalibrationError, match=message):
        rig.validate("calibration.json")


def test_layout_of_a_ring_rig_reports_its_geometry() -> None:
    from tasks.synth.rig import ring_rig

    layout = ring_rig(21, radius=0.6, heights=(-0.1, 0.3)).layout()
    assert layout["kind"] == "ring"
    assert layout["ring_radius_m"] == pytest.approx(0.6, abs=1e-9)
    assert layout["ring_radius_spread_m"] < 1e-9
    assert layout["max_gap_deg"] == pytest.approx(360 / 21, abs=1e-6)
    assert layout["max_aim_error_deg"] < 1e-4
    np.testing.assert_allclose(layout["focus_point_m"], [0, 0, 0], atol=1e-9)
