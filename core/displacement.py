"""Node elevations and vertical displacement (paper, 2.1.4 and 2.2).

For the U-Net, a node's elevation is the median of ``uni − correction`` over
the cells of its square with ``u < ulim`` and ``|correction| <= max_correction``.
For the "w/o filtering" baseline it is the median of all points in the square.
Either way a node is not determined when ``max_empty_fraction`` or more of its
square's ``uni`` cells are empty in either epoch. ``dz = z2 − z1``.

:func:`rethreshold` recomputes every node for a new ``ulim`` from the cached
per-cell predictions. Each epoch's cells are sorted once by corrected value;
for a threshold, the positions of the passing cells in those sorted rows
give the medians directly, so a slider move costs a few vectorised passes
over ``(nodes, 400)`` arrays and no network pass.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.config import PipelineConfig
from core.errors import ParameterError
from core.nodes import NodeGrid

#: Node status words, as written to the CSV.
STATUS_OK = "ok"
STATUS_SPARSE = "sparse"
STATUS_UNCERTAIN = "uncertain"
STATUS_OUTSIDE = "outside_data"


@dataclass(frozen=True)
class EpochCells:
    """Per-cell network results of one epoch for every node's square.

    Arrays are ``(n_nodes, cells)``; rows of nodes that were not inferred hold
    ``NaN``. Built by :meth:`build`, which also prepares the sorted views that
    make :func:`rethreshold` cheap.

    Attributes
    ----------
    uni : ndarray of float64
        Cleaned, inpainted ``uni`` elevation of each cell.
    correction : ndarray of float32
        Predicted correction (``uni`` minus ground), metres.
    log_variance : ndarray of float32
        Predicted ``ln σ²`` of the correction.
    value_sorted : ndarray of float64
        ``uni − correction`` sorted ascending per row; cells that can never
        pass (non-finite, ``|correction| > max_correction``) are ``+inf``.
    u_of_value : ndarray of float32
        ``u`` of the cells in ``value_sorted`` order (``+inf`` where they can
        never pass).
    u_sorted : ndarray of float32
        ``u`` sorted ascending per row, ``+inf`` for cells that can never pass.
    """

    uni: np.ndarray
    correction: np.ndarray
    log_variance: np.ndarray
    value_sorted: np.ndarray
    u_of_value: np.ndarray
    u_sorted: np.ndarray

    @classmethod
    def build(cls, uni: np.ndarray, correction: np.ndarray, log_variance: np.ndarray,
              max_correction: float) -> EpochCells:
        """Assemble from ``(n, cells)`` arrays and sort once for re-thresholding."""
        uni = np.asarray(uni, dtype=np.float64)
        correction = np.asarray(correction, dtype=np.float32)
        log_variance = np.asarray(log_variance, dtype=np.float32)
        if not uni.shape == correction.shape == log_variance.shape:
            raise ParameterError(
                f"cell arrays differ in shape: uni {uni.shape}, correction {correction.shape}, "
                f"log_variance {log_variance.shape}")
        u = uncertainty(log_variance)
        value = uni - correction
        usable = np.isfinite(value) & np.isfinite(u) & (np.abs(correction) <= max_correction)
        value = np.where(usable, value, np.inf)
        u = np.where(usable, u, np.float32(np.inf))
        order = np.argsort(value, axis=1, kind="stable")
        return cls(uni, correction, log_variance,
                   np.take_along_axis(value, order, axis=1),
                   np.take_along_axis(u, order, axis=1),
                   np.sort(u, axis=1))


def uncertainty(log_variance: np.ndarray) -> np.ndarray:
    """Equation 8: ``u = sqrt(exp(y2))``, the correction's standard uncertainty."""
    return np.sqrt(np.exp(np.asarray(log_variance, dtype=np.float32)))


def _masked_sorted_median(sorted_values: np.ndarray, passing: np.ndarray
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Median of the passing entries of each row of an ascending-sorted array.

    Returns the medians (``NaN`` where nothing passes) and the passing counts.
    Equals ``np.median`` of each row's passing subset. The flat positions of
    the passing entries come out in row order, so each row's middle entries
    are found by offsetting into that list (no per-row scan or sort).
    """
    at = np.flatnonzero(passing)
    k = np.count_nonzero(passing, axis=1)
    before = np.cumsum(k) - k
    has = k > 0
    lo = at[(before + (k - 1) // 2)[has]]
    hi = at[(before + k // 2)[has]]
    flat = sorted_values.ravel()
    median = np.full(k.shape, np.nan)
    median[has] = 0.5 * (flat[lo] + flat[hi])
    return median, k


def median_of_passing(cells: EpochCells, ulim: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Corrected node elevation, node uncertainty and used-cell count for ``ulim``.

    The node uncertainty is the median ``u`` of the cells used: a description
    of how sure the network was there, not a propagated standard error (the
    cells' errors are spatially correlated).
    """
    z, used = _masked_sorted_median(cells.value_sorted, cells.u_of_value < ulim)
    rows = np.arange(cells.u_sorted.shape[0])
    lo = np.maximum((used - 1) // 2, 0)
    hi = np.maximum(used // 2, 0)
    u = 0.5 * (cells.u_sorted[rows, lo].astype(np.float64)
               + cells.u_sorted[rows, hi].astype(np.float64))
    return z, np.where(used > 0, u, np.nan), used


@dataclass(frozen=True)
class Displacement:
    """Node results of one run.

    Attributes
    ----------
    nodes : NodeGrid
        The nodes, in output order.
    method : str
        ``"unet"`` or ``"none"``.
    ulim : float or None
        Threshold applied (``None`` for methods without one).
    z1, z2, dz : ndarray of float64
        Node elevations and ``z2 − z1`` (metres); ``NaN`` where undetermined.
    u1, u2 : ndarray of float64
        Node uncertainties (metres); ``NaN`` when not applicable.
    cells1, cells2 : ndarray of int
        Non-empty ``uni`` cells in each node's square.
    used1, used2 : ndarray of int
        Values that entered each median (cells for the U-Net, points for ``none``).
    status : ndarray of str
        ``ok``, ``sparse``, ``uncertain`` or ``outside_data``.
    config : PipelineConfig
        Parameters of the run (the empty-cell rule is reapplied on re-thresholding).
    predictions : tuple of EpochCells, or None
        The cached per-cell predictions that :func:`rethreshold` reuses.
    """

    nodes: NodeGrid
    method: str
    ulim: float | None
    z1: np.ndarray
    z2: np.ndarray
    dz: np.ndarray
    u1: np.ndarray
    u2: np.ndarray
    cells1: np.ndarray
    cells2: np.ndarray
    used1: np.ndarray
    used2: np.ndarray
    status: np.ndarray
    config: PipelineConfig
    predictions: tuple[EpochCells, EpochCells] | None = None

    @property
    def determined(self) -> np.ndarray:
        """Mask of nodes with a displacement."""
        return self.status == STATUS_OK

    def summary(self) -> dict:
        """Counts of nodes per status, for the run record and logs."""
        words, counts = np.unique(self.status, return_counts=True)
        return {"nodes": len(self.nodes), **{str(w): int(c) for w, c in zip(words, counts)}}


def node_status(cells1: np.ndarray, cells2: np.ndarray, used1: np.ndarray, used2: np.ndarray,
                config: PipelineConfig) -> np.ndarray:
    """Status word of each node from its observed and used cell counts."""
    cells_per_square = config.output_cells ** 2
    limit = config.max_empty_fraction * cells_per_square
    sparse = ((cells_per_square - cells1) >= limit) | ((cells_per_square - cells2) >= limit)
    status = np.full(cells1.shape, STATUS_OK, dtype="<U12")
    status[(used1 == 0) | (used2 == 0)] = STATUS_UNCERTAIN
    status[sparse] = STATUS_SPARSE
    status[(cells1 == 0) | (cells2 == 0)] = STATUS_OUTSIDE
    return status


def _finish(nodes: NodeGrid, method: str, ulim: float | None, z1, z2, u1, u2, cells1, cells2,
            used1, used2, config: PipelineConfig, predictions=None) -> Displacement:
    status = node_status(cells1, cells2, used1, used2, config)
    ok = status == STATUS_OK
    nan = np.float64(np.nan)
    z1, z2 = np.where(ok, z1, nan), np.where(ok, z2, nan)
    return Displacement(nodes, method, ulim, z1, z2, z2 - z1,
                        np.where(ok, u1, nan), np.where(ok, u2, nan),
                        cells1, cells2, used1, used2, status, config, predictions)


def check_ulim(ulim: float) -> float:
    """Validate an uncertainty limit (metres, strictly positive)."""
    if not (isinstance(ulim, (int, float)) and np.isfinite(ulim) and ulim > 0):
        raise ParameterError(f"ulim must be a positive number of metres, got {ulim!r}")
    return float(ulim)


def unet_displacement(nodes: NodeGrid, cells1: np.ndarray, cells2: np.ndarray,
                      predictions: tuple[EpochCells, EpochCells], config: PipelineConfig,
                      ulim: float | None = None) -> Displacement:
    """Node displacement from per-cell U-Net predictions (2.1.4).

    Parameters
    ----------
    nodes : NodeGrid
    cells1, cells2 : ndarray of int
        Non-empty ``uni`` cells of each node's square per epoch.
    predictions : (EpochCells, EpochCells)
    config : PipelineConfig
        Supplies the empty-cell rule and the default ``ulim``.
    ulim : float, optional
        Overrides ``config.ulim``.
    """
    ulim = check_ulim(config.ulim if ulim is None else ulim)
    e1, e2 = predictions
    z1, u1, used1 = median_of_passing(e1, ulim)
    z2, u2, used2 = median_of_passing(e2, ulim)
    return _finish(nodes, "unet", ulim, z1, z2, u1, u2, cells1, cells2, used1, used2,
                   config, predictions)


def rethreshold(result: Displacement, ulim: float) -> Displacement:
    """The same run re-thresholded at ``ulim``, without touching the network.

    For methods without an uncertainty (``none``) the result is returned as is.
    """
    ulim = check_ulim(ulim)
    if result.predictions is None:
        return result
    return unet_displacement(result.nodes, result.cells1, result.cells2, result.predictions,
                             result.config, ulim)


def grouped_median(group: np.ndarray, values: np.ndarray, n_groups: int
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Median of ``values`` per group id in ``[0, n_groups)``; ``NaN`` for empty groups.

    Returns the medians and the group sizes.
    """
    order = np.lexsort((values, group))
    g, v = group[order], values[order]
    size = np.bincount(g, minlength=n_groups)
    start = np.concatenate(([0], np.cumsum(size)[:-1]))
    has = size > 0
    lo = start + np.maximum(size - 1, 0) // 2
    hi = start + size // 2
    median = np.full(n_groups, np.nan)
    median[has] = 0.5 * (v[lo[has]] + v[hi[has]])
    return median, size


def baseline_displacement(nodes: NodeGrid, cells1: np.ndarray, cells2: np.ndarray,
                          points1: tuple[np.ndarray, np.ndarray],
                          points2: tuple[np.ndarray, np.ndarray],
                          config: PipelineConfig, method: str = "none") -> Displacement:
    """Median of the points in each square: "w/o filtering", or of a filter's ground (2.2).

    Parameters
    ----------
    points1, points2 : (node index, z) arrays
        The points of each epoch that fell in a node square (all of them for
        ``none``, the ground-classified ones for a filter), with their node.
    method : str
        The method the points come from, for the result.
    """
    n = len(nodes)
    z1, used1 = grouped_median(points1[0], points1[1], n)
    z2, used2 = grouped_median(points2[0], points2[1], n)
    nan = np.full(n, np.nan)
    return _finish(nodes, method, None, z1, z2, nan, nan, cells1, cells2, used1, used2, config)

