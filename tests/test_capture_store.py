"""Capture store: exact chunk reads, zarr compatibility, atomic commits."""

from pathlib import Path

import numpy as np
import pytest
import zarr

from storage.capture_store import CaptureError, CaptureStore, check_capture_id
from storage.chunk_io import FRAMES_COMPRESSOR, ChunkLayout, fast_path_supported, read_images

from conftest import small_rig


def write_random_capture(store: CaptureStore, capture_id: str = "cap", V: int = 5, F: int = 9,
                         H: int = 24, W: int = 32, seed: int = 0) -> np.ndarray:
    rig = small_rig(V, (W, H))
    data = np.random.default_rng(seed).integers(0, 256, (V, F, H, W, 3), dtype=np.uint8)
    with store.create(capture_id, rig, F, H, W, 30.0, source="test") as writer:
        for f in range(F):
            writer.write_frame(f, data[:, f])
        writer.commit()
    return data


def test_chunk_reads_return_exactly_the_frames_written(tmp_path: Path) -> None:
    store = CaptureStore(tmp_path)
    data = write_random_capture(store)
    cap = store.open("cap")
    assert cap._frames.layout is not None  # the direct chunk path is in use
    for start, n, views in [(0, 5, [0, 2, 4]), (4, 5, None), (8, 1, [3]), (2, 3, [4, 0])]:
        chunk = cap.chunk(start, n, views)
        expected = data[views if views is not None else slice(None), start:start + n].swapaxes(0, 1)
        assert chunk.shape == expected.shape
        np.testing.assert_array_equal(chunk, expected)
    np.testing.assert_array_equal(cap.frame(3, 7), data[3, 7])
    assert cap.compute_content_hash() == cap.content_hash


def test_frames_written_directly_are_read_identically_by_zarr_and_vice_versa(tmp_path: Path) -> None:
    store = CaptureStore(tmp_path)
    data = write_random_capture(store)
    np.testing.assert_array_equal(zarr.open_group(str(store.path("cap")), mode="r")["frames"][:], data)
    group = zarr.open_group(str(tmp_path / "by_zarr.zarr"), mode="w", zarr_format=3)
    arr = group.create_array("frames", shape=data.shape, chunks=(1, 1, *data.shape[2:]), dtype="uint8",
                             compressors=FRAMES_COMPRESSOR)
    arr[:] = data
    arr[1, 2] = 0  # an all-fill chunk zarr does not write to disk
    expected = data.copy()
    expected[1, 2] = 0
    layout = ChunkLayout(arr, fast_path_supported(arr))
    got = read_images(layout, [(v, f) for v in range(5) for f in range(9)])
    np.testing.assert_array_equal(np.stack(got).reshape(data.shape), expected)


def test_unsupported_layouts_fall_back_to_zarr(tmp_path: Path) -> None:
    group = zarr.open_group(str(tmp_path / "g.zarr"), mode="w", zarr_format=3)
    arr = group.create_array("frames", shape=(2, 2, 4, 4, 3), chunks=(1, 2, 4, 4, 3), dtype="uint8")
    assert fast_path_supported(arr) is None


def test_out_of_range_reads_name_the_capture(tmp_path: Path) -> None:
    store = CaptureStore(tmp_path)
    write_random_capture(store)
    cap = store.open("cap")
    with pytest.raises(CaptureError, match=r"cap: frame 9 out of range \[0, 9\)"):
        cap.chunk(5, 5)
    with pytest.raises(CaptureError, match="view 5 out of range"):
        cap.frame(5, 0)


def test_uncommitted_capture_is_never_listed_and_leaves_nothing(tmp_path: Path) -> None:
    store = CaptureStore(tmp_path)
    rig = small_rig(2, (8, 8))
    with pytest.raises(RuntimeError):
        with store.create("half", rig, 4, 8, 8, 30.0, source="test") as writer:
            writer.write_frame(0, np.zeros((2, 8, 8, 3), np.uint8))
            raise RuntimeError("writer dies")
    assert store.list() == []
    assert not store.path("half").exists()
    assert list(store.tmp_dir.iterdir()) == []
    with store.create("half", rig, 1, 8, 8, 30.0, source="test") as writer:
        with pytest.raises(CaptureError, match="commit after 0 of 1 frames"):
            writer.commit()


def test_existing_capture_is_kept_unless_overwritten(tmp_path: Path) -> None:
    store = CaptureStore(tmp_path)
    write_random_capture(store, seed=1)
    with pytest.raises(CaptureError, match="already exists"):
        write_random_capture(store, seed=2)
    rig = small_rig(5, (32, 24))
    new = np.full((5, 24, 32, 3), 7, np.uint8)
    with store.create("cap", rig, 1, 24, 32, 30.0, source="test", overwrite=True) as writer:
        writer.write_frame(0, new)
        writer.commit()
    assert store.list() == ["cap"]
    np.testing.assert_array_equal(store.open("cap").chunk(0, 1)[0], new)


def test_frames_must_arrive_in_order_with_the_right_shape(tmp_path: Path) -> None:
    store = CaptureStore(tmp_path)
    rig = small_rig(2, (8, 8))
    with store.create("c", rig, 3, 8, 8, 30.0, source="test") as writer:
        with pytest.raises(CaptureError, match="frame 1 written out of order"):
            writer.write_frame(1, np.zeros((2, 8, 8, 3), np.uint8))
        with pytest.raises(CaptureError, match=r"shape \(2, 8, 9, 3\)"):
            writer.write_frame(0, np.zeros((2, 8, 9, 3), np.uint8))


@pytest.mark.parametrize("bad", ["", ".hidden", "a/b", "../x", "x.zarr", "sp ace"])
def test_capture_ids_that_could_escape_or_collide_are_refused(bad: str) -> None:
    with pytest.raises(CaptureError, match="invalid capture id"):
        check_capture_id(bad)
