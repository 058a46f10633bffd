"""Gaussian detrending of ``uni`` into the network input (paper, section 2.1.1).

:func:`network_input` is the one place where the network's input is made from
a raw ``uni``, for inference and for every kind of training image alike:
outlier removal (Figure 3) and then ``hdgauss``.

``hgauss`` is ``uni`` blurred by a 41 x 41 cell Gaussian of standard deviation
10 cells; ``hdgauss = uni - hgauss`` is what the network sees. Borders are
replicated, as MATLAB's ``imgaussfilt`` does by default.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from core.config import PipelineConfig
from core.errors import ParameterError
from core.grid import Raster
from core.outliers import remove_outliers
from core.progress import Progress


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


@dataclass(frozen=True)
class NetworkInput:
    """What the network sees of one epoch's window, and the raster it corrects.

    Attributes
    ----------
    clean : Raster
        ``uni`` with its outliers removed and every cell filled (inpainted).
    hdgauss : numpy.ndarray
        float32 :func:`hdgauss` of ``clean``: the network input.
    seconds : dict
        Wall-clock seconds of the ``outliers`` and ``smoothing`` stages.
    """

    clean: Raster
    hdgauss: np.ndarray
    seconds: dict = field(default_factory=dict)


def network_input(uni: Raster, config: PipelineConfig, progress: Progress | None = None,
                  label: str = "") -> NetworkInput:
    """Outlier removal (Figure 3) and then ``hdgauss`` of a raw ``uni`` window.

    Parameters
    ----------
    uni : Raster
        Lowest point per cell, ``NaN`` where empty, edges on ``sparse_cell``
        multiples (as :func:`core.outliers.remove_outliers` needs).
    config : PipelineConfig
    progress : Progress, optional
        The outlier removal takes its first three quarters, the smoothing the rest.
    label : str
        Names the epoch in the progress text.

    Returns
    -------
    NetworkInput
    """
    progress = progress or Progress()
    t0 = time.perf_counter()
    clean = remove_outliers(uni, config, progress.sub(0.0, 0.75)).uni
    t1 = time.perf_counter()
    progress.sub(0.75, 1.0).step(0.0, f"Gaussian smoothing, {label}" if label
                                 else "Gaussian smoothing")
    x = hdgauss(clean.values, config)
    return NetworkInput(clean, x, {"outliers": t1 - t0, "smoothing": time.perf_counter() - t1})
