"""Gaussian detrending of ``uni`` into the network input (paper, section 2.1.1).

``hgauss`` is ``uni`` blurred by a 41 x 41 cell Gaussian of standard deviation
10 cells; ``hdgauss = uni - hgauss`` is what the network sees. Borders are
replicated, as MATLAB's ``imgaussfilt`` does by default.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from core.config import PipelineConfig
from core.errors import ParameterError


def gaussian_kernel(config: PipelineConfig) -> np.ndarray:
    """The 2-D kernel that :func:`hgauss` applies.

    Parameters
    ----------
    config : PipelineConfig
        Supplies ``gauss_size_cells`` (side) and ``gauss_sigma_cells``.

    Returns
    -------
    numpy.ndarray
        ``(gauss_size_cells, gauss_size_cells)`` float64 weights summing to 1:
        the outer product of the normalised 1-D Gaussian, as
        :func:`scipy.ndimage.gaussian_filter` builds it, since the filter is
        applied one axis at a time.
    """
    radius = config.gauss_size_cells // 2
    x = np.arange(-radius, radius + 1, dtype=np.float64)
    k = np.exp(-0.5 * (x / config.gauss_sigma_cells) ** 2)
    k /= k.sum()
    return np.outer(k, k)


def _checked(uni: np.ndarray) -> np.ndarray:
    """``uni`` as float64, after checking it is a NaN-free 2-D raster."""
    uni = np.asarray(uni, dtype=np.float64)
    if uni.ndim != 2:
        raise ParameterError(f"uni must be a 2-D raster, got {uni.ndim} dimension(s)")
    bad = int(np.count_nonzero(~np.isfinite(uni)))
    if bad:
        raise ParameterError(
            f"uni must hold no NaN or infinite cell before smoothing (inpaint it first), "
            f"got {bad} such cell(s)")
    return uni


def _blur(uni: np.ndarray, config: PipelineConfig) -> np.ndarray:
    """:func:`hgauss` of an already checked ``uni``."""
    # radius fixes the kernel's half-width exactly at gauss_size_cells // 2,
    # where truncate would get it through int(truncate * sigma + 0.5).
    return ndimage.gaussian_filter(uni, sigma=config.gauss_sigma_cells,
                                   radius=config.gauss_size_cells // 2, mode="nearest")


def hgauss(uni: np.ndarray, config: PipelineConfig) -> np.ndarray:
    """Blur ``uni`` with the paper's Gaussian, replicating the border.

    Parameters
    ----------
    uni : numpy.ndarray
        2-D raster without ``NaN`` (inpainted).
    config : PipelineConfig
        Supplies ``gauss_size_cells`` and ``gauss_sigma_cells``.

    Returns
    -------
    numpy.ndarray
        float64 raster of ``uni``'s shape: the correlation of the
        edge-replicated ``uni`` with :func:`gaussian_kernel`.

    Raises
    ------
    ParameterError
        If ``uni`` is not 2-D or holds a non-finite cell.
    """
    return _blur(_checked(uni), config)


def hdgauss(uni: np.ndarray, config: PipelineConfig) -> np.ndarray:
    """Detrended ``uni``, the network input: ``uni - hgauss(uni)``.

    Parameters
    ----------
    uni : numpy.ndarray
        2-D raster without ``NaN`` (inpainted).
    config : PipelineConfig
        Supplies the Gaussian's size and standard deviation.

    Returns
    -------
    numpy.ndarray
        float32 raster of ``uni``'s shape; the difference is taken in float64
        so elevations of hundreds of metres lose no precision before the cast.

    Raises
    ------
    ParameterError
        If ``uni`` is not 2-D or holds a non-finite cell.
    """
    uni = _checked(uni)
    return (uni - _blur(uni, config)).astype(np.float32)
