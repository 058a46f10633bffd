"""Outlier removal from the ``uni`` raster (paper, section 2.1.1, Figure 3).

A coarse surface ``hsparse`` (the lowest ``uni`` cell of each 1 m cell) is
cleaned of spikes and pits by a morphological opening of itself and of its
negation, as in SMRF; ``uni`` cells farther than ``slope_thresh`` from their
1 m cell's ``hsparse`` are then cleared, and ``uni`` is filled by harmonic
inpainting.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from core.config import PipelineConfig
from core.errors import EmptyDataError, ParameterError
from core.grid import GridSpec, Raster
from core.inpainting import inpaint
from core.progress import Progress


@dataclass(frozen=True)
class OutlierResult:
    """What :func:`remove_outliers` produces.

    Attributes
    ----------
    uni : Raster
        ``uni`` with outliers cleared and every empty or cleared cell filled
        by inpainting (float64, no ``NaN``).
    hsparse : Raster
        The final 1 m grid: block minima, gaps filled, outliers replaced.
    cleared : numpy.ndarray of bool
        ``uni`` cells that held a value and were cleared as outliers (step 6).
    sparse_outliers : int
        ``hsparse`` cells detected as outliers above or below the terrain
        (steps 3 and 4).
    """

    uni: Raster
    hsparse: Raster
    cleared: np.ndarray
    sparse_outliers: int


def disk(radius: float) -> np.ndarray:
    """Disk footprint: the cells whose centre lies within ``radius`` cells of the centre.

    Parameters
    ----------
    radius : float
        Radius in cells; non-integral radii are allowed.

    Returns
    -------
    numpy.ndarray of bool
        Square array of side ``2 * floor(radius) + 1``.
    """
    half = int(np.floor(radius))
    y, x = np.mgrid[-half:half + 1, -half:half + 1]
    return x * x + y * y <= radius * radius


def sparse_grid(grid: GridSpec, config: PipelineConfig) -> GridSpec:
    """The ``sparse_cell`` grid whose cells are the blocks of ``grid``'s cells.

    Parameters
    ----------
    grid : GridSpec
        Grid of a ``uni`` raster.
    config : PipelineConfig
        Supplies ``cell_size`` and ``sparse_cell``.

    Returns
    -------
    GridSpec
        Grid of side ``sparse_cell`` covering exactly the same area.

    Raises
    ------
    ParameterError
        If ``grid``'s resolution is not ``cell_size`` or its edges do not fall
        on multiples of ``sparse_cell``.
    """
    if abs(grid.res - config.cell_size) > 1e-9 * config.cell_size:
        raise ParameterError(
            f"uni raster resolution must be cell_size ({config.cell_size}), got {grid.res}")
    f = config.sparse_factor
    # Global lattice indices of the west, east, north and south outer edges.
    edges = (grid.col0, grid.col0 + grid.ncols, grid.row0 + 1, grid.row0 + 1 - grid.nrows)
    if any(e % f for e in edges):
        raise ParameterError(
            f"uni raster bounds {grid.bounds} must fall on multiples of sparse_cell "
            f"({config.sparse_cell}) so its cells group into whole {f} x {f} blocks")
    return GridSpec(config.sparse_cell, grid.col0 // f, (grid.row0 + 1) // f - 1,
                    grid.ncols // f, grid.nrows // f, grid.crs)


def remove_outliers(uni: Raster, config: PipelineConfig,
                    progress: Progress | None = None) -> OutlierResult:
    """Remove outliers above and below the terrain from ``uni`` (Figure 3).

    Parameters
    ----------
    uni : Raster
        Lowest point per ``cell_size`` cell, ``NaN`` where a cell is empty.
        Its edges must lie on multiples of ``sparse_cell``.
    config : PipelineConfig
        Supplies ``sparse_cell``, ``opening_radius`` and ``slope_thresh``.
    progress : Progress, optional
        Told between the steps; may cancel there.

    Returns
    -------
    OutlierResult
        The cleaned and filled ``uni``, the final ``hsparse``, the mask of
        cleared cells and the count of ``hsparse`` outliers.

    Raises
    ------
    ParameterError
        If ``uni``'s grid does not fit the ``sparse_cell`` blocks.
    EmptyDataError
        If ``uni`` holds no finite elevation.
    CancelledError
        If ``progress`` reports a cancel request.
    """
    progress = progress or Progress()
    coarse = sparse_grid(uni.grid, config)
    f = config.sparse_factor
    values = np.array(uni.values, dtype=np.float64)
    empty = ~np.isfinite(values)
    if empty.all():
        raise EmptyDataError(
            f"uni raster of {uni.grid.nrows} x {uni.grid.ncols} cells holds no elevation")
    values[empty] = np.nan
    # (rows, f, cols, f) view: axes 1 and 3 run over the cells of one block.
    blocks = values.reshape(coarse.nrows, f, coarse.ncols, f)

    # 1. Lowest cell per block; fmin skips NaN, so only all-empty blocks are NaN.
    hsparse = np.fmin.reduce(blocks, axis=(1, 3))
    progress.step(0.05, "outliers: sparse grid")
    # 2. At least one cell is finite, so every gap touches data and is filled.
    hsparse = inpaint(hsparse)
    progress.step(0.10, "outliers: sparse gaps filled")

    # 3-4. Opening removes peaks narrower than the disk; opening the negated
    # surface removes pits. An opening never exceeds its input, so the
    # absolute differences of the paper are these one-sided ones.
    footprint = disk(config.opening_radius / config.sparse_cell)
    above = hsparse - ndimage.grey_opening(hsparse, footprint=footprint, mode="nearest")
    below = -hsparse - ndimage.grey_opening(-hsparse, footprint=footprint, mode="nearest")
    outliers = (above > config.slope_thresh) | (below > config.slope_thresh)
    progress.step(0.15, "outliers: sparse outliers detected")
    # 5.
    hsparse = inpaint(hsparse, outliers)
    progress.step(0.20, "outliers: sparse outliers replaced")

    # 6. NaN compares false, so empty cells are never counted as cleared.
    cleared = (np.abs(blocks - hsparse[:, None, :, None]) > config.slope_thresh)
    cleared = cleared.reshape(values.shape)
    progress.step(0.30, "outliers: uni compared with sparse grid")
    # 7.
    filled = inpaint(values, empty | cleared)
    progress.step(1.0, "outliers: uni filled")
    return OutlierResult(Raster(filled, uni.grid), Raster(hsparse, coarse), cleared,
                         int(np.count_nonzero(outliers)))
