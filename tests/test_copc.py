"""COPC inputs: a read with a box decodes only the octree nodes it overlaps."""

from __future__ import annotations

import struct
import subprocess
import sys
import time
from pathlib import Path

import laspy
import numpy as np
import pytest
from pyproj import CRS

from core import gridding
from core.errors import (CancelledError, EmptyDataError, ParameterError, PointCloudFormatError,
                         SubsidenceError)
from core.grid import GridSpec
from core.progress import Progress
from core.reading import copc_points_in, inspect_cloud, read_points
from tests.conftest import shared

#: The two COPC files of the shared collection; lone-star's WKT says geocentric but
#: its coordinates are UTM 12N metres (SOURCES.md), hence the override.
COPC = {"simple": ("format_edge_cases/laspy/simple.copc.laz", None),
        "lone-star": ("format_edge_cases/pdal/lone-star.copc.laz", "EPSG:32612")}


def _info(name: str):
    relative, override = COPC[name]
    return inspect_cloud(shared(relative), crs_override=override)


def _read_all(info, **kwargs):
    """Concatenated chunks of read_points (empty arrays when none)."""
    chunks = list(read_points(info, **kwargs))
    return tuple(np.concatenate([c[i] for c in chunks]) for i in range(3))


def _boxes(x: np.ndarray, y: np.ndarray):
    """Sub-boxes of a cloud: a corner quarter, a thin central strip, and one whose
    lower-left corner is a point (edges are inclusive)."""
    x0, x1, y0, y1 = x.min(), x.max(), y.min(), y.max()
    w, h = x1 - x0, y1 - y0
    i = len(x) // 3
    return [(x0, y0, x0 + w / 2, y0 + h / 2),
            (x0 + 0.45 * w, y0, x0 + 0.55 * w, y1),
            (float(x[i]), float(y[i]), float(x[i]) + w / 5, float(y[i]) + h / 5)]


class _DecodeSpy:
    """Counts the points laspy's COPC node decoder returns."""

    def __init__(self, monkeypatch):
        self.points = 0
        original = laspy.CopcReader._fetch_and_decompress_points_of_nodes

        def spy(reader, nodes):
            records = original(reader, nodes)
            self.points += len(records)
            return records

        monkeypatch.setattr(laspy.CopcReader, "_fetch_and_decompress_points_of_nodes", spy)


def test_copc_is_detected_and_recorded():
    for name in COPC:
        info = _info(name)
        assert info.copc and info.compressed
        assert info.to_record()["copc"] is True
    for plain in ("format_edge_cases/pdal/simple.laz", "format_edge_cases/pdal/simple.las"):
        info = inspect_cloud(shared(plain))
        assert not info.copc and info.to_record()["copc"] is False


def test_full_read_of_a_large_copc_is_laspy_s():
    """518 862 points: decoded chunks are handed on in several slices, none lost or repeated."""
    info = _info("lone-star")
    x, y, z = _read_all(info, chunk_points=1_000_000)
    las = laspy.read(shared(COPC["lone-star"][0]))
    assert len(x) == info.point_count == len(las.points)
    np.testing.assert_array_equal(x, np.asarray(las.x))
    np.testing.assert_array_equal(y, np.asarray(las.y))
    np.testing.assert_array_equal(z, np.asarray(las.z))


@pytest.mark.parametrize("name", sorted(COPC))
@pytest.mark.parametrize("chunk_points", [100, 1_000_000])
def test_box_read_is_the_full_read_filtered(name, chunk_points):
    info = _info(name)
    x, y, z = _read_all(info)
    for box in _boxes(x, y):
        keep = (x >= box[0]) & (x <= box[2]) & (y >= box[1]) & (y <= box[3])
        assert 0 < keep.sum() < len(x)
        bx, by, bz = _read_all(info, bbox=box, chunk_points=chunk_points)
        np.testing.assert_array_equal(bx, x[keep])
        np.testing.assert_array_equal(by, y[keep])
        np.testing.assert_array_equal(bz, z[keep])


def test_box_read_decodes_only_the_overlapping_nodes(monkeypatch):
    info = _info("lone-star")
    xmin, ymin, _, xmax, ymax, _ = info.bounds
    box = (xmin, ymin, xmin + (xmax - xmin) / 4, ymin + (ymax - ymin) / 4)
    spy = _DecodeSpy(monkeypatch)
    fractions = []
    bx, _, _ = _read_all(info, bbox=box, chunk_points=20_000,
                         progress=Progress.of(lambda f, m: fractions.append(f)))
    assert len(bx) <= spy.points < info.point_count / 2
    assert len(fractions) > 1 and fractions == sorted(fractions) and fractions[-1] == 1.0


def test_box_read_with_reprojection_is_the_full_read_filtered():
    info = _info("lone-star")
    target = CRS("EPSG:32613")
    x, y, z = _read_all(info, target_crs=target)
    for box in _boxes(x, y)[:2]:
        keep = (x >= box[0]) & (x <= box[2]) & (y >= box[1]) & (y <= box[3])
        bx, by, bz = _read_all(info, bbox=box, target_crs=target)
        np.testing.assert_array_equal(bx, x[keep])
        np.testing.assert_array_equal(by, y[keep])
        np.testing.assert_array_equal(bz, z[keep])


def test_gridding_a_copc_tile_matches_gridding_the_full_read():
    info = _info("lone-star")
    xmin, ymin, _, xmax, ymax, _ = info.bounds
    grid = GridSpec.covering(xmin + 5.0, ymin + 5.0, xmin + 15.0, ymin + 12.0, 0.05)
    full = gridding.UniAccumulator(grid)
    for x, y, z in read_points(info):
        full.add(z, full.cell_index(x, y))
    expected = full.result()
    tile = gridding.grid_cloud(info, grid, target_crs=info.horizontal_crs, chunk_points=30_000)
    assert 0 < tile.points < info.point_count
    np.testing.assert_array_equal(tile.z.values, expected.z.values)
    np.testing.assert_array_equal(tile.count, expected.count)
    assert tile.points == expected.points


def test_cancel_stops_a_box_read():
    info = _info("simple")
    xmin, ymin, _, xmax, ymax, _ = info.bounds
    chunks = read_points(info, bbox=(xmin, ymin, xmax, ymax), chunk_points=100,
                         progress=Progress.of(cancelled=lambda: True))
    with pytest.raises(CancelledError):
        next(chunks)


def test_box_outside_a_copc_is_empty_and_names_the_header_extent():
    info = _info("simple")
    with pytest.raises(EmptyDataError, match=r"none of its 1065 points lies inside the box x "
                                             r"0\.00\.\.10\.00.*spans x 635619\.85\.\.638982\.55"):
        list(read_points(info, bbox=(0.0, 0.0, 10.0, 10.0)))


def test_octree_count_bounds_the_points_a_box_read_returns(monkeypatch):
    info = _info("lone-star")
    xmin, ymin, _, xmax, ymax, _ = info.bounds
    box = (xmin + 5.0, ymin + 5.0, xmin + 15.0, ymin + 12.0)
    spy = _DecodeSpy(monkeypatch)
    inside = len(_read_all(info, bbox=box)[0])
    # The count is that of the nodes the read decodes, from the hierarchy alone.
    assert copc_points_in(info, box) == spy.points
    assert inside <= spy.points < info.point_count
    assert copc_points_in(info, (xmin, ymin, xmax, ymax)) == info.point_count
    assert copc_points_in(info, (0.0, 0.0, 10.0, 10.0)) == 0


def test_octree_count_of_a_plain_file_is_refused():
    info = inspect_cloud(shared("format_edge_cases/laspy/simple1_4.las"))
    with pytest.raises(ParameterError, match="simple1_4.las: not a COPC file"):
        copc_points_in(info, (0.0, 0.0, 1.0, 1.0))


def _copy(tmp_path: Path, data: bytes, name: str) -> Path:
    path = tmp_path / name
    path.write_bytes(data)
    return path


def _hierarchy(data: bytes) -> tuple[int, int]:
    """Offset and size of the root hierarchy page, from the COPC info VLR (the first VLR)."""
    header_size = struct.unpack_from("<H", data, 94)[0]
    return struct.unpack_from("<QQ", data, header_size + 54 + 40)


def _cut(data: bytes, fraction: float) -> bytes:
    return data[:int(len(data) * fraction)]


def _root_beyond_end(data: bytes) -> bytes:
    out = bytearray(data)
    header_size = struct.unpack_from("<H", data, 94)[0]
    struct.pack_into("<Q", out, header_size + 54 + 40, 2 * len(data))
    return bytes(out)


def _node_beyond_end(data: bytes) -> bytes:
    """The first hierarchy entry's node moved past the end.

    Entries are 32 bytes: voxel key (4 int32), offset (uint64), size and count (int32).
    """
    out = bytearray(data)
    start, _ = _hierarchy(data)
    struct.pack_into("<Q", out, start + 16, len(data) + 10)
    return bytes(out)


def _page_pointer(data: bytes, offset: int) -> bytes:
    """The first hierarchy entry made a pointer (count -1) to a 32-byte page at ``offset``."""
    out = bytearray(data)
    start, _ = _hierarchy(data)
    struct.pack_into("<Qii", out, start + 16, offset, 32, -1)
    return bytes(out)


def _zeroed_node(data: bytes) -> bytes:
    """The first node's compressed points zeroed, as in a partly written download."""
    out = bytearray(data)
    start, _ = _hierarchy(data)
    node, size = struct.unpack_from("<Qi", data, start + 16)
    out[node:node + size] = bytes(size)
    return bytes(out)


@pytest.mark.parametrize("damage, fragment", [
    (lambda d: _cut(d, 0.5), "do not fit"),
    (lambda d: _cut(d, 0.95), "COPC hierarchy of 2080 bytes"),
    (_root_beyond_end, "COPC hierarchy of 2080 bytes"),
    (_node_beyond_end, "outside its point data"),
    (_zeroed_node, "COPC nodes cannot be decoded"),
])
def test_damaged_copc_gives_one_line_error(tmp_path, damage, fragment):
    data = shared(COPC["simple"][0]).read_bytes()
    path = _copy(tmp_path, damage(data), "damaged.copc.laz")
    start = time.monotonic()
    with pytest.raises(PointCloudFormatError, match=fragment) as excinfo:
        info = inspect_cloud(path)
        xmin, ymin, _, xmax, ymax, _ = info.bounds
        list(read_points(info, bbox=(xmin, ymin, xmax, ymax)))
    assert time.monotonic() - start < 5
    message = str(excinfo.value)
    assert isinstance(excinfo.value, SubsidenceError)
    assert path.name in message and "\n" not in message


@pytest.mark.parametrize("target", ["beyond the end", "its own page"])
def test_hierarchy_page_pointer_going_nowhere_does_not_hang(tmp_path, target):
    """laspy re-reads a page that does not list the entry pointing to it, forever."""
    data = shared(COPC["simple"][0]).read_bytes()
    offset = len(data) + 10 if target == "beyond the end" else _hierarchy(data)[0]
    path = _copy(tmp_path, _page_pointer(data, offset), "damaged.copc.laz")
    # In a child process so that a regression shows as a timeout, not a stuck test run.
    code = ("import sys; from core.reading import copc_points_in, inspect_cloud, read_points\n"
            "from core.errors import PointCloudFormatError\n"
            "info = inspect_cloud(sys.argv[1]); b = info.bounds\n"
            "try:\n    list(read_points(info, bbox=(b[0], b[1], b[3], b[4])))\n"
            "except PointCloudFormatError as e:\n    print(e)\n")
    done = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True,
                          text=True, timeout=60, cwd=Path(__file__).resolve().parents[1])
    assert "damaged.copc.laz: the COPC hierarchy cannot be read" in done.stdout, done.stderr
    assert "does not list it" in done.stdout and done.stdout.count("\n") == 1
