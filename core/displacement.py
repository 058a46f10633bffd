"""Node elevations and vertical displacement (paper, 2.1.4 and 2.2).

For the U-Net, a node's elevation is the median of ``uni − correction`` over
the cells of its square with ``u < ulim`` and ``|correction| <= max_correction``.
For the "w/o filtering" baseline it is the median of all points in the square.
Either way a node is not determined when ``max_empty_fraction`` or more of its
square's ``uni`` cells are empty in either epoch. ``dz = z2 − z1``.

:func:`rethreshold` recomputes every node for a new ``ulim`` from the cached
per-cell predictions, without a network pass. The cells that pass a ``ulim``
are always the first ``k`` of a node's cells sorted by ``u``, so
:meth:`EpochCells.build` works out once, for every ``k``, where the median of
those ``k`` cells lies among the node's cells sorted by corrected value. A
threshold then costs one binary search per node for ``k`` and one lookup.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.config import PipelineConfig, is_number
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
        Predicted ``ln σ²`` of the correction: the aleatoric part, what the
        network expects its error to be.
    epistemic : ndarray of float32
        Variance of the correction across the test-time passes (m²): the
        network's own disagreement with itself, zero for a single pass.
    u_scale : float
        Calibration factor of the checkpoint: ``u = u_scale · sqrt(σ² + epistemic)``.
    value_sorted : ndarray of float64
        ``uni − correction`` sorted ascending per row; cells that can never
        pass (non-finite, ``|correction| > max_correction``) are ``+inf``.
    u_of_value : ndarray of float32
        ``u`` of the cells in ``value_sorted`` order (``+inf`` where they can
        never pass).
    u_sorted : ndarray of float32
        ``u`` sorted ascending per row, ``+inf`` for cells that can never pass.
    prefix_median : ndarray of float64, optional
        ``(n, cells + 1)``: the median corrected value of the first ``k``
        cells in ``u`` order (``NaN`` for ``k = 0``), the cells that pass any
        ``ulim`` between the ``k``-th and the next ``u``. ``None`` when built
        for a single threshold (dense mode's blocks), which then takes the
        masked path (:func:`_masked_sorted_median`), with the same result.
    """

    uni: np.ndarray
    correction: np.ndarray
    log_variance: np.ndarray
    epistemic: np.ndarray
    u_scale: float
    value_sorted: np.ndarray
    u_of_value: np.ndarray
    u_sorted: np.ndarray
    prefix_median: np.ndarray | None = None

    @classmethod
    def build(cls, uni: np.ndarray, correction: np.ndarray, log_variance: np.ndarray,
              max_correction: float, epistemic: np.ndarray | None = None,
              u_scale: float = 1.0, prefix: bool = True) -> EpochCells:
        """Assemble from ``(n, cells)`` arrays and sort once for re-thresholding.

        ``epistemic`` (default zero) and ``u_scale`` (default 1) give the
        combined uncertainty :func:`combined_uncertainty`. ``prefix`` builds
        the prefix medians that make every later threshold cheap; a caller
        that thresholds once leaves it off.
        """
        uni = np.asarray(uni, dtype=np.float64)
        correction = np.asarray(correction, dtype=np.float32)
        log_variance = np.asarray(log_variance, dtype=np.float32)
        epistemic = (np.zeros(correction.shape, dtype=np.float32) if epistemic is None
                     else np.asarray(epistemic, dtype=np.float32))
        if not uni.shape == correction.shape == log_variance.shape == epistemic.shape:
            raise ParameterError(
                f"cell arrays differ in shape: uni {uni.shape}, correction {correction.shape}, "
                f"log_variance {log_variance.shape}, epistemic {epistemic.shape}")
        if not (np.isfinite(u_scale) and u_scale > 0):
            raise ParameterError(f"u_scale must be a positive number, got {u_scale!r}")
        u = combined_uncertainty(log_variance, epistemic, u_scale)
        value = uni - correction
        usable = np.isfinite(value) & np.isfinite(u) & (np.abs(correction) <= max_correction)
        value = np.where(usable, value, np.inf)
        u = np.where(usable, u, np.float32(np.inf))
        order = np.argsort(value, axis=1, kind="stable")
        u_sorted = np.sort(u, axis=1)
        value_sorted = np.take_along_axis(value, order, axis=1)
        medians = None
        if prefix:
            lo, hi = _prefix_medians(order, u)
            medians = 0.5 * (np.take_along_axis(value_sorted, lo, axis=1)
                             + np.take_along_axis(value_sorted, hi, axis=1))
            medians[:, 0] = np.nan
        return cls(uni, correction, log_variance, epistemic, float(u_scale), value_sorted,
                   np.take_along_axis(u, order, axis=1), u_sorted, medians)


def uncertainty(log_variance: np.ndarray) -> np.ndarray:
    """Equation 8: ``u = sqrt(exp(y2))``, the correction's standard uncertainty."""
    return np.sqrt(np.exp(np.asarray(log_variance, dtype=np.float32)))


def combined_uncertainty(log_variance: np.ndarray, epistemic: np.ndarray,
                         u_scale: float = 1.0) -> np.ndarray:
    """``u = u_scale · sqrt(exp(y2) + epistemic)``: aleatoric and epistemic variance added.

    With no epistemic part and a scale of 1 this is Equation 8 exactly.
    """
    var = np.exp(np.asarray(log_variance, dtype=np.float32)) + np.asarray(epistemic,
                                                                           dtype=np.float32)
    u = np.sqrt(var)
    return u if u_scale == 1.0 else (u * np.float32(u_scale)).astype(np.float32)


def _prefix_medians(value_order: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper median positions (in value order) of every prefix of the cells in u order.

    ``value_order`` is each row's argsort by corrected value, ``u`` the cells'
    uncertainties. Going backwards from the full set, the cells are removed
    in reverse ``u`` order (ties in a stable order) from a doubly linked list
    of positions in value order; removing one cell moves the lower median by
    at most one link, so each of the ``cells`` steps is a few vectorised
    operations on one entry per row.
    """
    n, m = u.shape
    if m > np.iinfo(np.int16).max - 2:
        raise ParameterError(f"prefix medians take at most 32 765 cells a row, got {m}")
    rows = np.arange(n)
    rank = np.empty_like(value_order)
    np.put_along_axis(rank, value_order, np.arange(m)[None, :], axis=1)
    # Value position of the k-th cell in u order, shifted by one for the list's head sentinel.
    leaving = np.take_along_axis(rank, np.argsort(u, axis=1, kind="stable"), axis=1) + 1
    prev = np.tile(np.arange(-1, m + 1, dtype=np.int16), (n, 1))   # 0 and m + 1: sentinels
    after = np.tile(np.arange(1, m + 3, dtype=np.int16), (n, 1))
    lo = np.zeros((n, m + 1), dtype=np.int16)
    hi = np.zeros((n, m + 1), dtype=np.int16)
    leaving = leaving.astype(np.int16)
    p = np.full(n, (m - 1) // 2 + 1, dtype=np.int16)   # the full set's lower median
    for k in range(m, 0, -1):
        lo[:, k] = p - 1
        hi[:, k] = p - 1 if k % 2 else after[rows, p] - 1
        x = leaving[:, k - 1]
        # Lower median of k − 1 members: rank (k − 2) // 2 + 1.
        if k % 2:
            p = np.where(x >= p, prev[rows, p], p)
        else:
            p = np.where(x <= p, after[rows, p], p)
        before, behind = prev[rows, x], after[rows, x]
        after[rows, before] = behind
        prev[rows, behind] = before
    return lo, hi


def _count_below(u_sorted: np.ndarray, ulim: float) -> np.ndarray:
    """Cells with ``u < ulim`` in each ascending row, in float32 as ``u_sorted < ulim`` counts.

    A branch-free binary search of all rows at once, on flat indices (the
    fastest gathers numpy has): ``log2(cells)`` steps of one read per row.
    """
    n, m = u_sorted.shape
    flat = u_sorted.ravel()
    start = np.arange(n, dtype=np.int64) * m - 1
    limit = np.float32(ulim)
    count = np.zeros(n, dtype=np.int64)
    step = 1 << (m.bit_length() - 1)
    while step:
        # Take ``step`` more cells where the last of them is still below the limit.
        reach = np.minimum(count + step, m)
        count = np.where(flat[start + reach] < limit, reach, count)
        step >>= 1
    return count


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
    n, m = cells.u_sorted.shape
    rows = np.arange(n, dtype=np.int64)
    if cells.prefix_median is None:
        z, used = _masked_sorted_median(cells.value_sorted, cells.u_of_value < ulim)
    else:
        used = _count_below(cells.u_sorted, ulim)
        z = cells.prefix_median.ravel()[rows * (m + 1) + used]
    flat_u = cells.u_sorted.ravel()
    lo = rows * m + np.maximum((used - 1) // 2, 0)
    hi = rows * m + np.maximum(used // 2, 0)
    u = 0.5 * (flat_u[lo].astype(np.float64) + flat_u[hi].astype(np.float64))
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


def too_sparse(cells, total: int, config: PipelineConfig):
    """The paper's 50 % rule: ``max_empty_fraction`` or more of ``total`` cells are empty.

    ``cells`` counts the cells with data (an array, or one count); a node
    whose square is too sparse in either epoch is not determined (2.1.4), and
    the same rule holds dense mode's blocks.
    """
    return (total - cells) >= config.max_empty_fraction * total


def node_status(cells1: np.ndarray, cells2: np.ndarray, used1: np.ndarray, used2: np.ndarray,
                config: PipelineConfig) -> np.ndarray:
    """Status word of each node from its observed and used cell counts."""
    cells_per_square = config.output_cells ** 2
    sparse = too_sparse(cells1, cells_per_square, config) | too_sparse(cells2, cells_per_square,
                                                                        config)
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
    if not (is_number(ulim) and np.isfinite(ulim) and ulim > 0):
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

