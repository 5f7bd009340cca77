"""Built-in hand skin: closed manifold surface, free of self-intersection in natural poses."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
import torch
import trimesh

from models.hand import PRESET_NAMES, hand_model, interpolate_pose, non_adjacent_part_pairs


@pytest.fixture(scope="module")
def right():
    return hand_model("right", dtype=torch.float64)


def _o3d_mesh(vertices: np.ndarray, faces: np.ndarray) -> o3d.geometry.TriangleMesh:
    return o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(faces))


@pytest.mark.parametrize("side", ["right", "left"])
def test_skin_is_closed_oriented_manifold(side):
    hand = hand_model(side, dtype=torch.float64)
    v, f = hand.v_template.numpy(), hand.faces.numpy()
    tm = trimesh.Trimesh(v, f, process=False)
    assert tm.is_watertight and tm.is_winding_consistent
    assert tm.euler_number == 2  # one closed genus-0 surface
    assert len(tm.split(only_watertight=False)) == 1
    assert 2e-4 < tm.volume < 6e-4  # 200-600 cm^3, adult hand
    m = _o3d_mesh(v, f)
    assert m.is_edge_manifold(allow_boundary_edges=False) and m.is_vertex_manifold()
    assert not m.is_self_intersecting()
    # no degenerate triangles, reasonably even sampling
    areas = tm.area_faces
    assert areas.min() > 1e-8
    edges = tm.edges_unique_length
    assert 2e-3 < np.median(edges) < 8e-3 and edges.max() < 15e-3


def _poses(hand):
    named = {n: hand.pose_preset(n).numpy() for n in PRESET_NAMES}
    mixed = {
        "flat->fist 0.5": interpolate_pose(named["flat"], named["fist"], 0.5),
        "relaxed->power_grasp 0.5": interpolate_pose(named["relaxed"], named["power_grasp"], 0.5),
        "flat->pinch 0.7": interpolate_pose(named["flat"], named["pinch"], 0.7),
    }
    return {**named, **mixed}


def test_no_self_intersection_in_natural_poses(right):
    faces = right.faces.numpy()
    poses = _poses(right)
    batch = torch.as_tensor(np.stack(list(poses.values())))
    verts = right(pose=batch).vertices.numpy()
    bad = {}
    for (name, _), v in zip(poses.items(), verts):
        pairs = np.asarray(_o3d_mesh(v, faces).get_self_intersecting_triangles())
        if len(pairs):
            bad[name] = len(pairs)
    assert not bad, f"self-intersecting triangle pairs per pose: {bad}"


def test_left_fist_is_free_of_self_intersection():
    left = hand_model("left", dtype=torch.float64)
    v = left(pose=left.pose_preset("fist")[None]).vertices[0].numpy()
    assert not _o3d_mesh(v, left.faces.numpy()).is_self_intersecting()


def test_non_adjacent_segments_keep_apart_in_presets(right):
    """Part labels support self-collision checks: in every preset, segments that are
    not parent/child of each other keep a vertex clearance above 1 mm."""
    from scipy.spatial import cKDTree

    pairs = non_adjacent_part_pairs(right.parents)
    assert (1, 4) in pairs and (0, 3) in pairs and (0, 1) not in pairs and (13, 14) not in pairs
    part = right.part_labels.numpy()
    for name in PRESET_NAMES:
        v = right(pose=right.pose_preset(name)[None]).vertices[0].numpy()
        trees = {k: cKDTree(v[part == k]) for k in range(16)}
        gap = min(trees[a].query(v[part == b])[0].min() for a, b in pairs)
        assert gap > 1e-3, (name, gap)


def test_presets_stay_free_of_self_intersection_for_varied_shapes(right):
    """Presets are meant for synthetic scenes with sampled shapes, so they keep a margin."""
    g = torch.Generator().manual_seed(123)
    betas = torch.randn(4, 10, generator=g, dtype=torch.float64).clamp(-2, 2)
    faces = right.faces.numpy()
    bad = []
    for name in PRESET_NAMES:
        pose = right.pose_preset(name)[None].expand(len(betas), -1, -1)
        for i, v in enumerate(right(betas=betas, pose=pose).vertices.numpy()):
            if _o3d_mesh(v, faces).is_self_intersecting():
                bad.append((name, i))
    assert not bad
