"""Volumetric hand proxy: tet mesh, surface embedding, caches, pose MLP + LBS, Gaussian anchors."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from models.hand import hand_model
from models.hand.arap import tet_arap_energy
from models.hand.lbs import axis_angle_to_matrix
from models.hand.volumetric import (
    NUM_POSE_INPUTS,
    PoseDeformationMLP,
    TetrahedralizationError,
    TetProxy,
    VolumetricHand,
    anchor_frames,
    anchor_layout,
    assert_not_inverted,
    boundary_faces,
    canonical_tet_proxy,
    clear_proxy_cache,
    inverted_tets,
    signed_tet_volumes,
    tangent_frames,
    tetrahedralize_surface,
    vertex_normals,
)

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def hand():
    return hand_model("right", dtype=torch.float64)


@pytest.fixture(scope="module")
def proxy(hand) -> TetProxy:
    clear_proxy_cache()
    t0 = time.perf_counter()
    p = canonical_tet_proxy(hand)
    print(f"\ntet proxy: {p.tet_vertices.shape[0]} vertices, {p.num_tets} tets, built in "
          f"{time.perf_counter() - t0:.1f} s; embedding error max {p.embedding_error_max * 1e3:.3f} mm, "
          f"mean {p.embedding_error_mean * 1e3:.3f} mm; {int((~p.embed_inside).sum())} of "
          f"{len(p.embed_inside)} vertices projected from outside")
    return p


def test_tet_proxy_is_small_positively_oriented_and_fills_the_hand(hand, proxy):
    assert 500 <= proxy.num_tets <= 6000
    tv, tt = torch.tensor(proxy.tet_vertices), torch.tensor(proxy.tets)
    assert_not_inverted(tv, tt, "right hand proxy")
    assert inverted_tets(tv, tt).numel() == 0
    skin = trimesh.Trimesh(proxy.rest_surface, hand.faces.numpy(), process=False)
    vol = float(signed_tet_volumes(tv, tt).sum())
    assert abs(vol - skin.volume) < 0.02 * skin.volume
    faces, _ = boundary_faces(proxy.tets)
    shell = trimesh.Trimesh(proxy.tet_vertices, faces, process=False)
    assert shell.is_watertight and shell.volume > 0  # outward-oriented closed boundary
    assert abs(shell.volume - vol) < 1e-12


def test_embedding_reconstructs_rest_surface_below_half_a_millimetre(hand, proxy):
    assert proxy.embedding_error_max < 0.5e-3
    w = proxy.embed_weights
    assert (w >= 0).all() and np.allclose(w.sum(1), 1.0)
    tv = torch.tensor(proxy.tet_vertices)
    surf = proxy.embed(tv)
    rest = torch.tensor(proxy.rest_surface)
    err = (surf - rest).norm(dim=-1)
    assert float(err.max()) == pytest.approx(proxy.embedding_error_max, abs=1e-12)
    assert float(err[torch.tensor(proxy.embed_inside)].max()) < 1e-12  # inside vertices are exact
    M = proxy.embedding_matrix()
    assert M.shape == (hand.num_vertices, tv.shape[0])
    assert torch.allclose(M @ tv, surf, atol=1e-12)
    expected = hand(torch.zeros(1, 10, dtype=torch.float64)).vertices[0]
    assert torch.allclose(rest, expected, atol=1e-12)  # the proxy is built from the zero-pose skin


def test_inverted_tets_are_reported_by_count(proxy):
    tv, tt = torch.tensor(proxy.tet_vertices), torch.tensor(proxy.tets)
    mirrored = tv * torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64)
    assert inverted_tets(mirrored, tt).numel() == proxy.num_tets
    with pytest.raises(ValueError, match=f"{proxy.num_tets} of {proxy.num_tets} tets inverted"):
        assert_not_inverted(mirrored, tt, "mirrored proxy")


def test_proxy_cache_in_process_and_on_disk(hand, proxy, tmp_path: Path, monkeypatch):
    import pytetwild

    def no_tetwild(*args, **kwargs):
        raise AssertionError("fTetWild ran although the proxy was cached")

    again = canonical_tet_proxy(hand, np.array([-0.0] * 10), cache_dir=tmp_path)  # -0.0 is the same shape
    assert again is proxy
    files = list(tmp_path.glob("tetproxy_right_*.npz"))
    assert len(files) == 1
    with np.load(files[0], allow_pickle=False) as z:  # plain arrays only
        assert z["tets"].dtype == np.int64
    clear_proxy_cache()
    monkeypatch.setattr(pytetwild, "tetrahedralize", no_tetwild)  # the disk cache must suffice
    loaded = canonical_tet_proxy(hand, None, cache_dir=tmp_path)
    assert loaded is not proxy
    for name in ("tet_vertices", "tets", "embed_index", "embed_weights", "rest_surface"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(proxy, name))
    assert loaded.embedding_error_max == proxy.embedding_error_max
    assert canonical_tet_proxy(hand) is loaded


def test_tetrahedralisation_leaves_no_file_in_the_working_directory(tmp_path: Path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    box = trimesh.creation.box((0.02, 0.03, 0.04))
    tv, tt = tetrahedralize_surface(box.vertices, box.faces, label="box", num_threads=1)
    assert tt.shape[0] > 0 and (signed_tet_volumes(torch.tensor(tv), torch.tensor(tt)) > 0).all()
    assert list(tmp_path.iterdir()) == []


def test_tetrahedralisation_refuses_open_surfaces_with_the_label():
    box = trimesh.creation.box((0.02, 0.02, 0.02))
    v, f = box.vertices, box.faces[:-1]  # a box with one triangle missing
    with pytest.raises(TetrahedralizationError, match=r"right hand, betas=\[0\.5.*not closed"):
        tetrahedralize_surface(v, f, label="right hand, betas=[0.5, 0]")


def test_deformation_mlp_is_5_layers_of_256_starts_near_zero_and_ignores_global_orientation():
    torch.manual_seed(0)
    mlp = PoseDeformationMLP()
    linears = [m for m in mlp.net if isinstance(m, torch.nn.Linear)]
    assert len(linears) == 5
    assert linears[0].in_features == 3 + NUM_POSE_INPUTS == 48
    assert all(m.out_features == 256 for m in linears[:-1]) and linears[-1].out_features == 3
    last = linears[-1]
    assert float(last.weight.detach().abs().max()) <= 1e-5 and float(last.bias.detach().abs().max()) <= 1e-5
    coords = torch.rand(50, 3) * 0.1
    pose = torch.randn(2, 16, 3) * 0.3
    turned, bent = pose.clone(), pose.clone()
    turned[:, 0] += 1.0
    bent[:, 5, 2] += 0.5
    with torch.no_grad():
        out = mlp(coords, pose)
        assert out.shape == (2, 50, 3) and float(out.abs().max()) < 1e-3
        assert torch.equal(mlp(coords, turned), out)
        assert not torch.equal(mlp(coords, bent), out)


def test_volumetric_hand_reproduces_lbs_at_initialisation_and_trains(hand, proxy):
    torch.manual_seed(0)
    vh = VolumetricHand(hand, proxy).double()
    pose = hand.pose_preset("fist")[None]
    transl = torch.tensor([[0.05, -0.02, 0.3]], dtype=torch.float64)
    out = vh(None, pose, transl)
    ref = hand(None, pose, transl)
    assert out.vertices.shape == ref.vertices.shape and out.tet_vertices.shape == (1, proxy.tet_vertices.shape[0], 3)
    assert float(out.offsets.detach().abs().max()) < 1e-4
    gap = (out.vertices.detach() - ref.vertices).norm(dim=-1).max()
    print(f"\nvolumetric vs plain LBS at init (fist): max {float(gap) * 1e3:.3f} mm")
    assert float(gap) < proxy.embedding_error_max + 2e-4
    assert torch.allclose(out.joints.detach(), ref.joints, atol=1e-12)
    assert float(tet_arap_energy(out.tet_vertices.detach(), vh.tet_rest, vh.tets)) < 1e-6
    # the posed surface depends on the MLP: gradients reach its first layer
    out.vertices[..., 1].sum().backward()
    assert float(vh.mlp.net[0].weight.grad.abs().sum()) > 0
    with pytest.raises(ValueError, match="betas differ"):
        vh(torch.ones(1, 10, dtype=torch.float64), pose, transl)


def test_tangent_frames_are_rotations_even_when_normal_is_parallel_to_the_reference():
    n = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [1e-9, 0.0, 1.0], [0.3, -0.5, 0.8]], dtype=torch.float64)
    F = tangent_frames(n, torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))
    assert torch.isfinite(F).all()
    eye = torch.eye(3, dtype=torch.float64).expand_as(F)
    assert torch.allclose(F.transpose(-1, -2) @ F, eye, atol=1e-12)
    assert torch.allclose(torch.linalg.det(F), torch.ones(4, dtype=torch.float64), atol=1e-12)
    assert torch.allclose(F[..., 2], torch.nn.functional.normalize(n, dim=-1), atol=1e-12)


def test_gaussian_anchors_follow_the_posed_mesh_rigidly_and_lie_on_it(hand):
    faces = hand.faces
    layout = anchor_layout(faces, hand.num_vertices, per_face=2, seed=1)
    assert layout.num_anchors == 2 * faces.shape[0] + hand.num_vertices
    verts = hand(None, hand.pose_preset("pinch")[None]).vertices[0]
    pos, frames = anchor_frames(verts, faces, layout)
    G = layout.num_anchors
    assert pos.shape == (G, 3) and frames.shape == (G, 3, 3)
    eye = torch.eye(3, dtype=torch.float64).expand_as(frames)
    assert torch.allclose(frames.transpose(-1, -2) @ frames, eye, atol=1e-9)
    assert torch.allclose(torch.linalg.det(frames), torch.ones(G, dtype=torch.float64), atol=1e-9)
    Gf = layout.face_ids.shape[0]
    assert torch.allclose(frames[Gf:, :, 2], vertex_normals(verts, faces)[layout.vertex_ids], atol=1e-12)
    # face Gaussians lie in their triangle's plane
    tri = verts[faces[layout.face_ids]]
    assert float(((pos[:Gf] - tri[:, 0]) * frames[:Gf, :, 2]).sum(-1).abs().max()) < 1e-12
    # a rigid motion of the mesh moves every anchor position and frame with it
    R = axis_angle_to_matrix(torch.tensor([0.4, -1.1, 2.0], dtype=torch.float64))
    t = torch.tensor([0.1, -0.2, 0.5], dtype=torch.float64)
    pos2, frames2 = anchor_frames(verts @ R.T + t, faces, layout)
    assert torch.allclose(pos2, pos @ R.T + t, atol=1e-12)
    assert torch.allclose(frames2, R @ frames, atol=1e-9)
    # the same layout on a batch of posed meshes
    batch = torch.stack([verts, verts @ R.T + t])
    pb, fb = anchor_frames(batch, faces, layout)
    assert pb.shape == (2, G, 3) and torch.allclose(fb[1], frames2, atol=1e-12)
