"""Tests of core.reading: LAS/LAZ headers, CRS, streamed points, bad inputs."""

from __future__ import annotations

import datetime as dt
import json
import shutil
import struct
import subprocess
import sys
import time
from pathlib import Path

import laspy
import numpy as np
import pytest
from laspy.vlrs.known import WktCoordinateSystemVlr
from pyproj import CRS, Transformer

from core import reading
from core.errors import (CancelledError, CRSError, EmptyDataError, MissingFileError,
                         ParameterError, PointCloudFormatError)
from core.progress import Progress
from core.reading import inspect_cloud, read_points, reconcile_crs

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
EDGE = DATA / "format_edge_cases"
BMX = DATA / "multi_epoch" / "autzen_bmx"
US_FOOT = 1200 / 3937

pytestmark = pytest.mark.skipif(not EDGE.is_dir(),
                                reason=f"shared test data not found at {DATA}")


def _laspy_xyz(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All points as laspy reads them, for comparison."""
    las = laspy.read(path)
    return np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)


def _read_all(info, **kwargs) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Concatenate the chunks of read_points."""
    chunks = list(read_points(info, **kwargs))
    return tuple(np.concatenate([c[i] for c in chunks]) for i in range(3))


def _write_cloud(path: Path, x, y, z, crs: str | None = None, version: str = "1.4",
                 point_format: int = 6) -> Path:
    """Write a small cloud with laspy (mm resolution)."""
    header = laspy.LasHeader(point_format=point_format, version=version)
    header.scales = np.array([0.001, 0.001, 0.001])
    header.offsets = np.array([np.floor(np.min(x)), np.floor(np.min(y)), 0.0])
    if crs is not None:
        header.add_crs(CRS(crs))
    las = laspy.LasData(header)
    las.x, las.y, las.z = x, y, z
    las.write(path)
    return path


def _grid_points(x0: float, y0: float, n: int = 20, step: float = 1.0):
    """Points at cell centres of an n x n metre grid, away from integer box edges."""
    gx, gy = np.meshgrid(np.arange(n) * step + 0.5, np.arange(n) * step + 0.5)
    x, y = gx.ravel() + x0, gy.ravel() + y0
    return x, y, 100.0 + 0.01 * np.arange(x.size)


# --- formats -------------------------------------------------------------------------------

@pytest.mark.parametrize("name, version, point_format", [
    ("pdal/permutations_1.0_0.las", "1.0", 0),
    ("pdal/permutations_1.0_1.las", "1.0", 1),
    ("pdal/permutations_1.1_0.las", "1.1", 0),
    ("pdal/permutations_1.1_1.las", "1.1", 1),
    ("pdal/permutations_1.2_0.las", "1.2", 0),
    ("pdal/permutations_1.2_1.las", "1.2", 1),
    ("pdal/permutations_1.2_2.las", "1.2", 2),
    ("pdal/permutations_1.2_3.las", "1.2", 3),
    ("laspy/simple1_1.las", "1.1", 1),
    ("laspy/simple1_3.las", "1.3", 4),
    ("pdal/extrabytes.las", "1.4", 3),
    ("pdal/wontcompress3.las", "1.4", 6),
    ("laspy/unregistered_extra_bytes.las", "1.4", 6),
])
def test_las_versions_read_like_laspy(name, version, point_format):
    path = EDGE / name
    info = inspect_cloud(path)
    assert (info.version, info.point_format, info.compressed) == (version, point_format, False)
    x, y, z = _read_all(info)
    ex, ey, ez = _laspy_xyz(path)
    assert info.point_count == len(ex) == len(x)
    assert x.dtype == y.dtype == z.dtype == np.float64
    np.testing.assert_array_equal(x, ex)
    np.testing.assert_array_equal(y, ey)
    np.testing.assert_array_equal(z, ez * info.z_to_metre)


@pytest.mark.parametrize("name", ["pdal/simple.laz", "pdal/liblas-generated.laz",
                                  "lazperf/point10-1.0.laz", "lazperf/point-time-1.4.las.laz",
                                  "laspy/simple.copc.laz", "laspy/fullwave.laz",
                                  "laspy/append-bug.laz"])
def test_laz_reads_like_laspy(name):
    path = EDGE / name
    info = inspect_cloud(path)
    assert info.compressed
    x, y, z = _read_all(info, chunk_points=500)
    ex, ey, ez = _laspy_xyz(path)
    np.testing.assert_array_equal(x, ex)
    np.testing.assert_array_equal(y, ey)
    np.testing.assert_array_equal(z, ez * info.z_to_metre)


def test_laz_and_las_of_the_same_points_agree():
    las = _read_all(inspect_cloud(EDGE / "pdal/simple.las"))
    laz = _read_all(inspect_cloud(EDGE / "pdal/simple.laz"))
    for a, b in zip(las, laz):
        np.testing.assert_array_equal(a, b)


def test_inspect_reports_header_facts():
    info = inspect_cloud(EDGE / "pdal/permutations_1.2_3.las")
    assert info.creation_date == dt.date(2008, 3, 18)
    assert info.bounds == pytest.approx((470692.44, 4602888.90, 16.0, 470692.44, 4602888.90, 16.0))
    # COPC writers leave the date as day 1 of year 1: that is "no date".
    assert inspect_cloud(EDGE / "laspy/simple.copc.laz").creation_date is None


# --- CRS -------------------------------------------------------------------------------

def test_crs_from_wkt():
    info = inspect_cloud(EDGE / "lazperf/point-time-1.4.las.laz")
    assert info.crs_source == "wkt"
    assert info.horizontal_crs.equals(CRS(26910), ignore_axis_order=True)
    assert info.crs_problem is None and info.z_unit == "metre" and info.z_to_metre == 1.0


def test_crs_from_wkt_with_towgs84_compares_equal_to_epsg(tmp_path):
    info = inspect_cloud(EDGE / "pdal/wontcompress3.las")
    assert info.horizontal_crs.is_bound
    path = _write_cloud(tmp_path / "one.las", [info.bounds[0]], [info.bounds[1]], [0.0],
                        crs="EPSG:26919")
    assert not reconcile_crs(info, inspect_cloud(path)).transform_epoch2


def test_crs_from_geotiff_keys():
    info = inspect_cloud(EDGE / "pdal/autzen-utm.las")
    assert info.crs_source == "geotiff"
    assert info.horizontal_crs.to_epsg() == 26910
    assert info.crs_problem is None


def test_vertical_crs_from_geotiff_keys():
    info = inspect_cloud(EDGE / "liblas/srs_vertcs.las")
    assert info.horizontal_crs.to_epsg() == 32617
    assert info.vertical_crs.to_epsg() == 5703
    assert info.crs.is_compound
    assert (info.z_unit, info.z_to_metre) == ("metre", 1.0)


def test_empty_wkt_is_unknown_crs_with_warning():
    info = inspect_cloud(EDGE / "pdal/warsaw_small.las")
    assert info.crs is None and info.crs_source == "none" and info.crs_problem is None
    assert any("WKT VLR" in w and "warsaw_small" in w for w in info.warnings)
    assert len(_read_all(info)[0]) == 3000


def test_wkt_wins_over_disagreeing_geotiff_when_wkt_bit_set():
    info = inspect_cloud(EDGE / "laspy/file_with_both_wkt_and_geotiff_vlrs.las")
    assert info.crs_source == "wkt"
    assert "Nebraska_ft" in info.horizontal_crs.name
    warning = next(w for w in info.warnings if "disagree" in w)
    assert "NAD83_2011_Nebraska_ft" in warning and "EPSG:32104" in warning
    # The WKT's CRS is in feet, so the file cannot feed the method.
    assert "US survey foot" in info.crs_problem
    with pytest.raises(CRSError, match="US survey foot"):
        read_points(info)


@pytest.mark.parametrize("wkt_bit, winner", [(False, 2180), (True, 32634)])
def test_geotiff_authoritative_without_wkt_bit(tmp_path, wkt_bit, winner):
    x, y, z = _grid_points(637000, 486000, n=2)
    path = _write_cloud(tmp_path / "both.las", x, y, z, crs="EPSG:2180", version="1.2",
                        point_format=3)
    las = laspy.read(path)
    las.header.vlrs.append(WktCoordinateSystemVlr(CRS(32634).to_wkt()))
    las.header.global_encoding.wkt = wkt_bit
    las.write(path)
    info = inspect_cloud(path)
    assert info.crs_source == ("wkt" if wkt_bit else "geotiff")
    assert info.horizontal_crs.to_epsg() == winner
    assert any("disagree" in w for w in info.warnings)


def test_us_survey_feet_converted_on_autzen_bmx():
    path = BMX / "autzen-bmx-2010.las"
    info = inspect_cloud(path)
    assert info.vertical_crs is not None
    assert info.z_unit == "US survey foot"
    assert info.z_to_metre == pytest.approx(US_FOOT, rel=1e-14)
    x, y, z = _read_all(info)
    ex, ey, ez = _laspy_xyz(path)
    np.testing.assert_array_equal(x, ex)
    np.testing.assert_allclose(z, ez * 0.3048006096012192, rtol=1e-14)
    assert 128 < z.min() < z.max() < 133  # 422..434 ftUS


def test_run_record_names_the_z_conversion():
    record = inspect_cloud(BMX / "autzen-bmx-2010.las").to_record()
    assert record["z_note"].startswith("Z converted from US survey foot to metre")
    assert record["crs"].startswith("NAD83 / Oregon LCC (m) + NAVD88 height (ftUS)")
    assert record["creation_date"] == "2025-12-05" and record["point_count"] == 829
    json.dumps(record)
    assert inspect_cloud(EDGE / "pdal/simple.las").to_record()["z_note"] is None


def test_feet_vertical_from_geotiff_key_kept_under_2d_override():
    path = EDGE / "liblas/certainty3d-color-utm-feet-navd88.las"
    info = inspect_cloud(path)
    assert info.z_unit == "US survey foot"
    assert "US survey foot" in info.crs_problem  # horizontal is California zone 5 (ftUS)
    fixed = inspect_cloud(path, crs_override="EPSG:26911")
    assert fixed.crs_problem is None and fixed.crs_source == "override"
    assert fixed.z_unit == "US survey foot"
    assert any("keeping the file's Z unit" in w for w in fixed.warnings)


@pytest.mark.parametrize("name, fragment", [
    ("pdal/epsg_4326.las", "geographic"),
    ("pdal/autzen-dd.las", "geographic"),
    ("pdal/lone-star.copc.laz", "geocentric"),
    ("pdal/test1_4.las", "US survey foot"),
])
def test_unusable_horizontal_crs_refused(name, fragment):
    info = inspect_cloud(EDGE / name)
    assert fragment in info.crs_problem
    for call in (lambda: read_points(info), lambda: reconcile_crs(info, info)):
        with pytest.raises(CRSError) as excinfo:
            call()
        message = str(excinfo.value)
        assert name.split("/")[1] in message and "metres is expected" in message
        assert "--crs" in message and "\n" not in message


def test_override_fixes_a_wrong_crs_tag():
    info = inspect_cloud(EDGE / "pdal/lone-star.copc.laz", crs_override="EPSG:32612")
    assert info.crs_source == "override" and info.crs_problem is None
    assert any("replaces" in w for w in info.warnings)
    x, y, z = _read_all(info, bbox=(515370, 4918350, 515380, 4918360))
    assert len(x) > 0 and x.min() >= 515370 and y.max() <= 4918360


def test_override_supplies_a_missing_crs_silently():
    info = inspect_cloud(EDGE / "pdal/simple.las", crs_override="EPSG:26910")
    assert info.crs_source == "override" and info.horizontal_crs.to_epsg() == 26910
    assert info.warnings == ()


def test_override_that_is_geographic_is_refused():
    info = inspect_cloud(EDGE / "pdal/simple.las", crs_override="EPSG:4326")
    assert info.crs_problem.startswith(f"{EDGE / 'pdal/simple.las'}: --crs")
    assert "geographic" in info.crs_problem


def test_unparsable_override_raises():
    with pytest.raises(CRSError, match="not-a-crs"):
        inspect_cloud(EDGE / "pdal/simple.las", crs_override="not-a-crs")


# --- two epochs -------------------------------------------------------------------------------

def test_reconcile_same_crs():
    epoch = reconcile_crs(inspect_cloud(BMX / "autzen-bmx-2010.las"),
                          inspect_cloud(BMX / "autzen-bmx-2023.las"))
    assert epoch.crs.to_epsg() == 2991 and not epoch.transform_epoch2
    assert epoch.warnings == ()


def test_reconcile_one_crs_missing():
    utm = inspect_cloud(EDGE / "pdal/autzen-utm.las")
    bare = inspect_cloud(EDGE / "pdal/simple.las")
    with pytest.raises(CRSError, match=r"epoch 2 .*simple\.las.* has no CRS, epoch 1 is .*"
                                       r"EPSG:26910.*--crs EPSG:26910"):
        reconcile_crs(utm, bare)
    with pytest.raises(CRSError, match="epoch 1 .* has no CRS"):
        reconcile_crs(bare, utm)


def test_reconcile_no_crs_at_all_proceeds_with_warning():
    bare = inspect_cloud(EDGE / "pdal/simple.las")
    epoch = reconcile_crs(bare, bare)
    assert epoch.crs is None and not epoch.transform_epoch2
    assert "neither epoch" in epoch.warnings[0]


def test_reprojection_between_different_crs_is_accurate(tmp_path):
    x, y, z = _grid_points(637000, 486000)
    to_utm = Transformer.from_crs(2180, 32634, always_xy=True)
    ux, uy = to_utm.transform(x, y)
    one = inspect_cloud(_write_cloud(tmp_path / "e1.las", x, y, z, crs="EPSG:2180"))
    two = inspect_cloud(_write_cloud(tmp_path / "e2.laz", ux, uy, z, crs="EPSG:32634"))
    epoch = reconcile_crs(one, two)
    assert epoch.transform_epoch2 and epoch.crs.to_epsg() == 2180
    assert any("reprojected" in w and "EPSG:32634" in w for w in epoch.warnings)

    rx, ry, rz = _read_all(two, target_crs=epoch.crs)
    assert np.abs(rx - x).max() < 3e-3 and np.abs(ry - y).max() < 3e-3
    np.testing.assert_allclose(rz, z, atol=1e-9)  # Z passes through

    # Clipping happens in the target CRS; box edges lie between the points.
    box = (637003.0, 486005.0, 637010.0, 486012.0)
    bx, by, _ = _read_all(two, bbox=box, target_crs=epoch.crs, chunk_points=13)
    inside = (x > box[0]) & (x < box[2]) & (y > box[1]) & (y < box[3])
    assert len(bx) == inside.sum() == 49
    np.testing.assert_allclose(np.sort(bx), np.sort(x[inside]), atol=3e-3)


def test_vertical_datum_difference_warns(tmp_path):
    x, y, z = _grid_points(637000, 486000, n=2)
    one = inspect_cloud(_write_cloud(tmp_path / "a.las", x, y, z, crs="EPSG:2180+EPSG:9651"))
    two = inspect_cloud(_write_cloud(tmp_path / "b.las", x, y, z, crs="EPSG:2180+EPSG:5703"))
    epoch = reconcile_crs(one, two)
    assert not epoch.transform_epoch2
    assert any("vertical datums differ" in w for w in epoch.warnings)


def test_extent_in_the_comparison_crs(tmp_path):
    x, y, z = _grid_points(637000, 486000)
    to_utm = Transformer.from_crs(2180, 32634, always_xy=True)
    one = inspect_cloud(_write_cloud(tmp_path / "e1.las", x, y, z, crs="EPSG:2180"))
    two = inspect_cloud(_write_cloud(tmp_path / "e2.las", *to_utm.transform(x, y), z,
                                     crs="EPSG:32634"))
    assert reading.extent_in(one, one.horizontal_crs) == (x.min(), y.min(), x.max(), y.max())
    # The UTM box, turned by the grids' convergence (~1.4 deg), encloses the points with ~0.5 m.
    box = reading.extent_in(two, one.horizontal_crs)
    assert box[0] <= x.min() and box[1] <= y.min() and box[2] >= x.max() and box[3] >= y.max()
    assert box == pytest.approx((x.min(), y.min(), x.max(), y.max()), abs=1.0)
    bare = inspect_cloud(EDGE / "pdal/simple.las")
    assert reading.extent_in(bare, None) == pytest.approx((635619.85, 848899.70, 638982.55,
                                                           853535.43))
    with pytest.raises(CRSError, match="has no CRS"):
        reading.extent_in(bare, one.horizontal_crs)


def test_target_crs_for_a_file_without_crs_is_refused():
    with pytest.raises(CRSError, match="has no CRS"):
        read_points(inspect_cloud(EDGE / "pdal/simple.las"), target_crs=CRS(26910))


# --- streaming -------------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["pdal/simple.las", "pdal/simple.laz"])
def test_chunk_size_does_not_change_the_result(name):
    info = inspect_cloud(EDGE / name)
    box = (636000.0, 849000.0, 638000.0, 852000.0)
    small = _read_all(info, bbox=box, chunk_points=7)
    large = _read_all(info, bbox=box, chunk_points=1_000_000)
    for a, b in zip(small, large):
        np.testing.assert_array_equal(a, b)


def test_bbox_clipping_keeps_points_on_edges():
    info = inspect_cloud(EDGE / "pdal/simple.las")
    x, y, z = _read_all(info)
    # Point 10 sits on the box's lower-left corner.
    box = (float(x[10]), float(y[10]), float(x[10]) + 800.0, float(y[10]) + 800.0)
    cx, cy, cz = _read_all(info, bbox=box, chunk_points=100)
    keep = (x >= box[0]) & (x <= box[2]) & (y >= box[1]) & (y <= box[3])
    assert 0 < keep.sum() < len(x)
    np.testing.assert_array_equal(cx, x[keep])
    np.testing.assert_array_equal(cz, z[keep])
    assert np.any((cx == x[10]) & (cy == y[10]))


def test_bbox_outside_the_data_is_empty():
    info = inspect_cloud(EDGE / "pdal/simple.las")
    chunks = read_points(info, bbox=(0.0, 0.0, 10.0, 10.0))
    with pytest.raises(EmptyDataError, match=r"simple\.las: none of its 1065 points lies inside "
                                             r"the box x 0\.00\.\.10\.00"):
        list(chunks)


def test_progress_is_stepped_per_chunk_and_cancel_stops():
    info = inspect_cloud(EDGE / "pdal/simple.las")
    calls = []
    _read_all(info, chunk_points=100, progress=Progress.of(lambda f, m: calls.append((f, m))))
    assert len(calls) == 11
    assert [f for f, _ in calls] == sorted(f for f, _ in calls) and calls[-1][0] == 1.0
    assert "simple.las" in calls[0][1]

    chunks = read_points(info, chunk_points=100,
                         progress=Progress.of(cancelled=lambda: True))
    with pytest.raises(CancelledError):
        next(chunks)


@pytest.mark.parametrize("kwargs", [dict(bbox=(1, 2, 0, 3)), dict(bbox=(0, 0, 1)),
                                    dict(bbox=(0, 0, float("nan"), 1)),
                                    dict(chunk_points=0), dict(chunk_points=2.5)])
def test_bad_read_parameters(kwargs):
    with pytest.raises(ParameterError):
        read_points(inspect_cloud(EDGE / "pdal/simple.las"), **kwargs)


# --- bad inputs -------------------------------------------------------------------------------

def _quick(call):
    """Run ``call`` and check it took under a few seconds (no hang, no full scan)."""
    start = time.monotonic()
    try:
        return call()
    finally:
        assert time.monotonic() - start < 5


def test_missing_file():
    with pytest.raises(MissingFileError, match="nope.las: file does not exist"):
        inspect_cloud(EDGE / "nope.las")


def test_directory_text_and_empty_files(tmp_path):
    (tmp_path / "notes.txt").write_text("x y z\n1 2 3\n")
    (tmp_path / "empty.las").write_bytes(b"")
    (tmp_path / "short.las").write_bytes(b"LASF" + bytes(100))
    cases = [(tmp_path, "is a directory"), (tmp_path / "notes.txt", "not a LAS"),
             (tmp_path / "empty.las", "empty"), (tmp_path / "short.las", "too short")]
    for path, fragment in cases:
        with pytest.raises(PointCloudFormatError, match=fragment):
            inspect_cloud(path)


def test_garbage_vlr_count_does_not_hang():
    # In a child process so that a regression shows as a timeout, not a stuck test run.
    code = ("import sys; from core.reading import inspect_cloud\n"
            "from core.errors import PointCloudFormatError\n"
            "try:\n    inspect_cloud(sys.argv[1])\n"
            "except PointCloudFormatError as e:\n    print(e)\n")
    garbage = EDGE / "pdal/garbage_nVariableLength.las"
    done = subprocess.run([sys.executable, "-c", code, str(garbage)],
                          capture_output=True, text=True, timeout=60,
                          cwd=Path(__file__).resolve().parents[1])
    assert "1069128089 VLRs" in done.stdout, done.stderr


@pytest.mark.parametrize("name, fragment", [
    ("pdal/1.2-with-color-clipped_truncated.las",
     "claims 1065 points but the file holds only 1064"),
    ("pdal/permutations_1.2-no-points_truncated.las",
     "claims 1065 points but the file holds only 0"),
])
def test_truncated_las(name, fragment):
    with pytest.raises(PointCloudFormatError, match=fragment):
        _quick(lambda: inspect_cloud(EDGE / name))


@pytest.mark.parametrize("fraction", [0.5, 0.9])
def test_truncated_laz(tmp_path, fraction):
    data = (EDGE / "pdal/simple.laz").read_bytes()
    path = tmp_path / "cut.laz"
    path.write_bytes(data[:int(len(data) * fraction)])
    info = inspect_cloud(path)  # the header is intact
    with pytest.raises(PointCloudFormatError, match="cut.laz"):
        _quick(lambda: list(read_points(info)))


def test_laz_cut_inside_the_header(tmp_path):
    path = tmp_path / "cut.laz"
    path.write_bytes((EDGE / "pdal/simple.laz").read_bytes()[:300])
    with pytest.raises(PointCloudFormatError, match="offset"):
        inspect_cloud(path)


def test_old_laszip_compressor_is_refused_before_lazrs_can_panic():
    """lazrs panics (a BaseException, from native code) on LASzip 1.x point-wise data."""
    with pytest.raises(PointCloudFormatError, match="1.2r0.laz: LAZ compressor 'point-wise'"):
        _quick(lambda: inspect_cloud(EDGE / "pdal/simple-laszip-compressor-version-1.2r0.laz"))


class _FakePanic(BaseException):
    """Stands in for pyo3's PanicException, which is not an Exception."""


class _FailingChunks:
    """A chunk iterator whose first step raises ``error``, as a failing codec does."""

    def __init__(self, error: BaseException):
        self.error = error

    def __iter__(self):
        return self

    def __next__(self):
        raise self.error


def _failing_chunks(error: BaseException):
    return lambda reader, points_per_iteration: _FailingChunks(error)


def test_base_exception_from_codec_is_converted(monkeypatch):
    monkeypatch.setattr(laspy.LasReader, "chunk_iterator", _failing_chunks(_FakePanic("boom")))
    info = inspect_cloud(EDGE / "pdal/simple.laz")
    with pytest.raises(PointCloudFormatError, match="_FakePanic: boom") as excinfo:
        list(read_points(info))
    assert isinstance(excinfo.value.__cause__, _FakePanic)


def test_keyboard_interrupt_is_not_converted(monkeypatch):
    monkeypatch.setattr(laspy.LasReader, "chunk_iterator", _failing_chunks(KeyboardInterrupt()))
    with pytest.raises(KeyboardInterrupt):
        list(read_points(inspect_cloud(EDGE / "pdal/simple.laz")))


@pytest.mark.parametrize("name", ["pdal/no-points.las", "lazperf/no-points-1.3.laz"])
def test_zero_points(name):
    info = inspect_cloud(EDGE / name)
    assert info.point_count == 0
    with pytest.raises(EmptyDataError, match="holds no points"):
        read_points(info)


def test_int32_range_coordinates_refused():
    info = inspect_cloud(EDGE / "lazperf/rand1_6.las")
    with pytest.raises(PointCloudFormatError, match="beyond any real survey"):
        _quick(lambda: list(read_points(info)))


def _patched(tmp_path: Path, name: str, offset: int, fmt: str, *values) -> Path:
    """A copy of a shared file with one header field overwritten."""
    path = tmp_path / Path(name).name
    shutil.copyfile(EDGE / name, path)
    data = bytearray(path.read_bytes())
    struct.pack_into(fmt, data, offset, *values)
    path.write_bytes(bytes(data))
    return path


@pytest.mark.parametrize("name, offset, fmt, values, fragment", [
    ("pdal/simple.las", 25, "<B", (5,), "version 1.5 is not supported"),
    ("pdal/simple.las", 96, "<I", (10**8,), "beyond the end"),
    ("pdal/simple.las", 94, "<H", (100,), "header size is 100"),
    ("pdal/simple.las", 104, "<B", (12,), "point format 12 is not defined"),
    ("pdal/simple.las", 105, "<H", (20,), "record length 20 is shorter"),
    ("pdal/simple.las", 131, "<d", (float("nan"),), "x scale nan"),
    ("pdal/test1_4.las", 243, "<I", (4_000_000_000,), "extended VLRs"),
    ("pdal/test1_4.las", 107, "<I", (999,), "point counts disagree"),
])
def test_corrupt_header_fields(tmp_path, name, offset, fmt, values, fragment):
    path = _patched(tmp_path, name, offset, fmt, *values)
    with pytest.raises(PointCloudFormatError, match=fragment):
        _quick(lambda: inspect_cloud(path))


def test_file_changed_after_inspection(tmp_path):
    path = tmp_path / "simple.las"
    shutil.copyfile(EDGE / "pdal/simple.las", path)
    info = inspect_cloud(path)
    shutil.copyfile(EDGE / "pdal/permutations_1.2_3.las", path)
    with pytest.raises(PointCloudFormatError, match="changed since it was inspected"):
        list(read_points(info))


# --- stored records ----------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["pdal/simple.las", "pdal/simple.laz"])
def test_records_scale_to_the_points_read(name):
    info = inspect_cloud(EDGE / name)
    x, y, z = _read_all(info)
    box = (float(x[10]), float(y[10]), float(x[10]) + 800.0, float(y[10]) + 800.0)
    px, py, pz = _read_all(info, bbox=box, chunk_points=100)
    chunks = list(reading.read_records(info, bbox=box, chunk_points=100))
    X, Y, rz = (np.concatenate([c[i] for c in chunks]) for i in range(3))
    assert X.dtype == Y.dtype == np.int32 and 0 < len(X) < len(x)
    (sx, sy, _), (ox, oy, _) = info.scales, info.offsets
    np.testing.assert_array_equal(X.astype(np.float64) * sx + ox, px)
    np.testing.assert_array_equal(Y.astype(np.float64) * sy + oy, py)
    np.testing.assert_array_equal(rz, pz)


def test_negative_scale_is_clipped_like_the_coordinates(tmp_path):
    """A negative X scale reverses the order of the stored integers; the box still holds."""
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales = np.array([-0.001, 0.001, 0.001])
    header.offsets = np.array([1000.0, 0.0, 0.0])
    las = laspy.LasData(header)
    las.X = np.arange(-3000, 3000, 7, dtype=np.int32)
    las.Y = np.arange(las.X.size, dtype=np.int32) * 3
    las.Z = np.arange(las.X.size, dtype=np.int32)
    las.write(tmp_path / "negative.las")
    info = inspect_cloud(tmp_path / "negative.las")
    x, y, z = _read_all(info)
    box = (float(x[100]), 0.0, float(x[40]), float(y[300]))
    keep = (x >= box[0]) & (x <= box[2]) & (y >= box[1]) & (y <= box[3])
    assert keep[40] and keep[100] and 0 < keep.sum() < len(x)
    cx, cy, cz = _read_all(info, bbox=box, chunk_points=50)
    np.testing.assert_array_equal(cx, x[keep])
    np.testing.assert_array_equal(cz, z[keep])


@pytest.mark.parametrize("scale, offset", [(0.001, 566000.0), (0.01, -12.0), (1.16451e-6, 1.6e6),
                                           (-0.00025, 515384.823)])
def test_first_records_finds_where_a_condition_starts(scale, offset):
    rng = np.random.default_rng(3)
    records = rng.integers(-2**31, 2**31, 20)
    thresholds = records.astype(np.float64) * scale + offset + rng.normal(0, abs(scale), 20)
    def value(X):
        return np.asarray(X, dtype=np.int64).astype(np.float64) * scale + offset
    if scale > 0:
        found = reading.first_records(scale, offset, lambda v: v >= thresholds, 20)
        assert (value(found) >= thresholds).all() and (value(found - 1) < thresholds).all()
    else:
        found = reading.first_records(scale, offset, lambda v: v <= thresholds, 20)
        assert (value(found) <= thresholds).all() and (value(found - 1) > thresholds).all()


def test_first_records_reports_a_condition_that_never_holds():
    found = reading.first_records(0.001, 0.0, lambda v: v > 1e7, 1)
    assert found.tolist() == [2**31]


def test_record_of_header_scales_offsets_and_copc():
    record = inspect_cloud(EDGE / "pdal/simple.las").to_record()
    assert record["copc"] is False
    assert record["scales"] == [0.01, 0.01, 0.01] and len(record["offsets"]) == 3


def test_a_file_that_is_not_las_is_described_in_plain_words(tmp_path):
    (tmp_path / "notes.las").write_text("this is not a point cloud\n")
    (tmp_path / "binary.las").write_bytes(bytes([0, 159, 146, 150]) + bytes(400))
    with pytest.raises(PointCloudFormatError) as text:
        inspect_cloud(tmp_path / "notes.las")
    assert 'starts with "this", where a LAS file starts with "LASF"' in str(text.value)
    with pytest.raises(PointCloudFormatError) as binary:
        inspect_cloud(tmp_path / "binary.las")
    assert "the bytes 00 9F 92 96" in str(binary.value)
    for error in (text.value, binary.value):
        assert "b'" not in str(error) and 'b"' not in str(error)
