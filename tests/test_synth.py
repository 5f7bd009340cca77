"""The synthetic world's ground truth, each property checked by an independent computation."""

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import trimesh

from models.hand import hand_model
from storage.capture_store import CaptureStore
from tasks.ingest import ingest_capture
from tasks.synth.capture import HAND_ORDER, SynthConfig, write_synthetic_capture
from tasks.synth.grasp import UnionSDF
from tasks.synth.motion import object_trajectory, rotation_speed_deg
from storage.cameras import CameraRig
from tasks.synth.render import CREASE_ANGLE_DEG, OBJECT, Lighting, Renderer, SceneMesh, corner_normals


def synth(tmp_path: Path, name: str = "syn", landing: Path | None = None, **kw):
    store = CaptureStore(tmp_path / "captures")
    config = SynthConfig(**{"views": 6, "frames": 4, "size": 96, "seed": 1, **kw})
    return write_synthetic_capture(store, config, name, landing=landing), store


def rasterise_silhouette(vertices: np.ndarray, faces: np.ndarray, K, dist, world_to_cam, size: int) -> np.ndarray:
    """Pixel-centre coverage of projected triangles (written here, independent of the renderer)."""
    rvec = cv2.Rodrigues(world_to_cam[:3, :3])[0]
    tri = cv2.projectPoints(vertices, rvec, world_to_cam[:3, 3], K, dist)[0].reshape(-1, 2)[faces]
    lo = np.clip(np.ceil(tri.min(1)), 0, size - 1).astype(int)
    hi = np.clip(np.floor(tri.max(1)), 0, size - 1).astype(int)
    w, h = np.maximum(hi - lo + 1, 0).T
    counts = w * h
    t = np.repeat(np.arange(len(tri)), counts)  # one row per (triangle, candidate pixel)
    k = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    p = np.stack([lo[t, 0] + k % w[t], lo[t, 1] + k // w[t]], 1).astype(np.float64)
    a, b, c = tri[t, 0], tri[t, 1], tri[t, 2]
    d = (b[:, 1] - c[:, 1]) * (a[:, 0] - c[:, 0]) + (c[:, 0] - b[:, 0]) * (a[:, 1] - c[:, 1])
    d = np.where(np.abs(d) < 1e-12, np.nan, d)
    w0 = ((b[:, 1] - c[:, 1]) * (p[:, 0] - c[:, 0]) + (c[:, 0] - b[:, 0]) * (p[:, 1] - c[:, 1])) / d
    w1 = ((c[:, 1] - a[:, 1]) * (p[:, 0] - c[:, 0]) + (a[:, 0] - c[:, 0]) * (p[:, 1] - c[:, 1])) / d
    inside = (w0 >= 0) & (w1 >= 0) & (w0 + w1 <= 1)
    mask = np.zeros((size, size), bool)
    mask[p[inside, 1].astype(int), p[inside, 0].astype(int)] = True
    return mask


@pytest.mark.parametrize("obj, k1", [("box", 0.0), ("mug", -0.08)])
def test_object_mask_equals_projected_gt_mesh(tmp_path: Path, obj: str, k1: float) -> None:
    cap, _ = synth(tmp_path, object=obj, hands=0, distortion_k1=k1, size=128)
    gt = cap.group["gt"]
    mesh = trimesh.Trimesh(gt["object_mesh/vertices"][:], gt["object_mesh/faces"][:])
    verts, faces = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, max_edge=0.008)
    poses = gt["object_to_world"][:]
    cams = cap.cameras
    masks = cap.ground_truth_block("masks", 0, cap.n_frames)
    for f in (0, cap.n_frames - 1):
        world = verts @ poses[f, :3, :3].T + poses[f, :3, 3]
        for v in range(cap.n_views):
            projected = rasterise_silhouette(world, faces, cams.K[v], cams.dist[v], cams.world_to_cam[v], 128)
            rendered = masks[f, v] == OBJECT
            iou = (projected & rendered).sum() / (projected | rendered).sum()
            assert iou >= 0.98, f"frame {f} view {v}: IoU {iou:.3f}"


def _unproject(depth: np.ndarray, K, dist, world_to_cam) -> tuple[np.ndarray, np.ndarray]:
    ys, xs = np.nonzero(depth > 0)
    pix = np.stack([xs, ys], 1).astype(np.float64)[:, None]
    norm = cv2.undistortPoints(pix, K, dist, criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-12))[:, 0]
    cam = np.concatenate([norm, np.ones((len(norm), 1))], 1) * depth[ys, xs, None]
    R, t = world_to_cam[:3, :3], world_to_cam[:3, 3]
    return (cam - t) @ R, np.stack([ys, xs], 1)


def test_depth_of_one_view_reprojects_onto_another(tmp_path: Path) -> None:
    cap, _ = synth(tmp_path, object="bottle", hands=2, distortion_k1=-0.05, size=128)
    cams = cap.cameras
    depth = cap.ground_truth_block("depth", 0, 1)[0]
    masks = cap.ground_truth_block("masks", 0, 1)[0]
    errors = []
    for i, j in [(0, 1), (2, 3), (4, 5), (0, 5)]:
        points, pix = _unproject(depth[i], cams.K[i], cams.dist[i], cams.world_to_cam[i])
        labels = masks[i][pix[:, 0], pix[:, 1]]
        T = cams.world_to_cam[j]
        z = points @ T[2, :3] + T[2, 3]
        uv = cv2.projectPoints(points, cv2.Rodrigues(T[:3, :3])[0], T[:3, 3], cams.K[j], cams.dist[j])[0].reshape(-1, 2)
        x0, y0 = np.floor(uv).astype(int).T
        inside = (x0 >= 0) & (y0 >= 0) & (x0 < 127) & (y0 < 127)
        x0, y0, uvi, zi, li = x0[inside], y0[inside], uv[inside], z[inside], labels[inside]
        corners = [(y0, x0), (y0, x0 + 1), (y0 + 1, x0), (y0 + 1, x0 + 1)]
        same = np.all([(depth[j][c] > 0) & (masks[j][c] == li) for c in corners], axis=0)
        fx, fy = uvi[:, 0] - x0, uvi[:, 1] - y0
        dj = ((1 - fx) * (1 - fy) * depth[j][corners[0]] + fx * (1 - fy) * depth[j][corners[1]]
              + (1 - fx) * fy * depth[j][corners[2]] + fx * fy * depth[j][corners[3]])
        err = np.abs(dj - zi)[same]
        visible = err < 0.01  # beyond 1 cm the other view sees an occluder instead
        assert visible.sum() > 200
        errors.append(np.median(err[visible]))
    assert max(errors) < 0.001, f"median reprojection depth errors (m): {errors}"


def test_hands_touch_the_object_without_entering_it(tmp_path: Path) -> None:
    cap, _ = synth(tmp_path, object="mug", hands=2, frames=30, views=2, size=64)
    gt = cap.group["gt"]
    poses = gt["object_to_world"][:]
    mesh = trimesh.Trimesh(gt["object_mesh/vertices"][:], gt["object_mesh/faces"][:])
    obj_sdf = UnionSDF(mesh.split(only_watertight=False))  # the mug's closed parts
    present = gt["hands/present"][:]
    assert present[:, 1].all() and present[:, 0].any() and not present[:, 0].all()  # left enters/leaves
    for h, side in enumerate(HAND_ORDER):
        hand = hand_model(side)
        frames = np.flatnonzero(present[:, h])
        with torch.no_grad():
            out = hand(torch.as_tensor(np.repeat(gt["hands/betas"][h][None], len(frames), 0), dtype=torch.float32),
                       torch.as_tensor(gt["hands/pose"][frames, h], dtype=torch.float32),
                       torch.as_tensor(gt["hands/trans"][frames, h], dtype=torch.float32))
        verts = out.vertices.numpy().astype(np.float64)
        tips = verts[:, hand.tip_ids.numpy()]
        for k, f in enumerate(frames):
            local = (verts[k] - poses[f, :3, 3]) @ poses[f, :3, :3]  # into the object frame
            depth_inside = -min(0.0, obj_sdf(local).min())
            assert depth_inside < 0.001, f"{side} hand frame {f}: {depth_inside * 1000:.2f} mm inside"
            hand_mesh = trimesh.Trimesh(verts[k], hand.faces.numpy(), process=False)
            surface = mesh.sample(3000, seed=f) @ poses[f, :3, :3].T + poses[f, :3, 3]
            inside_hand = UnionSDF([hand_mesh])(surface).min()
            assert inside_hand > -0.001, f"object enters the {side} hand by {-inside_hand * 1000:.2f} mm"
        # holding frames: fingertips on the surface
        held = np.flatnonzero(gt["hands/grasping"][frames, h])
        assert len(held) >= 3
        local_tips = np.einsum("kij,kti->ktj", poses[frames[held], :3, :3], tips[held] - poses[frames[held], None, :3, 3])
        gaps = np.abs(obj_sdf(local_tips.reshape(-1, 3))).reshape(len(held), 5)
        assert np.median((gaps < 0.004).sum(axis=1)) >= 2, f"{side}: fingertips not on the surface"


def test_landing_round_trip_gives_the_same_frames_and_cameras(tmp_path: Path) -> None:
    cap, store = synth(tmp_path, landing=tmp_path / "landing", noise_sigma=0.0)
    ingest_capture(tmp_path / "landing", store, capture_id="back")
    back = store.open("back")
    a = cap.chunk(0, cap.n_frames).astype(np.float64)
    b = back.chunk(0, back.n_frames).astype(np.float64)
    psnr = 10 * np.log10(255**2 / np.mean((a - b) ** 2))
    assert psnr > 40.0, f"PSNR through video {psnr:.1f} dB"
    np.testing.assert_allclose(back.cameras.world_to_cam, cap.cameras.world_to_cam, atol=1e-9)
    np.testing.assert_allclose(back.cameras.K, cap.cameras.K, atol=1e-9)
    assert back.cameras.names == cap.cameras.names


def test_same_seed_gives_the_same_capture_bit_for_bit(tmp_path: Path) -> None:
    a, _ = synth(tmp_path / "a", frames=3, views=3, size=48)
    b, _ = synth(tmp_path / "b", frames=3, views=3, size=48)
    c, _ = synth(tmp_path / "c", frames=3, views=3, size=48, seed=2)
    assert a.content_hash == b.content_hash != c.content_hash
    np.testing.assert_array_equal(a.group["gt"]["hands/pose"][:], b.group["gt"]["hands/pose"][:])


@pytest.mark.parametrize("peak", [60.0, 180.0])
def test_object_motion_reaches_the_requested_peak_rotation_speed(peak: float) -> None:
    poses = object_trajectory(90, 30.0, seed=4, max_rotation_speed_deg=peak)
    speed = rotation_speed_deg(poses, 30.0)
    assert speed.max() == pytest.approx(peak, rel=0.05)
    np.testing.assert_allclose(np.einsum("fij,fkj->fik", poses[:, :3, :3], poses[:, :3, :3]),
                               np.tile(np.eye(3), (90, 1, 1)), atol=1e-9)


@pytest.mark.parametrize("suffix", [".stl", ".obj", ".ply"])
def test_any_mesh_file_becomes_a_hand_held_object(tmp_path: Path, suffix: str) -> None:
    from tasks.synth.objects import HANDHELD_SIZE_M, make_object

    path = tmp_path / f"capsule{suffix}"
    trimesh.creation.capsule(height=2.0, radius=0.5).export(path)  # 3 units long, any scale
    obj = make_object(str(path), seed=0, texture="checker")
    assert obj.name == "capsule"
    assert max(obj.mesh.extents) == pytest.approx(HANDHELD_SIZE_M, rel=1e-6)
    np.testing.assert_allclose(obj.mesh.bounds.mean(axis=0), 0.0, atol=1e-9)
    cap, _ = synth(tmp_path, object=str(path), hands=0, views=2, frames=1, size=48)
    assert (cap.ground_truth_block("masks", 0, 1) == OBJECT).any()


def test_bad_object_inputs_are_refused_clearly(tmp_path: Path) -> None:
    from tasks.synth.objects import make_object

    with pytest.raises(ValueError, match="unknown object 'teapot'"):
        make_object("teapot")
    (tmp_path / "broken.obj").write_text("this is not a mesh\n")
    with pytest.raises(ValueError, match="broken.obj"):
        make_object(str(tmp_path / "broken.obj"))


def test_shading_normals_keep_sharp_edges_and_smooth_curved_surfaces() -> None:
    # A box's corners are shared by three faces at 90 deg: each face shades with its own normal.
    box = trimesh.creation.box(extents=(0.07, 0.05, 0.10))
    normals = corner_normals(box.vertices, box.faces, CREASE_ANGLE_DEG)
    assert np.allclose(np.einsum("tkd,td->tk", normals, box.face_normals), 1.0, atol=1e-12)
    # A sphere has no crease: corner normals are the vertex normals, close to the radial direction.
    sphere = trimesh.creation.icosphere(subdivisions=3)
    normals = corner_normals(sphere.vertices, sphere.faces, CREASE_ANGLE_DEG)
    radial = sphere.vertices[sphere.faces] / np.linalg.norm(sphere.vertices[sphere.faces], axis=-1, keepdims=True)
    assert np.einsum("tkd,tkd->tk", normals, radial).min() > 0.999
    # A cylinder: flat caps, smooth sides (48 sections, 7.5 deg apart) blended across the side faces.
    cyl = trimesh.creation.cylinder(radius=0.03, height=0.11, sections=48)
    normals = corner_normals(cyl.vertices, cyl.faces, CREASE_ANGLE_DEG)
    cap = np.abs(cyl.face_normals[:, 2]) > 0.99
    assert np.allclose(np.abs(normals[cap, :, 2]), 1.0)
    side = normals[~cap]
    assert np.abs(side[..., 2]).max() < 1e-9  # no cap normal leaks into the sides
    corner_radial = cyl.vertices[cyl.faces[~cap]][..., :2]
    corner_radial /= np.linalg.norm(corner_radial, axis=-1, keepdims=True)
    assert np.einsum("tkd,tkd->tk", side[..., :2], corner_radial).min() > 0.999
    # With no crease (the default, for hands and exported meshes) corners share the vertex normal.
    smooth = corner_normals(box.vertices, box.faces).reshape(-1, 3)
    for v in range(len(box.vertices)):
        at_v = smooth[box.faces.reshape(-1) == v]
        assert np.allclose(at_v, at_v[0]) and np.all(np.abs(at_v[0]) > 0.2)  # one blended (oblique) normal


def test_supersampled_pixels_integrate_coverage_in_linear_light() -> None:
    # One camera at the origin looking down +z at a white plane 1 m away whose edge x = x0 crosses
    # column 10 a fifth of a pixel right of its centre: of that column's 3 x 3 rays only the right
    # third hits, so its linear colour is 1/3 plane + 2/3 backdrop, while the annotations (class,
    # depth) stay the pixel centre's, exactly as with one ray per pixel.
    f, size = 40.0, 21
    K = np.array([[f, 0, 10.0], [0, f, 10.0], [0, 0, 1]])
    rig = CameraRig(["c0"], K[None], np.zeros((1, 5)), np.eye(4)[None], [size], [size])
    sh = np.zeros((9, 3))
    sh[0] = 0.5 / 0.282095
    lighting = Lighting(sh, np.array([0.0, 0.0, -1.0]), np.full(3, 1.0))
    x0 = (10.2 - 10.0) / f
    plane = SceneMesh(np.array([[x0, -1, 1], [5, -1, 1], [5, 1, 1], [x0, 1, 1]], float), np.array([[0, 1, 2], [0, 2, 3]]),
                      OBJECT, vertex_albedo=np.full((4, 3), 0.8), specular=0.0)
    one, three = (Renderer(rig, lighting, supersample=s).render([plane]) for s in (1, 3))
    assert np.array_equal(one.mask, three.mask) and np.array_equal(one.depth, three.depth)
    assert (one.mask[0, :, 10] == 0).all() and (one.mask[0, :, 11] == OBJECT).all()
    linear = (three.rgb[0].astype(float) / 255.0) ** 2.2
    edge = (linear[:, 11] + 2 * linear[:, 9]) / 3  # plane and backdrop from the neighbouring columns
    assert np.abs(linear[:, 10] - edge).max() < 0.01
    assert np.abs(linear[:, 10] - linear[:, 9]).min() > 0.05  # and the edge column is not the backdrop
    with pytest.raises(ValueError, match="odd"):
        Renderer(rig, lighting, supersample=2)
