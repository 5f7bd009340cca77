"""Gaussian fields to/from binary little-endian PLY (numpy only, no pickles).

One ``vertex`` element, float32 properties: x y z, scale_0 scale_1 (tangent sigmas, metres),
rot_0..rot_3 (wxyz), opacity, then the appearance: albedo_0..2, specular, roughness,
transfer_0..K-1 (decomposed) or sh_0..3K-1 (baseline, coefficient-major, RGB inner).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from .appearance import DecomposedAppearance, SHColourAppearance
from .fields import ObjectField

_PLY_TYPES = {"float": "<f4", "float32": "<f4", "double": "<f8", "float64": "<f8", "uchar": "u1",
              "uint8": "u1", "int": "<i4", "int32": "<i4", "uint": "<u4", "uint32": "<u4",
              "short": "<i2", "ushort": "<u2", "char": "i1"}


def write_ply(path: str | Path, columns: dict[str, np.ndarray], comments: tuple[str, ...] = ()) -> None:
    """Write named per-vertex columns as float32.

    Args:
        path: Output file.
        columns: name -> [N] or [N, k] arrays; a [N, k] column becomes ``name_0 .. name_{k-1}``.
        comments: Header comment lines.
    """
    flat: dict[str, np.ndarray] = {}
    n = None
    for name, arr in columns.items():
        a = np.asarray(arr, dtype=np.float32)
        n = len(a) if n is None else n
        if len(a) != n:
            raise ValueError(f"column {name!r} has {len(a)} rows, expected {n}")
        if a.ndim == 1:
            flat[name] = a
        else:
            for j in range(a.reshape(n, -1).shape[1]):
                flat[f"{name}_{j}"] = a.reshape(n, -1)[:, j]
    n = n or 0
    header = ["ply", "format binary_little_endian 1.0", *[f"comment {c}" for c in comments],
              f"element vertex {n}", *[f"property float {k}" for k in flat], "end_header"]
    record = np.empty(n, dtype=[(k, "<f4") for k in flat])
    for k, v in flat.items():
        record[k] = v
    with open(path, "wb") as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        fh.write(record.tobytes())


def read_ply(path: str | Path) -> tuple[dict[str, np.ndarray], list[str]]:
    """Read a binary little-endian PLY's ``vertex`` element -> (columns by property name, comments)."""
    data = Path(path).read_bytes()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise ValueError(f"{path}: not a PLY file (missing 'ply' magic or 'end_header')")
    lines = data[:end].decode("ascii").splitlines()
    if "format binary_little_endian 1.0" not in lines:
        raise ValueError(f"{path}: only binary_little_endian 1.0 is supported")
    comments, props, count, in_vertex = [], [], 0, False
    for line in lines[1:]:
        tok = line.split()
        if tok[0] == "comment":
            comments.append(line[len("comment "):])
        elif tok[0] == "element":
            in_vertex = tok[1] == "vertex"
            if in_vertex:
                count = int(tok[2])
            elif props:
                raise ValueError(f"{path}: elements after 'vertex' are not supported")
        elif tok[0] == "property" and in_vertex:
            if tok[1] == "list":
                raise ValueError(f"{path}: list properties are not supported")
            props.append((tok[2], _PLY_TYPES[tok[1]]))
    record = np.frombuffer(data, dtype=props, count=count, offset=end + len(b"end_header\n"))
    return {k: np.array(record[k]) for k, _ in props}, comments


def stack_columns(columns: dict[str, np.ndarray], prefix: str) -> np.ndarray:
    """Gather ``prefix_0 .. prefix_{k-1}`` into [N, k]."""
    k = 0
    while f"{prefix}_{k}" in columns:
        k += 1
    if k == 0:
        raise KeyError(f"PLY has no '{prefix}_0' property")
    return np.stack([columns[f"{prefix}_{j}"] for j in range(k)], axis=1)


def object_field_columns(field: ObjectField) -> dict[str, np.ndarray]:
    """The canonical object field as PLY columns (activated values, float32)."""
    with torch.no_grad():
        q = field.quats / field.quats.norm(dim=-1, keepdim=True)
        cols = {"x": field.means[:, 0], "y": field.means[:, 1], "z": field.means[:, 2],
                "scale": field.scales(), "rot": q, "opacity": field.opacities()}
        app = field.appearance
        if isinstance(app, DecomposedAppearance):
            cols.update(albedo=app.albedo(), specular=app.specular(), roughness=app.roughness(), transfer=app.transfer)
        elif isinstance(app, SHColourAppearance):
            cols.update(sh=app.sh.reshape(len(q), -1))
        return {k: v.detach().cpu().numpy() for k, v in cols.items()}


def save_object_field(path: str | Path, field: ObjectField) -> None:
    """Export the canonical object Gaussians (appearance kind recorded in a comment)."""
    write_ply(path, object_field_columns(field), comments=(f"hopg appearance {field.appearance.kind}",))


def load_gaussian_columns(path: str | Path) -> dict[str, np.ndarray]:
    """Read a :func:`save_object_field` file back into the same named [N] / [N, k] arrays."""
    cols, comments = read_ply(path)
    kind = next((c.split()[-1] for c in comments if c.startswith("hopg appearance")), None)
    out = {"x": cols["x"], "y": cols["y"], "z": cols["z"], "scale": stack_columns(cols, "scale"),
           "rot": stack_columns(cols, "rot"), "opacity": cols["opacity"]}
    if kind == "decomposed":
        out.update(albedo=stack_columns(cols, "albedo"), specular=cols["specular"],
                   roughness=cols["roughness"], transfer=stack_columns(cols, "transfer"))
    elif kind == "baseline":
        out.update(sh=stack_columns(cols, "sh"))
    else:
        raise ValueError(f"{path}: missing 'hopg appearance' comment")
    return out
