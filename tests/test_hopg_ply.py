"""Gaussian PLY export reads back bit for bit."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from models.hopg.fields import ObjectField
from models.hopg.ply import load_gaussian_columns, object_field_columns, read_ply, save_object_field, write_ply
from models.hopg.sh import fibonacci_sphere


def _field(appearance: str) -> ObjectField:
    g = torch.Generator().manual_seed(0)
    normals = fibonacci_sphere(200, torch.float32)
    obj = ObjectField(0.05 * normals, normals, torch.rand(200, 3, generator=g), torch.eye(4, dtype=torch.float64)[None],
                      appearance=appearance)
    with torch.no_grad():  # make every stored attribute non-trivial
        for p in obj.parameters():
            p.add_(0.01 * torch.randn(p.shape, generator=g))
    return obj


@pytest.mark.parametrize("appearance", ["decomposed", "baseline"])
def test_object_field_ply_round_trip_is_exact(tmp_path: Path, appearance: str) -> None:
    obj = _field(appearance)
    path = tmp_path / "object.ply"
    save_object_field(path, obj)
    written = object_field_columns(obj)
    back = load_gaussian_columns(path)
    assert set(back) == set(written)
    for key, value in written.items():
        assert back[key].dtype == np.float32
        np.testing.assert_array_equal(back[key], value.astype(np.float32).reshape(back[key].shape))
    if appearance == "decomposed":
        assert back["transfer"].shape == (200, 9) and back["albedo"].shape == (200, 3)
    else:
        assert back["sh"].shape == (200, 48)


def test_ply_header_is_standard_binary_little_endian(tmp_path: Path) -> None:
    path = tmp_path / "t.ply"
    write_ply(path, {"x": np.arange(3.0), "rot": np.ones((3, 4))}, comments=("hello",))
    head = path.read_bytes().split(b"end_header\n")[0].decode()
    assert head.startswith("ply\nformat binary_little_endian 1.0\ncomment hello\nelement vertex 3\n")
    assert "property float rot_3" in head
    cols, comments = read_ply(path)
    assert comments == ["hello"]
    np.testing.assert_array_equal(cols["x"], [0, 1, 2])
    assert path.stat().st_size == len(head) + len("end_header\n") + 3 * 5 * 4


def test_reader_rejects_ascii_ply(tmp_path: Path) -> None:
    path = tmp_path / "a.ply"
    path.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 0\nend_header\n")
    with pytest.raises(ValueError, match="binary_little_endian"):
        read_ply(path)
