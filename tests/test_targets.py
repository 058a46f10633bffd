"""Reference ground targets from real data (2.1.2): ALS TIN, rasters, cleaning, images, CLI."""

import csv

import laspy
import numpy as np
import pytest
from pyproj import CRS
from scipy.spatial import Delaunay, cKDTree

from app.cli import main
from conftest import shared
from core import reading
from core.config import PipelineConfig
from core.errors import CRSError, ParameterError, SubsidenceError
from core.grid import GridSpec
from core.network import load_checkpoint
from core.synthetic import GENERATOR_VERSION, SceneSpec, epoch_points, write_las
from core.targets import (CheckPoints, TargetConfig, TargetSet, cell_centres, check_set,
                          exclude_disagreements, raster_on_grid, read_check_points, read_ground,
                          read_manifest, set_images, strip_shifts, tin_reference)
from core.training import CropSampler, loss_cells

CONFIG = PipelineConfig()
TARGETS = TargetConfig()
EPSG = "EPSG:2180"
X0, Y0 = 566_000.0, 244_000.0
#: Half the diagonal of a 5 cm cell: how far a point may lie from its cell's centre.
HALF_DIAGONAL = 0.05 * np.sqrt(0.5)


def plane(x, y):
    """The test terrain: 200 m at (X0, Y0), rising 3 % east and falling 2 % north."""
    return 200.0 + 0.03 * (x - X0) - 0.02 * (y - Y0)


def grid(x0, y0, x1, y1, crs=EPSG):
    """The 5 cm grid whose outer edges are ``X0 + x0 .. X0 + x1``, ``Y0 + y0 .. Y0 + y1``."""
    res = 0.05
    col0, row_n = round((X0 + x0) / res), round((Y0 + y1) / res)
    return GridSpec(res, col0, row_n - 1, round((x1 - x0) / res), round((y1 - y0) / res),
                    CRS.from_user_input(crs) if crs else None)


def centres(g):
    cx, cy = cell_centres(g)
    return np.meshgrid(cx, cy)


def scatter(rng, n, x0, y0, x1, y1):
    return rng.uniform(X0 + x0, X0 + x1, n), rng.uniform(Y0 + y0, Y0 + y1, n)


def write_als(path, x, y, z, cls=2, ret=1, nret=1, strip=1, crs=EPSG):
    """An ALS-like LAS 1.4 file at 0.1 mm resolution with classes, returns and strips."""
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales = np.array([1e-4, 1e-4, 1e-4])
    header.offsets = np.floor([x.min(), y.min(), z.min()])
    if crs:
        header.add_crs(CRS.from_user_input(crs))
    las = laspy.LasData(header)
    las.x, las.y, las.z = x, y, z
    n = len(x)
    las.classification = np.broadcast_to(cls, n).astype(np.uint8)
    las.number_of_returns = np.broadcast_to(nret, n).astype(np.uint8)
    las.return_number = np.broadcast_to(ret, n).astype(np.uint8)
    las.point_source_id = np.broadcast_to(strip, n).astype(np.uint16)
    las.write(str(path))
    return path


def ground_of(path, crs=None):
    return read_ground(reading.inspect_cloud(path, crs_override=crs))


def write_raster(path, values, x0, y1, pixel, crs=EPSG):
    import rasterio
    from affine import Affine

    with rasterio.open(path, "w", driver="GTiff", width=values.shape[1], height=values.shape[0],
                       count=1, dtype="float64", crs=crs, nodata=np.nan,
                       transform=Affine(pixel, 0.0, x0, 0.0, -pixel, y1)) as dst:
        dst.write(values, 1)
    return path


def planar_raster(path, x0, y0, x1, y1, pixel, crs=EPSG):
    """The plane sampled at pixel centres over ``X0 + x0 .. X0 + x1`` (and y)."""
    cols = int(round((x1 - x0) / pixel))
    rows = int(round((y1 - y0) / pixel))
    cx = X0 + x0 + (np.arange(cols) + 0.5) * pixel
    cy = Y0 + y1 - (np.arange(rows) + 0.5) * pixel
    xx, yy = np.meshgrid(cx, cy)
    return write_raster(path, plane(xx, yy), X0 + x0, Y0 + y1, pixel, crs)


def write_checks(path, x, y, z):
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["id", "x", "y", "z"])
        w.writerows([i, f"{a:.4f}", f"{b:.4f}", f"{c:.4f}"] for i, (a, b, c)
                    in enumerate(zip(x, y, z)))
    return path


# --------------------------------------------------------------------------- the ALS TIN

def test_planar_als_gives_the_exact_plane_inside_its_hull_and_near_points(tmp_path):
    rng = np.random.default_rng(1)
    x, y = scatter(rng, 3600, 0, 0, 30, 30)
    hole = np.hypot(x - X0 - 20, y - Y0 - 20) < 5.0
    x, y = x[~hole], y[~hole]
    ground = ground_of(write_als(tmp_path / "als.las", x, y, plane(x, y)))
    g = grid(-2, -2, 32, 32)
    ref = tin_reference(ground, g, TARGETS.max_point_gap)
    cx, cy = centres(g)
    ok = np.isfinite(ref)
    # 0.1 mm coordinates: linear interpolation of a plane is exact to the file's resolution
    assert np.abs(ref[ok] - plane(cx[ok], cy[ok])).max() < 1e-4
    q = np.column_stack([cx.ravel(), cy.ravel()])
    in_hull = (Delaunay(np.column_stack([x, y])).find_simplex(q) >= 0).reshape(g.shape)
    gap = cKDTree(np.column_stack([x, y])).query(q)[0].reshape(g.shape)
    assert not ok[~in_hull].any()
    assert ok[in_hull & (gap < TARGETS.max_point_gap - HALF_DIAGONAL)].all()
    assert not ok[gap > TARGETS.max_point_gap + HALF_DIAGONAL].any()
    assert np.isnan(ref[g.cell_of(np.array([X0 + 20]), np.array([Y0 + 20]))]).all()


def test_only_last_returns_of_ground_and_buildings_make_the_reference(tmp_path):
    rng = np.random.default_rng(2)
    gx, gy = scatter(rng, 2000, 0, 0, 30, 20)
    tx, ty = scatter(rng, 300, 5, 5, 9, 9)              # a tree: class 5, 8 m up
    fx, fy = scatter(rng, 300, 0, 0, 18, 20)            # first of two returns, class 2, 3 m up
    bx, by = scatter(rng, 200, 24, 5, 30, 15)           # a building roof: class 6, 5 m up
    parts = [(gx, gy, 0.0, 2, 1, 1), (tx, ty, 8.0, 5, 2, 2), (fx, fy, 3.0, 2, 1, 2),
             (bx, by, 5.0, 6, 1, 1)]
    x, y = (np.concatenate([p[i] for p in parts]) for i in (0, 1))
    z = plane(x, y) + np.concatenate([np.full(len(p[0]), p[2]) for p in parts])
    field = [np.concatenate([np.full(len(p[0]), p[i]) for p in parts]) for i in (3, 4, 5)]
    ground = ground_of(write_als(tmp_path / "als.las", x, y, z, *field))
    assert len(ground) == len(gx) + len(bx)
    assert np.abs(np.sort(ground.z - plane(ground.x, ground.y))[-len(bx):] - 5.0).max() < 1e-3
    g = grid(1, 1, 18, 19)                              # away from the roof, over the tree
    ref = tin_reference(ground, g, TARGETS.max_point_gap)
    cx, cy = centres(g)
    assert np.isfinite(ref).all()
    assert np.abs(ref - plane(cx, cy)).max() < 1e-4


def test_a_real_classified_als_file_gives_a_bounded_reference():
    path = shared("classified_als/pdal_sample_c.las")   # classes 2 and 6, four strips, no CRS
    info = reading.inspect_cloud(path, crs_override=EPSG)
    ground = read_ground(info, target_crs=info.horizontal_crs)
    las = laspy.read(str(path))
    keep = np.isin(las.classification, (2, 6)) & (las.return_number == las.number_of_returns)
    assert len(ground) == int(keep.sum())
    assert set(np.unique(ground.strip)) <= set(np.unique(las.point_source_id))
    box = (float(ground.x.min()), float(ground.y.min()), float(ground.x.max()),
           float(ground.y.max()))
    res = 0.05
    g = GridSpec(res, int(box[0] // res), int(box[3] // res), int((box[2] - box[0]) // res),
                 int((box[3] - box[1]) // res), info.horizontal_crs)
    ref = tin_reference(ground, g, TARGETS.max_point_gap)
    ok = np.isfinite(ref)
    # the file's points cluster: a reference exactly where the TIN and a near point are
    cx, cy = centres(g)
    q = np.column_stack([cx.ravel(), cy.ravel()])
    xy = np.column_stack([ground.x, ground.y])
    in_hull = (Delaunay(xy).find_simplex(q) >= 0).reshape(g.shape)
    gap = cKDTree(xy).query(q)[0].reshape(g.shape)
    assert ok[in_hull & (gap < TARGETS.max_point_gap - HALF_DIAGONAL)].all()
    assert not ok[~in_hull | (gap > TARGETS.max_point_gap + HALF_DIAGONAL)].any()
    assert ok.mean() > 0.3
    # linear interpolation never leaves the range of the kept points' heights
    assert ref[ok].min() >= ground.z.min() - 1e-9 and ref[ok].max() <= ground.z.max() + 1e-9


# --------------------------------------------------------------------------- cleaning

def _two_strips(tmp_path, shift):
    """Strip 1 covers x 0..25 m, strip 2 x 15..40 m and is ``shift`` too high."""
    rng = np.random.default_rng(3)
    x1, y1 = scatter(rng, 3000, 0, 0, 25, 30)
    x2, y2 = scatter(rng, 3000, 15, 0, 40, 30)
    x, y = np.concatenate([x1, x2]), np.concatenate([y1, y2])
    strip = np.repeat([1, 2], [len(x1), len(x2)])
    z = plane(x, y) + np.where(strip == 2, shift, 0.0)
    return ground_of(write_als(tmp_path / "strips.las", x, y, z, strip=strip))


def _check_grid(step=4.0):
    cx, cy = np.meshgrid(np.arange(2, 39, step), np.arange(2, 29, step))
    x, y = X0 + cx.ravel(), Y0 + cy.ravel()
    return CheckPoints(x, y, plane(x, y), "checks")


def test_a_planted_strip_shift_is_recovered_and_removed(tmp_path):
    ground = _two_strips(tmp_path, 0.07)
    shifts = {s.strip: s for s in strip_shifts(ground, _check_grid(), TARGETS)}
    assert set(shifts) == {1, 2}
    assert abs(shifts[1].shift) < 2e-4 and abs(shifts[2].shift + 0.07) < 2e-4
    assert shifts[1].checks >= TARGETS.min_strip_checks and shifts[2].checks >= 3
    g = grid(1, 1, 39, 29)
    cx, cy = centres(g)
    before = tin_reference(ground, g, TARGETS.max_point_gap) - plane(cx, cy)
    assert np.nanmax(np.abs(before)) > 0.03             # the overlap zigzags between strips
    fixed = ground.shifted({s: v.shift for s, v in shifts.items()})
    after = tin_reference(fixed, g, TARGETS.max_point_gap) - plane(cx, cy)
    assert np.isfinite(after).all() and np.abs(after).max() < 2e-4


def test_a_strip_without_enough_check_points_stays_unshifted(tmp_path):
    ground = _two_strips(tmp_path, 0.07)
    checks = _check_grid()
    west = checks.inside((X0, Y0, X0 + 12, Y0 + 30))    # only strip 1 covers them
    shifts = {s.strip: s for s in strip_shifts(ground, west, TARGETS)}
    assert shifts[2].shift == 0.0 and shifts[2].checks == 0


def test_check_points_and_a_dsm_that_disagree_by_30_cm_exclude_cells(tmp_path):
    g = grid(0, 0, 30, 30)
    cx, cy = centres(g)
    reference = plane(cx, cy)
    checks = _check_grid(5.0).inside((X0, Y0, X0 + 30, Y0 + 30))
    z = checks.z.copy()
    bad = np.argmin(np.hypot(checks.x - X0 - 7, checks.y - Y0 - 7))
    mild = np.argmin(np.hypot(checks.x - X0 - 22, checks.y - Y0 - 22))
    z[bad] += 0.30
    z[mild] += 0.15
    checks = CheckPoints(checks.x, checks.y, z, "checks")
    dsm = reference.copy()
    high = (cx > X0 + 20) & (cx < X0 + 26) & (cy > Y0 + 2) & (cy < Y0 + 6)
    low = (cx > X0 + 2) & (cx < X0 + 8) & (cy > Y0 + 20) & (cy < Y0 + 26)
    dsm[high] += 0.30
    dsm[low] += 0.15
    dsm[(cx > X0 + 12) & (cx < X0 + 16)] = np.nan       # no DSM there: no verdict
    dsm_path = write_raster(tmp_path / "dsm.tif", dsm, X0, Y0 + 30, 0.05)
    dsm_on_grid = raster_on_grid(dsm_path, g, "DSM", TARGETS)
    np.testing.assert_array_equal(dsm_on_grid, dsm)    # aligned 5 cm raster: copied exactly
    cleaned, excl = exclude_disagreements(reference, g, checks, dsm_on_grid, TARGETS)
    near_bad = np.hypot(cx - checks.x[bad], cy - checks.y[bad]) <= TARGETS.exclusion_radius
    np.testing.assert_array_equal(np.isnan(cleaned), near_bad | high)
    assert excl.checks_failed == 1 and excl.by_checks == near_bad.sum()
    assert excl.by_dsm == (high & ~near_bad).sum()


# --------------------------------------------------------------------------- check-point CSV

@pytest.mark.parametrize("text, where", [
    ("566000,244000,200\n566001,244001,200\n", "line 1"),         # no header
    ("x,y,height\n566000,244000,200\n", "line 1"),                # no z column
    ("x,y,z\n566000,244000,200\n566001,244001,abc\n", "line 3, column z"),
    ("x,y,z\n566000,244000\n", "line 2"),                         # a field missing
    ("x,y,z\n566000,nan,200\n", "line 2, column y"),
    ("", "empty"),
    ("x,y,z\n", "no point"),
])
def test_a_bad_check_point_csv_is_a_one_line_error_naming_the_place(tmp_path, text, where):
    path = tmp_path / "rtk.csv"
    path.write_text(text)
    with pytest.raises(SubsidenceError) as err:
        read_check_points(path)
    message = str(err.value)
    assert "\n" not in message and str(path) in message and where in message


def test_a_check_point_csv_is_read_by_column_name(tmp_path):
    path = tmp_path / "rtk.csv"
    path.write_text("Z,name,X,Y\n200.5,a,566000.25,244000.75\n\n201,b,566001,244002\n")
    checks = read_check_points(path)
    np.testing.assert_array_equal(checks.x, [566000.25, 566001])
    np.testing.assert_array_equal(checks.y, [244000.75, 244002])
    np.testing.assert_array_equal(checks.z, [200.5, 201])


# --------------------------------------------------------------------------- rasters

def test_a_reference_raster_is_resampled_onto_the_cells(tmp_path):
    path = planar_raster(tmp_path / "dtm.tif", 0, 0, 30, 30, 0.25)
    g = grid(1, 1, 31, 29)                              # reaches 1 m beyond the raster's east edge
    ref = raster_on_grid(path, g, "reference raster", TARGETS)
    cx, cy = centres(g)
    inside = cx < X0 + 30
    assert np.isnan(ref[~inside]).all()
    core = cx < X0 + 30 - 0.125                         # within the raster's pixel centres
    assert np.abs(ref[core] - plane(cx[core], cy[core])).max() < 1e-9


def test_a_raster_in_another_crs_is_reprojected_only_when_that_is_exact(tmp_path):
    from pyproj import Transformer

    g = grid(2, 2, 12, 12)
    # Poland CS2000 zone 6 shares the datum of EPSG:2180: an exact conversion
    to2177 = Transformer.from_crs(EPSG, "EPSG:2177", always_xy=True)
    ex, ey = to2177.transform([X0, X0 + 14], [Y0, Y0 + 14])
    pixel, cols = 0.25, 80
    px = ex[0] - 1 + (np.arange(cols) + 0.5) * pixel
    py = ey[1] + 4 - (np.arange(cols) + 0.5) * pixel
    xx, yy = np.meshgrid(px, py)
    back = Transformer.from_crs("EPSG:2177", EPSG, always_xy=True)
    values = plane(*back.transform(xx, yy))
    path = write_raster(tmp_path / "cs2000.tif", values, ex[0] - 1, ey[1] + 4, pixel, "EPSG:2177")
    ref = raster_on_grid(path, g, "reference raster", TARGETS)
    cx, cy = centres(g)
    assert np.isfinite(ref).all() and np.abs(ref - plane(cx, cy)).max() < 1e-3
    # WGS 84 / UTM 34N: only a 1 m datum shift is known offline, so it is refused
    utm = write_raster(tmp_path / "utm.tif", values, 400000, 5500000, pixel, "EPSG:32634")
    with pytest.raises(CRSError, match="1 m"):
        raster_on_grid(utm, g, "reference raster", TARGETS)


def test_a_raster_too_coarse_for_the_cells_is_refused(tmp_path):
    path = planar_raster(tmp_path / "coarse.tif", 0, 0, 30, 30, 2.0)
    with pytest.raises(ParameterError, match="max_raster_cell"):
        raster_on_grid(path, grid(0, 0, 10, 10), "reference raster", TARGETS)


# --------------------------------------------------------------------------- images

def _uav_epoch(path, size=14.0, tower=None, per_cell=2):
    """UAV points on the plane, ``per_cell`` in every 5 cm cell of ``size`` m (none empty).

    ``tower`` = ``(x0, y0, side, height)`` raises the points of a square.
    """
    rng = np.random.default_rng(5)
    cells = round(size / 0.05)
    c, r = np.meshgrid(np.arange(cells), np.arange(cells))
    c, r = np.repeat(c.ravel(), per_cell), np.repeat(r.ravel(), per_cell)
    # 2 mm clear of the cell edges, so millimetre coordinates stay in their cell
    x = X0 + 0.05 * c + rng.uniform(0.002, 0.048, c.size)
    y = Y0 + 0.05 * r + rng.uniform(0.002, 0.048, c.size)
    z = plane(x, y)
    if tower is not None:
        tx0, ty0, side, height = tower
        on = (x >= X0 + tx0) & (x < X0 + tx0 + side) & (y >= Y0 + ty0) & (y < Y0 + ty0 + side)
        z[on] += height
    write_las(path, x, y, z, EPSG)
    return path


def _planar_als(path, size=18.0, crs=EPSG):
    rng = np.random.default_rng(6)
    x, y = scatter(rng, int(4 * (size + 4) ** 2), -2, -2, size + 2, size + 2)
    return write_als(path, x, y, plane(x, y), crs=crs)


def test_corrections_beyond_5_m_stay_in_the_image_but_leave_the_loss(tmp_path):
    uav = _uav_epoch(tmp_path / "uav.las", tower=(6, 6, 2, 7.0))
    als = _planar_als(tmp_path / "als.las")
    tset = TargetSet(uav, als, label="tower")
    got = set_images(check_set(tset, CONFIG, TARGETS), CONFIG, TARGETS)
    assert len(got.images) == 1
    im = got.images[0]
    t = im.target
    g = grid(0, 0, 14, 14)
    assert t.shape == g.shape                           # the tile is the UAV extent in whole metres
    cx, cy = centres(g)
    tower = (cx > X0 + 6) & (cx < X0 + 8) & (cy > Y0 + 6) & (cy < Y0 + 8)
    # uni is the lowest point of a cell on the plane: within a half diagonal's rise of the
    # centre, plus the millimetre coordinates
    bound = 0.036 * HALF_DIAGONAL + 1e-3
    assert np.abs(t[tower] - 7.0).max() < bound
    assert np.isfinite(t).all() and np.abs(t[~tower]).max() < bound
    np.testing.assert_array_equal(loss_cells(t, CONFIG.max_correction), ~tower)
    # a crop whose output covers the tower is complete: it is drawn, the tower masked
    sampler = CropSampler([im], CONFIG, 10)
    assert sampler.crop(im, 140 - 102, 140 - 102) is not None
    assert got.report["beyond_max_correction"] == tower.sum()


def test_images_are_tiles_of_at_most_tile_size_with_their_context(tmp_path):
    uav = _uav_epoch(tmp_path / "uav.las", size=24.0, per_cell=1)
    als = _planar_als(tmp_path / "als.las", size=28.0)
    targets = TargetConfig(tile_size=12.0)
    got = set_images(check_set(TargetSet(uav, als), CONFIG, targets), CONFIG, targets)
    assert [im.hdgauss.shape for im in got.images] == [(240, 240)] * 4
    assert got.report["tiles"] == 4
    # each tile's input was smoothed with the data around it: at the seams the tiles match one
    # image of the whole area (they differ only where the Gaussian reaches the inpainted cells
    # beyond the data, within 1 m of its edge)
    one = set_images(check_set(TargetSet(uav, als), CONFIG, TARGETS), CONFIG, TARGETS).images[0]
    sw, se, nw, ne = got.images                          # rows run south to north
    tiled = np.block([[nw.hdgauss, ne.hdgauss], [sw.hdgauss, se.hdgauss]])
    edge = CONFIG.gauss_size_cells // 2 + 1
    inner = (slice(edge, -edge), slice(edge, -edge))
    np.testing.assert_allclose(tiled[inner], one.hdgauss[inner], rtol=0, atol=1e-6)
    assert np.abs(tiled - one.hdgauss).max() > 1e-6     # the edges do see the extent
    np.testing.assert_allclose(np.block([[nw.target, ne.target], [sw.target, se.target]]),
                               one.target, rtol=0, atol=1e-7)


def test_a_raster_reference_with_a_region_and_a_bbox(tmp_path):
    uav = _uav_epoch(tmp_path / "uav.las")
    dtm = planar_raster(tmp_path / "dtm.tif", -2, -2, 16, 16, 0.5)
    # its hypotenuse passes 1 cm from a row of cell centres, so each centre is clearly in or out
    triangle = f"POLYGON (({X0} {Y0}, {X0 + 14.01} {Y0}, {X0} {Y0 + 14.01}, {X0} {Y0}))"
    tset = TargetSet(uav, dtm, region=triangle, bbox=(X0 + 0.5, Y0 + 0.5, X0 + 12, Y0 + 13))
    im, = set_images(check_set(tset, CONFIG, TARGETS), CONFIG, TARGETS).images
    g = grid(0, 0, 12, 13)                              # the bbox, out to whole metres
    assert im.hdgauss.shape == g.shape
    cx, cy = centres(g)
    inside = (cx - X0) + (cy - Y0) < 14.01
    np.testing.assert_array_equal(np.isfinite(im.hdgauss), inside)
    assert np.abs(im.target).max() < 0.036 * HALF_DIAGONAL + 1e-3


def test_an_als_cloud_in_a_crs_without_an_exact_transformation_is_refused(tmp_path):
    uav = _uav_epoch(tmp_path / "uav.las")
    als = _planar_als(tmp_path / "als.las", crs="EPSG:32634")
    with pytest.raises(CRSError, match="1 m"):
        check_set(TargetSet(uav, als), CONFIG, TARGETS)
    bare = _planar_als(tmp_path / "bare.las", crs=None)
    with pytest.raises(CRSError, match="crs column"):
        check_set(TargetSet(uav, bare), CONFIG, TARGETS)


# --------------------------------------------------------------------------- manifest and CLI

def test_manifest_errors_name_the_line_and_column(tmp_path):
    uav = _uav_epoch(tmp_path / "uav.las")
    bad = {"uav,reference,rkt\nuav.las,als.las,\n": "unknown rkt",
           "uav,reference\nuav.las,missing.las\n": "line 2, column reference",
           "uav,reference,split\nuav.las,uav.las,test\n": "column split",
           "uav,reference,bbox\nuav.las,uav.las,1 2 3\n": "column bbox"}
    for text, expect in bad.items():
        path = tmp_path / "manifest.csv"
        path.write_text(text)
        with pytest.raises(SubsidenceError, match=expect) as err:
            read_manifest(path)
        assert "\n" not in str(err.value)


def _scene_set(folder):
    """A small synthetic UAV epoch, an ALS of its true ground and RTK points on it."""
    spec = SceneSpec(seed=4, size=10.5, margin=1.0, density=400, trees_per_ha=0.0,
                     hedges=False)
    from core.synthetic import Scene

    scene = Scene(spec)
    write_las(folder / "uav.las", *epoch_points(spec, 1), spec.crs)
    rng = np.random.default_rng(7)
    x0, y0, x1, y1 = spec.bounds
    x, y = rng.uniform(x0 - 2, x1 + 2, 900), rng.uniform(y0 - 2, y1 + 2, 900)
    write_als(folder / "als.laz", x, y, scene.ground(x, y, 1), crs=spec.crs)
    cx, cy = np.meshgrid(np.arange(x0 + 1, x1, 3.0), np.arange(y0 + 1, y1, 3.0))
    cx, cy = cx.ravel(), cy.ravel()
    write_checks(folder / "rtk.csv", cx, cy, scene.ground(cx, cy, 1))
    (folder / "manifest.csv").write_text(
        "uav,reference,rtk,split\nuav.las,als.laz,rtk.csv,train\nuav.las,als.laz,,validation\n")
    return folder / "manifest.csv"


def test_train_on_real_data_alone_and_mixed_with_synthetic_scenes(tmp_path, capsys):
    manifest = _scene_set(tmp_path)
    common = ["--real", str(manifest), "--validation-synthetic", "0", "--base-width", "4",
              "--batch-size", "2", "--max-epochs", "2", "--validation-frequency", "1",
              "--crops-per-image", "2", "--precision", "fp32", "-q"]
    rc = main(["train", "--out", str(tmp_path / "real"), "--synthetic", "0",
               "--cache", str(tmp_path / "cache"), *common])
    assert rc == 0, capsys.readouterr().err
    training = load_checkpoint(tmp_path / "real" / "best.pt").training
    assert training["train_images"] == 1
    sets = training["real"]["sets"]
    assert [s["split"] for s in sets] == ["train", "validation"]
    assert list(sets[0]["strip_shifts_m"]) == ["1"]     # the one strip, checked by the RTK grid
    assert abs(sets[0]["strip_shifts_m"]["1"]) < 0.005  # RTK on the true ground: (almost) no shift
    rc = main(["train", "--out", str(tmp_path / "mixed"), "--synthetic", "1", "--scene-size",
               "12", "--cache", str(tmp_path / "cache"), *common])
    assert rc == 0, capsys.readouterr().err
    mixed = load_checkpoint(tmp_path / "mixed" / "best.pt").training
    assert mixed["train_images"] == 1 + 2               # a scene gives one image per epoch
    assert "synthetic" in mixed["data"] and "real" in mixed["data"]
    assert mixed["generator_version"] == GENERATOR_VERSION and "generator_version" not in training


def test_train_without_any_training_image_is_a_one_line_error(tmp_path, capsys):
    manifest = tmp_path / "manifest.csv"
    _scene_set(tmp_path)
    manifest.write_text("uav,reference,split\nuav.las,als.laz,validation\n")
    rc = main(["train", "--out", str(tmp_path / "none"), "--real", str(manifest),
               "--synthetic", "0", "--validation-synthetic", "0", "-q"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "no train images" in err[0]
