"""Dense mode: the U-Net run fully convolutionally over a whole raster.

The network has valid convolutions, so it maps any valid input side
``n = 16·m + 12`` to ``n − 184`` output cells, output cell ``i`` lying under
input cell ``i + 92`` (depth 4; see :mod:`core.network`). :func:`predict_dense`
cuts the raster into equal blocks of such a side, runs them in bounded
batches and writes each interior cell from exactly one block, giving
per-cell correction and ``ln σ²`` rasters.

Pooling phase
    The output of a valid U-Net depends on where its 2×2 poolings fall, which
    repeats every 16 input cells. Blocks therefore start at global lattice
    indices ``≡ P (mod 16)``, counted eastward for columns (``col``) and
    southward for rows (``−(row + 1)``, so both axes run the way the array
    does). ``P = −patch_cells / 2 mod 16`` (10 for 204-cell patches), so a
    node's paper patch, which starts ``patch_cells / 2`` cells west and north
    of the node, has the dense phase exactly when the node's lattice indices
    are multiples of 16 cells (0.8 m at 5 cm cells). The phase is a property
    of the global lattice: where a raster starts changes neither which cells
    are predicted together nor their values.

Relation to the paper's per-node patches
    For a phase-matched node the dense cells of its square and its own
    204-cell patch are the same function of the same input, so they are
    equal up to the order in which the convolutions sum. In float64, and in
    float32 with PyTorch's reference kernels (oneDNN off, batches of fewer
    than 16 patches), that order does not depend on the input size: the
    values are bitwise equal. oneDNN picks its kernels by shape (even the
    batch size changes the last bits of
    :func:`core.inference.predict_squares`), so in production they agree to
    float32 rounding, about 1e-6 of the output's scale. At a 10 m node
    spacing (200 cells ≡ 8 mod 16) the nodes alternate between matched and
    half-period shifted phases; for the shifted ones the dense cells are
    the network's answer on a pooling grid moved by 8 cells, which differs
    from the patch output by as much as the network is not shift-invariant
    (see ``bench/dense_phase.py``).

From the dense rasters, :func:`dense_displacement` gives a displacement
raster at any resolution from the node square (1 m) up, and
:func:`node_displacement` gives node results for any node spacing, both by
the node rules of :mod:`core.displacement` and without another network pass.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from core.config import PipelineConfig, is_count, is_number
from core.displacement import (Displacement, EpochCells, check_ulim, median_of_passing,
                               too_sparse, unet_displacement)
from core.errors import ParameterError
from core.grid import GridSpec, Raster
from core.inference import autocast
from core.nodes import NodeGrid, NodeSquares
from core.progress import Progress

logger = logging.getLogger(__name__)

#: Input cells per network forward pass (batch × block area) unless told otherwise:
#: one 1036 × 1036 block (852² output cells), whose forward pass adds about 0.45 GB
#: to the process for the 64-wide model in fp32 on the CPU (0.2 GB at 716 × 716,
#: which gives about 30 % fewer output cells per second; bench/inference_throughput.py).
DEFAULT_MAX_CELLS = 1036 * 1036
#: Cells of the R-blocks of :func:`dense_displacement` sorted at a time.
_MEDIAN_CELLS = 4_000_000


# ------------------------------------------------------------------------- layout

@dataclass(frozen=True)
class AxisPlan:
    """Blocks along one raster axis.

    Attributes
    ----------
    starts : ndarray of int
        Array index of each block's first input cell, ascending.
    side : int
        Input side of every block along this axis (a valid network size).
    own : ndarray of int, shape (n_blocks, 2)
        Array index range ``[lo, hi)`` of the output cells each block writes;
        consecutive ranges abut, so together they cover the interior once.
    margin : int
        Input cells before a block's first output cell (92 at depth 4).
    """

    starts: np.ndarray
    side: int
    own: np.ndarray
    margin: int

    @property
    def interior(self) -> slice:
        """Array index range of the predicted cells."""
        return slice(int(self.own[0, 0]), int(self.own[-1, 1]))


@dataclass(frozen=True)
class Block:
    """One network input window and the output cells it writes (array indices)."""

    rows: slice
    cols: slice
    own_rows: slice
    own_cols: slice

    def output_part(self, margin: int) -> tuple[slice, slice]:
        """Where the written cells lie in the block's own output array."""
        r0, c0 = self.rows.start + margin, self.cols.start + margin
        return (slice(self.own_rows.start - r0, self.own_rows.stop - r0),
                slice(self.own_cols.start - c0, self.own_cols.stop - c0))


@dataclass(frozen=True)
class DensePlan:
    """How :func:`predict_dense` cuts a raster into network blocks.

    Attributes
    ----------
    rows, cols : AxisPlan
        The blocks along each axis; the blocks are their product.
    batch : int
        Blocks per forward pass.
    phase : int
        ``P``: every block starts at global indices ``≡ P (mod period)``.
    period : int
        ``2**depth`` (16).
    """

    rows: AxisPlan
    cols: AxisPlan
    batch: int
    phase: int
    period: int

    @property
    def interior(self) -> tuple[slice, slice]:
        """Array ``(rows, cols)`` ranges of the predicted cells."""
        return self.rows.interior, self.cols.interior

    def __len__(self) -> int:
        return len(self.rows.starts) * len(self.cols.starts)

    def blocks(self) -> Iterator[Block]:
        """Every block, row-major."""
        for r, (rlo, rhi) in zip(self.rows.starts, self.rows.own):
            for c, (clo, chi) in zip(self.cols.starts, self.cols.own):
                yield Block(slice(int(r), int(r) + self.rows.side),
                            slice(int(c), int(c) + self.cols.side),
                            slice(int(rlo), int(rhi)), slice(int(clo), int(chi)))


def pooling_phase(config: PipelineConfig, depth: int = 4) -> int:
    """``P``, the global index (mod ``2**depth``) at which dense blocks start.

    Chosen so that nodes whose lattice indices (in cells) are multiples of
    ``2**depth`` have their paper patch on the dense pooling grid.
    """
    return (-(config.patch_cells // 2)) % 2 ** depth


def _largest_valid(n: int, like: int, period: int) -> int:
    """Largest side ``<= n`` that is ``≡ like (mod period)``."""
    return n - (n - like) % period


def _axis_plan(first: int, length: int, side: int, phase: int, depth: int, shrink: int,
               axis: str) -> AxisPlan:
    """Blocks of input side at most ``side`` along an axis starting at global index ``first``."""
    from core.network import output_size

    period = 2 ** depth
    start = (phase - first) % period
    span = _largest_valid(length - start, side, period)
    smallest = shrink + (side - shrink) % period
    if span < smallest:
        raise ParameterError(
            f"the raster's {length} cells along {axis} leave no valid dense block: blocks "
            f"start on the pooling phase ({start} cells in) and need at least {smallest} cells")
    side = min(side, span)
    output_size(side, depth)  # the rule above yields valid sides; the network has the last word
    out = side - shrink
    end = start + span
    # Blocks step by whole periods and the last one ends where the span ends; the
    # floor keeps the step positive for a lone 188-cell block (a 4-cell output).
    step = max(out - out % period, period)
    starts = list(range(start, end - side, step)) + [end - side]
    margin = shrink // 2
    lo = [s + margin for s in starts]
    own = np.column_stack([lo, lo[1:] + [end - margin]])
    return AxisPlan(np.asarray(starts, dtype=np.int64), side, own.astype(np.int64), margin)


def dense_plan(grid: GridSpec, config: PipelineConfig, depth: int = 4,
               max_cells: int = DEFAULT_MAX_CELLS) -> DensePlan:
    """Cut a raster into network blocks on the global pooling phase.

    Parameters
    ----------
    grid : GridSpec
        The network input raster's grid.
    config : PipelineConfig
        ``patch_cells`` and ``output_cells`` fix the network's shrink and phase.
    depth : int, optional
        The network's depth (4).
    max_cells : int, optional
        Input cells per forward pass; the block side is the largest valid side
        whose square fits, and as many blocks as fit form a batch.

    Returns
    -------
    DensePlan

    Raises
    ------
    ParameterError
        If ``max_cells`` cannot hold a block whose output steps by a whole
        period (a 204 × 204 block at depth 4), or the raster is too small for
        one block.
    """
    from core.network import output_size

    period = 2 ** depth
    shrink = config.patch_cells - output_size(config.patch_cells, depth)
    smallest_step = shrink + period + (config.patch_cells - shrink) % period
    if not is_count(max_cells) \
            or max_cells < smallest_step ** 2:
        raise ParameterError(
            f"max_cells must be an integer of at least {smallest_step}² = {smallest_step ** 2} "
            f"input cells (one {smallest_step}-cell block), got {max_cells!r}")
    side = _largest_valid(math.isqrt(max_cells), config.patch_cells, period)
    phase = pooling_phase(config, depth)
    cols = _axis_plan(grid.col0, grid.ncols, side, phase, depth, shrink, "x")
    # Rows count southward, -(row + 1), so array rows and lattice rows run alike.
    rows = _axis_plan(-(grid.row0 + 1), grid.nrows, side, phase, depth, shrink, "y")
    batch = max(1, max_cells // (rows.side * cols.side))
    return DensePlan(rows, cols, batch, phase, period)


# ---------------------------------------------------------------------- inference

def predict_dense(hdgauss: Raster, model, config: PipelineConfig, device=None,
                  progress: Progress | None = None, *, max_cells: int = DEFAULT_MAX_CELLS
                  ) -> tuple[Raster, Raster]:
    """Per-cell correction and ``ln σ²`` over a whole raster.

    Parameters
    ----------
    hdgauss : Raster
        The network input (float32, no ``NaN``).
    model : UNet
        In eval mode, on ``device``.
    config : PipelineConfig
        Patch and output sizes; ``precision`` picks the autocast (:func:`core.inference.autocast`).
    device : torch.device, optional
        Where ``model`` lives (default: its parameters' device).
    progress : Progress, optional
        Reported and checked for cancellation before and after every batch.
    max_cells : int, optional
        Input cells per forward pass, which bounds the network's memory
        (see :func:`dense_plan`).

    Returns
    -------
    correction, log_variance : Raster
        float32 on ``hdgauss.grid``; ``NaN`` outside the interior that
        :func:`dense_plan` predicts (92 to 107 cells in from the edges).

    Raises
    ------
    ParameterError
        If ``hdgauss`` holds non-finite cells, or for the reasons of
        :func:`dense_plan`.
    CancelledError
        If ``progress`` reports a cancel request.
    """
    import torch

    progress = progress or Progress()
    values = np.asarray(hdgauss.values)
    bad = int(np.count_nonzero(~np.isfinite(values)))
    if bad:
        raise ParameterError(f"hdgauss must be finite everywhere for dense inference, got "
                             f"{bad} non-finite cell(s)")
    if device is None:
        device = next(model.parameters()).device
    device = torch.device(device)
    plan = dense_plan(hdgauss.grid, config, getattr(model, "depth", 4), max_cells)
    correction = np.full(hdgauss.grid.shape, np.nan, dtype=np.float32)
    log_variance = np.full(hdgauss.grid.shape, np.nan, dtype=np.float32)
    blocks = list(plan.blocks())
    margin = plan.rows.margin
    logger.info("dense U-Net: %d blocks of %d x %d cells, %d per batch", len(blocks),
                plan.rows.side, plan.cols.side, plan.batch)
    with torch.inference_mode(), autocast(device, config.precision):
        for first in range(0, len(blocks), plan.batch):
            progress.check()
            batch = blocks[first:first + plan.batch]
            x = np.stack([values[b.rows, b.cols] for b in batch])[:, None]
            x = x.astype(np.float32, copy=False)
            x = torch.from_numpy(x).to(device, memory_format=torch.channels_last)
            y = model(x).float().cpu().numpy()
            for b, out in zip(batch, y):
                part = b.output_part(margin)
                correction[b.own_rows, b.own_cols] = out[0][part]
                log_variance[b.own_rows, b.own_cols] = out[1][part]
            done = first + len(batch)
            progress.step(done / len(blocks), f"U-Net (dense): {done} of {len(blocks)} blocks")
    return Raster(correction, hdgauss.grid), Raster(log_variance, hdgauss.grid)


# ------------------------------------------------------------------- displacement

@dataclass(frozen=True)
class DenseEpoch:
    """Dense network results of one epoch, all on the ``uni`` grid.

    Attributes
    ----------
    uni : Raster
        Cleaned, inpainted ``uni`` (what the medians correct).
    observed : ndarray of bool
        Cells of the raw ``uni`` that received a point (the empty-cell rule).
    correction, log_variance : Raster
        From :func:`predict_dense`; ``NaN`` where not predicted.
    """

    uni: Raster
    observed: np.ndarray
    correction: Raster
    log_variance: Raster

    def __post_init__(self) -> None:
        grid = self.uni.grid
        if self.correction.grid != grid or self.log_variance.grid != grid:
            raise ParameterError("the dense correction and log-variance rasters must lie on "
                                 "the uni grid")
        if self.observed.shape != grid.shape or self.observed.dtype != bool:
            raise ParameterError(f"observed must be a boolean {grid.shape} mask, got "
                                 f"{self.observed.dtype} {self.observed.shape}")

    @property
    def predicted(self) -> np.ndarray:
        """Cells with a finite correction and log-variance."""
        return np.isfinite(self.correction.values) & np.isfinite(self.log_variance.values)


@dataclass(frozen=True)
class DenseDisplacement:
    """Displacement on R × R blocks of the global lattice.

    Attributes
    ----------
    z1, z2, dz : Raster
        Block elevations and ``z2 − z1`` (metres, float64); ``NaN`` where
        undetermined.
    ulim : float
        Uncertainty limit applied.
    """

    z1: Raster
    z2: Raster
    dz: Raster
    ulim: float


def _block_grid(grid: GridSpec, predicted: np.ndarray, f: int, res: float) -> GridSpec:
    """The R-block grid (``f`` cells a side) inside the predicted cells' bounding box."""
    rows = np.flatnonzero(predicted.any(axis=1))
    cols = np.flatnonzero(predicted.any(axis=0))
    if rows.size == 0:
        raise ParameterError("the dense rasters hold no predicted cell")
    # Global lattice ranges [lo, hi) of the box, then the whole blocks inside them.
    c_lo, c_hi = grid.col0 + cols[0], grid.col0 + cols[-1] + 1
    j_lo, j_hi = grid.row0 - rows[-1], grid.row0 - rows[0] + 1
    b_c0, b_c1 = -(-c_lo // f), c_hi // f
    b_j0, b_j1 = -(-j_lo // f), j_hi // f
    if b_c1 <= b_c0 or b_j1 <= b_j0:
        raise ParameterError(
            f"the predicted area ({rows.size} x {cols.size} cells) holds no whole "
            f"{res:g} m block of the lattice")
    return GridSpec(res, int(b_c0), int(b_j1 - 1), int(b_c1 - b_c0),
                    int(b_j1 - b_j0), grid.crs)


def _blocks_of(values: np.ndarray, top: int, left: int, nrows: int, ncols: int,
               f: int) -> np.ndarray:
    """``(nrows·ncols, f²)`` cells of the blocks whose first cell is ``(top, left)``."""
    window = values[top:top + nrows * f, left:left + ncols * f]
    return window.reshape(nrows, f, ncols, f).swapaxes(1, 2).reshape(nrows * ncols, f * f)


def dense_displacement(epoch1: DenseEpoch, epoch2: DenseEpoch, resolution: float,
                       config: PipelineConfig, ulim: float | None = None,
                       progress: Progress | None = None) -> DenseDisplacement:
    """Displacement raster of R × R blocks from the dense rasters of both epochs.

    Each block is treated like a node square (2.1.4): per epoch, the median
    of ``uni − correction`` over its cells with ``u < ulim`` and
    ``|correction| <= max_correction``; undetermined where
    ``max_empty_fraction`` or more of its cells are empty in either epoch,
    where no cell passes in an epoch, or where a cell lacks a prediction.
    Blocks are aligned on the global lattice (edges on multiples of R).

    Parameters
    ----------
    epoch1, epoch2 : DenseEpoch
        On the same grid.
    resolution : float
        Block side R in metres: a whole multiple of the cell size, at least
        the node square (``config.square_size``, 1 m).
    config : PipelineConfig
        ``max_correction``, ``max_empty_fraction`` and the default ``ulim``.
    ulim : float, optional
        Overrides ``config.ulim``.
    progress : Progress, optional
        Reported and checked for cancellation between strips of blocks.

    Returns
    -------
    DenseDisplacement
        On the blocks that lie wholly inside the predicted area's bounding box.

    Raises
    ------
    ParameterError
        If the epochs' grids differ, R is not a whole multiple of the cell
        size or is below the node square, or no whole block is predicted.
    CancelledError
        If ``progress`` reports a cancel request.
    """
    progress = progress or Progress()
    ulim = check_ulim(config.ulim if ulim is None else ulim)
    grid = epoch1.uni.grid
    if epoch2.uni.grid != grid:
        raise ParameterError(f"the epochs' dense rasters lie on different grids: {grid} and "
                             f"{epoch2.uni.grid}")
    number = is_number(resolution)
    ratio = resolution / grid.res if number else math.nan
    f = round(ratio) if math.isfinite(ratio) else 0
    if f < 1 or abs(ratio - f) > 1e-9 * f or resolution < config.square_size * (1 - 1e-9):
        raise ParameterError(
            f"dense resolution must be a whole multiple of the {grid.res:g} m cell and at "
            f"least the {config.square_size:g} m node square, got {resolution!r}")
    predicted = epoch1.predicted & epoch2.predicted
    blocks = _block_grid(grid, predicted, f, float(resolution))
    top = grid.row0 - (blocks.row0 + 1) * f + 1
    left = blocks.col0 * f - grid.col0
    cells = f * f
    z = np.full((2, blocks.nrows, blocks.ncols), np.nan)
    strip = max(1, _MEDIAN_CELLS // (blocks.ncols * cells))
    for r0 in range(0, blocks.nrows, strip):
        n = min(strip, blocks.nrows - r0)
        at = (top + r0 * f, left, n, blocks.ncols, f)
        ok = _blocks_of(predicted, *at).all(axis=1)
        medians = []
        for epoch in (epoch1, epoch2):
            sparse = too_sparse(_blocks_of(epoch.observed, *at).sum(axis=1), cells, config)
            e = EpochCells.build(_blocks_of(epoch.uni.values, *at),
                                 _blocks_of(epoch.correction.values, *at),
                                 _blocks_of(epoch.log_variance.values, *at),
                                 config.max_correction, prefix=False)
            zi, _, used = median_of_passing(e, ulim)
            ok &= ~sparse & (used > 0)
            medians.append(zi)
        for i, zi in enumerate(medians):
            z[i, r0:r0 + n] = np.where(ok, zi, np.nan).reshape(n, blocks.ncols)
        progress.step((r0 + n) / blocks.nrows,
                      f"dense displacement: {r0 + n} of {blocks.nrows} block rows")
    return DenseDisplacement(Raster(z[0], blocks), Raster(z[1], blocks),
                             Raster(z[1] - z[0], blocks), ulim)


def node_cells(epoch: DenseEpoch, squares: NodeSquares, config: PipelineConfig) -> EpochCells:
    """A node's :class:`~core.displacement.EpochCells` taken out of dense rasters.

    A node whose square is not wholly predicted gets a ``NaN`` row, like a node
    that per-node inference skips.
    """
    if squares.grid != epoch.uni.grid:
        raise ParameterError("node squares must lie on the dense rasters' grid")
    correction = squares.take(epoch.correction.values, np.nan)
    log_variance = squares.take(epoch.log_variance.values, np.nan)
    partial = ~(np.isfinite(correction) & np.isfinite(log_variance)).all(axis=1)
    correction[partial] = np.nan
    log_variance[partial] = np.nan
    return EpochCells.build(squares.take(epoch.uni.values, np.nan), correction, log_variance,
                            config.max_correction)


def node_displacement(nodes: NodeGrid, squares: NodeSquares, epoch1: DenseEpoch,
                      epoch2: DenseEpoch, config: PipelineConfig,
                      ulim: float | None = None) -> Displacement:
    """Node results for any node lattice from the dense rasters, without re-inference.

    The result carries its per-cell predictions, so
    :func:`core.displacement.rethreshold` works on it as on a per-node run.

    Parameters
    ----------
    nodes : NodeGrid
    squares : NodeSquares
        ``NodeSquares.of(nodes, grid, config)`` on the dense rasters' grid.
    epoch1, epoch2 : DenseEpoch
    config : PipelineConfig
    ulim : float, optional
        Overrides ``config.ulim``.
    """
    counts = [squares.take(e.observed, False).sum(axis=1) for e in (epoch1, epoch2)]
    cells = (node_cells(epoch1, squares, config), node_cells(epoch2, squares, config))
    return unet_displacement(nodes, counts[0], counts[1], cells, config, ulim)
