"""Harmonic (Laplace) filling of missing raster cells.

:func:`inpaint` is the ``inpaint`` of the paper's Figure 3. It works like
MATLAB's ``regionfill`` and the Laplacian method of D'Errico's
``inpaint_nans``: every filled cell equals the mean of its in-raster
4-neighbours, i.e. the filled values satisfy the discrete 5-point Laplace
equation with the known cells as Dirichlet data. At the raster's outer border
a cell has only the neighbours that exist, which is the natural (Neumann)
boundary: the fill meets the border with zero normal slope.

Connected components (4-connectivity, the reach of the 5-point stencil) of
missing cells are independent linear systems, and the solver treats them by
size, because real rasters hold millions of tiny gaps and a few large holes:

* components of at most ``_DENSE_MAX`` cells are dense systems, stacked by size
  and solved exactly by batched LAPACK (``numpy.linalg.solve``), which costs
  well under a microsecond per cell;
* larger components form one sparse system solved by conjugate gradients,
  preconditioned with a smoothed-aggregation multigrid V-cycle built on
  square boxes of cells. Its cost grows linearly with the hole, where a sparse
  direct factorisation (SuperLU) took 3 s for a 500 x 500 hole and 65 s and
  9 GB for a 2000 x 2000 one.

A component that touches no known cell (the whole raster missing, say) has no
data to interpolate from and stays ``NaN``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy import ndimage
from scipy.sparse.linalg import LinearOperator, SuperLU, cg, splu

from core.errors import ParameterError

#: Largest component (in cells) solved as a dense system. Batched dense solves
#: cost about 0.25 us per cell at 32 cells, several times less than the
#: multigrid path, and grow with the square of the size beyond. At most 255:
#: sizes are sorted as uint8.
_DENSE_MAX = 32
#: Matrix entries in one batched dense solve, so memory stays near 32 MB
#: however many small components there are.
_DENSE_BATCH = 1 << 22
#: Side, in cells, of the boxes whose cells (of one component) form one
#: multigrid aggregate. Boxes of 3 keep the coarse operators at 9 points.
_BOX = 3
#: The multigrid hierarchy ends, with a direct solve, at this many unknowns...
_COARSEST = 2000
#: ...or once a level keeps more than this fraction of the unknowns, as happens
#: when every remaining component has shrunk to a single aggregate.
_MIN_COARSENING = 0.5
#: CG stops at this residual relative to the right-hand side. Against a sparse
#: direct solve, the filled values of a 2000 x 2000 hole in terrain of 10 m
#: relief then differ by less than 1e-9 m.
_RTOL = 1e-10


def inpaint(values: np.ndarray, missing: np.ndarray | None = None) -> np.ndarray:
    """Fill missing raster cells with the harmonic (Laplace) interpolant.

    Parameters
    ----------
    values : numpy.ndarray
        2-D raster. Cells outside ``missing`` are the known data and must be
        finite.
    missing : numpy.ndarray of bool, optional
        Cells to fill, same shape as ``values``. Defaults to the non-finite
        cells of ``values``.

    Returns
    -------
    numpy.ndarray
        A new float64 raster: known cells as given, each missing cell the mean
        of its in-raster 4-neighbours. Missing cells in a 4-connected component
        with no known neighbour (for example an all-missing raster) are
        ``NaN``. ``values`` is not modified.

    Raises
    ------
    ParameterError
        If ``values`` is not 2-D, ``missing`` is not a boolean array of the
        same shape, or a cell outside ``missing`` is not finite.
    """
    values = np.asarray(values, dtype=np.float64)
    if values.ndim != 2:
        raise ParameterError(f"values must be a 2-D raster, got {values.ndim} dimension(s)")
    finite = np.isfinite(values)
    if missing is None:
        missing = ~finite
    else:
        missing = np.asarray(missing)
        if missing.dtype != np.bool_ or missing.shape != values.shape:
            raise ParameterError(
                f"missing must be a boolean mask of shape {values.shape}, got "
                f"{missing.dtype} of shape {missing.shape}")
        bad = int(np.count_nonzero(~finite & ~missing))
        if bad:
            raise ParameterError(
                f"{bad} non-finite cell(s) lie outside missing; known cells must be finite")
    out = values.copy()
    out[missing] = np.nan
    known = ~missing
    if not known.any() or not missing.any():
        return out
    # Rows of the system sum to zero, so shifting all data by a constant shifts
    # the solution by it. Solving about the known mean keeps the right-hand
    # side at the scale of the relief, not of the elevations (hundreds of
    # metres), which keeps the solver's relative tolerance meaningful.
    ref = float(values[known].mean())
    cells, filled = _solve(np.where(known, values - ref, 0.0), missing)
    out.flat[cells] = filled + ref
    return out


def _neighbour_sum(a: np.ndarray) -> np.ndarray:
    """Sum of each cell's in-raster 4-neighbours of ``a``."""
    s = np.zeros_like(a)
    s[1:] += a[:-1]
    s[:-1] += a[1:]
    s[:, 1:] += a[:, :-1]
    s[:, :-1] += a[:, 1:]
    return s


def _solve(data: np.ndarray, missing: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Solve the Laplace equation on the missing cells.

    Parameters
    ----------
    data : numpy.ndarray
        Known values, zero on missing cells.
    missing : numpy.ndarray of bool
        Cells to solve for.

    Returns
    -------
    cells : numpy.ndarray
        Flat indices of the missing cells, in raster order.
    x : numpy.ndarray
        Their values; ``NaN`` in components with no known neighbour.
    """
    nrows, ncols = missing.shape
    cells = np.flatnonzero(missing)
    n = cells.size
    # Unknown u sits at flat index cells[u]; its equation is
    #   deg[u] * x[u] - sum(x of missing neighbours) = b[u],
    # with deg the count of in-raster neighbours and b the sum of known ones.
    rows, cols = np.divmod(cells, ncols)
    deg = (4.0 - (rows == 0) - (rows == nrows - 1) - (cols == 0) - (cols == ncols - 1))
    b = _neighbour_sum(data).ravel()[cells]
    known_nbrs = _neighbour_sum((~missing).astype(np.int8)).ravel()[cells]

    index = np.full(missing.shape, -1, dtype=np.int32 if n < 2**31 else np.int64)
    index.flat[cells] = np.arange(n)
    # Each unknown's missing right and lower neighbour (-1 where none): every
    # unknown-unknown coupling once.
    right = np.full(n, -1, dtype=index.dtype)
    pair = missing[:, :-1] & missing[:, 1:]
    right[index[:, :-1][pair]] = index[:, 1:][pair]
    down = np.full(n, -1, dtype=index.dtype)
    pair = missing[:-1] & missing[1:]
    down[index[:-1][pair]] = index[1:][pair]

    labels, ncomp = ndimage.label(missing)
    comp = labels.ravel()[cells]
    size = np.bincount(comp, minlength=ncomp + 1)
    solvable = np.zeros(ncomp + 1, dtype=bool)
    solvable[comp[known_nbrs > 0]] = True
    x = np.full(n, np.nan)

    small = solvable & (size <= _DENSE_MAX)
    _solve_dense(np.flatnonzero(small[comp]), comp, size, deg, b, right, down, x)
    big = np.flatnonzero((solvable & (size > _DENSE_MAX))[comp])
    if big.size:
        x[big] = _solve_sparse(big, comp, rows, cols, deg, b, right, down)
    return cells, x


def _solve_dense(units: np.ndarray, comp: np.ndarray, size: np.ndarray, deg: np.ndarray,
                 b: np.ndarray, right: np.ndarray, down: np.ndarray, x: np.ndarray) -> None:
    """Solve small components exactly, stacked by size, writing into ``x``.

    ``units`` are the unknowns of the small components; the other arrays are
    those of :func:`_solve`.
    """
    # Stable sorts: by component (the labels run in raster order, so the input
    # is nearly sorted), then by component size with a radix sort on small
    # integers. Each size group is then whole components of s cells, in a row.
    units = units[np.argsort(comp[units], kind="stable")]
    sizes = size[comp[units]].astype(np.uint8)
    order = np.argsort(sizes, kind="stable")
    units, sizes = units[order], sizes[order]
    local = np.zeros(x.size, dtype=np.intp)
    starts = np.searchsorted(sizes, np.arange(1, _DENSE_MAX + 2))
    for s, (a, z) in enumerate(zip(starts[:-1], starts[1:]), start=1):
        group = units[a:z]
        local[group] = np.tile(np.arange(s), group.size // s)
        step = max(_DENSE_BATCH // (s * s), 1) * s
        for c in range(0, group.size, step):
            batch = group[c:c + step]
            m = batch.size // s
            slot = np.arange(batch.size) // s
            mat = np.zeros((m, s, s))
            mat[slot, local[batch], local[batch]] = deg[batch]
            for nbr in (right[batch], down[batch]):
                has = nbr >= 0
                i, j = local[batch[has]], local[nbr[has]]
                mat[slot[has], i, j] = -1.0
                mat[slot[has], j, i] = -1.0
            x[batch] = np.linalg.solve(mat, b[batch].reshape(m, s, 1)).ravel()


@dataclass(frozen=True)
class _Level:
    """One fine level of the multigrid hierarchy."""

    A: sp.csr_matrix
    #: Damped-Jacobi weights, omega / diag(A).
    jacobi: np.ndarray
    #: Smoothed prolongator to the next coarser level, and its transpose.
    P: sp.csr_matrix
    R: sp.csr_matrix


def _solve_sparse(units: np.ndarray, comp: np.ndarray, rows: np.ndarray, cols: np.ndarray,
                  deg: np.ndarray, b: np.ndarray, right: np.ndarray,
                  down: np.ndarray) -> np.ndarray:
    """Solve the large components by multigrid-preconditioned CG.

    ``units`` are their unknowns in raster order; the other arrays are those of
    :func:`_solve`. Returns the values of ``units``.
    """
    n = units.size
    local = np.full(comp.size, -1, dtype=np.intp)
    local[units] = np.arange(n)
    i, j = [np.arange(n)], [np.arange(n)]
    for nbr in (right[units], down[units]):
        has = nbr >= 0
        i += [local[units[has]], local[nbr[has]]]
        j += [local[nbr[has]], local[units[has]]]
    i, j = np.concatenate(i), np.concatenate(j)
    vals = np.full(i.size, -1.0)
    vals[:n] = deg[units]
    A = sp.csr_matrix((vals, (i, j)), shape=(n, n))
    levels, coarsest = _hierarchy(A, comp[units], rows[units], cols[units])
    # A module-level cycle, not a recursive closure: a closure that refers to
    # itself is a reference cycle, which kept the whole hierarchy alive until
    # the garbage collector's next full pass, tile after tile.
    M = LinearOperator((n, n), matvec=lambda r: _vcycle(levels, coarsest, r), dtype=np.float64)
    # CG's status is not checked: A is positive definite (every component
    # touches a known cell) and so is the cycle, and the cycle keeps the
    # iteration count near 20-30 whatever the hole's size, far below CG's cap
    # of 10 n iterations.
    sol, _ = cg(A, b[units], rtol=_RTOL, atol=0.0, M=M)
    return sol


def _vcycle(levels: list, coarsest, r: np.ndarray, k: int = 0) -> np.ndarray:
    """One multigrid V-cycle of :func:`_hierarchy`'s levels from level ``k``.

    One damped-Jacobi sweep before and after the coarse correction: a
    symmetric cycle, as CG needs of its preconditioner.
    """
    if k == len(levels):
        return coarsest.solve(r)
    lv = levels[k]
    z = lv.jacobi * r
    z += lv.P @ _vcycle(levels, coarsest, lv.R @ (r - lv.A @ z), k + 1)
    z += lv.jacobi * (r - lv.A @ z)
    return z


def _hierarchy(A: sp.csr_matrix, comp: np.ndarray, rows: np.ndarray,
               cols: np.ndarray) -> tuple[list[_Level], SuperLU]:
    """Build the smoothed-aggregation levels and factorise the coarsest.

    Aggregates are the cells of one component inside one ``_BOX`` x ``_BOX``
    box; coarse unknowns inherit the box's position, so the same rule
    coarsens every level.
    """
    levels = []
    while A.shape[0] > _COARSEST:
        rows, cols = rows // _BOX, cols // _BOX
        width = int(cols.max()) + 1
        key = (comp.astype(np.int64) * (int(rows.max()) + 1) + rows) * width + cols
        _, first, agg = np.unique(key, return_index=True, return_inverse=True)
        n, nc = A.shape[0], first.size
        if nc > _MIN_COARSENING * n:
            break
        tentative = sp.csr_matrix((np.ones(n), (np.arange(n), agg)), shape=(n, nc))
        dinv = 1.0 / A.diagonal()
        # Gershgorin bound on the spectral radius of D^-1 A; 4/3 of its inverse
        # is the classic weight for both Jacobi smoothing and prolongator
        # smoothing.
        omega = 4.0 / 3.0 / float((abs(A) @ np.ones(n) * dinv).max())
        P = (tentative - sp.diags(omega * dinv) @ (A @ tentative)).tocsr()
        R = P.T.tocsr()
        levels.append(_Level(A, omega * dinv, P, R))
        A = (R @ A @ P).tocsr()
        comp, rows, cols = comp[first], rows[first], cols[first]
    return levels, splu(A.tocsc())
