"""``uni``: the lowest point in each 5 cm cell (paper, 2.1.1).

Points arrive in chunks from the reader and are folded into the raster with
``np.minimum.at`` (the fastest vectorised scatter-min measured here), so no
epoch is ever held in memory as a whole.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from core.grid import GridSpec, Raster
from core.progress import Progress


@dataclass(frozen=True)
class Uni:
    """The uniformed cloud of one epoch.

    Attributes
    ----------
    z : Raster
        Lowest elevation per cell (metres); ``NaN`` where the cell is empty.
    count : ndarray of uint32
        Points per cell; zero marks the empty cells.
    points : int
        Points that fell on the grid.
    """

    z: Raster
    count: np.ndarray
    points: int

    @property
    def empty(self) -> np.ndarray:
        """Mask of the cells that received no point."""
        return self.count == 0


class UniAccumulator:
    """Folds point chunks into a lowest-point raster.

    Parameters
    ----------
    grid : GridSpec
        The raster; points outside it are ignored.
    """

    def __init__(self, grid: GridSpec) -> None:
        self.grid = grid
        self._zmin = np.full(grid.nrows * grid.ncols, np.inf)
        self._count = np.zeros(grid.nrows * grid.ncols, dtype=np.uint32)
        self._points = 0

    def cell_index(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Flat cell index of each point, ``-1`` for points off the grid."""
        row, col = self.grid.cell_of(x, y)
        inside = self.grid.contains_cells(row, col)
        return np.where(inside, row * self.grid.ncols + col, -1)

    def add(self, z: np.ndarray, flat: np.ndarray) -> None:
        """Fold points with flat cell indices ``flat`` (from :meth:`cell_index`)."""
        keep = flat >= 0
        flat, z = flat[keep], z[keep]
        np.minimum.at(self._zmin, flat, z)
        # A scalar of the array's dtype keeps ufunc.at on its fast path.
        np.add.at(self._count, flat, np.uint32(1))
        self._points += int(flat.size)

    def result(self) -> Uni:
        """The finished raster."""
        z = self._zmin.reshape(self.grid.shape).copy()
        z[np.isinf(z)] = np.nan
        return Uni(Raster(z, self.grid), self._count.reshape(self.grid.shape).copy(),
                   self._points)


def grid_lowest(chunks: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray]], grid: GridSpec,
                progress: Progress | None = None) -> Uni:
    """Grid point chunks ``(x, y, z)`` to the lowest point per cell.

    Parameters
    ----------
    chunks : iterable of (x, y, z) arrays
        Points in the grid's CRS, z in metres.
    grid : GridSpec
        Target raster.
    progress : Progress, optional
        Checked for cancellation after each chunk.

    Returns
    -------
    Uni
    """
    progress = progress or Progress()
    acc = UniAccumulator(grid)
    for x, y, z in chunks:
        acc.add(z, acc.cell_index(x, y))
        progress.check()
    return acc.result()
