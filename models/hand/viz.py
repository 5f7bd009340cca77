"""Tiny CPU renderer for looking at hand meshes (orthographic ray casting).

Uses open3d's RaycastingScene, so it needs no display or GPU. Meant for docs
and debugging, not for the synthetic-data renderer.
"""

from __future__ import annotations

import numpy as np


def _look_basis(direction: np.ndarray, up: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    f = direction / np.linalg.norm(direction)
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    return f, r, np.cross(r, f)


def render_orthographic(
    vertices: np.ndarray,
    faces: np.ndarray,
    direction=(0.0, -1.0, 0.0),
    up=(-1.0, 0.0, 0.0),
    size: int = 256,
    vertex_colors: np.ndarray | None = None,
    extent: float | None = None,
) -> np.ndarray:
    """Shaded orthographic view, returns an RGB float image [size, size, 3].

    vertices: [V, 3]; faces: [F, 3]; direction: viewing direction (camera looks
    along it); up: screen-up hint; vertex_colors: optional [V, 3] in 0..1
    (per-face colour is the mean of its vertices).
    """
    import open3d as o3d

    v = np.asarray(vertices, np.float32)
    f = np.asarray(faces, np.uint32)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(f))
    fwd, right, upv = _look_basis(np.asarray(direction, float), np.asarray(up, float))
    center = 0.5 * (v.min(0) + v.max(0))
    half = extent if extent is not None else 0.55 * float(np.max(v.max(0) - v.min(0)))
    s = (np.arange(size) + 0.5) / size * 2.0 - 1.0
    X, Y = np.meshgrid(s * half, -s * half)
    origins = center[None, None] + X[..., None] * right + Y[..., None] * upv - fwd * 10.0 * half
    rays = np.concatenate([origins, np.broadcast_to(fwd, origins.shape)], axis=-1).astype(np.float32)
    ans = scene.cast_rays(o3d.core.Tensor(rays.reshape(-1, 6)))
    hit = np.isfinite(ans["t_hit"].numpy()).reshape(size, size)
    prim = ans["primitive_ids"].numpy().reshape(size, size)
    uv = ans["primitive_uvs"].numpy().reshape(size, size, 2)
    # smooth shading: interpolate area-weighted vertex normals with the hit's barycentrics
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]).astype(float)
    vn = np.zeros((len(v), 3))
    for k in range(3):
        np.add.at(vn, f[:, k], fn)
    vn /= np.linalg.norm(vn, axis=1, keepdims=True) + 1e-12
    tri = f[np.where(hit, prim, 0)]
    bary = np.concatenate([1.0 - uv.sum(-1, keepdims=True), uv], axis=-1)  # [H, W, 3]
    normals = np.einsum("hwk,hwkc->hwc", bary, vn[tri])
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True) + 1e-12
    light = _look_basis(fwd + 0.5 * upv - 0.3 * right, upv)[0]
    shade = np.clip(-(normals @ light), 0.0, 1.0) * 0.75 + 0.25
    if vertex_colors is None:
        base = np.broadcast_to(np.array([0.85, 0.7, 0.6]), (size, size, 3))
    else:
        fc = np.asarray(vertex_colors)[faces].mean(axis=1)
        base = fc[np.where(hit, prim, 0)]
    img = np.ones((size, size, 3))
    img[hit] = (base * shade[..., None])[hit]
    return img


def part_colors(labels: np.ndarray) -> np.ndarray:
    """Distinct colours [V, 3] for the 16 segment labels."""
    rng = np.random.default_rng(3)
    table = rng.uniform(0.35, 1.0, size=(16, 3))
    table[0] = (0.85, 0.75, 0.65)
    return table[np.asarray(labels)]
