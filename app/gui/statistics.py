"""What the statistics panel shows, computed from a result; plain numpy, no Qt.

With a reference, accuracy comes from :mod:`core.evaluation` (the paper's
metrics); this module adds what the panel needs besides: the displacement
distribution when there is no reference, and histograms of either.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from core.evaluation import Evaluation


@dataclass(frozen=True)
class Histogram:
    """Counts over equal bins.

    Attributes
    ----------
    edges : ndarray
        Bin edges, one more than ``counts`` (metres).
    counts : ndarray of int
    """

    edges: np.ndarray
    counts: np.ndarray


@dataclass(frozen=True)
class DisplacementSummary:
    """The distribution of determined displacements (metres).

    Statistics are ``NaN`` when no node is determined.
    """

    n_nodes: int
    n_determined: int
    mean: float
    median: float
    std: float
    minimum: float
    maximum: float
    status_counts: dict[str, int]

    @property
    def determined_pct(self) -> float:
        """Share of all nodes with a displacement."""
        return 100.0 * self.n_determined / self.n_nodes if self.n_nodes else math.nan


def summarize(dz: np.ndarray, determined: np.ndarray, status: np.ndarray) -> DisplacementSummary:
    """Summary statistics of ``dz`` over the ``determined`` nodes."""
    values = np.asarray(dz, dtype=np.float64)[np.asarray(determined, dtype=bool)]
    values = values[np.isfinite(values)]
    words, counts = np.unique(np.asarray(status), return_counts=True)
    nan = math.nan
    if values.size:
        stats = (float(values.mean()), float(np.median(values)), float(values.std()),
                 float(values.min()), float(values.max()))
    else:
        stats = (nan,) * 5
    return DisplacementSummary(int(np.asarray(dz).size), int(values.size), *stats,
                               {str(w): int(c) for w, c in zip(words, counts)})


def histogram(values: np.ndarray, bins: int = 30,
              limits: tuple[float, float] | None = None) -> Histogram:
    """Histogram of the finite ``values`` over ``limits`` (their range when omitted).

    A single distinct value gets one bin of 1 cm around it, so a constant
    result still draws.
    """
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    if limits is None:
        if v.size == 0:
            return Histogram(np.zeros(1), np.zeros(0, dtype=np.int64))
        lo, hi = float(v.min()), float(v.max())
        if hi - lo < 1e-9:
            lo, hi, bins = lo - 0.005, hi + 0.005, 1
    else:
        lo, hi = limits
    counts, edges = np.histogram(v, bins=bins, range=(lo, hi))
    return Histogram(edges, counts)


def error_histogram(evaluation: Evaluation, bins: int = 30) -> Histogram:
    """Histogram of the determined errors within the outlier limit (as Figures 6 and 8)."""
    limit = evaluation.config.outlier_limit
    e = evaluation.error[np.isfinite(evaluation.error)]
    return histogram(e[np.abs(e) <= limit], bins, (-limit, limit))
