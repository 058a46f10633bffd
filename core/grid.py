"""Georeferenced raster types shared by the pipeline steps.

Cells live on a global lattice of side ``res`` anchored at the CRS origin:
global column ``i`` covers ``x`` in ``[i*res, (i+1)*res)`` and global row
``j`` covers ``y`` in ``[j*res, (j+1)*res)``. Two rasters with the same
``res`` therefore share cells exactly. Arrays are north-up: array row 0 is
the northernmost row, as GeoTIFF expects.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from affine import Affine
from pyproj import CRS

from core.errors import InputFileError, MissingFileError, ParameterError

#: Fraction of a cell by which lattice indices are nudged up before flooring, so a
#: coordinate printed as an exact multiple of ``res`` (e.g. 0.15 for 5 cm cells)
#: lands in the cell it starts even after binary rounding of ``x / res``.
_SNAP = 1e-6


def lattice_index(v: np.ndarray | float, res: float) -> np.ndarray:
    """Global lattice index of coordinates ``v`` for cells of side ``res``."""
    return np.floor(np.asarray(v, dtype=np.float64) / res + _SNAP).astype(np.int64)


@dataclass(frozen=True)
class GridSpec:
    """A north-up raster on the global lattice.

    Attributes
    ----------
    res : float
        Cell side in CRS units (metres).
    col0 : int
        Global column index of the westernmost column.
    row0 : int
        Global row index of the northernmost row.
    ncols, nrows : int
        Raster size.
    crs : pyproj.CRS or None
        Horizontal CRS; ``None`` when the inputs carried none.
    """

    res: float
    col0: int
    row0: int
    ncols: int
    nrows: int
    crs: CRS | None = None

    def __post_init__(self) -> None:
        if not self.res > 0:
            raise ParameterError(f"grid resolution must be positive, got {self.res!r}")
        if self.ncols <= 0 or self.nrows <= 0:
            raise ParameterError(
                f"grid must have at least one cell, got {self.nrows} x {self.ncols}")

    @classmethod
    def covering(cls, xmin: float, ymin: float, xmax: float, ymax: float, res: float,
                 crs: CRS | None = None, align: float | None = None) -> GridSpec:
        """Smallest lattice grid covering a box, optionally snapped outward to ``align``.

        ``align`` must be a whole multiple of ``res``; the grid's edges then fall
        on multiples of ``align`` (used so 1 m blocks of 5 cm cells line up).
        """
        step = res if align is None else align
        k = round(step / res)
        x0 = int(np.floor(xmin / step + _SNAP)) * k
        y0 = int(np.floor(ymin / step + _SNAP)) * k
        x1 = (int(np.floor(xmax / step + _SNAP)) + 1) * k
        y1 = (int(np.floor(ymax / step + _SNAP)) + 1) * k
        return cls(res, x0, y1 - 1, x1 - x0, y1 - y0, crs)

    @property
    def shape(self) -> tuple[int, int]:
        """``(nrows, ncols)``."""
        return (self.nrows, self.ncols)

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """``(xmin, ymin, xmax, ymax)`` of the outer cell edges."""
        return (self.col0 * self.res, (self.row0 - self.nrows + 1) * self.res,
                (self.col0 + self.ncols) * self.res, (self.row0 + 1) * self.res)

    @property
    def transform(self) -> Affine:
        """Affine map from ``(col, row)`` array indices to CRS coordinates."""
        return Affine(self.res, 0.0, self.col0 * self.res,
                      0.0, -self.res, (self.row0 + 1) * self.res)

    def cell_of(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Array ``(row, col)`` of the cells holding points; may fall outside the grid."""
        col = lattice_index(x, self.res) - self.col0
        row = self.row0 - lattice_index(y, self.res)
        return row, col

    def contains_cells(self, row: np.ndarray, col: np.ndarray) -> np.ndarray:
        """Boolean mask of ``(row, col)`` pairs inside the grid."""
        return (row >= 0) & (row < self.nrows) & (col >= 0) & (col < self.ncols)


@dataclass(frozen=True)
class Raster:
    """A 2-D array of values with its grid; ``NaN`` marks missing cells."""

    values: np.ndarray
    grid: GridSpec

    def __post_init__(self) -> None:
        if self.values.shape != self.grid.shape:
            raise ParameterError(
                f"raster values have shape {self.values.shape}, grid expects {self.grid.shape}")


def open_raster_file(path: Path, what: str):
    """Open a raster file with rasterio; a missing or unreadable file is a one-line error.

    ``what`` names the file in the message ("reference raster"). Returns the
    open dataset, which the caller closes.
    """
    import rasterio
    from rasterio.errors import RasterioError

    if not path.exists():
        raise MissingFileError(f"{path}: {what} does not exist")
    try:
        return rasterio.open(path)
    except RasterioError as exc:
        message = " ".join(str(exc).split())
        raise InputFileError(f"{path}: cannot read {what} ({message})") from None
