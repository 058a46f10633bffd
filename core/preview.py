"""A coarse terrain raster of one epoch, for showing where the data is.

Front ends need a quick picture of a cloud before any processing: this
module streams the cloud once, keeps the lowest point per coarse cell (the
same rule as ``uni``, so crops do not hide the ground pattern) and derives a
hillshade. The resolution is picked so the raster stays small whatever the
extent; nothing here is used by the displacement pipeline itself.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pyproj import CRS

from core import reading
from core.config import is_count
from core.errors import ParameterError
from core.grid import GridSpec, Raster
from core.gridding import grid_cloud
from core.progress import Progress

#: Candidate cell sides (m), finest first; the first one that fits is used.
_NICE_STEPS = (1.0, 2.0, 2.5, 5.0)
#: Finest preview cell (m): below it a preview would cost as much as ``uni``.
MIN_RESOLUTION = 0.25
#: Default longest raster side, in cells.
MAX_SIDE = 1024


@dataclass(frozen=True)
class TerrainPreview:
    """Coarse elevation and hillshade of one epoch.

    Attributes
    ----------
    elevation : Raster
        Lowest elevation per cell (m); ``NaN`` where no point fell.
    hillshade : ndarray of float32
        Relief shading in [0, 1] on the same grid; ``NaN`` where the elevation
        or a neighbour is missing.
    points : int
        Points that fell on the grid.
    """

    elevation: Raster
    hillshade: np.ndarray
    points: int

    @property
    def grid(self) -> GridSpec:
        """The preview raster's grid."""
        return self.elevation.grid


def preview_resolution(bounds: tuple[float, float, float, float],
                       max_side: int = MAX_SIDE) -> float:
    """The finest "nice" cell side (1, 2, 2.5 or 5 × 10^k m) keeping both sides ≤ ``max_side``.

    Parameters
    ----------
    bounds : tuple of float
        ``(xmin, ymin, xmax, ymax)``.
    max_side : int
        Largest number of cells along either axis.
    """
    if not (is_count(max_side) and max_side >= 16):
        raise ParameterError(f"max_side must be an integer of at least 16, got {max_side!r}")
    extent = max(bounds[2] - bounds[0], bounds[3] - bounds[1], 0.0)
    # One extra cell: the lattice grid may start up to a cell west/south of the box.
    need = max(extent / (max_side - 1), MIN_RESOLUTION)
    decade = 10.0 ** math.floor(math.log10(need))
    # decade <= need < 10 * decade, so the last candidate always fits.
    step = next(f * decade for f in (*_NICE_STEPS, 10.0) if f * decade >= need * (1 - 1e-9))
    return float(f"{step:.12g}")


def hillshade(z: np.ndarray, res: float, azimuth: float = 315.0,
              altitude: float = 45.0) -> np.ndarray:
    """Lambertian relief shading of a north-up elevation array.

    Parameters
    ----------
    z : ndarray
        Elevations, array row 0 northernmost; ``NaN`` for missing cells.
    res : float
        Cell side (m), in the same unit as ``z``.
    azimuth, altitude : float
        Direction of the light (degrees clockwise from north; degrees above
        the horizon). The cartographic default lights from the north-west.

    Returns
    -------
    ndarray of float32
        Values in [0, 1]; ``NaN`` on missing cells and where the gradient needs one.
    """
    z = np.asarray(z, dtype=np.float64)
    if z.ndim != 2 or min(z.shape) < 2:
        return np.full(z.shape, np.nan, dtype=np.float32)
    # Rows run south, so d/dy (north) is minus the row derivative.
    dz_drow, dz_dx = np.gradient(z, res)
    dz_dy = -dz_drow
    az = math.radians(azimuth)
    alt = math.radians(altitude)
    # Unit vector towards the light: east component sin(az), north component cos(az).
    lx, ly, lz = math.sin(az) * math.cos(alt), math.cos(az) * math.cos(alt), math.sin(alt)
    shade = (lz - lx * dz_dx - ly * dz_dy) / np.sqrt(1.0 + dz_dx ** 2 + dz_dy ** 2)
    # Central differences skip the cell itself, so an empty cell would get a shade.
    shade[~np.isfinite(z)] = np.nan
    return np.clip(shade, 0.0, 1.0).astype(np.float32)


def terrain_preview(info: reading.CloudInfo, target_crs: CRS | None = None,
                    max_side: int = MAX_SIDE, chunk_points: int = 1_000_000,
                    progress: Progress | None = None) -> TerrainPreview:
    """Grid one epoch coarsely to its lowest point per cell and shade it.

    Parameters
    ----------
    info : reading.CloudInfo
        The cloud, from :func:`core.reading.inspect_cloud`.
    target_crs : pyproj.CRS, optional
        CRS of the raster (the epochs' working CRS); the file's own when omitted.
    max_side : int
        Largest raster side in cells.
    chunk_points : int
        Points decoded per chunk.
    progress : Progress, optional
        Stepped once per chunk; its cancel check stops the reading.

    Returns
    -------
    TerrainPreview

    Raises
    ------
    EmptyDataError, PointCloudFormatError, CRSError
        As :func:`core.reading.read_points`.
    """
    progress = progress or Progress()
    box = reading.extent_in(info, target_crs)
    res = preview_resolution(box, max_side)
    crs = target_crs if target_crs is not None else info.horizontal_crs
    grid = GridSpec.covering(*box, res, crs)
    uni = grid_cloud(info, grid, target_crs=target_crs, chunk_points=chunk_points,
                     progress=progress)
    progress.step(1.0, "shading the terrain preview")
    return TerrainPreview(uni.z, hillshade(uni.z.values, res), uni.points)
