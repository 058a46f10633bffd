"""Reference ground targets from real survey data (paper, section 2.1.2).

A training image pairs the network input of one UAV epoch with its target
corrections ``uni − reference``. The reference ground comes from either

* an ALS cloud (LAS/LAZ): its last returns of classes 2 and 6 (ground and
  buildings, whose elevations do not change with the season), interpolated
  linearly on their Delaunay triangulation (a TIN) at the centres of the
  ``uni`` cells. Cells outside the triangulation, or farther than
  ``max_point_gap`` from any kept point, get no reference; or
* a ground raster (GeoTIFF or anything GDAL reads), resampled bilinearly onto
  the cells.

The paper's optional cleaning follows: each ALS flight strip (LAS
``point_source_id``) is shifted by the median of ``RTK z − strip`` over the
GNSS RTK check points the strip covers, and reference cells are dropped where
the shifted reference and a check point, or a low-vegetation DSM, differ by
more than ``check_tolerance`` (20 cm). Cells whose ``|correction|`` exceeds
5 m keep their value in the image and are left out of the loss
(:func:`core.training.loss_cells`), as for the synthetic scenes.

An area is cut into images of at most ``tile_size`` (100 m) a side. Each is
prepared as the pipeline prepares an epoch (``uni`` → outlier removal →
``hdgauss``) on the tile plus a context margin, which is then cut off, so the
input at the tile's edge is what inference sees there too.

Check-point CSV
    Comma-separated, UTF-8, a header row first. Columns ``x``, ``y`` and
    ``z`` (any case and order; other columns are ignored), one check point a
    row: X/Y in the UAV epoch's horizontal CRS, Z in metres on the reference's
    vertical datum.

Manifest CSV (:func:`read_manifest`)
    Comma-separated, UTF-8, a header row, one set of training images a row.
    Columns: ``uav`` (the UAV epoch, LAS/LAZ) and ``reference`` (an ALS cloud
    ``.las``/``.laz``, else a ground raster) are required; optional are ``rtk``
    (check-point CSV), ``dsm`` (low-vegetation DSM raster), ``region`` (a
    polygon file or inline WKT that the images are limited to), ``bbox``
    (``xmin ymin xmax ymax``, space-separated), ``split`` (``train``, the
    default, or ``validation``) and ``crs`` (assumed for clouds that state
    none, or replacing theirs). Empty fields mean "not given"; relative paths
    are relative to the manifest's folder.

CRSs
    Everything is brought into the UAV epoch's horizontal CRS. A cloud or
    raster in another CRS is reprojected only when PROJ knows a transformation
    accurate to one cell (5 cm); otherwise it is refused. Z is never
    transformed: ALS, DSM, check points and UAV heights must share a vertical
    datum (a difference of stated vertical datums is logged).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pyproj import CRS
from pyproj.exceptions import CRSError as PyprojCRSError
from scipy import ndimage
from scipy.interpolate import LinearNDInterpolator
from scipy.spatial import QhullError, cKDTree
from shapely.geometry.base import BaseGeometry

from core import reading
from core.config import PipelineConfig, is_count, is_number
from core.crs import describe, same_vertical_datum, split_crs
from core.crs import transformer as crs_transformer
from core.csvtable import read_csv_table
from core.errors import (CRSError, EmptyDataError, InputContentError, InputFileError,
                         MissingFileError, ParameterError)
from core.grid import GridSpec, Raster, open_raster_file
from core.progress import Progress
from core.training import TrainingImage, image_from_rasters

log = logging.getLogger(__name__)

#: ``(xmin, ymin, xmax, ymax)``.
BBox = tuple[float, float, float, float]

#: Reference files read as point clouds (by suffix); anything else is a raster.
CLOUD_SUFFIXES = (".las", ".laz")
#: The manifest's columns; the first two are required.
MANIFEST_COLUMNS = ("uav", "reference", "rtk", "dsm", "region", "bbox", "split", "crs")
SPLITS = ("train", "validation")
#: ALS points taken around a tile for its TIN (m): triangles over the tile then
#: do not depend on where the selection ends.
TIN_BUFFER = 10.0
#: Tiles whose UAV points are read in one pass over the file (a row of tiles).
TILES_PER_READ = 8
#: The LAS fields :func:`read_ground` needs beside the coordinates.
_GROUND_FIELDS = (*reading.RETURN_FIELDS, "point_source_id")


@dataclass(frozen=True)
class TargetConfig:
    """Settings of the reference ground and its cleaning.

    Attributes
    ----------
    reference_classes : tuple of int
        ALS classes kept (2.1.2: ground 2 and buildings 6); only last returns
        (``return_number == number_of_returns``) that are not withheld.
    max_point_gap : float
        Cells farther than this from every kept ALS point get no reference (m;
        distances between cell centres; not from the paper).
    check_tolerance : float
        Reference cells are dropped where a check point or the DSM differs by
        more than this (2.1.2: 0.20 m).
    exclusion_radius : float
        Around a disagreeing check point, the cells within this distance are
        dropped (m; the paper says "the corresponding section").
    min_strip_checks : int
        Check points a strip must cover for its median shift; strips with
        fewer stay unshifted.
    tile_size : float
        Largest side of a training image (2.1.3: 100 m); areas are split into
        equal tiles of at most this size, edges on whole ``sparse_cell``.
    max_input_gap : float
        Input cells farther than this from any UAV point are outside the data
        (NaN), so crops there are redrawn (m).
    max_raster_cell : float
        Coarsest pixel a reference or DSM raster may have (m): coarser ground
        models smooth away the relief the targets are made of.
    """

    reference_classes: tuple[int, ...] = (2, 6)
    max_point_gap: float = 2.0
    check_tolerance: float = 0.20
    exclusion_radius: float = 5.0
    min_strip_checks: int = 3
    tile_size: float = 100.0
    max_input_gap: float = 5.0
    max_raster_cell: float = 1.0

    def __post_init__(self) -> None:
        for name in ("max_point_gap", "check_tolerance", "exclusion_radius", "tile_size",
                     "max_input_gap", "max_raster_cell"):
            value = getattr(self, name)
            if not (is_number(value) and math.isfinite(value) and value > 0):
                raise ParameterError(f"{name} must be a positive number, got {value!r}")
        if not (is_count(self.min_strip_checks) and self.min_strip_checks > 0):
            raise ParameterError(
                f"min_strip_checks must be a positive integer, got {self.min_strip_checks!r}")
        classes = self.reference_classes
        if not classes or not all(is_count(c) and 0 <= c <= 255 for c in classes):
            raise ParameterError(
                f"reference_classes must be LAS classes 0-255, got {classes!r}")


# --------------------------------------------------------------------------- check points

@dataclass(frozen=True)
class CheckPoints:
    """GNSS RTK check points in the UAV epoch's CRS.

    Attributes
    ----------
    x, y, z : ndarray of float64
    source : str
    """

    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    source: str

    def __len__(self) -> int:
        return len(self.x)

    def inside(self, box: BBox) -> CheckPoints:
        """The check points inside ``box`` (edges included)."""
        keep = (self.x >= box[0]) & (self.x <= box[2]) & (self.y >= box[1]) & (self.y <= box[3])
        return CheckPoints(self.x[keep], self.y[keep], self.z[keep], self.source)


def read_check_points(path: str | Path) -> CheckPoints:
    """Read GNSS RTK check points from a CSV with columns ``x``, ``y``, ``z``.

    See the module docstring for the format.

    Raises
    ------
    MissingFileError
        The file does not exist.
    InputFileError
        Unreadable, no header naming ``x``, ``y`` and ``z``, a row with a
        different field count, or a value that is not a finite number (the
        message names the line and column).
    EmptyDataError
        A header but no check point.
    """
    path = Path(path)
    table = read_csv_table(path, "check-point CSV")
    head, header, rows = table.header_line, table.header, table.rows
    missing = [c for c in ("x", "y", "z") if c not in header]
    if missing:
        raise InputContentError(
            f"{path}: line {head}: the header must name the columns x, y and z (found "
            f"{', '.join(header) or 'none'}; missing {', '.join(missing)}); a header row is "
            "required")
    values = np.empty((3, len(rows)))
    for k, name in enumerate("xyz"):
        col = header.index(name)
        for i, (line, fields_) in enumerate(rows):
            text = fields_[col].strip()
            try:
                v = float(text)
            except ValueError:
                v = math.nan
            if not math.isfinite(v):
                raise InputContentError(
                    f"{path}: line {line}, column {name}: expected a finite number in metres, "
                    f"got {text!r}")
            values[k, i] = v
    if not rows:
        raise EmptyDataError(f"{path}: the check-point CSV holds a header but no point")
    return CheckPoints(values[0], values[1], values[2], str(path))


# --------------------------------------------------------------------------- ALS ground

@dataclass(frozen=True)
class GroundPoints:
    """Kept ALS points in the UAV epoch's CRS, Z in metres.

    Attributes
    ----------
    x, y, z : ndarray of float64
    strip : ndarray of int64
        Flight strip of each point (LAS ``point_source_id``).
    source : str
    """

    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    strip: np.ndarray
    source: str

    def __len__(self) -> int:
        return len(self.x)

    @property
    def origin(self) -> tuple[float, float]:
        """Whole metres at the points' south-west corner.

        Triangulating relative to it keeps Qhull's in-circle tests precise
        (projected coordinates of 10⁵–10⁶ m lose digits when squared), and one
        origin for a whole cloud makes every tile's TIN agree.
        """
        return float(np.floor(self.x.min())), float(np.floor(self.y.min()))

    def shifted(self, shifts: dict[int, float]) -> GroundPoints:
        """Copy with each strip's Z raised by ``shifts[strip]`` (missing strips unchanged)."""
        z = self.z.copy()
        for strip, dz in shifts.items():
            z[self.strip == strip] += dz
        return GroundPoints(self.x, self.y, z, self.strip, self.source)


def read_ground(info: reading.CloudInfo, bbox: BBox | None = None,
                target_crs: CRS | None = None, classes: tuple[int, ...] = (2, 6),
                chunk_points: int = 1_000_000, progress: Progress | None = None,
                tolerance: float = 0.05) -> GroundPoints:
    """Read the last returns of ``classes`` from an ALS cloud.

    Parameters
    ----------
    info : reading.CloudInfo
        The cloud, from :func:`core.reading.inspect_cloud`.
    bbox : tuple of float, optional
        ``(xmin, ymin, xmax, ymax)`` in ``target_crs``; points on its edges are kept.
    target_crs : pyproj.CRS, optional
        The UAV epoch's horizontal CRS; ``None`` keeps the file's.
    classes : tuple of int
        LAS classes kept.
    chunk_points : int
        Points decoded at a time.
    progress : Progress, optional
        Stepped per chunk; may cancel there.
    tolerance : float
        Accuracy a reprojection must reach (m).

    Returns
    -------
    GroundPoints
        Points whose ``return_number`` equals ``number_of_returns`` (writers
        that leave both 0 count as single returns) and that are not withheld.

    Raises
    ------
    CRSError
        The file's CRS is unusable, or missing while ``target_crs`` is given,
        or cannot be transformed accurately.
    PointCloudFormatError
        The points cannot be decoded, or fewer than the header declares.
    EmptyDataError
        No kept point lies in ``bbox`` (the message lists the classes found).
    """
    progress = progress or Progress()
    if info.crs_problem is not None:
        raise CRSError(info.crs_problem)
    path = info.path
    transformer = None
    if target_crs is not None:
        if info.horizontal_crs is None:
            raise CRSError(f"{path}: the ALS cloud has no CRS, the UAV epoch is in "
                           f"{describe(target_crs)}; give a crs")
        transformer = crs_transformer(info.horizontal_crs, target_crs, f"{path}", tolerance)
    found = np.zeros(256, dtype=np.int64)
    parts, n_read = [], 0
    for x, y, z, f in reading.read_fields(info, _GROUND_FIELDS, chunk_points, progress):
        n_read += len(x)
        cls = np.asarray(f["classification"], dtype=np.int64)
        found += np.bincount(cls, minlength=256)
        keep = reading.last_returns(f, classes)
        if keep.any():
            x, y, z = x[keep], y[keep], z[keep]
            strip = np.asarray(f["point_source_id"], dtype=np.int64)[keep]
            if transformer is not None:
                x, y = transformer.transform(x, y, errcheck=False)
                x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
            inside = np.isfinite(x) & np.isfinite(y)
            if bbox is not None:
                inside &= (x >= bbox[0]) & (x <= bbox[2]) & (y >= bbox[1]) & (y <= bbox[3])
            parts.append((x[inside], y[inside], z[inside], strip[inside]))
    x, y, z, strip = (np.concatenate([p[i] for p in parts]) if parts else np.zeros(0)
                      for i in range(4))
    if not len(x):
        present = ", ".join(f"{c}: {n}" for c, n in enumerate(found) if n) or "none"
        where = (f" inside x {bbox[0]:.2f}..{bbox[2]:.2f}, y {bbox[1]:.2f}..{bbox[3]:.2f}"
                 if bbox is not None else "")
        raise EmptyDataError(
            f"{path}: no last return of class {' or '.join(map(str, classes))}{where} "
            f"(classes in the file: {present})")
    log.debug("%s: %d reference points kept of %d", path, len(x), n_read)
    return GroundPoints(x, y, z, strip.astype(np.int64), str(path))


def _one_line(exc: BaseException) -> str:
    """An exception as one line: its type and the first line of its message."""
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__


def cell_centres(grid: GridSpec) -> tuple[np.ndarray, np.ndarray]:
    """X (per column) and Y (per row) of a grid's cell centres."""
    x = (grid.col0 + np.arange(grid.ncols) + 0.5) * grid.res
    y = (grid.row0 - np.arange(grid.nrows) + 0.5) * grid.res
    return x, y


def _near_points(grid: GridSpec, x: np.ndarray, y: np.ndarray, max_gap: float) -> np.ndarray:
    """Cells whose centre lies within ``max_gap`` of the centre of a cell holding a point."""
    pad = math.ceil(max_gap / grid.res)
    row, col = grid.cell_of(x, y)
    row, col = row + pad, col + pad
    shape = (grid.nrows + 2 * pad, grid.ncols + 2 * pad)
    on = (row >= 0) & (row < shape[0]) & (col >= 0) & (col < shape[1])
    if not on.any():
        return np.zeros(grid.shape, dtype=bool)
    empty = np.ones(shape, dtype=bool)
    empty[row[on], col[on]] = False
    dist = ndimage.distance_transform_edt(empty, sampling=grid.res)
    return dist[pad:pad + grid.nrows, pad:pad + grid.ncols] <= max_gap


def tin_reference(ground: GroundPoints, grid: GridSpec, max_gap: float) -> np.ndarray:
    """Interpolate ALS points linearly on their Delaunay TIN at the cell centres.

    Parameters
    ----------
    ground : GroundPoints
    grid : GridSpec
    max_gap : float
        Cells farther than this from every point (centre to centre of the
        cells holding them) get ``NaN``.

    Returns
    -------
    ndarray of float64
        ``grid.shape``; ``NaN`` outside the TIN's hull and in gaps.
    """
    b = grid.bounds
    pad = TIN_BUFFER + max_gap
    sel = ((ground.x >= b[0] - pad) & (ground.x <= b[2] + pad)
           & (ground.y >= b[1] - pad) & (ground.y <= b[3] + pad))
    out = np.full(grid.shape, np.nan)
    if np.count_nonzero(sel) < 3:
        return out
    x, y = ground.x[sel], ground.y[sel]
    ox, oy = ground.origin
    try:
        tin = LinearNDInterpolator(np.column_stack([x - ox, y - oy]), ground.z[sel])
    except QhullError:
        log.info("%s: the reference points near %s are collinear; no TIN", ground.source, b)
        return out
    near = _near_points(grid, x, y, max_gap)
    if not near.any():
        return out
    cx, cy = cell_centres(grid)
    rows, cols = np.nonzero(near)
    out[rows, cols] = tin(np.column_stack([cx[cols] - ox, cy[rows] - oy]))
    return out


@dataclass(frozen=True)
class StripShift:
    """The vertical shift of one ALS flight strip.

    Attributes
    ----------
    strip : int
        ``point_source_id``.
    shift : float
        Added to the strip's Z: the median of ``RTK z − strip`` (m); 0 when
        too few check points lie in its coverage.
    checks : int
        Check points in its coverage.
    """

    strip: int
    shift: float
    checks: int


def strip_shifts(ground: GroundPoints, checks: CheckPoints, targets: TargetConfig
                 ) -> list[StripShift]:
    """Median vertical offset of each flight strip against the check points (2.1.2).

    A check point lies in a strip's coverage when it falls inside the TIN of
    that strip's points and within ``max_point_gap`` of one of them; the
    discrepancy there is ``RTK z − TIN``. Only the strip's points near check
    points are triangulated.

    Returns
    -------
    list of StripShift
        One per strip, by strip id; strips with fewer than
        ``min_strip_checks`` check points get shift 0 (and a log line).
    """
    out = []
    reach = TIN_BUFFER + targets.max_point_gap
    ox, oy = ground.origin
    check_xy = np.column_stack([checks.x - ox, checks.y - oy])
    ground_xy = np.column_stack([ground.x - ox, ground.y - oy])
    near_check = cKDTree(check_xy).query(ground_xy, distance_upper_bound=reach)[0] < np.inf
    for strip in np.unique(ground.strip):
        mine = (ground.strip == strip) & near_check
        d = np.zeros(0)
        if np.count_nonzero(mine) >= 3:
            xy = ground_xy[mine]
            try:
                at = LinearNDInterpolator(xy, ground.z[mine])(check_xy)
            except QhullError:
                at = np.full(len(checks), np.nan)
            gap = cKDTree(xy).query(check_xy, distance_upper_bound=targets.max_point_gap)[0]
            covered = np.isfinite(at) & (gap <= targets.max_point_gap)
            d = checks.z[covered] - at[covered]
        if len(d) >= targets.min_strip_checks:
            out.append(StripShift(int(strip), float(np.median(d)), len(d)))
        else:
            log.warning("%s: strip %d covers %d check point(s), fewer than %d; not shifted",
                        ground.source, strip, len(d), targets.min_strip_checks)
            out.append(StripShift(int(strip), 0.0, len(d)))
    return out


# --------------------------------------------------------------------------- rasters

def _rio_crs(crs: CRS):
    from rasterio.crs import CRS as RioCRS

    return RioCRS.from_wkt(crs.to_wkt())


def _open_raster(path: Path, work_crs: CRS | None, what: str, targets: TargetConfig,
                 cell_size: float):
    """Open a raster and decide the CRSs GDAL resamples between.

    Returns ``(dataset, source_crs, destination_crs)`` as rasterio CRSs.
    """
    src = open_raster_file(path, what)
    try:
        pixel = max(abs(src.res[0]), abs(src.res[1]))
        if pixel > targets.max_raster_cell:
            raise ParameterError(
                f"{path}: {what} has {pixel:g} m pixels, coarser than max_raster_cell "
                f"({targets.max_raster_cell:g} m); a ground model that coarse smooths away the "
                "relief the targets are made of")
        raster_crs = None
        if src.crs is not None:
            try:
                raster_crs = split_crs(CRS.from_wkt(src.crs.to_wkt()))[0]
            except PyprojCRSError as exc:
                raise CRSError(f"{path}: cannot interpret the {what}'s CRS ({exc})") from None
        if raster_crs is None or work_crs is None:
            if (raster_crs is None) != (work_crs is None):
                log.warning("%s: %s carries no CRS; assumed to be the other's", path,
                            what if raster_crs is None else "the UAV epoch")
            # GDAL needs a CRS; the same one on both sides makes it only resample.
            same = _rio_crs(raster_crs or work_crs or CRS.from_epsg(3857))
            return src, same, same
        if crs_transformer(raster_crs, work_crs, f"{path} ({what})", cell_size) is None:
            same = _rio_crs(work_crs)
            return src, same, same
        return src, _rio_crs(raster_crs), _rio_crs(work_crs)
    except BaseException:
        src.close()
        raise


def raster_extent(path: Path, work_crs: CRS | None, what: str, targets: TargetConfig,
                  cell_size: float) -> BBox:
    """A raster's bounds in the UAV epoch's CRS, after the checks of :func:`raster_on_grid`."""
    from rasterio.warp import transform_bounds

    src, src_crs, dst_crs = _open_raster(Path(path), work_crs, what, targets, cell_size)
    with src:
        if src_crs == dst_crs:
            return tuple(float(v) for v in src.bounds)
        return tuple(float(v) for v in transform_bounds(src_crs, dst_crs, *src.bounds,
                                                        densify_pts=21))


def raster_on_grid(path: str | Path, grid: GridSpec, what: str, targets: TargetConfig
                   ) -> np.ndarray:
    """Band 1 of a raster resampled onto ``grid`` (bilinear; averaged when finer).

    Within half a pixel of the raster's edge GDAL extends the edge pixels;
    cells beyond the raster, and nodata, are ``NaN``. Values are metres.

    Raises
    ------
    MissingFileError, InputFileError
        Missing or unreadable raster.
    ParameterError
        Pixels coarser than ``max_raster_cell``.
    CRSError
        A CRS that cannot be transformed into ``grid.crs`` to one cell.
    """
    import rasterio
    from rasterio.errors import RasterioError
    from rasterio.warp import Resampling, reproject

    path = Path(path)
    src, src_crs, dst_crs = _open_raster(path, grid.crs, what, targets, grid.res)
    out = np.full(grid.shape, np.nan)
    with src:
        finer = max(abs(src.res[0]), abs(src.res[1])) < grid.res
        try:
            reproject(rasterio.band(src, 1), out, src_crs=src_crs, dst_crs=dst_crs,
                      dst_transform=grid.transform, src_nodata=src.nodata, dst_nodata=np.nan,
                      resampling=Resampling.average if finer else Resampling.bilinear)
        except RasterioError as exc:
            raise InputFileError(f"{path}: cannot resample the {what} ({_one_line(exc)})") \
                from None
    return out


# --------------------------------------------------------------------------- cleaning

@dataclass(frozen=True)
class Exclusions:
    """Reference cells dropped by the cleaning of one grid.

    Attributes
    ----------
    checks_failed : int
        Check points differing from the reference by more than the tolerance.
    by_checks, by_dsm : int
        Cells dropped around those check points, and where the DSM disagrees.
    """

    checks_failed: int
    by_checks: int
    by_dsm: int


def exclude_disagreements(reference: np.ndarray, grid: GridSpec, checks: CheckPoints | None,
                          dsm: np.ndarray | None, targets: TargetConfig
                          ) -> tuple[np.ndarray, Exclusions]:
    """Drop reference cells that check points or a low-vegetation DSM contradict (2.1.2).

    A check point is compared with the reference of the cell holding it; when
    they differ by more than ``check_tolerance`` every cell within
    ``exclusion_radius`` of it is dropped. Cells where ``|reference − dsm|``
    exceeds ``check_tolerance`` are dropped too; cells without DSM keep their
    reference.

    Returns
    -------
    reference : ndarray
        A copy with the dropped cells ``NaN``.
    Exclusions
    """
    ref = np.array(reference, dtype=np.float64)
    failed = by_checks = by_dsm = 0
    if checks is not None and len(checks):
        row, col = grid.cell_of(checks.x, checks.y)
        on = grid.contains_cells(row, col)
        at = np.full(len(checks), np.nan)
        at[on] = ref[row[on], col[on]]
        bad = np.abs(checks.z - at) > targets.check_tolerance
        failed = int(np.count_nonzero(bad))
        if failed:
            cx, cy = cell_centres(grid)
            drop = np.zeros(grid.shape, dtype=bool)
            r = targets.exclusion_radius
            for px, py in zip(checks.x[bad], checks.y[bad]):
                cols = np.flatnonzero(np.abs(cx - px) <= r)
                rows = np.flatnonzero(np.abs(cy - py) <= r)
                if cols.size and rows.size:
                    disk = ((cx[cols][None, :] - px) ** 2 + (cy[rows][:, None] - py) ** 2) <= r * r
                    drop[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1] |= disk
            drop &= np.isfinite(ref)
            by_checks = int(np.count_nonzero(drop))
            ref[drop] = np.nan
    if dsm is not None:
        drop = np.abs(ref - dsm) > targets.check_tolerance
        by_dsm = int(np.count_nonzero(drop))
        ref[drop] = np.nan
    return ref, Exclusions(failed, by_checks, by_dsm)


# --------------------------------------------------------------------------- sets

@dataclass(frozen=True)
class TargetSet:
    """One UAV epoch and the reference its training images are made with.

    Attributes
    ----------
    uav : Path
        The UAV epoch (LAS/LAZ).
    reference : Path
        ALS cloud (``.las``/``.laz``) or ground raster.
    rtk : Path, optional
        Check-point CSV.
    dsm : Path, optional
        Low-vegetation DSM raster.
    region : Path or str, optional
        Polygon file, or inline WKT, the images are limited to.
    bbox : tuple of float, optional
        ``(xmin, ymin, xmax, ymax)`` the images are limited to.
    split : str
        ``"train"`` or ``"validation"``.
    crs : str, optional
        CRS for clouds that state none (or replacing theirs).
    label : str
        Where the set was described, for messages.
    """

    uav: Path
    reference: Path
    rtk: Path | None = None
    dsm: Path | None = None
    region: Path | str | None = None
    bbox: BBox | None = None
    split: str = "train"
    crs: str | None = None
    label: str = "training set"

    @property
    def reference_is_cloud(self) -> bool:
        """Whether the reference is an ALS cloud (by suffix)."""
        return self.reference.suffix.lower() in CLOUD_SUFFIXES


def _parse_bbox(text: str, where: str) -> BBox:
    try:
        box = tuple(float(v) for v in text.replace(",", " ").split())
    except ValueError:
        box = ()
    if len(box) != 4 or not all(math.isfinite(v) for v in box) \
            or box[0] >= box[2] or box[1] >= box[3]:
        raise ParameterError(f"{where}: bbox must be 'xmin ymin xmax ymax' with xmin < xmax and "
                             f"ymin < ymax, got {text!r}")
    return box


def _manifest_path(row: dict[str, str], column: str, base: Path, where: str) -> Path | None:
    """A manifest field as an existing path (relative to ``base``); ``None`` when empty."""
    text = row.get(column, "")
    if not text:
        if column in MANIFEST_COLUMNS[:2]:
            raise InputContentError(f"{where}, column {column}: empty, expected a file")
        return None
    path = Path(text)
    path = path if path.is_absolute() else base / path
    if not path.exists():
        raise MissingFileError(f"{where}, column {column}: {path} does not exist")
    return path


def read_manifest(path: str | Path) -> list[TargetSet]:
    """Read a manifest of real training sets (format in the module docstring).

    Raises
    ------
    MissingFileError
        The manifest, or a file it names, does not exist (the message names
        the line and column).
    InputFileError
        Unreadable, a missing required or an unknown column, a row with a
        different field count, an empty required field.
    ParameterError
        A bad ``split`` or ``bbox`` value.
    EmptyDataError
        No row.
    """
    path = Path(path)
    table = read_csv_table(path, "manifest")
    head, header, rows = table.header_line, table.header, table.rows
    unknown = [c for c in header if c not in MANIFEST_COLUMNS]
    missing = [c for c in MANIFEST_COLUMNS[:2] if c not in header]
    if unknown or missing:
        problems = ([f"missing {', '.join(missing)}"] if missing else []) + \
            ([f"unknown {', '.join(unknown)}"] if unknown else [])
        raise InputContentError(
            f"{path}: line {head}: the header must name uav and reference and may name "
            f"{', '.join(MANIFEST_COLUMNS[2:])}; {'; '.join(problems)}")
    sets = []
    for line, fields_ in rows:
        row = {name: value.strip() for name, value in zip(header, fields_)}
        where = f"{path}: line {line}"
        paths = {c: _manifest_path(row, c, path.parent, where) for c in ("uav", "reference",
                                                                         "rtk", "dsm")}
        region = row.get("region") or None
        if region and not region.upper().startswith(("POLYGON", "MULTIPOLYGON")):
            region = _manifest_path(row, "region", path.parent, where)
        split = row.get("split") or "train"
        if split not in SPLITS:
            raise ParameterError(f"{where}, column split: expected train or validation, got "
                                 f"{split!r}")
        bbox = _parse_bbox(row["bbox"], f"{where}, column bbox") if row.get("bbox") else None
        sets.append(TargetSet(paths["uav"], paths["reference"], paths["rtk"], paths["dsm"],
                              region, bbox, split, row.get("crs") or None, where))
    if not sets:
        raise EmptyDataError(f"{path}: the manifest holds a header but no training set")
    return sets


@dataclass(frozen=True)
class CheckedSet:
    """A :class:`TargetSet` after the cheap checks: headers, CRSs, area, check points.

    Attributes
    ----------
    target_set : TargetSet
    uav : reading.CloudInfo
    reference_cloud : reading.CloudInfo or None
        The ALS cloud's header (``None`` for a raster reference).
    crs : pyproj.CRS or None
        The UAV epoch's horizontal CRS, in which everything is gridded.
    area : tuple of float
        What the UAV epoch, the reference, the region and the bbox all cover.
    region : shapely geometry or None
    checks : CheckPoints or None
        Check points inside the area plus the context margin.
    """

    target_set: TargetSet
    uav: reading.CloudInfo
    reference_cloud: reading.CloudInfo | None
    crs: CRS | None
    area: BBox
    region: BaseGeometry | None
    checks: CheckPoints | None


def _intersect(boxes: list[tuple[str, BBox]], label: str) -> BBox:
    area = (max(b[0] for _, b in boxes), max(b[1] for _, b in boxes),
            min(b[2] for _, b in boxes), min(b[3] for _, b in boxes))
    if area[0] >= area[2] or area[1] >= area[3]:
        listed = "; ".join(f"{name} x {b[0]:.2f}..{b[2]:.2f}, y {b[1]:.2f}..{b[3]:.2f}"
                           for name, b in boxes)
        raise EmptyDataError(f"{label}: the inputs do not overlap ({listed})")
    return area


def context_margin(config: PipelineConfig, targets: TargetConfig) -> float:
    """Context kept around a tile, in whole sparse cells.

    The Gaussian's radius plus the outlier removal's opening radius and one
    sparse cell, so ``hdgauss`` in the tile does not see the raster edge; at
    least ``exclusion_radius``, so check points just outside the tile count.
    """
    need = max((config.gauss_size_cells // 2) * config.cell_size + config.opening_radius
               + config.sparse_cell, targets.exclusion_radius)
    return math.ceil(need / config.sparse_cell - 1e-9) * config.sparse_cell


def check_set(tset: TargetSet, config: PipelineConfig, targets: TargetConfig) -> CheckedSet:
    """The cheap checks of a set, before any point is read.

    Raises
    ------
    SubsidenceError
        A missing or unreadable file, an unusable or conflicting CRS, inputs
        that do not overlap, a bad check-point CSV, a raster too coarse.
    """
    from core.nodes import read_region

    label = tset.label
    uav = reading.inspect_cloud(tset.uav, crs_override=tset.crs)
    if uav.crs_problem is not None:
        raise CRSError(uav.crs_problem)
    if uav.point_count == 0:
        raise EmptyDataError(f"{label}: the UAV epoch {tset.uav} holds no points")
    crs = uav.horizontal_crs
    boxes = [("UAV epoch", reading.extent_in(uav, None))]
    als = None
    if tset.reference_is_cloud:
        als = reading.inspect_cloud(tset.reference, crs_override=tset.crs)
        if als.crs_problem is not None:
            raise CRSError(als.crs_problem)
        if (als.horizontal_crs is None) != (crs is None):
            raise CRSError(
                f"{label}: the UAV epoch {tset.uav} is in {describe(crs)}, the ALS reference "
                f"{tset.reference} in {describe(als.horizontal_crs)}; give a crs column")
        if crs is None:
            log.warning("%s: neither the UAV epoch nor the ALS states a CRS; assumed the same",
                        label)
            boxes.append(("ALS", reading.extent_in(als, None)))
        else:
            crs_transformer(als.horizontal_crs, crs, f"{tset.reference}", config.cell_size)
            boxes.append(("ALS", reading.extent_in(als, crs)))
        if uav.vertical_crs is not None and als.vertical_crs is not None \
                and not same_vertical_datum(uav.vertical_crs, als.vertical_crs):
            log.warning("%s: the UAV epoch's vertical datum (%s) differs from the ALS's (%s); "
                        "Z is not transformed", label, describe(uav.vertical_crs),
                        describe(als.vertical_crs))
    else:
        boxes.append(("reference raster", raster_extent(tset.reference, crs, "reference raster",
                                                        targets, config.cell_size)))
    if tset.dsm is not None:
        raster_extent(tset.dsm, crs, "DSM", targets, config.cell_size)
    region = None
    if tset.region is not None:
        region = read_region(tset.region, crs).geometry
        boxes.append(("region", tuple(region.bounds)))
    if tset.bbox is not None:
        boxes.append(("bbox", tset.bbox))
    area = _intersect(boxes, label)
    checks = None
    if tset.rtk is not None:
        ctx = context_margin(config, targets)
        checks = read_check_points(tset.rtk).inside(
            (area[0] - ctx, area[1] - ctx, area[2] + ctx, area[3] + ctx))
        if not len(checks):
            log.warning("%s: no check point of %s lies in the area", label, tset.rtk)
    return CheckedSet(tset, uav, als, crs, area, region, checks)


def _grid_of(box: BBox, res: float, crs: CRS | None) -> GridSpec:
    """The lattice grid whose outer edges are exactly ``box`` (multiples of ``res``)."""
    col0, col1 = round(box[0] / res), round(box[2] / res)
    row_s, row_n = round(box[1] / res), round(box[3] / res)
    return GridSpec(res, col0, row_n - 1, col1 - col0, row_n - row_s, crs)


def tile_boxes(area: BBox, config: PipelineConfig, targets: TargetConfig) -> list[BBox]:
    """Split ``area`` into equal tiles of at most ``tile_size``, edges on whole sparse cells.

    Rows run south to north, tiles west to east within a row.
    """
    step = config.sparse_cell
    x0, y0 = math.floor(area[0] / step) * step, math.floor(area[1] / step) * step
    x1, y1 = math.ceil(area[2] / step) * step, math.ceil(area[3] / step) * step

    def edges(a: float, b: float) -> list[float]:
        n = math.ceil((b - a) / targets.tile_size - 1e-9)
        return [a + round((b - a) / step * k / n) * step for k in range(n + 1)]

    xs, ys = edges(x0, x1), edges(y0, y1)
    return [(xs[i], ys[j], xs[i + 1], ys[j + 1])
            for j in range(len(ys) - 1) for i in range(len(xs) - 1)]


@dataclass(frozen=True)
class SetImages:
    """The training images of one set and what making them found.

    Attributes
    ----------
    images : list of TrainingImage
    split : str
    report : dict
        Plain-JSON facts: tiles, images, reference coverage, strip shifts,
        cleaning counts, share of cells beyond ``max_correction``.
    """

    images: list[TrainingImage]
    split: str
    report: dict = field(repr=False)


def _window(outer: GridSpec, inner: GridSpec) -> tuple[slice, slice]:
    """Array slices of ``outer`` that hold ``inner`` (both on one lattice)."""
    r, c = outer.row0 - inner.row0, inner.col0 - outer.col0
    return slice(r, r + inner.nrows), slice(c, c + inner.ncols)


def set_images(checked: CheckedSet, config: PipelineConfig, targets: TargetConfig,
               progress: Progress | None = None) -> SetImages:
    """Cut a checked set into training images (2.1.2, 2.1.3).

    The ALS cloud is read once and its strips shifted; the UAV epoch is read
    once per row of up to :data:`TILES_PER_READ` tiles. Tiles narrower than a
    patch, without UAV points or without any reference are skipped.

    Raises
    ------
    EmptyDataError
        No tile gave an image.
    """
    from rasterio.features import geometry_mask

    from core.gridding import UniAccumulator, grid_cloud

    progress = progress or Progress()
    tset = checked.target_set
    ctx = context_margin(config, targets)
    area = checked.area
    report = {"set": tset.label, "uav": str(tset.uav), "reference": str(tset.reference),
              "split": tset.split}
    ground = None
    if checked.reference_cloud is not None:
        pad = ctx + TIN_BUFFER + targets.max_point_gap
        ground = read_ground(checked.reference_cloud,
                             (area[0] - pad, area[1] - pad, area[2] + pad, area[3] + pad),
                             checked.crs, targets.reference_classes, config.chunk_points,
                             progress.sub(0.0, 0.1), config.cell_size)
        report["reference_points"] = len(ground)
        if checked.checks is not None and len(checked.checks):
            shifts = strip_shifts(ground, checked.checks, targets)
            ground = ground.shifted({s.strip: s.shift for s in shifts})
            report["strip_shifts_m"] = {str(s.strip): round(s.shift, 4) for s in shifts}
            report["strip_checks"] = {str(s.strip): s.checks for s in shifts}
            for s in shifts:
                log.info("%s: strip %d shifted by %+.3f m (%d check points)", tset.label,
                         s.strip, s.shift, s.checks)
    boxes = tile_boxes(area, config, targets)
    runs = []
    for box in boxes:
        if runs and runs[-1][-1][1] == box[1] and len(runs[-1]) < TILES_PER_READ:
            runs[-1].append(box)
        else:
            runs.append([box])
    images = []
    tally = {"tiles": len(boxes), "skipped_small": 0, "skipped_empty": 0, "tile_cells": 0,
             "reference_cells": 0, "beyond_max_correction": 0, "checks_failed": 0,
             "excluded_by_checks": 0, "excluded_by_dsm": 0}
    done = 0
    work = progress.sub(0.1, 1.0)
    for run in runs:
        ctx_boxes = [(b[0] - ctx, b[1] - ctx, b[2] + ctx, b[3] + ctx) for b in run]
        band = _grid_of((ctx_boxes[0][0], ctx_boxes[0][1], ctx_boxes[-1][2], ctx_boxes[0][3]),
                        config.cell_size, checked.crs)
        try:
            uni = grid_cloud(checked.uav, band, chunk_points=config.chunk_points,
                             progress=work.sub(done / len(boxes), (done + 0.5) / len(boxes)))
        except EmptyDataError:
            log.info("%s: no UAV point in %s", tset.label, band.bounds)
            uni = UniAccumulator(band).result()
        for box, cbox in zip(run, ctx_boxes):
            done += 1
            work.step(done / len(boxes), f"training images: {tset.uav.name}, tile {done} of "
                                         f"{len(boxes)}")
            tile = _grid_of(box, config.cell_size, checked.crs)
            if min(tile.shape) < config.patch_cells:
                tally["skipped_small"] += 1
                continue
            grid = _grid_of(cbox, config.cell_size, checked.crs)
            win = _window(band, grid)
            count = uni.count[win]
            if not count.any():
                tally["skipped_empty"] += 1
                continue
            support = ndimage.distance_transform_edt(count == 0, sampling=grid.res) \
                <= targets.max_input_gap
            if checked.region is not None:
                support &= geometry_mask([checked.region], grid.shape, grid.transform,
                                         invert=True)
            if ground is not None:
                reference = tin_reference(ground, grid, targets.max_point_gap)
            else:
                reference = raster_on_grid(tset.reference, grid, "reference raster", targets)
            dsm = raster_on_grid(tset.dsm, grid, "DSM", targets) if tset.dsm else None
            reference, excl = exclude_disagreements(reference, grid, checked.checks, dsm, targets)
            inner = _window(grid, tile)
            if not (np.isfinite(reference[inner]) & support[inner]).any():
                tally["skipped_empty"] += 1
                continue
            full = image_from_rasters(Raster(uni.z.values[win], grid), reference, config,
                                      f"{tset.uav.name} tile {box[0]:.0f},{box[1]:.0f}", support)
            image = TrainingImage(np.ascontiguousarray(full.hdgauss[inner]),
                                  np.ascontiguousarray(full.target[inner]), full.name)
            images.append(image)
            has_ref = np.isfinite(image.target)
            tally["tile_cells"] += image.target.size
            tally["reference_cells"] += int(np.count_nonzero(has_ref))
            tally["beyond_max_correction"] += int(np.count_nonzero(
                np.abs(image.target[has_ref]) > config.max_correction))
            tally["checks_failed"] += excl.checks_failed
            tally["excluded_by_checks"] += excl.by_checks
            tally["excluded_by_dsm"] += excl.by_dsm
    if not images:
        raise EmptyDataError(
            f"{tset.label}: no training image: of {len(boxes)} tile(s), {tally['skipped_small']} "
            f"are narrower than a {config.patch_cells}-cell patch and {tally['skipped_empty']} "
            "have no UAV point or no reference")
    report.update(tally, images=len(images))
    log.info("%s: %d images from %d tiles, reference on %.1f %% of their cells", tset.label,
             len(images), len(boxes), 100 * tally["reference_cells"] / max(tally["tile_cells"], 1))
    return SetImages(images, tset.split, report)


def images_of_sets(sets: list[TargetSet], config: PipelineConfig, targets: TargetConfig,
                   progress: Progress | None = None
                   ) -> tuple[dict[str, list[TrainingImage]], list[dict]]:
    """Training and validation images of several sets (e.g. a manifest's).

    Every set is checked (:func:`check_set`) before any point is read.

    Returns
    -------
    images : dict
        ``{"train": [...], "validation": [...]}``.
    reports : list of dict
        One :attr:`SetImages.report` per set.
    """
    progress = progress or Progress()
    checked = [check_set(s, config, targets) for s in sets]
    images: dict[str, list[TrainingImage]] = {name: [] for name in SPLITS}
    reports = []
    for i, c in enumerate(checked):
        got = set_images(c, config, targets, progress.sub(i / len(checked),
                                                          (i + 1) / len(checked)))
        images[got.split].extend(got.images)
        reports.append(got.report)
    return images, reports
