"""CPU ray-cast renderer of the synthetic world (open3d RaycastingScene, Embree).

Per pixel an s x s grid of rays (s odd; the middle one through the pixel centre): each hit gives
the class (object / left / right hand / background), depth along the camera z axis, the surface
point, the shading normal (smooth across faces that meet below the mesh's crease angle: a box's
edges stay sharp, hands are smooth) and albedo. Colour in linear light = albedo x (order-2 SH
environment irradiance + a shadowed directional light) + a Blinn-Phong highlight of the
directional light (per-object roughness and strength). The pixel's colour is the mean of its rays'
linear colours, as a sensor integrates light over its area, then sRGB gamma and optional sensor
noise; class, depth and albedo are the annotations at the pixel centre. Lens distortion is
honoured by casting rays through the undistorted sample points.

Why area sampling: with one ray per pixel every edge pixel is wholly object or wholly background,
which no camera records, while HOPG's splatting renderer blends coverage in linear light as a
sensor does. Against such aliased images the blend reads as a dilated silhouette wherever the
object is brighter than what lies behind it (a sun-lit top), and the fit pays for it by moving
the object away from the cameras (benchmarks/RESULTS.md, 2026-12-20).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from storage.cameras import CameraRig, pixel_rays

BACKGROUND, LEFT_HAND, RIGHT_HAND, OBJECT = 0, 1, 2, 3
SHADOW_EPS_M = 2e-4


# ---- lighting -------------------------------------------------------------------------------

def sh_basis(d: np.ndarray) -> np.ndarray:
    """Real SH basis up to l = 2 at unit directions d [N, 3] -> [N, 9]."""
    x, y, z = d[:, 0], d[:, 1], d[:, 2]
    return np.stack([
        0.282095 * np.ones_like(x),
        0.488603 * y, 0.488603 * z, 0.488603 * x,
        1.092548 * x * y, 1.092548 * y * z, 0.315392 * (3 * z * z - 1),
        1.092548 * x * z, 0.546274 * (x * x - y * y)], axis=1)


# Convolution of radiance SH with the clamped cosine (Ramamoorthi & Hanrahan 2001), per band.
IRRADIANCE_BAND = np.array([np.pi] + [2 * np.pi / 3] * 3 + [np.pi / 4] * 5)


@dataclass
class Lighting:
    """radiance_sh: [9, 3] environment radiance; sun: unit direction *towards* the light."""

    radiance_sh: np.ndarray
    sun_direction: np.ndarray
    sun_colour: np.ndarray

    @classmethod
    def random(cls, rng: np.random.Generator) -> "Lighting":
        # A studio: bright sky from +z, darker floor, one tinted lobe; fitted to SH numerically.
        dirs = rng.normal(size=(4000, 3))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        lobe = rng.normal(size=3)
        lobe /= np.linalg.norm(lobe)
        tint = rng.uniform(0.6, 1.0, 3)
        radiance = (0.55 + 0.35 * dirs[:, 2:3]) * np.array([0.9, 0.95, 1.0]) \
            + 0.5 * np.clip(dirs @ lobe, 0, 1)[:, None] ** 3 * tint
        Y = sh_basis(dirs)
        coeffs = np.linalg.lstsq(Y, radiance, rcond=None)[0]
        sun = np.array([rng.uniform(-0.6, 0.6), rng.uniform(-0.6, 0.6), 1.0])
        return cls(coeffs, sun / np.linalg.norm(sun), np.full(3, rng.uniform(1.6, 2.2)))

    def irradiance(self, normals: np.ndarray) -> np.ndarray:
        """Diffuse environment irradiance / pi at normals [N, 3] -> [N, 3] (white albedo)."""
        return np.clip(sh_basis(normals) @ (self.radiance_sh * IRRADIANCE_BAND[:, None]), 0, None) / np.pi

    def radiance(self, directions: np.ndarray) -> np.ndarray:
        return np.clip(sh_basis(directions) @ self.radiance_sh, 0, None)


# ---- rays -----------------------------------------------------------------------------------

def camera_rays(rig: CameraRig, view: int, supersample: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Unit ray directions in the camera frame through an s x s grid of points in each pixel
    (undistorted), pixel-major: [H*W*s*s, 3], the s*s rays of pixel p at rows p*s*s...; and their
    z components (to turn ray length into depth). With s odd the middle ray of each pixel goes
    through its centre; s = 1 is one ray per pixel centre."""
    s, w, h = supersample, int(rig.width[view]), int(rig.height[view])
    if s < 1 or s % 2 == 0:
        raise ValueError(f"supersample must be an odd number >= 1 (a ray through each pixel centre), got {s}")
    K = np.array(rig.K[view], np.float64)
    K[:2, :] *= s  # the same camera with s x s smaller pixels; pixel centres stay at integers
    K[:2, 2] += 0.5 * s - 0.5
    d = pixel_rays(K, rig.dist[view], w * s, h * s)
    d = d.reshape(h, s, w, s, 3).transpose(0, 2, 1, 3, 4).reshape(-1, 3)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return d, d[:, 2].copy()


@dataclass
class SceneMesh:
    """One posed mesh of the frame: world vertices [N, 3], faces [M, 3], its class and shading."""

    vertices: np.ndarray
    faces: np.ndarray
    label: int
    vertex_albedo: np.ndarray | None = None  # [N, 3] linear, or None to use albedo_fn
    albedo_fn: object = None  # callable(world points [K, 3]) -> [K, 3], for solid textures
    roughness: float = 0.5
    specular: float = 0.05
    crease_deg: float = 180.0  # shading normals blend faces meeting below this angle (180: all, smooth)


#: The synthetic objects' crease angle: faces meeting at more than this keep their own normals at
#: the shared vertex (a box's edges stay sharp); below it the normals are averaged (a cylinder's
#: sides shade smoothly). Hands (and meshes by default) shade smoothly everywhere.
CREASE_ANGLE_DEG = 40.0


def corner_normals(vertices: np.ndarray, faces: np.ndarray, crease_deg: float = 180.0) -> np.ndarray:
    """Shading normal at each face corner, [T, 3, 3]: the area-weighted mean of the normals of the
    faces around that corner's vertex that lie within ``crease_deg`` of the corner's own face.

    Plain per-vertex averaging rounds every edge: a box's 8 shared corners get diagonal normals, so
    its faces shade like a blob's and their highlights sit where no flat face would put them.
    """
    fn = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]])
    unit = fn / np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-20)
    corner_vertex = faces.reshape(-1)  # corner c = 3 f + k
    order = np.argsort(corner_vertex, kind="stable")
    degree = np.bincount(corner_vertex, minlength=len(vertices))
    start = np.cumsum(degree) - degree
    incident_face = order // 3  # faces around each vertex, grouped by vertex
    counts = degree[corner_vertex]
    corner = np.repeat(np.arange(len(corner_vertex)), counts)
    offset = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    other = incident_face[start[corner_vertex[corner]] + offset]
    keep = np.einsum("nd,nd->n", unit[corner // 3], unit[other]) >= np.cos(np.radians(crease_deg))
    out = np.zeros((len(corner_vertex), 3))
    np.add.at(out, corner[keep], fn[other[keep]])
    out /= np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-20)
    return out.reshape(-1, 3, 3)


@dataclass
class FrameRender:
    rgb: np.ndarray  # [V, H, W, 3] uint8
    mask: np.ndarray  # [V, H, W] uint8 class
    depth: np.ndarray  # [V, H, W] float32 metres, 0 = background
    albedo: np.ndarray  # [V, H, W, 3] uint8, linear albedo x 255


class Renderer:
    """Renders frames of one rig; ray directions are computed once per camera.

    ``supersample`` s (odd): s x s rays per pixel, their linear colours averaged (see the module's
    docstring); the annotations come from each pixel's middle ray.
    """

    def __init__(self, rig: CameraRig, lighting: Lighting, noise_sigma: float = 0.0, seed: int = 0,
                 supersample: int = 1) -> None:
        self.rig, self.lighting, self.noise_sigma = rig, lighting, noise_sigma
        self.rng = np.random.default_rng(seed)
        self.H, self.W = int(rig.height[0]), int(rig.width[0])
        self.supersample = supersample
        dirs, self.ray_z = zip(*(camera_rays(rig, v, supersample) for v in range(len(rig))))
        R = rig.world_to_cam[:, :3, :3]
        self.world_dirs = np.concatenate([d @ R[v] for v, d in enumerate(dirs)]).astype(np.float32)
        self.origins = np.repeat(rig.centers, self.H * self.W * supersample ** 2, axis=0).astype(np.float32)
        self.ray_z = np.concatenate(self.ray_z)
        self.backdrop = lighting.radiance(self.world_dirs.astype(np.float64)) * 0.6  # the studio walls

    def render(self, meshes: list[SceneMesh]) -> FrameRender:
        V, H, W = len(self.rig), self.H, self.W
        scene = o3d.t.geometry.RaycastingScene()
        for m in meshes:
            scene.add_triangles(o3d.core.Tensor(m.vertices.astype(np.float32)),
                                o3d.core.Tensor(m.faces.astype(np.uint32)))
        rays = o3d.core.Tensor(np.concatenate([self.origins, self.world_dirs], axis=1))
        hit = scene.cast_rays(rays)
        t = hit["t_hit"].numpy()
        gid = hit["geometry_ids"].numpy()
        pid = hit["primitive_ids"].numpy()
        uv = hit["primitive_uvs"].numpy().astype(np.float64)
        hits = np.isfinite(t)

        n_rays = len(t)
        label = np.zeros(n_rays, np.uint8)
        depth = np.zeros(n_rays, np.float32)
        albedo = np.zeros((n_rays, 3))
        linear = self.backdrop.copy()
        idx = np.flatnonzero(hits)
        points = self.origins[idx] + t[idx, None] * self.world_dirs[idx]
        depth[idx] = t[idx] * self.ray_z[idx]
        normals = np.zeros((len(idx), 3))
        rough = np.zeros(len(idx))
        spec = np.zeros(len(idx))
        for g, m in enumerate(meshes):
            sel = np.flatnonzero(gid[idx] == g)
            if len(sel) == 0:
                continue
            faces = m.faces[pid[idx[sel]]]
            w = np.stack([1 - uv[idx[sel]].sum(1), uv[idx[sel], 0], uv[idx[sel], 1]], axis=1)
            n = np.einsum("nk,nkd->nd", w, corner_normals(m.vertices, m.faces, m.crease_deg)[pid[idx[sel]]])
            normals[sel] = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
            label[idx[sel]] = m.label
            if m.vertex_albedo is not None:
                albedo[idx[sel]] = np.einsum("nk,nkd->nd", w, m.vertex_albedo[faces])
            else:
                albedo[idx[sel]] = m.albedo_fn(points[sel])
            rough[sel], spec[sel] = m.roughness, m.specular
        view_dirs = -self.world_dirs[idx].astype(np.float64)
        flip = np.einsum("nd,nd->n", normals, view_dirs) < 0
        normals[flip] *= -1  # shade the side the camera sees
        sun = self.lighting.sun_direction
        shadow_rays = np.concatenate([points + normals * SHADOW_EPS_M, np.broadcast_to(sun, points.shape)], 1)
        lit = ~np.isfinite(scene.cast_rays(o3d.core.Tensor(shadow_rays.astype(np.float32)))["t_hit"].numpy())
        ndl = np.clip(normals @ sun, 0, None) * lit
        diffuse = self.lighting.irradiance(normals) + ndl[:, None] * self.lighting.sun_colour / np.pi
        half = view_dirs + sun
        half /= np.linalg.norm(half, axis=1, keepdims=True)
        shininess = 2.0 / np.maximum(rough, 0.05) ** 2 - 2.0
        highlight = spec * (shininess + 8) / (8 * np.pi) * np.clip(np.einsum("nd,nd->n", normals, half), 0, 1) ** shininess
        linear[idx] = albedo[idx] * diffuse + (highlight * ndl)[:, None] * self.lighting.sun_colour

        samples = self.supersample ** 2
        linear = linear.reshape(-1, samples, 3).mean(axis=1).clip(0, 1)  # the sensor's integral, then its full well
        centre = slice(samples // 2, None, samples)  # each pixel's middle ray
        label, depth, albedo = label[centre], depth[centre], albedo[centre]
        srgb = linear ** (1 / 2.2) * 255.0
        if self.noise_sigma > 0:
            srgb += self.rng.normal(scale=self.noise_sigma, size=srgb.shape)
        rgb = np.clip(np.round(srgb), 0, 255).astype(np.uint8)
        return FrameRender(rgb.reshape(V, H, W, 3), label.reshape(V, H, W), depth.reshape(V, H, W),
                           np.clip(np.round(albedo * 255), 0, 255).astype(np.uint8).reshape(V, H, W, 3))
