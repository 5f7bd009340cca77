"""Picture panels of a fitted HOPG scene (models/hopg/figures.py) on a tiny synthetic problem.

24 px, 3 frames, 300 points; the tiles are upscaled 8x to 192 px. Only the panel layout and
what each tile must show are checked, not how good a 1-step fit looks.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from models.hopg.figures import hand_overlay_panels, save_panels, scene_panels
from models.hopg.fit import FitConfig, SceneFit
from models.hopg.hands import HandField, HandParameters
from tasks.hopg_problem import build_problem

torch.set_num_threads(1)

SIZE, FRAMES, VIEW = 24, 3, 2
TILE = 192  # 24 px x 8
BAND = 28  # rows below this are free of the tile labels


@pytest.fixture(scope="module")
def problem(tmp_path_factory):
    return build_problem(tmp_path_factory.mktemp("hopg_figures"), size=SIZE, frames=FRAMES, n_points=300)


def _fit(problem, appearance: str = "decomposed", **kw) -> SceneFit:
    cfg = FitConfig(steps=1, views_per_frame=1, background_splats=200, backend="tile", appearance=appearance)
    return SceneFit(problem.images, problem.K, problem.world_to_cam, problem.init_poses, problem.points,
                    problem.normals, problem.colours, train_views=[1, 2, 3], config=cfg, **kw)


def _tiles(row: np.ndarray) -> list[np.ndarray]:
    assert row.shape[1] % TILE == 0
    return [row[:, i:i + TILE] for i in range(0, row.shape[1], TILE)]


def _plain(problem, frame: int, view: int) -> np.ndarray:
    """The captured image as the panels show it: BGR, upscaled (nearest) to the tile size."""
    bgr = np.ascontiguousarray(problem.images[frame, view][..., ::-1])
    return cv2.resize(bgr, (TILE, TILE), interpolation=cv2.INTER_NEAREST)


def test_scene_panels_layout_and_tiles(problem):
    fit = _fit(problem)
    row = scene_panels(fit, 1, VIEW)
    assert row.dtype == np.uint8 and row.ndim == 3 and row.shape == (TILE, 5 * TILE, 3)
    gt, rendered, albedo, specular, normals = _tiles(row)
    assert np.array_equal(gt[BAND:], _plain(problem, 1, VIEW)[BAND:])
    for tile in (rendered, albedo, normals):
        assert tile[BAND:].std() > 5.0  # the object shows: not a constant image
    assert specular[BAND:].max() > 20  # the initial specular MLP gives a non-zero term already
    fit.step()
    row = scene_panels(fit, 1, VIEW, gt_albedo=problem.albedo[1, VIEW])
    assert row.shape == (TILE, 6 * TILE, 3)
    tiles = _tiles(row)
    assert tiles[4][BAND:].max() > 20  # specular, after one step
    assert tiles[3][BAND:].std() > 5.0  # GT albedo
    gt_albedo_dn = np.round(255 * np.clip(problem.albedo[1, VIEW], 1e-4, 1) ** (1 / 2.2))[..., ::-1]
    assert np.abs(tiles[3][32::8, ::8].astype(float) - gt_albedo_dn[4:]).max() <= 1


def test_baseline_specular_tile_is_black(problem):
    row = scene_panels(_fit(problem, "baseline"), 0, VIEW)
    assert row.shape == (TILE, 5 * TILE, 3)
    specular = _tiles(row)[3]
    assert specular[BAND:].max() == 0 and specular[:BAND].max() == 255  # black, labelled


@pytest.fixture(scope="module")
def hand_fit(problem, pytestconfig):
    """A right hand (flat pose, zero betas) across the object, in every frame."""
    transl = torch.tensor(problem.gt_poses[:, :3, 3] + np.array([0.08, 0.0, 0.0]), dtype=torch.float32)
    initial = {"right": HandParameters(torch.zeros(FRAMES, 16, 3), transl, torch.zeros(10))}
    hands = HandField(initial, cache_dir=pytestconfig.cache.mkdir("hopg_tetproxy"))
    return _fit(problem, hands=hands, hand_present={"right": np.ones(FRAMES, bool)}), initial


def _changed(a: np.ndarray, b: np.ndarray) -> int:
    return int((np.abs(a[BAND:].astype(int) - b[BAND:].astype(int)).max(-1) > 10).sum())


def test_hand_overlays_draw_initial_and_refined_meshes(problem, hand_fit):
    fit, initial = hand_fit
    g = torch.Generator().manual_seed(0)
    pose, transl, betas = initial["right"]
    perturbed = {"right": HandParameters(pose + 0.2 * torch.randn(pose.shape, generator=g), transl + 0.01, betas)}
    row = hand_overlay_panels(fit, perturbed, 0, VIEW)
    assert row.dtype == np.uint8 and row.shape == (TILE, 4 * TILE, 3)
    before, after, rendered, normals = _tiles(row)
    plain = _plain(problem, 0, VIEW)
    assert _changed(before, plain) > 2000 and _changed(after, plain) > 2000  # the meshes are drawn
    assert _changed(before, after) > 1000  # the perturbed initial hand is elsewhere
    assert rendered[BAND:].std() > 5.0 and normals[BAND:].std() > 5.0
    # With the field's own initial parameters (no refinement yet) the two meshes coincide.
    same = _tiles(hand_overlay_panels(fit, initial, 0, VIEW))
    assert _changed(same[0], same[1]) < 0.1 * _changed(before, after)
    # The scene row shows the hand too (albedo of object + hands).
    assert scene_panels(fit, 0, VIEW).shape == (TILE, 5 * TILE, 3)


def test_save_panels_pads_and_writes(tmp_path):
    rows = [np.full((10, 30, 3), 200, np.uint8), np.full((20, 50, 3), 100, np.uint8)]
    path = save_panels(rows, tmp_path / "docs" / "sub" / "panels.png")
    img = cv2.imread(str(path))
    assert img.shape == (30, 50, 3)
    assert (img[:10, :30] == 200).all() and (img[:10, 30:] == 0).all() and (img[10:] == 100).all()
