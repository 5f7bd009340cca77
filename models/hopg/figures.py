"""Picture panels of a fitted HOPG scene (:class:`~models.hopg.fit.SceneFit`), for docs/.

* :func:`scene_panels`: one row for one (frame, view): GT | render | albedo (| GT albedo) |
  specular | normals;
* :func:`hand_overlay_panels`: before (initial hand meshes over the captured image) | after
  (refined meshes) | render | normals;
* :func:`save_panels`: rows stacked into one image file.

Every tile is a uint8 BGR image (OpenCV), upscaled with nearest neighbour by an integer factor
so that its shorter side is at least ``min_size`` pixels, and labelled in its top-left corner.
Display colour is ``scene.linear_to_display`` of the linear renders (the captures' gamma);
normals are the rendered camera-frame normals coloured as in ``render/figure.py``
(x right -> red, y up -> green, towards the camera -> blue).

Usage::

    fit = SceneFit(...); fit.run()
    rows = [scene_panels(fit, frame=0, view=3), hand_overlay_panels(fit, inputs.hands, 0, 3)]
    save_panels(rows, "docs/hopg_panels.png")
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import Tensor

from models.hand import hand_model

from .appearance import DecomposedAppearance, ShadingInputs
from .fields import Splats
from .hands import HAND_LABELS, HandParameters
from .render import RenderOutput, render
from .rigid import quat_to_matrix
from .scene import camera_centres, linear_to_display, render_frame, render_reflectance

#: Wireframe colours per hand side, BGR (the label palette of ``render/figure.py``).
SIDE_COLOURS = {"left": (255, 102, 51), "right": (51, 102, 255)}
MIN_TILE = 192


# ---- small image helpers -------------------------------------------------------------------
def upscale_factor(height: int, width: int, min_size: int = MIN_TILE) -> int:
    """Integer nearest-neighbour factor making the shorter side at least ``min_size`` pixels."""
    return max(1, math.ceil(min_size / max(1, min(height, width))))


def _to_bgr(rgb: np.ndarray | Tensor) -> np.ndarray:
    """Display RGB in [0, 1] (float) -> uint8 BGR."""
    if isinstance(rgb, Tensor):
        rgb = rgb.detach().float().cpu().numpy()
    return np.ascontiguousarray((np.clip(rgb, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)[..., ::-1])


def _upscale(img: np.ndarray, factor: int) -> np.ndarray:
    if factor == 1:
        return img.copy()
    return cv2.resize(img, (img.shape[1] * factor, img.shape[0] * factor), interpolation=cv2.INTER_NEAREST)


def _label(img: np.ndarray, text: str) -> np.ndarray:
    """Write ``text`` top-left (white on a black outline), shrunk to fit the tile's width."""
    font = cv2.FONT_HERSHEY_SIMPLEX
    scale = max(0.35, min(1.0, img.shape[1] / 400.0))
    thick = 1 if scale < 0.7 else 2
    (w, h), _ = cv2.getTextSize(text, font, scale, thick)
    if w > img.shape[1] - 8:
        scale *= (img.shape[1] - 8) / w
        (w, h), _ = cv2.getTextSize(text, font, scale, thick)
    org = (4, 4 + h)
    cv2.putText(img, text, org, font, scale, (0, 0, 0), thick + 2, cv2.LINE_AA)
    cv2.putText(img, text, org, font, scale, (255, 255, 255), thick, cv2.LINE_AA)
    return img


def _tile(img: np.ndarray, factor: int, text: str) -> np.ndarray:
    return _label(_upscale(img, factor), text)


def normal_image(out: RenderOutput, view: int = 0) -> np.ndarray:
    """Rendered camera-frame normals of one view as uint8 BGR (black where nothing was hit).

    The blended normals are divided by the alpha (not renormalised further), then mapped as in
    ``render/figure.py``: ``(n * (1, -1, -1) + 1) / 2``, faded by the alpha.
    """
    alpha = out.alpha[view].detach().float().cpu().numpy()
    normals = out.normals[view].detach().float().cpu().numpy() / np.maximum(alpha[..., None], 1e-6)
    rgb = (normals * np.array([1.0, -1.0, -1.0]) + 1.0) / 2.0 * np.clip(alpha[..., None], 0.0, 1.0)
    return _to_bgr(rgb)


# ---- renders --------------------------------------------------------------------------------
def _camera(fit, view: int) -> tuple[Tensor, Tensor]:
    return fit.w2c[view:view + 1], fit.K[view:view + 1]


def _hand_sides(fit, frame: int) -> tuple[str, ...]:
    return fit.sides_in(frame) if fit.hands is not None else ()


def _render_and_reflectance(fit, frame: int, view: int):
    """(display render [H, W, 3], reflectance RenderOutput of object + hands) of one view."""
    w2c, K = _camera(fit, view)
    hands, sides = fit.hands, _hand_sides(fit, frame)
    rendered = render_frame(fit.obj, fit.background, frame, w2c, K, fit.width, fit.height, fit.config.backend,
                            hands=hands, hand_sides=sides, antialias=fit.config.antialias, sun=fit.sun)
    reflectance = render_reflectance(fit.obj, frame, w2c, K, fit.width, fit.height, fit.config.backend,
                                     hands=hands, hand_sides=sides, antialias=fit.config.antialias)
    return rendered.image[0], reflectance


def _specular_splats(fit, frame: int, view: int) -> Splats | None:
    """Object and hand splats of one frame coloured by the specular term only (linear, per view);
    parts without a specular term (baseline appearance) are black but still occlude.
    None when no part has a specular term."""
    w2c, _ = _camera(fit, view)
    centres = camera_centres(w2c)
    parts: list[tuple[Splats, object]] = [(fit.obj.splats(frame, centres), fit.obj.appearance)]
    if fit.hands is not None:
        for side in _hand_sides(fit, frame):
            parts.append((fit.hands.splats(frame, centres, sides=(side,)), fit.hands.hands[side].appearance))
    if not any(isinstance(app, DecomposedAppearance) for _, app in parts):
        return None
    coloured = []
    for s, app in parts:
        if isinstance(app, DecomposedAppearance):
            # Both fields build their quaternions from the primitive-to-world frames, so
            # quat_to_matrix gives back the rotations their appearance was evaluated with.
            rot = quat_to_matrix(s.quats)
            colours = app.specular_colour(ShadingInputs(s.means, rot, torch.eye(3, dtype=s.means.dtype,
                                                                                  device=s.means.device), centres))
        else:
            colours = torch.zeros_like(s.colors)
        coloured.append(Splats(s.means, s.quats, s.scales, s.opacities, colours, s.labels))
    return Splats.cat(coloured)


def _specular_tile(fit, frame: int, view: int, factor: int) -> np.ndarray:
    s = _specular_splats(fit, frame, view)
    if s is None:
        return _tile(np.zeros((fit.height, fit.width, 3), np.uint8), factor, "specular: n/a (baseline)")
    w2c, K = _camera(fit, view)
    out = render(s.means, s.quats, s.scales, s.opacities, s.colors, s.labels, w2c, K, fit.width, fit.height,
                 backend=fit.config.backend, antialias=fit.config.antialias)
    return _tile(_to_bgr(linear_to_display(out.color[0])), factor, "specular")


# ---- panels ---------------------------------------------------------------------------------
@torch.no_grad()
def scene_panels(fit, frame: int, view: int, gt_albedo: np.ndarray | None = None,
                 min_size: int = MIN_TILE) -> np.ndarray:
    """One row for one (frame, view) of a fit: GT | render | albedo (| GT albedo) | specular | normals.

    Args:
        fit: A :class:`~models.hopg.fit.SceneFit`.
        frame, view: Which image (view indexes the fit's cameras, any of them, not only training views).
        gt_albedo: Ground-truth linear albedo of that image in [0, 1]. [H, W, 3]
        min_size: Tiles are upscaled (nearest) until their shorter side has at least this many pixels.

    Returns:
        uint8 BGR image [H * s, n_tiles * W * s, 3], s = ``upscale_factor(H, W, min_size)``.

    "render" is ``render_frame`` with hands and background; "albedo" the reflectance render of
    object and hands on black; "specular" the object (and decomposed hands) coloured by the
    specular term alone, on black ("n/a" for the baseline appearance); "normals" the camera-frame
    normals of the object and hands.
    """
    factor = upscale_factor(fit.height, fit.width, min_size)
    image, reflectance = _render_and_reflectance(fit, frame, view)
    tiles = [_tile(_to_bgr(fit.target[frame, view]), factor, "GT"),
             _tile(_to_bgr(image), factor, "render"),
             _tile(_to_bgr(linear_to_display(reflectance.color[0])), factor, "albedo")]
    if gt_albedo is not None:
        gt = torch.as_tensor(np.asarray(gt_albedo, dtype=np.float32))
        if gt.shape != (fit.height, fit.width, 3):
            raise ValueError(f"gt_albedo must be [{fit.height}, {fit.width}, 3], got {list(gt.shape)}")
        tiles.append(_tile(_to_bgr(linear_to_display(gt)), factor, "GT albedo"))
    tiles.append(_specular_tile(fit, frame, view, factor))
    tiles.append(_tile(normal_image(reflectance), factor, "normals"))
    return np.concatenate(tiles, axis=1)


def project(points: np.ndarray, world_to_cam: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole projection: ``x = R X + t``, ``u = (K x / z)[:2]``; returns (uv [N, 2], z [N])."""
    cam = points @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]
    z = cam[:, 2]
    pix = cam @ K.T
    uv = pix[:, :2] / np.where(np.abs(z) > 1e-9, z, 1e-9)[:, None]
    return uv, z


def draw_wireframe(img: np.ndarray, vertices: np.ndarray, faces: np.ndarray, world_to_cam: np.ndarray,
                   K: np.ndarray, factor: int, colour: tuple[int, int, int], fill_alpha: float = 0.25,
                   edge_alpha: float = 0.55, near: float = 1e-3) -> np.ndarray:
    """Draw a mesh over ``img`` (already upscaled by ``factor`` from the camera's resolution):
    its silhouette filled semi-transparently and outlined, and the edges of the camera-facing
    triangles blended on top, all antialiased at the upscaled resolution (sub-pixel coordinates).
    Triangles with a vertex closer than ``near`` (metres, camera z) are skipped. Modifies and
    returns ``img``."""
    v = np.asarray(vertices, np.float64)
    world_to_cam = np.asarray(world_to_cam, np.float64)
    uv, z = project(v, world_to_cam, np.asarray(K, np.float64))
    # Original pixel i covers upscaled pixels [i s, (i + 1) s): its centre is at (i + 0.5) s - 0.5.
    up = (uv + 0.5) * factor - 0.5
    faces = np.asarray(faces, np.int64)
    faces = faces[(z[faces] > near).all(1)]
    if len(faces) == 0:
        return img
    shift = 4
    pts = np.round(np.clip(up, -1e5, 1e5) * (1 << shift)).astype(np.int32)
    fill = np.zeros(img.shape[:2], np.uint8)
    cv2.fillPoly(fill, list(pts[faces]), 255, cv2.LINE_AA, shift)
    # Camera-facing triangles; the orientation is taken from the mesh's signed volume.
    a, b, c = v[faces[:, 0]], v[faces[:, 1]], v[faces[:, 2]]
    n = np.cross(b - a, c - a)
    if np.einsum("ij,ij->i", a, np.cross(b, c)).sum() < 0:  # inward-oriented mesh
        n = -n
    centre = -world_to_cam[:3, :3].T @ world_to_cam[:3, 3]
    front = faces[np.einsum("ij,ij->i", n, centre - (a + b + c) / 3.0) > 0]
    edges = np.unique(np.sort(np.concatenate([front[:, [0, 1]], front[:, [1, 2]], front[:, [2, 0]]]), axis=1), axis=0)
    lines = np.zeros(img.shape[:2], np.uint8)
    for i, j in edges:
        cv2.line(lines, (int(pts[i, 0]), int(pts[i, 1])), (int(pts[j, 0]), int(pts[j, 1])), 255, 1, cv2.LINE_AA, shift)
    alpha = np.maximum(fill_alpha * (fill / 255.0), edge_alpha * (lines / 255.0))[..., None]
    blended = img.astype(np.float64) * (1.0 - alpha) + np.asarray(colour, np.float64) * alpha
    img[...] = np.clip(blended + 0.5, 0, 255).astype(np.uint8)
    contours, _ = cv2.findContours((fill > 127).astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(img, contours, -1, colour, 1, cv2.LINE_AA)
    return img


def _initial_vertices(fit, initial_hands: Mapping[str, HandParameters], frame: int,
                      sides: Sequence[str]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Initial hand meshes of one frame from the plain hand model: {side: (vertices [V, 3], faces [T, 3])}."""
    out = {}
    for side in sides:
        pose, transl, betas = HandParameters(*initial_hands[side])
        model = None
        if fit.hands is not None and side in fit.hands.sides:  # the field's own model (e.g. MANO)
            model = fit.hands.hands[side].volumetric.hand
        if model is None:
            model = hand_model(side)
        dt, dev = model.v_template.dtype, model.v_template.device
        pose = torch.as_tensor(pose)[frame].to(dev, dt).reshape(1, 16, 3)
        transl = torch.as_tensor(transl)[frame].to(dev, dt).reshape(1, 3)
        betas = torch.as_tensor(betas).to(dev, dt).reshape(1, -1)
        verts = model(betas, pose, transl).vertices[0]
        out[side] = verts.double().cpu().numpy(), model.faces.cpu().numpy()
    return out


@torch.no_grad()
def hand_overlay_panels(fit, initial_hands: Mapping[str, HandParameters], frame: int, view: int,
                        min_size: int = MIN_TILE) -> np.ndarray:
    """One row: before (initial hand meshes over the captured image) | after (the fit's refined
    meshes) | render | normals of the refined scene, for one (frame, view).

    Args:
        fit: A :class:`~models.hopg.fit.SceneFit`, normally with hands.
        initial_hands: The hands' initial parameters per side (e.g. ``HopgInputs.hands``): pose
            [F, 16, 3], transl [F, 3], betas [10]; the initial meshes are the hand model's forward
            pass (the field's own hand model for a side it has, else ``hand_model(side)``).
        frame, view: Which image.

    Only the hands present in the frame (``fit.sides_in``) are drawn; a side the fit has no
    presence flags for is drawn whenever ``initial_hands`` has it.
    """
    factor = upscale_factor(fit.height, fit.width, min_size)
    w2c = fit.w2c[view].double().cpu().numpy()
    K = fit.K[view].double().cpu().numpy()
    captured = _upscale(_to_bgr(fit.target[frame, view]), factor)

    def present(side: str) -> bool:
        flags = fit.hand_present.get(side)
        return True if flags is None else bool(flags[frame])

    before = captured.copy()
    init_sides = [s for s in HAND_LABELS if s in initial_hands and present(s)]
    for side, (verts, faces) in _initial_vertices(fit, initial_hands, frame, init_sides).items():
        draw_wireframe(before, verts, faces, w2c, K, factor, SIDE_COLOURS[side])
    after = captured.copy()
    sides = _hand_sides(fit, frame)
    if sides:
        refined = fit.hands.vertices([frame])
        for side in sides:
            draw_wireframe(after, refined[side][0].double().cpu().numpy(), fit.hands.faces(side).cpu().numpy(),
                           w2c, K, factor, SIDE_COLOURS[side])
    image, reflectance = _render_and_reflectance(fit, frame, view)
    tiles = [_label(before, "before"), _label(after, "after"), _tile(_to_bgr(image), factor, "render"),
             _tile(normal_image(reflectance), factor, "normals")]
    return np.concatenate(tiles, axis=1)


def save_panels(rows: Sequence[np.ndarray], path: str | Path) -> Path:
    """Stack rows vertically (narrower rows padded on the right with black) and write ``path``."""
    if not rows:
        raise ValueError("no rows to save")
    width = max(r.shape[1] for r in rows)
    padded = [np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0))) if r.shape[1] < width else r for r in rows]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), np.concatenate(padded, axis=0)):
        raise OSError(f"could not write {path}")
    return path


__all__ = ["scene_panels", "hand_overlay_panels", "save_panels", "draw_wireframe", "normal_image", "project",
           "upscale_factor", "SIDE_COLOURS"]
