"""Calibration file formats: hostpg JSON, EasyMocap OpenCV YAML, COLMAP text. Read and write.

Every reader returns a :class:`CameraRig` in hostpg conventions and raises
:class:`CalibrationError` naming the file and the problem. Writers exist so a rig can be
exported to the tools that use these formats, and so each format is round-trip tested.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from storage.cameras import CalibrationError, CameraRig

CalibrationFormat = Literal["hostpg-json", "easymocap-yaml", "colmap-text"]
HOSTPG_JSON = "calibration.json"
EASYMOCAP_FILES = ("intri.yml", "extri.yml")
COLMAP_FILES = ("cameras.txt", "images.txt")
# COLMAP puts the image origin at the top-left pixel's corner, OpenCV at its centre.
COLMAP_PIXEL_OFFSET = 0.5


def detect_format(folder: Path) -> CalibrationFormat:
    """Which calibration a landing folder carries; refuses none or several."""
    found: list[CalibrationFormat] = []
    if (folder / HOSTPG_JSON).is_file():
        found.append("hostpg-json")
    if all((folder / f).is_file() for f in EASYMOCAP_FILES):
        found.append("easymocap-yaml")
    if all((folder / f).is_file() for f in COLMAP_FILES):
        found.append("colmap-text")
    if not found:
        raise CalibrationError(
            f"{folder}: no calibration found; expected {HOSTPG_JSON}, or {' + '.join(EASYMOCAP_FILES)}, "
            f"or {' + '.join(COLMAP_FILES)}")
    if len(found) > 1:
        raise CalibrationError(f"{folder}: several calibrations found ({', '.join(found)}); keep one")
    return found[0]


def read_calibration(folder: Path) -> tuple[CameraRig, CalibrationFormat]:
    """Read whichever calibration format ``folder`` holds."""
    fmt = detect_format(folder)
    reader = {"hostpg-json": read_hostpg_json, "easymocap-yaml": read_easymocap,
              "colmap-text": read_colmap}[fmt]
    return reader(folder), fmt


def write_calibration(rig: CameraRig, folder: Path, fmt: CalibrationFormat = "hostpg-json") -> None:
    writer = {"hostpg-json": write_hostpg_json, "easymocap-yaml": write_easymocap,
              "colmap-text": write_colmap}[fmt]
    folder.mkdir(parents=True, exist_ok=True)
    writer(rig, folder)


# ---- hostpg JSON -----------------------------------------------------------------------


def write_hostpg_json(rig: CameraRig, folder: Path) -> None:
    cameras = [
        {"name": n, "width": int(w), "height": int(h), "K": K.tolist(), "dist": d.tolist(),
         "world_to_cam": T.tolist()}
        for n, w, h, K, d, T in zip(rig.names, rig.width, rig.height, rig.K, rig.dist, rig.world_to_cam)
    ]
    doc = {"schema": "hostpg.calibration/1", "fps": rig.fps, "cameras": cameras}
    (folder / HOSTPG_JSON).write_text(json.dumps(doc, indent=1))


def read_hostpg_json(folder: Path) -> CameraRig:
    path = folder / HOSTPG_JSON
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CalibrationError(f"{path}: not readable JSON ({exc})") from exc
    if not isinstance(doc, dict) or not isinstance(doc.get("cameras"), list) or not doc["cameras"]:
        raise CalibrationError(f"{path}: expected an object with a non-empty 'cameras' list")
    fields: dict[str, list] = {k: [] for k in ("name", "width", "height", "K", "dist", "world_to_cam")}
    for i, cam in enumerate(doc["cameras"]):
        missing = [k for k in fields if k not in cam]
        if missing:
            raise CalibrationError(f"{path}: camera #{i} ({cam.get('name', '?')}) lacks {missing}")
        for key in fields:
            fields[key].append(cam[key])
    try:
        rig = CameraRig(
            names=[str(n) for n in fields["name"]],
            K=np.array(fields["K"], dtype=np.float64),
            dist=np.array(fields["dist"], dtype=np.float64),
            world_to_cam=np.array(fields["world_to_cam"], dtype=np.float64),
            width=np.array(fields["width"]), height=np.array(fields["height"]),
            fps=float(doc["fps"]) if doc.get("fps") is not None else None)
    except (ValueError, TypeError) as exc:
        raise CalibrationError(f"{path}: malformed camera arrays ({exc})") from exc
    return rig


# ---- EasyMocap: intri.yml (names, K_<n>, dist_<n>[, H_<n>, W_<n>]) + extri.yml (R_, Rot_, T_) ----


def write_easymocap(rig: CameraRig, folder: Path) -> None:
    intri = cv2.FileStorage(str(folder / "intri.yml"), cv2.FILE_STORAGE_WRITE)
    extri = cv2.FileStorage(str(folder / "extri.yml"), cv2.FILE_STORAGE_WRITE)
    for fs in (intri, extri):
        fs.startWriteStruct("names", cv2.FileNode_SEQ)
        for name in rig.names:
            fs.write("", name)
        fs.endWriteStruct()
    for i, name in enumerate(rig.names):
        intri.write(f"K_{name}", rig.K[i])
        intri.write(f"dist_{name}", rig.dist[i].reshape(1, 5))
        intri.write(f"H_{name}", int(rig.height[i]))
        intri.write(f"W_{name}", int(rig.width[i]))
        R = rig.world_to_cam[i, :3, :3]
        extri.write(f"R_{name}", cv2.Rodrigues(R)[0])
        extri.write(f"Rot_{name}", R)
        extri.write(f"T_{name}", rig.world_to_cam[i, :3, 3].reshape(3, 1))
    intri.release()
    extri.release()


def _yaml_matrix(fs: cv2.FileStorage, key: str, path: Path, shape: tuple[int, ...] | None) -> np.ndarray:
    node = fs.getNode(key)
    if node.empty():
        raise CalibrationError(f"{path}: missing entry {key}")
    mat = node.mat()
    if mat is None:
        raise CalibrationError(f"{path}: entry {key} is not an OpenCV matrix")
    mat = np.asarray(mat, dtype=np.float64)
    if shape is not None:
        if mat.size != math.prod(shape):
            raise CalibrationError(f"{path}: {key} has shape {mat.shape}, expected {shape}")
        mat = mat.reshape(shape)
    return mat


def _yaml_names(fs: cv2.FileStorage, path: Path) -> list[str]:
    node = fs.getNode("names")
    if node.empty() or not node.isSeq():
        raise CalibrationError(f"{path}: missing 'names' sequence")
    return [node.at(i).string() or str(int(node.at(i).real())) for i in range(node.size())]


def _open_yaml(path: Path) -> cv2.FileStorage:
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as exc:  # OpenCV reports parse errors either way
        raise CalibrationError(f"{path}: not a readable OpenCV YAML file ({exc})") from exc
    if not fs.isOpened():
        raise CalibrationError(f"{path}: not a readable OpenCV YAML file")
    return fs


def read_easymocap(folder: Path) -> CameraRig:
    ipath, epath = folder / "intri.yml", folder / "extri.yml"
    intri, extri = _open_yaml(ipath), _open_yaml(epath)
    names = _yaml_names(intri, ipath)
    if (enames := _yaml_names(extri, epath)) != names:
        raise CalibrationError(f"{epath}: camera names {enames} differ from {ipath}'s {names}")
    K, dist, w2c, width, height = [], [], [], [], []
    for name in names:
        K.append(_yaml_matrix(intri, f"K_{name}", ipath, (3, 3)))
        d = _yaml_matrix(intri, f"dist_{name}", ipath, None).reshape(-1)
        dist.append(np.pad(d, (0, max(0, 5 - d.size))))
        h, w = intri.getNode(f"H_{name}"), intri.getNode(f"W_{name}")
        height.append(0 if h.empty() else int(h.real()))
        width.append(0 if w.empty() else int(w.real()))
        if not extri.getNode(f"Rot_{name}").empty():
            R = _yaml_matrix(extri, f"Rot_{name}", epath, (3, 3))
        else:
            R = cv2.Rodrigues(_yaml_matrix(extri, f"R_{name}", epath, (3, 1)))[0]
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = _yaml_matrix(extri, f"T_{name}", epath, (3, 1)).reshape(3)
        w2c.append(T)
    if len({d.size for d in dist}) != 1:
        raise CalibrationError(f"{ipath}: cameras have distortion vectors of different lengths")
    return CameraRig(names, np.stack(K), np.stack(dist), np.stack(w2c), np.array(width), np.array(height))


# ---- COLMAP text model: cameras.txt + images.txt ------------------------------------------

# model name -> (parameter names); distortion terms map onto OpenCV's (k1, k2, p1, p2, k3).
COLMAP_MODELS: dict[str, tuple[str, ...]] = {
    "SIMPLE_PINHOLE": ("f", "cx", "cy"),
    "PINHOLE": ("fx", "fy", "cx", "cy"),
    "SIMPLE_RADIAL": ("f", "cx", "cy", "k1"),
    "RADIAL": ("f", "cx", "cy", "k1", "k2"),
    "OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"),
    "FULL_OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"),
}


def _rotation_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Rotation matrix -> unit quaternion (w, x, y, z), numerically stable branch choice."""
    m = R
    tr = np.trace(m)
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k])
        q = [0.0] * 4
        q[0] = (m[k, j] - m[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (m[j, i] + m[i, j]) / s
        q[1 + k] = (m[k, i] + m[i, k]) / s
    q = np.array(q)
    return q / np.linalg.norm(q)


def _quaternion_to_rotation(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def colmap_camera_name(image_name: str) -> str:
    """Camera name from a COLMAP image NAME: 'cam03/000000.png' -> 'cam03', 'cam03.png' -> 'cam03'."""
    parts = Path(image_name).parts
    return parts[0] if len(parts) > 1 else Path(image_name).stem


def write_colmap(rig: CameraRig, folder: Path) -> None:
    cam_lines, img_lines = ["# CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]"], [
        "# IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME", "# POINTS2D[] as (X, Y, POINT3D_ID)"]
    for i, name in enumerate(rig.names):
        K, d = rig.K[i], rig.dist[i]
        fx, fy = K[0, 0], K[1, 1]
        cx, cy = K[0, 2] + COLMAP_PIXEL_OFFSET, K[1, 2] + COLMAP_PIXEL_OFFSET
        if K[0, 1] != 0:
            raise CalibrationError(f"camera {name!r}: COLMAP cannot represent a skewed K")
        if not np.any(d):
            model, params = "PINHOLE", [fx, fy, cx, cy]
        elif d[4] == 0:
            model, params = "OPENCV", [fx, fy, cx, cy, *d[:4]]
        else:
            model, params = "FULL_OPENCV", [fx, fy, cx, cy, *d[:5], 0.0, 0.0, 0.0]
        cam_lines.append(" ".join([str(i + 1), model, str(int(rig.width[i])), str(int(rig.height[i])),
                                   *(repr(float(p)) for p in params)]))
        q = _rotation_to_quaternion(rig.world_to_cam[i, :3, :3])
        t = rig.world_to_cam[i, :3, 3]
        img_lines.append(" ".join([str(i + 1), *(repr(float(v)) for v in (*q, *t)), str(i + 1), f"{name}.png"]))
        img_lines.append("")
    (folder / "cameras.txt").write_text("\n".join(cam_lines) + "\n")
    (folder / "images.txt").write_text("\n".join(img_lines) + "\n")


def _data_lines(path: Path) -> list[tuple[int, str]]:
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise CalibrationError(f"{path}: not readable ({exc})") from exc
    return [(n + 1, line) for n, line in enumerate(text.splitlines()) if not line.startswith("#")]


def read_colmap(folder: Path) -> CameraRig:
    cpath, ipath = folder / "cameras.txt", folder / "images.txt"
    intrinsics: dict[int, tuple[np.ndarray, np.ndarray, int, int]] = {}
    for lineno, line in _data_lines(cpath):
        if not line.strip():
            continue
        tok = line.split()
        try:
            cam_id, model, width, height = int(tok[0]), tok[1], int(tok[2]), int(tok[3])
            params = dict(zip(COLMAP_MODELS[model], map(float, tok[4:]), strict=True))
        except KeyError:
            raise CalibrationError(f"{cpath}:{lineno}: unsupported camera model {tok[1]!r}; "
                                   f"supported: {', '.join(COLMAP_MODELS)}") from None
        except (ValueError, IndexError) as exc:
            raise CalibrationError(f"{cpath}:{lineno}: malformed camera line ({exc})") from exc
        if any(params.get(k, 0.0) != 0.0 for k in ("k4", "k5", "k6")):
            raise CalibrationError(f"{cpath}:{lineno}: rational distortion (k4..k6) is not supported")
        fx = params.get("fx", params.get("f"))
        fy = params.get("fy", params.get("f"))
        K = np.array([[fx, 0.0, params["cx"] - COLMAP_PIXEL_OFFSET],
                      [0.0, fy, params["cy"] - COLMAP_PIXEL_OFFSET], [0.0, 0.0, 1.0]])
        dist = np.array([params.get(k, 0.0) for k in ("k1", "k2", "p1", "p2", "k3")])
        intrinsics[cam_id] = (K, dist, width, height)

    names, K, dist, w2c, width, height = [], [], [], [], [], []
    lines = _data_lines(ipath)
    # Image records are pairs of lines: the pose line, then a (possibly empty) 2D points line.
    for (lineno, line), _points in zip(lines[0::2], lines[1::2] + [(0, "")] * (len(lines) % 2)):
        tok = line.split()
        if not tok:
            continue
        try:
            q = np.array(tok[1:5], dtype=np.float64)
            t = np.array(tok[5:8], dtype=np.float64)
            cam_id, image_name = int(tok[8]), tok[9]
        except (ValueError, IndexError) as exc:
            raise CalibrationError(f"{ipath}:{lineno}: malformed image line ({exc})") from exc
        if cam_id not in intrinsics:
            raise CalibrationError(f"{ipath}:{lineno}: image {image_name} uses unknown CAMERA_ID {cam_id}")
        name = colmap_camera_name(image_name)
        if name in names:
            continue  # further frames of a camera already seen: one pose per rig camera
        Ki, di, wi, hi = intrinsics[cam_id]
        T = np.eye(4)
        T[:3, :3] = _quaternion_to_rotation(q)
        T[:3, 3] = t
        names.append(name)
        K.append(Ki)
        dist.append(di)
        w2c.append(T)
        width.append(wi)
        height.append(hi)
    if not names:
        raise CalibrationError(f"{ipath}: no images")
    return CameraRig(names, np.stack(K), np.stack(dist), np.stack(w2c), np.array(width), np.array(height))
