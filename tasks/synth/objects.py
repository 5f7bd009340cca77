"""The object library of the synthetic world: procedural hand-held shapes, or any mesh file.

An object is a set of closed parts (a mug is a hollow body plus a handle tube) in its canonical
frame, centred at its bounding-box centre, with a solid texture and specular parameters.
Containment and signed distance take the union of the parts, so overlapping parts are fine.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import trimesh

# Hand-held size: the longest side of a loaded mesh file is scaled to this.
HANDHELD_SIZE_M = 0.12
PROCEDURAL = ("box", "cylinder", "bottle", "mug", "torus", "blob", "tool")
# Shapes whose appearance repeats under some rotation: the paper's hard cases when textureless.
SYMMETRIC = ("cylinder", "bottle", "torus")


@dataclass
class SynthObject:
    """Closed mesh parts [metres, canonical frame] + appearance."""

    name: str
    parts: list[trimesh.Trimesh]
    texture: "Texture"
    roughness: float = 0.3
    specular: float = 0.4
    symmetric: bool = False
    meta: dict = field(default_factory=dict)

    @property
    def mesh(self) -> trimesh.Trimesh:
        """All parts as one mesh (for rendering and export)."""
        return trimesh.util.concatenate(self.parts) if len(self.parts) > 1 else self.parts[0]


# ---- shapes -------------------------------------------------------------------------------


def _revolve(profile_rz: list[tuple[float, float]], sections: int = 48) -> trimesh.Trimesh:
    """Revolve a (radius, z) polyline that starts and ends on the axis into a closed solid."""
    mesh = trimesh.creation.revolve(np.asarray(profile_rz, dtype=np.float64), sections=sections)
    mesh.merge_vertices()
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def _tube_along_arc(radius: float, tube: float, start: float, stop: float, center: np.ndarray,
                    segments: int = 24, sides: int = 12) -> trimesh.Trimesh:
    """A closed tube of radius ``tube`` along an arc in the x-z plane (a mug handle), capped."""
    angles = np.linspace(start, stop, segments)
    axis = center + radius * np.stack([np.cos(angles), np.zeros_like(angles), np.sin(angles)], 1)
    radial = np.stack([np.cos(angles), np.zeros_like(angles), np.sin(angles)], 1)
    binormal = np.array([0.0, 1.0, 0.0])
    ring = np.linspace(0, 2 * np.pi, sides, endpoint=False)
    verts = (axis[:, None] + tube * (np.cos(ring)[None, :, None] * radial[:, None]
                                     + np.sin(ring)[None, :, None] * binormal)).reshape(-1, 3)
    faces = []
    for i in range(segments - 1):
        for j in range(sides):
            a, b = i * sides + j, i * sides + (j + 1) % sides
            faces += [[a, b, a + sides], [b, b + sides, a + sides]]
    ends = len(verts)
    verts = np.vstack([verts, axis[0], axis[-1]])
    last = (segments - 1) * sides
    for j in range(sides):
        faces.append([ends, (j + 1) % sides, j])
        faces.append([ends + 1, last + j, last + (j + 1) % sides])
    mesh = trimesh.Trimesh(verts, np.array(faces), process=True)
    trimesh.repair.fix_normals(mesh)
    return mesh


def _blob(seed: int) -> trimesh.Trimesh:
    rng = np.random.default_rng(seed)
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.045)
    v = sphere.vertices / 0.045
    bumps = np.zeros(len(v))
    for _ in range(5):  # a few smooth low-frequency lobes
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        bumps += rng.uniform(0.05, 0.12) * np.cos(rng.integers(1, 3) * np.arccos(np.clip(v @ direction, -1, 1)))
    sphere.vertices = sphere.vertices * (1.0 + bumps - bumps.mean())[:, None]
    return sphere


def procedural_parts(name: str, seed: int = 0) -> list[trimesh.Trimesh]:
    if name == "box":
        return [trimesh.creation.box(extents=(0.07, 0.05, 0.10))]
    if name == "cylinder":
        return [trimesh.creation.cylinder(radius=0.03, height=0.11, sections=48)]
    if name == "bottle":
        return [_revolve([(0, -0.075), (0.032, -0.075), (0.034, -0.07), (0.034, 0.02), (0.022, 0.045),
                          (0.012, 0.055), (0.012, 0.075), (0, 0.075)])]
    if name == "mug":
        body = _revolve([(0, -0.05), (0.04, -0.05), (0.04, 0.05), (0.03, 0.05), (0.03, -0.04), (0, -0.04)])
        handle = _tube_along_arc(0.03, 0.0045, -np.pi / 2.4, np.pi / 2.4, np.array([0.0272, 0.0, 0.0]))
        return [body, handle]
    if name == "torus":
        return [trimesh.creation.torus(major_radius=0.04, minor_radius=0.014, major_sections=48, minor_sections=16)]
    if name == "blob":
        return [_blob(seed)]
    if name == "tool":  # a screwdriver: grip, shaft and blade, elongated and thin
        grip = trimesh.creation.cylinder(radius=0.013, height=0.09, sections=24)
        grip.apply_translation((0, 0, -0.04))
        shaft = trimesh.creation.cylinder(radius=0.003, height=0.09, sections=16)
        shaft.apply_translation((0, 0, 0.045))
        blade = trimesh.creation.box(extents=(0.006, 0.0012, 0.012))
        blade.apply_translation((0, 0, 0.094))
        return [grip, shaft, blade]
    raise ValueError(f"unknown object {name!r}; choose one of {', '.join(PROCEDURAL)} or a mesh file path")


def load_mesh_parts(path: Path, size: float = HANDHELD_SIZE_M) -> list[trimesh.Trimesh]:
    """Any mesh file trimesh reads (OBJ/PLY/GLB/STL), scaled so its longest side is ``size``."""
    try:
        mesh = trimesh.load(str(path), force="mesh")
    except Exception as exc:  # trimesh raises many types for bad files
        raise ValueError(f"{path}: not a readable mesh ({exc})") from exc
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"{path}: no triangles")
    mesh.apply_scale(size / float(np.max(mesh.extents)))
    return [mesh]


def _centre(parts: list[trimesh.Trimesh]) -> list[trimesh.Trimesh]:
    lo = np.min([p.bounds[0] for p in parts], axis=0)
    hi = np.max([p.bounds[1] for p in parts], axis=0)
    for p in parts:
        p.apply_translation(-(lo + hi) / 2)
    return parts


# ---- textures: albedo as a function of the canonical surface point --------------------------

AlbedoFn = Callable[[np.ndarray], np.ndarray]  # points [N, 3] (canonical) -> linear RGB [N, 3]


@dataclass
class Texture:
    name: str
    albedo: AlbedoFn


def _palette(rng: np.random.Generator, n: int) -> np.ndarray:
    hues = rng.uniform(0, 1, n)
    sat = rng.uniform(0.45, 0.85, n)
    val = rng.uniform(0.35, 0.9, n)
    # HSV -> RGB, vectorised
    i = np.floor(hues * 6).astype(int) % 6
    f = hues * 6 - np.floor(hues * 6)
    p, q, t = val * (1 - sat), val * (1 - f * sat), val * (1 - (1 - f) * sat)
    table = np.stack([np.stack(c, 1) for c in ((val, t, p), (q, val, p), (p, val, t), (p, q, val),
                                                (t, p, val), (val, p, q))])
    return table[i, np.arange(n)]


def make_texture(kind: str, seed: int = 0, image: Path | None = None, extent: float = 0.1) -> Texture:
    """Solid textures: checker, stripes (rotationally symmetric), noise, plain; or an image file."""
    rng = np.random.default_rng(seed)
    colours = _palette(rng, 3)
    if image is not None:
        return _image_texture(Path(image), extent)
    if kind == "checker":
        cell = 0.02

        def albedo(p: np.ndarray) -> np.ndarray:
            parity = np.floor(p / cell).astype(np.int64).sum(axis=1) % 2
            return np.where(parity[:, None] == 0, colours[0], colours[1] * 0.6 + 0.2)
    elif kind == "stripes":
        def albedo(p: np.ndarray) -> np.ndarray:
            band = (np.floor(p[:, 2] / 0.015).astype(np.int64) % 3)
            return colours[band]
    elif kind == "noise":
        freqs = rng.normal(scale=60.0, size=(3, 6, 3))
        phases = rng.uniform(0, 2 * np.pi, size=(3, 6))

        def albedo(p: np.ndarray) -> np.ndarray:
            waves = np.sin(np.einsum("nd,ckd->nck", p, freqs) + phases).mean(axis=2)
            return np.clip(0.5 + 0.9 * waves, 0.05, 0.95) * 0.5 + 0.45 * colours[0]
    elif kind == "plain":
        def albedo(p: np.ndarray) -> np.ndarray:
            return np.broadcast_to(colours[0], (len(p), 3)).copy()
    else:
        raise ValueError(f"unknown texture {kind!r}; choose checker, stripes, noise, plain or an image path")
    return Texture(kind, albedo)


def _image_texture(path: Path, extent: float) -> Texture:
    """Triplanar mapping of an image onto the object (no UVs needed)."""
    import cv2

    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"{path}: unreadable texture image")
    img = (cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB).astype(np.float64) / 255.0) ** 2.2  # to linear
    h, w = img.shape[:2]

    def albedo(p: np.ndarray) -> np.ndarray:
        uv = (p / extent + 0.5) % 1.0
        out = np.zeros((len(p), 3))
        for a, b in ((0, 1), (1, 2), (0, 2)):
            out += img[(uv[:, b] * (h - 1)).astype(int), (uv[:, a] * (w - 1)).astype(int)]
        return out / 3.0
    return Texture(f"image:{path.name}", albedo)


def make_object(name: str | Path, seed: int = 0, texture: str | None = None,
                texture_image: Path | None = None) -> SynthObject:
    """A library object by name, or a mesh file by path; texture chosen by seed unless given."""
    rng = np.random.default_rng(seed + 7919)
    path = Path(str(name))
    if str(name) in PROCEDURAL:
        parts = procedural_parts(str(name), seed)
        label = str(name)
    elif path.suffix and path.exists():
        parts = load_mesh_parts(path)
        label = path.stem
    else:
        raise ValueError(f"unknown object {name!r}; choose one of {', '.join(PROCEDURAL)} or a mesh file path")
    parts = _centre(parts)
    kind = texture or str(rng.choice(["checker", "noise", "stripes", "plain"], p=[0.35, 0.35, 0.15, 0.15]))
    extent = float(np.max(np.max([p.bounds[1] for p in parts], 0) - np.min([p.bounds[0] for p in parts], 0)))
    return SynthObject(
        name=label, parts=parts, texture=make_texture(kind, seed, texture_image, extent),
        roughness=float(rng.uniform(0.15, 0.5)), specular=float(rng.uniform(0.2, 0.6)),
        symmetric=label in SYMMETRIC and kind in ("plain", "stripes"))
