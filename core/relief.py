"""Real terrain relief from the ground class of an ALS cloud, for synthetic scenes.

The training world (:mod:`core.synthetic`) can lay real relief under its
fields instead of procedural waves. A :class:`Relief` is built from one ALS
file:

1. the last returns of LAS class 2 (ground) are read, as
   :func:`core.targets.read_ground` reads them (same fields, same rule, Z in
   metres: feet are converted by :mod:`core.reading`);
2. the best-fit plane is removed, so only the relief remains (the scene
   brings its own tilt);
3. the detrended points, thinned to one mean point per cell of twice the
   raster's spacing, are interpolated linearly on their (scipy) Delaunay
   triangulation onto a regular raster (0.5 m by default), nodes outside the
   convex hull take the nearest point's value, and a light Gaussian removes
   the facets' kinks; the raster's own best-fit plane (a few micrometres per
   metre after step 2) is removed again, so the raster is relief alone.

The raster evaluated bilinearly (:meth:`Relief.__call__`) is the relief by
definition: scenes built on it keep an exact ground. Rasters are cached per
file, since many scenes reuse one.

Refused, each with a one-line error: files without a CRS or whose CRS is not
in metres (:class:`~core.errors.CRSError`), files with fewer than
:data:`MIN_POINTS` ground points, an extent below :data:`MIN_EXTENT` a side,
or ground that is flat at Z = 0 (height-normalised clouds, whose "ground" is
the zero of a canopy-height model) (:class:`~core.errors.EmptyDataError`).

The points are read through :mod:`core.reading` directly rather than through
:func:`core.targets.read_ground`: :mod:`core.targets` imports
:mod:`core.training`, which imports :mod:`core.synthetic`, which needs this
module, and the project keeps its imports free of circles. A test checks
that both readers keep the same points.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import ndimage
from matplotlib import tri as mtri
from scipy.interpolate import RegularGridInterpolator
from scipy.spatial import Delaunay, QhullError, cKDTree

from core import reading
from core.errors import CRSError, EmptyDataError, ParameterError, SubsidenceError

log = logging.getLogger(__name__)

#: Ground class read (LAS class 2).
GROUND_CLASS = 2
#: Fewest ground points a relief is built from.
MIN_POINTS = 200
#: Shortest side of the ground points' extent (m): a scene's data is about 50 m.
MIN_EXTENT = 40.0
#: Ground whose 1st percentile lies within this of Z = 0 and whose 99th
#: percentile stays below :data:`_NORMALISED_TOP` is height-normalised (m).
_NORMALISED_ZERO = 0.05
_NORMALISED_TOP = 1.0
#: Ground flatter than this between its 1st and 99th percentiles has no relief (m).
MIN_RANGE = 0.05


@dataclass(frozen=True, eq=False)
class Relief:
    """A detrended ground raster and its bilinear surface.

    Coordinates ``(u, v)`` are metres east and north of the raster's first
    node, which lies at ``origin`` in the file's CRS.

    Attributes
    ----------
    source : str
        The ALS file.
    res : float
        Node spacing (m).
    values : ndarray of float64, shape (nv, nu)
        Relief at the nodes (m), row ``j`` at ``v = j · res`` (south first);
        read-only.
    origin : (float, float)
        File coordinates of node ``(0, 0)``.
    plane : (float, float, float)
        The removed plane ``z = a + b (x − x0) + c (y − y0)`` with
        ``(x0, y0) = origin`` (m, m/m, m/m).
    points : int
        Ground points the raster was built from.
    inside_hull : float
        Share of the nodes inside the points' convex hull (the rest are the
        nearest point's relief).
    """

    source: str
    res: float
    values: np.ndarray
    origin: tuple[float, float]
    plane: tuple[float, float, float]
    points: int
    inside_hull: float
    _surface: RegularGridInterpolator = field(repr=False)

    @property
    def width(self) -> float:
        """Extent east-west of the nodes (m)."""
        return (self.values.shape[1] - 1) * self.res

    @property
    def height(self) -> float:
        """Extent north-south of the nodes (m)."""
        return (self.values.shape[0] - 1) * self.res

    @property
    def std(self) -> float:
        """Standard deviation of the relief over the nodes (m)."""
        return float(self.values.std())

    def __call__(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Relief at ``(u, v)`` (m from the first node), bilinear between nodes.

        Points outside ``[0, width] × [0, height]`` are folded back by
        :meth:`fold` first, so the surface is defined and continuous everywhere.
        """
        u, v = np.broadcast_arrays(np.asarray(u, dtype=np.float64),
                                   np.asarray(v, dtype=np.float64))
        fu, fv = self.fold(u, v)
        return self._surface(np.column_stack([fv.ravel(), fu.ravel()])).reshape(u.shape)

    def fold(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(u, v)`` mirrored into the raster: the relief tiled by reflections."""
        return _mirror(np.asarray(u, dtype=np.float64), self.width), \
            _mirror(np.asarray(v, dtype=np.float64), self.height)


def _mirror(t: np.ndarray, length: float) -> np.ndarray:
    """``t`` folded into ``[0, length]`` by reflection at both ends (period 2 length)."""
    m = np.mod(t, 2 * length)
    return length - np.abs(m - length)


def ground_points(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The last returns of class 2 of an ALS cloud, in its CRS, Z in metres.

    Kept by the rule :func:`core.targets.read_ground` keeps them by
    (:func:`core.reading.last_returns`).

    Raises
    ------
    MissingFileError, InputFileError, PointCloudFormatError
        The file cannot be read.
    CRSError
        The file has no CRS, or its CRS is not projected in metres.
    EmptyDataError
        The file has no ground point.
    """
    info = reading.inspect_cloud(path)
    if info.crs_problem is not None:
        raise CRSError(info.crs_problem)
    if info.horizontal_crs is None:
        raise CRSError(f"{info.path}: the cloud states no CRS, so its X/Y may not be metres; "
                       "relief needs a projected CRS in metres")
    units = {a.unit_name.lower() for a in info.horizontal_crs.axis_info[:2]}
    if not units <= {"metre", "meter"}:
        raise CRSError(f"{info.path}: X/Y are in {', '.join(sorted(units))}; "
                       "relief needs a projected CRS in metres")
    parts = []
    for x, y, z, f in reading.read_fields(info, reading.RETURN_FIELDS):
        keep = reading.last_returns(f, (GROUND_CLASS,))
        parts.append((x[keep], y[keep], z[keep]))
    x, y, z = (np.concatenate([p[i] for p in parts]) if parts else np.zeros(0) for i in range(3))
    if not len(x):
        raise EmptyDataError(f"{info.path}: no last return of class {GROUND_CLASS} (ground)")
    return x, y, z


def _plane(u: np.ndarray, v: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Least-squares ``(a, b, c)`` of ``z = a + b u + c v``.

    Solved from the normal equations of the centred coordinates with plain
    reductions: a BLAS least-squares call over many rows can stall for minutes
    when OpenBLAS's threads compete with other processes for the cores.
    """
    mu, mv, mz = u.mean(), v.mean(), z.mean()
    du, dv, dz = u - mu, v - mv, z - mz
    suu, svv, suv = np.sum(du * du), np.sum(dv * dv), np.sum(du * dv)
    suz, svz = np.sum(du * dz), np.sum(dv * dz)
    det = suu * svv - suv * suv
    b = (suz * svv - svz * suv) / det
    c = (svz * suu - suz * suv) / det
    return np.array([mz - b * mu - c * mv, b, c])


def plane_fit(values: np.ndarray, res: float = 1.0) -> tuple[float, float, float]:
    """Best-fit plane ``(a, b, c)`` of a raster, ``z = a + b u + c v`` (u, v in m)."""
    vv, uu = np.mgrid[0:values.shape[0], 0:values.shape[1]] * float(res)
    return tuple(float(c) for c in _plane(uu.ravel(), vv.ravel(), np.ravel(values)))


def _thinned(u: np.ndarray, v: np.ndarray, z: np.ndarray, cell: float
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The mean point of every ``cell`` square holding points (no duplicates remain)."""
    col, row = (u / cell).astype(np.int64), (v / cell).astype(np.int64)
    key = row * (int(col.max()) + 1) + col
    _, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    return tuple(np.bincount(inverse, weights=a) / counts for a in (u, v, z))


def load_relief(path: str | Path, res: float = 0.5, smooth: float = 0.5) -> Relief:
    """The relief of an ALS file's ground, built once per file and settings.

    Parameters
    ----------
    path : str or pathlib.Path
        A LAS/LAZ cloud with classified ground (class 2) and a projected CRS
        in metres.
    res : float
        Node spacing of the raster (m).
    smooth : float
        Standard deviation of the Gaussian applied to the raster (m); 0 keeps
        the TIN's facets.

    Returns
    -------
    Relief
        Shared between calls (cached on the resolved path, the file's size and
        modification time, and the settings); do not modify.

    Raises
    ------
    ParameterError
        ``res`` or ``smooth`` is out of range.
    CRSError
        No CRS, or one not in metres.
    EmptyDataError
        Too few ground points, too small an extent, or ground flat at Z = 0.
    """
    if isinstance(res, bool) or not (isinstance(res, (int, float)) and 0.05 <= res <= 5):
        raise ParameterError(f"relief res must be 0.05 to 5 m, got {res!r}")
    if isinstance(smooth, bool) or not (isinstance(smooth, (int, float)) and 0 <= smooth <= 10):
        raise ParameterError(f"relief smooth must be 0 to 10 m, got {smooth!r}")
    p = Path(path)
    try:
        stat = p.resolve().stat()
        key = (str(p.resolve()), stat.st_size, stat.st_mtime_ns)
    except OSError:
        key = (str(p), -1, -1)          # inspect_cloud raises the file's own error
    return _build(key, float(res), float(smooth))


@functools.lru_cache(maxsize=16)
def _build(key: tuple[str, int, int], res: float, smooth: float) -> Relief:
    """The relief of ``key``'s file (see :func:`load_relief`)."""
    path = key[0]
    x, y, z = ground_points(path)
    lo, hi = np.percentile(z, [1, 99])
    if abs(lo) <= _NORMALISED_ZERO and hi < _NORMALISED_TOP:
        raise EmptyDataError(
            f"{path}: ground Z lies at 0 (1st-99th percentile {lo:.2f} to {hi:.2f} m): a "
            "height-normalised cloud holds no terrain relief")
    if hi - lo < MIN_RANGE:
        raise EmptyDataError(f"{path}: ground is flat (1st-99th percentile range "
                             f"{hi - lo:.3f} m), no relief to use")
    # One mean point per cell of twice the raster's spacing: enough for the
    # raster, fewer triangles, averaged noise, and no duplicate positions.
    x0, y0 = float(x.min()), float(y.min())
    u, v, z = _thinned(x - x0, y - y0, z, 2 * res)
    if len(u) < MIN_POINTS:
        raise EmptyDataError(f"{path}: {len(u)} ground points ({2 * res:g} m apart at most), "
                             f"at least {MIN_POINTS} needed for a relief")
    width, height = float(u.max() - u.min()), float(v.max() - v.min())
    if min(width, height) < MIN_EXTENT:
        raise EmptyDataError(f"{path}: ground extent {width:.1f} x {height:.1f} m, at least "
                             f"{MIN_EXTENT:g} m a side needed for a relief")
    x0, y0 = x0 + float(u.min()), y0 + float(v.min())
    u, v = u - u.min(), v - v.min()
    coef = _plane(u, v, z)
    rel = z - (coef[0] + coef[1] * u + coef[2] * v)
    nu, nv = int(np.floor(width / res)) + 1, int(np.floor(height / res)) + 1
    gv, gu = np.mgrid[0:nv, 0:nu] * res
    try:
        simplices = Delaunay(np.column_stack([u, v])).simplices
    except QhullError as exc:
        raise EmptyDataError(f"{path}: ground points cannot be triangulated "
                             f"({str(exc).strip().splitlines()[0]})") from None
    # Linear on the TIN; matplotlib's point location, as scipy's first lookup
    # computes its barycentric transforms through LAPACK, which stalls in the
    # same way as above.
    tin = mtri.LinearTriInterpolator(mtri.Triangulation(u, v, triangles=simplices), rel)
    found = tin(gu, gv)
    outside = np.ma.getmaskarray(found)
    values = np.ma.getdata(found).astype(np.float64, copy=True)
    if outside.any():
        _, nearest = cKDTree(np.column_stack([u, v])).query(
            np.column_stack([gu[outside], gv[outside]]))
        values[outside] = rel[nearest]
    if smooth > 0:
        values = ndimage.gaussian_filter(values, sigma=smooth / res, mode="nearest")
    # What the smoothing and the hull fill leave of a plane goes too.
    a, b, c = plane_fit(values, res)
    values = values - (a + b * gu + c * gv)
    values.flags.writeable = False
    surface = RegularGridInterpolator((np.arange(nv) * res, np.arange(nu) * res), values,
                                      method="linear", bounds_error=False, fill_value=None)
    relief = Relief(source=path, res=res, values=values, origin=(x0, y0),
                    plane=(float(coef[0] + a), float(coef[1] + b), float(coef[2] + c)),
                    points=int(len(u)), inside_hull=float(1 - outside.mean()),
                    _surface=surface)
    log.info("%s: relief of %d ground points, %.0f x %.0f m at %g m, std %.2f m, "
             "%.0f %% inside the hull", path, relief.points, relief.width, relief.height, res,
             relief.std, 100 * relief.inside_hull)
    return relief


def usable(paths: Iterable[str | Path]) -> tuple[list[str], list[tuple[str, str]]]:
    """Split ALS files into those a relief can be built from and the refused.

    Returns
    -------
    kept : list of str
        The usable files, as absolute paths, in the given order.
    refused : list of (str, str)
        Each refused file with the one-line reason.
    """
    kept, refused = [], []
    for p in paths:
        try:
            load_relief(p)
        except SubsidenceError as exc:
            text = str(exc).strip().splitlines()
            refused.append((str(p), text[0] if text else type(exc).__name__))
        else:
            kept.append(str(Path(p).resolve()))
    return kept, refused
