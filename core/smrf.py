"""SMRF ground filter (Pingel, Clarke & McBride 2013), for the paper's comparison (2.2).

"An improved simple morphological filter for the terrain classification of
airborne LIDAR data" works on a raster and touches the points only twice,
when they are binned and when they are classified, so millions of points cost
a few vectorised passes:

1. ``ZImin``: the lowest point of every ``cell`` (:func:`core.gridding.grid_lowest`),
   empty cells filled with the mean of the 8 nearest filled cells, which
   Pingel found as good as D'Errico's spring method (his choice) and which
   PDAL uses. Harmonic
   (Laplace) inpainting, which Pingel found to give nearly three times the
   errors, is available as ``zimin_fill="harmonic"``: it joins a roof to
   the ground beyond a data gap by a smooth ramp, which the progressive filter
   then takes for terrain (``bench/smrf_kappa.py``, PDAL's ``sample_c`` with
   slope 0.15 and an 80 m window: Cohen's kappa 0.01 with it, 0.98 with the
   8-neighbour fill).
2. Low outliers: the progressive filter on ``-ZImin`` with Pingel's fixed
   slope of 500 % and window of 1 m (his "separate processing fork").
3. Objects: the progressive filter on ``ZImin``. For radius ``r = 1 ..
   ceil(max_window / cell)`` cells the last surface is opened with a disk of
   radius ``r``; a cell whose drop exceeds ``slope * r * cell`` is an object,
   and the opened surface becomes the last surface.
4. ``ZIpro``: object, low-outlier and empty cells are cleared and refilled
   from the remaining ground cells by harmonic inpainting
   (:func:`core.inpainting.inpaint`), a smooth surface whose slope step 5 uses.
5. A point is ground when ``|z - ZIpro| <= elevation_threshold +
   elevation_scale * slope(ZIpro)``, both interpolated bilinearly at the point.
   The absolute value is Pingel's (and PDAL's): points far below the
   provisional DEM are low noise, not ground.

Nothing depends on return numbers, which photogrammetric clouds lack. Pingel's
optional "net cutting" for buildings longer than ~40 m is not implemented:
farmland has none, and he left it out of his own evaluation.

The disk openings are exact (the footprint of :func:`core.outliers.disk`) but
not computed as 2-D filters, whose cost grows with the disk's area (a radius
of 36 cells covers 4,000 cells). A disk is the union of the rectangles of its
staircase outline, erosion by a union is the minimum of the erosions, and the
rectangles' 1-D running minima are chained so that a radius-``r`` erosion
costs about ``4 r`` shifted array minima instead of ``pi r^2`` comparisons per
cell (:func:`_rectangle_union_filter`). The openings still dominate the run
time, so they run in float32.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from core.config import is_count, is_number
from core.errors import ParameterError
from core.grid import GridSpec
from core.gridding import grid_lowest
from core.inpainting import inpaint
from core.outliers import disk
from core.points import checked_points
from core.progress import Progress

log = logging.getLogger(__name__)

#: Share of the progress bar spent before the object windows (gridding, the
#: first inpainting, the low-outlier fork) and after them (ZIpro, classification).
_PROGRESS_BEFORE = 0.15
_PROGRESS_AFTER = 0.90
#: Ways of filling the empty cells of ``ZImin``.
ZIMIN_FILLS = ("knn", "harmonic")
#: Empty cells queried at once in the nearest-neighbour fill, which bounds
#: its index arrays to ``knn`` x 8 MB.
_KNN_CHUNK = 1 << 20
#: Fraction of empty ZImin cells beyond which the cell is finer than the
#: point spacing, and the result mostly interpolation: worth a warning.
_SPARSE_WARNING = 0.5


@dataclass(frozen=True)
class SMRFParams:
    """Parameters of :func:`smrf_ground`, the paper's settings as defaults (2.2).

    Attributes
    ----------
    cell : float
        Grid resolution of ``ZImin`` (paper: 0.5 m).
    max_window : float
        Largest opening radius, metres (paper: 18 m); converted to
        ``ceil(max_window / cell)`` cells as Pingel does.
    slope : float
        Slope threshold ``st`` (rise over run). The paper sweeps 0.001 to 0.15;
        0.01 is the default because it was the best setting in five of the
        nine interval/region cases of Tables 2 and 3 (0.005, 0.03, 0.05 and
        0.15 won once each).
    elevation_threshold : float
        Fixed part of the ground tolerance around the provisional DEM
        (paper: 5 cm).
    elevation_scale : float
        Metres of extra tolerance per unit of DEM slope (paper: 1.25).
    low_outlier_slope : float
        Slope of the low-outlier fork on the negated surface (Pingel: 5, i.e. 500 %).
    low_outlier_window : float
        Largest radius of that fork, metres (Pingel: 1 m).
    zimin_fill : str
        ``"knn"`` (default): an empty ``ZImin`` cell takes the mean of the
        ``knn`` nearest filled cells (Pingel; PDAL). ``"harmonic"``: Laplace
        inpainting, kept for comparison (see the module notes).
    knn : int
        Neighbours averaged by the ``"knn"`` fill (Pingel: 8).
    max_cells : int
        Largest ``ZImin`` raster accepted; bounds beyond it are refused, not
        allocated. Measured peaks are about 80 bytes a cell when points fill
        the cells (2 GB at the default of 25 M cells, 6 km^2 at 0.5 m) and
        about 400 when most cells are empty and inpainted, as with 1 point/m^2
        at 0.5 m cells, which also draws a warning.
    """

    cell: float = 0.5
    max_window: float = 18.0
    slope: float = 0.01
    elevation_threshold: float = 0.05
    elevation_scale: float = 1.25
    low_outlier_slope: float = 5.0
    low_outlier_window: float = 1.0
    zimin_fill: str = "knn"
    knn: int = 8
    max_cells: int = 25_000_000

    def __post_init__(self) -> None:
        for name in ("cell", "max_window", "slope", "low_outlier_slope", "low_outlier_window"):
            _check_number(name, getattr(self, name), positive=True)
        for name in ("elevation_threshold", "elevation_scale"):
            _check_number(name, getattr(self, name), positive=False)
        for name in ("knn", "max_cells"):
            value = getattr(self, name)
            if not (is_count(value) and value > 0):
                raise ParameterError(f"{name} must be a positive integer, got {value!r}")
        if self.zimin_fill not in ZIMIN_FILLS:
            raise ParameterError(
                f"zimin_fill must be one of {', '.join(ZIMIN_FILLS)}, got {self.zimin_fill!r}")

    @property
    def max_radius(self) -> int:
        """Largest object-window radius in cells (36 for the paper's settings)."""
        return _radius_cells(self.max_window, self.cell)

    @property
    def low_outlier_radius(self) -> int:
        """Largest low-outlier window radius in cells (2 at 0.5 m cells)."""
        return _radius_cells(self.low_outlier_window, self.cell)


def _check_number(name: str, value: object, positive: bool) -> None:
    """Raise :class:`ParameterError` unless ``value`` is finite and positive (or non-negative)."""
    ok = is_number(value) and math.isfinite(value) and (value > 0 if positive else value >= 0)
    if not ok:
        kind = "positive" if positive else "non-negative"
        raise ParameterError(f"{name} must be a finite {kind} number, got {value!r}")


def _radius_cells(window: float, cell: float) -> int:
    """``ceil(window / cell)``, ignoring binary rounding of an exact ratio (18 / 0.5)."""
    return max(math.ceil(window / cell - 1e-9), 1)


def smrf_ground(x: np.ndarray, y: np.ndarray, z: np.ndarray, params: SMRFParams | None = None,
                progress: Progress | None = None) -> np.ndarray:
    """Classify points as ground with SMRF.

    Parameters
    ----------
    x, y, z : numpy.ndarray
        Point coordinates, metres, in a projected CRS; 1-D, equal length, finite.
    params : SMRFParams, optional
        Defaults to the paper's settings.
    progress : Progress, optional
        Told after each step and each window radius; may cancel there.

    Returns
    -------
    numpy.ndarray of bool
        True for ground points, in input order. Empty for empty input.

    Raises
    ------
    ParameterError
        If the arrays differ in length or hold non-finite values, or the
        points' bounds need more than ``params.max_cells`` cells.
    CancelledError
        If ``progress`` reports a cancel request.
    """
    params = params or SMRFParams()
    progress = progress or Progress()
    x, y, z = checked_points(x, y, z).T
    if x.size == 0:
        return np.zeros(0, dtype=bool)
    grid = _grid(x, y, params)

    zmin = grid_lowest([(x, y, z)], grid).z.values
    empty = np.isnan(zmin)
    if empty.mean() > _SPARSE_WARNING:
        log.warning("SMRF: %.0f %% of the %s m cells hold no point; the cell is finer than "
                    "the point spacing, so ZImin is mostly interpolated", 100 * empty.mean(),
                    params.cell)
    if params.zimin_fill == "knn":
        zmin = _knn_fill(zmin, empty, params.knn)
    else:
        zmin = inpaint(zmin, empty)
    progress.step(0.08, "SMRF: minimum surface")
    # The openings dominate the run time and are bound by memory traffic, so
    # they run in float32, which halves it. An opening only selects values,
    # so the sole rounding is this conversion: relative to the mean, relief
    # of 100 m is held to 4e-6 m, far below the smallest threshold
    # (slope 0.001 x 0.5 m = 5e-4 m).
    relief = (zmin - zmin.mean()).astype(np.float32)
    low = _progressive_filter(-relief, params.cell, params.low_outlier_slope,
                              params.low_outlier_radius)
    progress.step(_PROGRESS_BEFORE, "SMRF: low outliers")
    objects = _progressive_filter(relief, params.cell, params.slope, params.max_radius,
                                  progress.sub(_PROGRESS_BEFORE, _PROGRESS_AFTER))
    # Empty cells are refilled too: their first fill leaned on object cells.
    cleared = objects | low | empty
    log.debug("SMRF: %d x %d cells, %d object, %d low-outlier, %d empty", grid.nrows,
              grid.ncols, int(objects.sum()), int(low.sum()), int(empty.sum()))
    dem = inpaint(zmin, cleared)
    progress.step(0.97, "SMRF: provisional DEM")
    ground = _classify(x, y, z, dem, grid, params)
    progress.step(1.0, "SMRF: points classified")
    return ground


def _grid(x: np.ndarray, y: np.ndarray, params: SMRFParams) -> GridSpec:
    """The ``cell`` lattice grid covering the points, refused beyond ``max_cells``."""
    bounds = (float(x.min()), float(y.min()), float(x.max()), float(y.max()))
    # Counted in floats first: absurd bounds would overflow the lattice integers.
    cells = (((bounds[2] - bounds[0]) / params.cell + 2)
             * ((bounds[3] - bounds[1]) / params.cell + 2))
    if cells > params.max_cells:
        raise ParameterError(
            f"points span x {bounds[0]:.2f}..{bounds[2]:.2f}, y {bounds[1]:.2f}..{bounds[3]:.2f}, "
            f"which needs about {cells:.3g} "
            f"SMRF cells of {params.cell} m, more than max_cells ({params.max_cells}); "
            "crop the cloud or use a coarser cell")
    return GridSpec.covering(*bounds, params.cell)


def _knn_fill(values: np.ndarray, missing: np.ndarray, k: int) -> np.ndarray:
    """Fill ``missing`` cells with the mean of their ``k`` nearest known cells.

    Distances are between cell centres; ties at equal distance are broken by
    the k-d tree. At least one cell must be known (the grid covers points).
    """
    out = values.copy()
    if not missing.any():
        return out
    known = np.argwhere(~missing)
    known_values = values[~missing]
    tree = cKDTree(known)
    k = min(k, known_values.size)
    holes = np.argwhere(missing)
    filled = np.empty(holes.shape[0])
    for start in range(0, holes.shape[0], _KNN_CHUNK):
        _, index = tree.query(holes[start:start + _KNN_CHUNK], k=k)
        # query drops the neighbour axis when k is 1.
        index = index.reshape(index.shape[0], k)
        filled[start:start + _KNN_CHUNK] = known_values[index].mean(axis=1)
    out[missing] = filled
    return out


def _progressive_filter(surface: np.ndarray, cell: float, slope: float, max_radius: int,
                        progress: Progress | None = None) -> np.ndarray:
    """Pingel's progressive morphological filter: the mask of object cells.

    Parameters
    ----------
    surface : numpy.ndarray
        Filled raster (no ``NaN``).
    cell : float
        Cell side, metres.
    slope : float
        Slope threshold; the drop allowed at radius ``r`` is ``slope * r * cell``.
    max_radius : int
        Largest disk radius, cells.
    progress : Progress, optional
        Told after each radius.
    """
    objects = np.zeros(surface.shape, dtype=bool)
    last = surface
    for radius in range(1, max_radius + 1):
        opened = opening(last, radius)
        objects |= (last - opened) > slope * radius * cell
        last = opened
        if progress is not None:
            progress.step(radius / max_radius, f"SMRF: window radius {radius} of {max_radius}")
    return objects


def opening(values: np.ndarray, radius: int) -> np.ndarray:
    """Grey opening by the disk of ``radius`` cells, the footprint of :func:`core.outliers.disk`.

    Equals ``scipy.ndimage.grey_opening(values, footprint=disk(radius),
    mode="nearest")``: for a footprint that is convex and symmetric, the
    replicated border adds only values already inside the window, so the
    border behaves like MATLAB's ``imopen`` (window cut at the edge).

    Parameters
    ----------
    values : numpy.ndarray
        2-D raster without ``NaN``.
    radius : int
        Disk radius in cells, at least 1.

    Returns
    -------
    numpy.ndarray
        The opened raster, same shape and dtype.
    """
    rectangles = _disk_rectangles(radius)
    eroded = _rectangle_union_filter(values, rectangles, np.minimum)
    return _rectangle_union_filter(eroded, rectangles, np.maximum)


def _disk_rectangles(radius: int) -> list[tuple[int, int]]:
    """Half-sizes ``(w, h)`` of the rectangles whose union is ``disk(radius)``.

    Row ``dy`` of the disk spans ``|dx| <= w(dy)``, non-increasing in ``|dy|``;
    each distinct ``w`` gives the rectangle ``|dx| <= w``, ``|dy| <= h``, with
    ``h`` the last row that still reaches ``w``. They come widest first, so
    ``w`` falls and ``h`` rises along the list.
    """
    half_widths = disk(radius)[radius:].sum(axis=1) // 2
    return [(int(w), int(np.count_nonzero(half_widths >= w)) - 1)
            for w in np.unique(half_widths)[::-1]]


def _rectangle_union_filter(values: np.ndarray, rectangles: list[tuple[int, int]],
                            combine) -> np.ndarray:
    """Erosion (``np.minimum``) or dilation (``np.maximum``) by a union of rectangles.

    With ``X_w`` the running extreme of half-width ``w`` along rows and
    ``Y_h`` along columns, the result is ``min_k Y_h[k] X_w[k] values``.
    Running extremes compose (``Y_a Y_b = Y_(a+b)``, also with the window cut
    at the border) and distribute over ``min``, so it is evaluated from the
    narrowest, tallest rectangle outwards as::

        S = X_w[K] v;  S = min(X_w[k] v, Y_(h[k+1]-h[k]) S) for k = K-1 .. 1;  Y_h[1] S

    where each ``X_w[k] v`` grows from the previous one by ``w[k] - w[k+1]``.
    Both chains advance by ``radius`` in total, so the cost is about
    ``4 * radius`` shifted array extremes, with a few rasters live at once.
    """
    (w_last, h_last), rest = rectangles[-1], rectangles[-2::-1]
    band = _running(values, w_last, axis=1, combine=combine)
    out = band
    for w, h in rest:
        band = _running(band, w - w_last, axis=1, combine=combine)
        out = combine(band, _running(out, h_last - h, axis=0, combine=combine))
        w_last, h_last = w, h
    return _running(out, h_last, axis=0, combine=combine)


def _running(values: np.ndarray, half: int, axis: int, combine) -> np.ndarray:
    """Running extreme over ``[i - half, i + half]`` along ``axis``, cut at the border."""
    if half == 0:
        return values
    out = values.copy()
    n = values.shape[axis]
    for s in range(1, min(half, n - 1) + 1):
        lo = (slice(None),) * axis + (slice(s, None),)
        hi = (slice(None),) * axis + (slice(None, n - s),)
        combine(out[lo], values[hi], out=out[lo])
        combine(out[hi], values[lo], out=out[hi])
    return out


def _classify(x: np.ndarray, y: np.ndarray, z: np.ndarray, dem: np.ndarray, grid: GridSpec,
              params: SMRFParams) -> np.ndarray:
    """Ground mask: points within the slope-scaled tolerance of the provisional DEM."""
    slope = _slope(dem, params.cell)
    # Fractional array indices of the points; cell (i, j) has its centre at
    # ((col0 + j + 0.5) res, (row0 - i + 0.5) res). Points in the outer half
    # cells take the border value (mode "nearest").
    coords = np.stack([grid.row0 + 0.5 - y / grid.res, x / grid.res - grid.col0 - 0.5])
    ez = ndimage.map_coordinates(dem, coords, order=1, mode="nearest")
    es = ndimage.map_coordinates(slope, coords, order=1, mode="nearest")
    # A DEM left NaN (no ground cell at all) compares false: nothing is ground.
    return np.abs(z - ez) <= params.elevation_threshold + params.elevation_scale * es


def _slope(dem: np.ndarray, cell: float) -> np.ndarray:
    """Gradient magnitude (rise over run), central differences as MATLAB's ``gradient``.

    An axis of a single cell has no difference and contributes no slope.
    """
    slope = np.zeros_like(dem)
    for axis in (0, 1):
        if dem.shape[axis] > 1:
            slope += np.gradient(dem, cell, axis=axis) ** 2
    return np.sqrt(slope)
