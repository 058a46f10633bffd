"""Moving-window IQR outlier filter on node displacements (paper, Discussion).

The paper removes the salt-and-pepper outliers of a displacement map with
"a moving window and an IQR rule, with a filtering window size of 150 m x
150 m and a filtering window step size of 10 m" (Jaworzno, Figure 10). It
does not say how the overlapping windows combine, nor how few nodes a window
may hold; this module fixes both:

* **Windows.** Square windows of side ``window`` on a global lattice: window
  ``(i, j)`` covers ``x`` in ``[i * step, i * step + window)`` and ``y``
  likewise, so the windows do not depend on the data's extent. At the
  paper's settings each node lies in 15 x 15 = 225 windows.
* **Rule.** In a window with at least ``min_nodes`` determined nodes, a node
  is flagged when its ``dz`` lies outside ``[Q1 - k IQR, Q3 + k IQR]``.
  Quartiles are MATLAB's (``prctile``/``iqr``, the paper's software):
  Hazen's ``(i - 0.5) / n`` plotting positions with linear interpolation,
  numpy's ``method="hazen"``. Windows with fewer nodes do not vote.
* **Vote.** A node is an outlier when it is flagged in more than
  ``min_flag_fraction`` (default one half, a strict majority) of the voting
  windows that contain it. A majority, not "any", because a window that
  only grazes a steep or curved part of a basin sees its few nodes there as
  a tail of its own distribution: on a smooth -2 m Knothe basin of radius
  200 m the "any" rule removes 87 % of the nodes, where the paper says its
  filter removed no genuine displacements, while the majority rule removes
  none and a spike is flagged by nearly every window around it.
  ``min_flag_fraction = 0`` gives the "any" rule. A node in no voting window
  is kept: nothing judged it.

Limits: the rule judges raw values, so a window on a basin's flank holds the
trend too, and a spike smaller than the trend's spread over the window is
not flagged. With 150 m windows on that basin (steepest gradient 1.5 cm/m),
+1 m spikes planted 25 at a time were removed at 99-100 % of the nodes where
the gradient is below 0.6 cm/m, 90 % at 0.6-0.9 cm/m and 0-9 % beyond, with
no false positive; the paper, too, reports "the removal of a significant
portion of outlier observations", not of all.

Detrending (``detrend``, off by default): each voting window fits a plane
to its ``dz`` by least squares, refits it without the nodes that the first
fit's residuals put beyond the fences (so a spike does not tilt the plane
that judges it), and applies the rule to the residuals from the second
plane, quartiles over all of the window's nodes. A plane, not a median
fit: its sums vectorise over all windows at once, and one refit removes
what the outliers did to it. ``bench/postfilter_detrend.py`` (Knothe basins
0.5-3 m deep, R = 150-300 m, 5 cm noise, 20 % holes, 2 % spikes of
0.45-2 m, a genuine 60 m secondary basin on the western flank, 3 seeds):

* caught spikes: 88-100 % raw against 95-100 % detrended; on flanks
  steeper than 1 cm/m 11-67 % raw against 61-100 % detrended;
* good nodes removed, mostly the noise's tail: 0.2-0.5 % raw, 0.35-0.5 %
  detrended (0.2 % against 0.35 % on the widest basin);
* the genuine anomaly: raw removed none of its nodes, bar 16 of 233 of a
  0.8 m one in the shallowest basin; detrended removed 3-8 % of a 0.4 m one
  in two of the five basins and 2-21 % of a 0.8 m one in four (none of a
  0.2 m one).

Detrending is therefore not clearly better: it finds the spikes on steep
flanks but eats into compact genuine anomalies, which the paper's filter
is praised for keeping, so the default stays the raw rule. The plane
leaves a basin's curvature in the residuals (they span 1.1 m in the window
at the centre of a 2 m basin with R = 200 m, whose raw values span the
same), which the majority vote absorbs: that smooth basin loses no node
either way. Detrending costs
about seven times as long (11 s against 1.6 s for 100,000 nodes).

Computation: the nodes are sorted by ``dz`` once; every (node, window)
membership of a band of window rows is then listed in that order and
grouped by window with a stable radix sort on the window number, so each
window's values come out sorted and its quartiles are read off by position.
There is no loop over nodes or windows, only over bands, which hold about
``_PAIRS_PER_BAND`` memberships and at most 65,536 windows (one 16-bit
radix pass) where the map's width allows.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass

import numpy as np

from core.config import is_count, is_number
from core.displacement import Displacement
from core.errors import ParameterError

log = logging.getLogger(__name__)

#: Status word of nodes removed by the post-filter.
STATUS_POSTFILTERED = "postfiltered"
#: Fraction of a step by which lattice indices are nudged before flooring, so
#: a node printed on a multiple of the step (nodes at 10 m, windows at 10 m)
#: falls in the window that starts there despite binary rounding.
_SNAP = 1e-6
#: (node, window) memberships handled at once: 4 M pairs is ~150 MB of
#: index, key and value arrays.
_PAIRS_PER_BAND = 1 << 22
#: Windows per band that one 16-bit radix pass can order.
_RADIX = 1 << 16


@dataclass(frozen=True)
class IQRParams:
    """Parameters of :func:`iqr_filter`.

    Attributes
    ----------
    window : float
        Side of the square windows (paper: 150 m).
    step : float
        Offset between neighbouring windows (paper: 10 m).
    k : float
        IQR multiplier of the fences (Tukey's 1.5).
    min_nodes : int
        Fewest determined nodes a window needs to vote. The paper gives
        none; 20 is about a tenth of a full window at 10 m spacing, and below
        some 20 values a sample quartile scatters by a sizeable part of the
        IQR itself.
    min_flag_fraction : float
        A node is an outlier when flagged in more than this fraction of the
        voting windows containing it (0.5: strict majority; 0: any window).
    detrend : bool
        Judge each window's residuals from a plane fitted to its ``dz``
        instead of the raw values (module notes, detrending).
    """

    window: float = 150.0
    step: float = 10.0
    k: float = 1.5
    min_nodes: int = 20
    min_flag_fraction: float = 0.5
    detrend: bool = False

    def __post_init__(self) -> None:
        for name in ("window", "step", "k"):
            value = getattr(self, name)
            if not (is_number(value) and math.isfinite(value) and value > 0):
                raise ParameterError(f"{name} must be a finite positive number, got {value!r}")
        if self.step > self.window:
            raise ParameterError(
                f"step ({self.step}) must not exceed window ({self.window}), or nodes between "
                "windows would never be judged")
        if not (is_count(self.min_nodes) and self.min_nodes >= 4):
            raise ParameterError(
                f"min_nodes must be an integer of at least 4 (quartiles need values), "
                f"got {self.min_nodes!r}")
        value = self.min_flag_fraction
        if not (is_number(value) and 0 <= value < 1):
            raise ParameterError(f"min_flag_fraction must be in [0, 1), got {value!r}")
        if not isinstance(self.detrend, bool):
            raise ParameterError(f"detrend must be true or false, got {self.detrend!r}")

    @property
    def windows_per_axis(self) -> int:
        """Most windows containing one node along one axis (15 at the paper's settings)."""
        return math.ceil(self.window / self.step - _SNAP)


def iqr_filter(x: np.ndarray, y: np.ndarray, dz: np.ndarray,
               params: IQRParams | None = None) -> np.ndarray:
    """Flag outlying node displacements by moving-window IQR voting.

    Parameters
    ----------
    x, y : numpy.ndarray
        Node coordinates, metres; 1-D, finite.
    dz : numpy.ndarray
        Node displacements; ``NaN`` marks undetermined nodes, which take no
        part and are never flagged.
    params : IQRParams, optional
        Defaults to the paper's window and step.

    Returns
    -------
    numpy.ndarray of bool
        True for the outliers, in input order.

    Raises
    ------
    ParameterError
        If the arrays differ in length or a coordinate is not finite.
    """
    params = params or IQRParams()
    x, y, dz = (np.asarray(v, dtype=np.float64) for v in (x, y, dz))
    if not x.shape == y.shape == dz.shape or x.ndim != 1:
        raise ParameterError(
            f"x, y and dz must be 1-D arrays of equal length, got shapes {x.shape}, "
            f"{y.shape}, {dz.shape}")
    bad = int(np.count_nonzero(~(np.isfinite(x) & np.isfinite(y))))
    if bad:
        raise ParameterError(f"{bad} node(s) have non-finite coordinates; they must be finite")
    outliers = np.zeros(x.shape, dtype=bool)
    # Determined nodes in ascending dz: memberships listed in this order stay
    # sorted by value within each window after the stable sort by window.
    nodes = np.flatnonzero(np.isfinite(dz))
    nodes = nodes[np.argsort(dz[nodes], kind="stable")]
    if nodes.size < params.min_nodes:
        return outliers
    lattice = _Lattice.of(x[nodes], y[nodes], params)
    # Planes are fitted to offsets from the map's corner, not to 5.6e6 m
    # northings, so their sums keep the millimetres.
    xy = np.column_stack((x[nodes] - x[nodes].min(), y[nodes] - y[nodes].min()))
    votes = np.zeros(nodes.size, dtype=np.int64)
    flags = np.zeros(nodes.size, dtype=np.int64)
    for lo, hi, members in lattice.bands():
        v, f = _band_votes(lattice, lo, hi, members, dz[nodes], xy, params)
        votes += v
        flags += f
    outliers[nodes] = (votes > 0) & (flags > params.min_flag_fraction * votes)
    log.debug("IQR post-filter: %d of %d determined nodes flagged, %d judged by no window",
              int(outliers.sum()), nodes.size, int(np.count_nonzero(votes == 0)))
    return outliers


@dataclass(frozen=True)
class _Lattice:
    """Which windows hold each node: columns ``ix_lo..ix_hi``, rows ``iy_lo..iy_hi``."""

    ix_lo: np.ndarray
    ix_hi: np.ndarray
    iy_lo: np.ndarray
    iy_hi: np.ndarray
    per_axis: int

    @classmethod
    def of(cls, x: np.ndarray, y: np.ndarray, params: IQRParams) -> _Lattice:
        """Windows of nodes at ``(x, y)``; window ``i`` spans ``[i step, i step + window)``."""
        hi = [np.floor(v / params.step + _SNAP).astype(np.int64) for v in (x, y)]
        lo = [np.floor((v - params.window) / params.step + _SNAP).astype(np.int64) + 1
              for v in (x, y)]
        return cls(lo[0], hi[0], lo[1], hi[1], params.windows_per_axis)

    @property
    def x0(self) -> int:
        """First window column."""
        return int(self.ix_lo.min())

    @property
    def width(self) -> int:
        """Window columns."""
        return int(self.ix_hi.max()) - self.x0 + 1

    def bands(self) -> list[tuple[int, int, np.ndarray]]:
        """Bands of window rows of about ``_PAIRS_PER_BAND`` memberships each.

        A band also holds at most ``_RADIX`` windows unless a single row has
        more. Returns ``(first row, end row, nodes)`` per band, ``nodes``
        being those in at least one of its rows, in ascending order.
        """
        j0 = int(self.iy_lo.min())
        rows = int(self.iy_hi.max()) - j0 + 1
        # Nodes per window row by a difference array; a node meets at most
        # per_axis windows of a row.
        change = (np.bincount(self.iy_lo - j0, minlength=rows + 1)
                  - np.bincount(self.iy_hi - j0 + 1, minlength=rows + 1))
        pairs = np.cumsum(np.cumsum(change)[:rows] * self.per_axis)
        cuts = np.searchsorted(
            pairs, np.arange(1, pairs[-1] // _PAIRS_PER_BAND + 1) * _PAIRS_PER_BAND, side="right")
        by_radix = np.arange(0, rows, max(_RADIX // self.width, 1))
        edges = np.unique(np.concatenate((cuts, by_radix, [rows])))
        bands = []
        for start, end in zip(edges[:-1], edges[1:]):
            lo, hi = j0 + int(start), j0 + int(end)
            members = np.flatnonzero((self.iy_hi >= lo) & (self.iy_lo < hi))
            if members.size:
                bands.append((lo, hi, members))
        return bands


def _band_votes(lattice: _Lattice, lo: int, hi: int, members: np.ndarray, dz: np.ndarray,
                xy: np.ndarray, params: IQRParams) -> tuple[np.ndarray, np.ndarray]:
    """Votes and flags that nodes get from the windows of rows ``lo .. hi - 1``.

    ``dz`` is ascending, so ``members`` (ascending indices) list their values
    in order; ``xy`` holds the nodes' coordinates for the planes of
    ``params.detrend``.
    """
    # Every candidate (node, window): offsets 0..per_axis-1 back from the
    # last window along each axis, kept where the window really holds the node.
    back = np.arange(lattice.per_axis)
    wx = lattice.ix_hi[members, None, None] - back[None, :, None]
    wy = lattice.iy_hi[members, None, None] - back[None, None, :]
    keep = ((wx >= lattice.ix_lo[members, None, None]) & (wy >= lattice.iy_lo[members, None, None])
            & (wy >= lo) & (wy < hi))
    node = np.broadcast_to(members[:, None, None], keep.shape)[keep]
    key = ((np.broadcast_to(wy, keep.shape)[keep] - lo) * lattice.width
           + np.broadcast_to(wx, keep.shape)[keep] - lattice.x0)
    order = _stable_order(key)
    key, node = key[order], node[order]
    value = dz[node]

    start = np.flatnonzero(np.concatenate(([True], key[1:] != key[:-1])))
    count = np.diff(np.append(start, key.size))
    voting = np.repeat(count >= params.min_nodes, count)
    if params.detrend:
        window = np.repeat(np.arange(start.size), count)
        x, y = xy[node, 0], xy[node, 1]
        # Pass 1 fits all members; pass 2 refits without pass 1's outliers,
        # so a spike does not tilt the plane that judges it.
        inlier = np.ones(key.size, dtype=bool)
        for _ in range(2):
            residual = value - _plane(window, x, y, value, inlier, start.size)
            order = _order_within(key, residual)
            outside = np.empty(key.size, dtype=bool)
            outside[order] = _fenced(residual[order], start, count, params.k)
            inlier = ~outside
        flagged = voting & outside
    else:
        flagged = voting & _fenced(value, start, count, params.k)
    return (np.bincount(node[voting], minlength=dz.size),
            np.bincount(node[flagged], minlength=dz.size))


def _fenced(value: np.ndarray, start: np.ndarray, count: np.ndarray, k: float) -> np.ndarray:
    """Which values of the sorted groups ``value[start:start + count]`` lie beyond the fences.

    The fences are ``Q1 - k IQR`` and ``Q3 + k IQR`` of each group.
    """
    q1 = _hazen(value, start, count, 0.25)
    q3 = _hazen(value, start, count, 0.75)
    spread = k * (q3 - q1)
    return (value < np.repeat(q1 - spread, count)) | (value > np.repeat(q3 + spread, count))


def _order_within(key: np.ndarray, value: np.ndarray) -> np.ndarray:
    """Order that sorts ``value`` within each run of the sorted ``key``, runs kept in place.

    The value sort need not be stable (equal values are interchangeable
    for quantiles); the sort by key must be, to keep the value order.
    """
    order = np.argsort(value)
    return order[_stable_order(key[order])]


def _plane(group: np.ndarray, x: np.ndarray, y: np.ndarray, value: np.ndarray,
           use: np.ndarray, groups: int) -> np.ndarray:
    """Least-squares plane of each group's ``use``-d values, evaluated at every member.

    ``group`` numbers each member's group (``0 .. groups - 1``). The plane
    passes through the used members' centroid; its two slopes solve the
    centred 2 x 2 normal equations by a pseudo-inverse, so a group whose
    used nodes are collinear (one row of a narrow region) gets the least
    slope that fits them, and one with a single used node a level plane.
    The centred moments come from raw sums: with coordinates measured from
    the map's corner, a 150 m window's spread is still some 1e-10 of its
    raw second moment on a 30 km map, far above rounding.
    """
    w = use.astype(np.float64)
    wx, wy, wv = w * x, w * y, w * value

    def total(weights):
        return np.bincount(group, weights, groups)

    n = np.maximum(total(w), 1.0)
    mx, my, mv = total(wx) / n, total(wy) / n, total(wv) / n
    moments = np.empty((groups, 2, 2))
    moments[:, 0, 0] = total(wx * x) - n * mx * mx
    moments[:, 0, 1] = moments[:, 1, 0] = total(wx * y) - n * mx * my
    moments[:, 1, 1] = total(wy * y) - n * my * my
    rhs = np.column_stack((total(wx * value) - n * mx * mv, total(wy * value) - n * my * mv))
    eigval, eigvec = np.linalg.eigh(moments)
    # Directions with (relatively) no spread of nodes carry no slope.
    kept = eigval > 1e-9 * eigval[:, 1:]
    inverse = np.where(kept, 1.0 / np.where(kept, eigval, 1.0), 0.0)
    along = np.einsum("gij,gi->gj", eigvec, rhs) * inverse
    slope = np.einsum("gij,gj->gi", eigvec, along)
    level = mv - slope[:, 0] * mx - slope[:, 1] * my
    return level[group] + slope[group, 0] * x + slope[group, 1] * y


def _stable_order(key: np.ndarray) -> np.ndarray:
    """Stable argsort of non-negative integer keys below 2**32 by 16-bit radix passes.

    numpy's stable sort is a radix sort for 16-bit integers, several times
    faster than its comparison sorts on 64-bit ones.
    """
    order = np.argsort((key & 0xFFFF).astype(np.uint16), kind="stable")
    if key.size and int(key.max()) >= _RADIX:
        order = order[np.argsort((key[order] >> 16).astype(np.uint16), kind="stable")]
    return order


def _hazen(values: np.ndarray, start: np.ndarray, count: np.ndarray, q: float) -> np.ndarray:
    """Quantile ``q`` of each sorted group ``values[start:start + count]``, Hazen's definition.

    The ``i``-th of ``n`` sorted values (from 1) sits at ``(i - 0.5) / n``;
    quantiles in between interpolate linearly and those beyond the ends take
    the end values, as MATLAB's ``prctile`` and numpy's ``method="hazen"``.
    """
    pos = np.clip(q * count - 0.5, 0, count - 1)
    below = np.floor(pos).astype(np.int64)
    above = np.minimum(below + 1, count - 1)
    frac = pos - below
    return (1 - frac) * values[start + below] + frac * values[start + above]


def postfilter_displacement(result: Displacement, params: IQRParams | None = None) -> Displacement:
    """Apply :func:`iqr_filter` to the determined nodes of a run.

    Parameters
    ----------
    result : Displacement
    params : IQRParams, optional

    Returns
    -------
    Displacement
        A copy in which the flagged nodes have ``dz`` set to ``NaN`` and the
        status :data:`STATUS_POSTFILTERED`; their ``z1``, ``z2`` and
        uncertainties are kept, as measured. Re-thresholding the copy
        (:func:`core.displacement.rethreshold`) starts again from the
        unfiltered predictions, so the filter must then be applied again.
    """
    determined = result.determined & np.isfinite(result.dz)
    flagged = iqr_filter(result.nodes.x, result.nodes.y,
                         np.where(determined, result.dz, np.nan), params)
    # np.where widens the string dtype to fit the new word.
    status = np.where(flagged, STATUS_POSTFILTERED, np.asarray(result.status, dtype=str))
    dz = np.where(flagged, np.nan, result.dz)
    log.info("IQR post-filter removed %d of %d determined nodes", int(flagged.sum()),
             int(determined.sum()))
    return dataclasses.replace(result, dz=dz, status=status)
