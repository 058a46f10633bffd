"""The U-Net step (paper, 2.1.2-2.1.4): per tile, the network input and the
network's corrections of each node square, then the node medians.

A tile's window of each epoch's raw ``uni`` is cleaned and smoothed
(:func:`core.smoothing.network_input`), the U-Net runs on the patch around
every node that some ``ulim`` could determine, and the tiles' node rows are
merged in node order into per-cell predictions (:class:`core.displacement.
EpochCells`) from which every ``ulim`` is a re-threshold. Tile planning,
window sources and the executors that run the tiles are :mod:`core.tiling`'s.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from core.calibration import scale_of
from core.config import PipelineConfig
from core.displacement import Displacement, EpochCells, too_sparse, unet_displacement
from core.errors import ParameterError
from core.grid import GridSpec, Raster
from core.memory import bound_allocator, check_memory, peak_rss, release_freed_memory
from core.nodes import NodeGrid, NodeSquares
from core.progress import Progress
from core.tiling import MemorySource, Tile, Tiling, plan_tiles, run_tiles, window_slices

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TileResult:
    """Node rows of one tile, in the order of :attr:`Tile.nodes`.

    Attributes
    ----------
    index : int
    nodes : ndarray of int
        Indices into the run's nodes.
    cells : (ndarray, ndarray)
        Non-empty raw ``uni`` cells of each node square, per epoch.
    uni, correction, log_variance, epistemic : (ndarray, ndarray)
        Per epoch, ``(n, output_cells²)`` cleaned ``uni``, correction,
        ``ln σ²`` and epistemic variance of each node's square (``NaN`` rows
        for nodes not inferred; epistemic ``None`` without test-time passes).
    seconds : dict
        Wall-clock seconds per stage inside the tile.
    peak_rss : int
        High-water resident memory of the process that ran the tile, bytes.
    dense : core.dense.DenseDisplacement or None
        Dense mode: the R-blocks whose centres lie in the tile's core (others ``NaN``).
    """

    index: int
    nodes: np.ndarray
    cells: tuple
    uni: tuple
    correction: tuple
    log_variance: tuple
    epistemic: tuple = (None, None)
    seconds: dict = field(default_factory=dict)
    peak_rss: int = 0
    dense: object = None


def determinable(cells1: np.ndarray, cells2: np.ndarray, fits: np.ndarray,
                 config: PipelineConfig) -> np.ndarray:
    """Nodes that some ``ulim`` could determine: patch on the grid, squares not half empty."""
    full = config.output_cells ** 2
    return fits & ~too_sparse(cells1, full, config) & ~too_sparse(cells2, full, config)


def process_tile(tile: Tile, nodes: NodeGrid, rasters: tuple[np.ndarray, np.ndarray],
                 config: PipelineConfig, model, device, progress: Progress,
                 dense: float | None = None) -> TileResult:
    """Outliers, smoothing and inference of one tile's window, for both epochs (2.1).

    ``rasters`` are the window's raw ``uni`` of each epoch (``NaN`` empty);
    ``nodes`` are the tile's nodes. With ``dense`` (a block side R in metres)
    the network also runs over the whole window (:mod:`core.dense`) and the
    tile returns the displacement of the R-blocks centred in its core.
    """
    from core.inference import predict_squares
    from core.smoothing import network_input

    bound_allocator()
    seconds: dict[str, float] = {}
    squares = NodeSquares.of(nodes, tile.window, config)
    cells = tuple((squares.take(np.isfinite(z), False)).sum(axis=1) for z in rasters)
    which = determinable(*cells, squares.fits, config)
    n, side = len(nodes), config.output_cells ** 2
    empty = np.full((n, side), np.nan, dtype=np.float32)
    uni, corr, logvar, epi, dense_epochs = [], [], [], [], []
    work = which.any() or (dense is not None and all(np.isfinite(z).any() for z in rasters))
    for i, z in enumerate(rasters, start=1):
        if not work:
            uni.append(empty.astype(np.float64))
            corr.append(empty)
            logvar.append(empty)
            epi.append(None if config.epistemic == "none" else empty)
            continue
        base = (i - 1) / 2
        prepared = network_input(Raster(z, tile.window), config, progress.sub(base, base + 0.2),
                                 f"epoch {i}")
        clean, net_input = prepared.clean, prepared.hdgauss
        t2 = time.perf_counter()
        c, lv, ep = predict_squares(net_input, squares, which, model, config, device,
                                progress.sub(base + 0.2, base + 0.5 if dense is None else 0.35))
        t3 = time.perf_counter()
        uni.append(squares.take(clean.values, np.nan))
        corr.append(c)
        logvar.append(lv)
        epi.append(ep)
        for name, dt in (*prepared.seconds.items(), ("inference", t3 - t2)):
            seconds[f"{name}_epoch{i}"] = dt
        if dense is not None:
            from core.dense import DenseEpoch, predict_dense

            dc, dlv = predict_dense(Raster(net_input, tile.window), model, config, device,
                                    progress.sub(base + 0.35, base + 0.5))
            dense_epochs.append(DenseEpoch(clean, np.isfinite(z), dc, dlv))
            seconds[f"dense_inference_epoch{i}"] = time.perf_counter() - t3
        del net_input, clean, prepared
    piece = _dense_piece(tile, dense_epochs, dense, config) if dense_epochs else None
    release_freed_memory()
    return TileResult(tile.index, tile.nodes, cells, tuple(uni), tuple(corr), tuple(logvar),
                      tuple(epi), seconds, peak_rss(), piece)


def _dense_piece(tile: Tile, epochs: list, resolution: float, config: PipelineConfig):
    """The tile's dense displacement, cut to the blocks centred in its core."""
    from dataclasses import replace as _replace

    from core.dense import dense_displacement

    d = dense_displacement(*epochs, resolution, config)
    g = d.dz.grid
    x0, y0, x1, y1 = g.bounds
    cx = x0 + (np.arange(g.ncols) + 0.5) * g.res
    cy = y1 - (np.arange(g.nrows) + 0.5) * g.res
    west, south, east, north = tile.core
    inside = ((cy >= south) & (cy < north))[:, None] & ((cx >= west) & (cx < east))[None, :]
    return _replace(d, **{k: Raster(np.where(inside, getattr(d, k).values, np.nan), g)
                          for k in ("z1", "z2", "dz")})


def _subset(nodes: NodeGrid, which: np.ndarray) -> NodeGrid:
    return NodeGrid(nodes.ix[which], nodes.iy[which], nodes.spacing, nodes.origin, nodes.crs)


@dataclass(frozen=True)
class TileTask:
    """A tile as it travels to a worker: everything but the model."""

    tile: Tile
    nodes: NodeGrid
    sources: tuple
    config: PipelineConfig
    dense: float | None = None

    def rasters(self, progress: Progress | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The window's raw ``uni`` of each epoch (``progress`` as for the sources)."""
        return tuple(s.window(self.tile.window, progress) for s in self.sources)

    def run(self, model, device, progress: Progress) -> TileResult:
        """Read the window of each epoch and process the tile (:func:`process_tile`)."""
        progress.step(0.0, f"Reading tile {self.tile.index + 1}")
        t0 = time.perf_counter()
        rasters = self.rasters(progress.sub(0.0, 0.0))
        seconds = time.perf_counter() - t0
        result = process_tile(self.tile, self.nodes, rasters, self.config, model, device,
                              progress, self.dense)
        result.seconds["read_windows"] = seconds
        return result

    def detached(self) -> TileTask:
        """This task with in-memory sources cut to its window, to send to a worker."""
        sources = tuple(MemorySource(s.window(self.tile.window), self.tile.window)
                        if isinstance(s, MemorySource) else s for s in self.sources)
        return TileTask(self.tile, self.nodes, sources, self.config, self.dense)


def tile_tasks(tiles: list[Tile], nodes: NodeGrid, sources, config: PipelineConfig,
               dense: float | None = None) -> list[TileTask]:
    """One task per tile, carrying its own nodes."""
    return [TileTask(t, _subset(nodes, t.nodes), tuple(sources), config, dense) for t in tiles]


@dataclass(frozen=True)
class UNetOutput:
    """What the tiled U-Net step produces.

    Attributes
    ----------
    displacement : Displacement
    dense : core.dense.DenseDisplacement or None
        Dense mode's R-block displacement raster, masked to the region.
    tiling : dict
        The tile layout and the workers' peak memory, for the run record.
    """

    displacement: Displacement
    dense: object
    tiling: dict


def plan_unet_tiles(nodes: NodeGrid, grid: GridSpec, config: PipelineConfig, tiling: Tiling,
                    dense: float | None = None) -> list[Tile]:
    """The tiles of a U-Net run; refused, before any reading, when they would not fit in memory."""
    tiles = plan_tiles(nodes, grid, config, tiling.tile_size, tiling.halo)
    if tiles:
        largest = max(tiles, key=lambda t: t.window.nrows * t.window.ncols).window
        check_memory(largest, config, min(tiling.worker_count, len(tiles)), dense is not None)
    return tiles


def unet_tiles(prep, config: PipelineConfig, loaded, device, progress: Progress,
               timer, tiling: Tiling | None = None, model_path: Path | None = None,
               dense: float | None = None, tiles: list[Tile] | None = None) -> UNetOutput:
    """Outliers, smoothing and inference of both epochs, tile by tile, then node medians (2.1).

    ``tiling`` (default: one tile, in this process) says how the nodes are cut
    and where tiles run; parallel workers load ``model_path``. ``dense`` (a
    block side in metres) adds dense mode's displacement raster. ``tiles``
    are those of :func:`plan_unet_tiles` (planned here when not given). ``prep``
    is a :class:`core.pipeline.Prepared`, ``timer`` a :class:`core.pipeline.Timer`.
    """
    tiling = tiling or Tiling()
    if tiles is None:
        tiles = plan_unet_tiles(prep.nodes, prep.grid, config, tiling, dense)
    workers = min(tiling.worker_count, len(tiles))
    parallel = tiling.scheduler is not None or workers > 1
    if parallel and model_path is None:
        raise ParameterError("parallel tiles need the model's checkpoint path")
    log.info("%d tile(s) of %s m, %d worker(s)", len(tiles), tiling.tile_size or "one", workers)
    tasks = tile_tasks(tiles, prep.nodes, prep.sources, config, dense)
    if parallel:
        tasks = [t.detached() for t in tasks]
    with timer("tiles"):
        results = run_tiles(tasks, tiling, progress, model=loaded.model if loaded else None,
                            device=device, model_path=model_path)
    for r in results:
        for name, seconds in r.seconds.items():
            timer.seconds[name] = timer.seconds.get(name, 0.0) + seconds
    record = {**tiling.to_record(), "tiles": len(tiles),
              "worker_peak_rss_bytes": max((r.peak_rss for r in results), default=0)}
    with timer("displacement"):
        (cells1, cells2), arrays = merge(results, len(prep.nodes), config)
        u_scale = scale_of(loaded.training, config.epistemic) if loaded else 1.0
        cells = tuple(EpochCells.build(*a[:3], config.max_correction, a[3], u_scale)
                      for a in arrays)
        result = unet_displacement(prep.nodes, cells1, cells2, cells, config)
        dense_result = merge_dense(results, prep.grid, prep.region.geometry) if dense else None
    return UNetOutput(result, dense_result, record)


def unet_step(prep, config: PipelineConfig, loaded, device, progress: Progress,
              timer, tiling: Tiling | None = None,
              model_path: Path | None = None) -> Displacement:
    """The node displacements of :func:`unet_tiles`."""
    return unet_tiles(prep, config, loaded, device, progress, timer, tiling,
                      model_path).displacement


def merge(results: list[TileResult], n_nodes: int, config: PipelineConfig):
    """Node-ordered ``cells`` and per-epoch ``(uni, correction, log_variance, epistemic)`` arrays.

    ``epistemic`` is ``None`` when the run made no test-time passes.
    """
    side = config.output_cells ** 2
    cells = [np.zeros(n_nodes, dtype=np.int64) for _ in range(2)]
    arrays = [[np.full((n_nodes, side), np.nan, dtype=dt)
               for dt in (np.float64, np.float32, np.float32, np.float32)] for _ in range(2)]
    seen = np.zeros(n_nodes, dtype=bool)
    for r in results:
        if seen[r.nodes].any():
            raise ParameterError(f"tile {r.index} repeats nodes of another tile")
        seen[r.nodes] = True
        for e in range(2):
            cells[e][r.nodes] = r.cells[e]
            arrays[e][0][r.nodes] = r.uni[e]
            arrays[e][1][r.nodes] = r.correction[e]
            arrays[e][2][r.nodes] = r.log_variance[e]
            if r.epistemic[e] is not None:
                arrays[e][3][r.nodes] = r.epistemic[e]
    if config.epistemic == "none":
        for a in arrays:
            a[3] = None
    return tuple(cells), tuple(tuple(a) for a in arrays)


def merge_dense(results: list[TileResult], grid: GridSpec, region_geometry):
    """The tiles' dense pieces pasted onto one R-block raster, masked to the region.

    Returns a :class:`core.dense.DenseDisplacement` on the R-blocks covering
    ``grid``, or ``None`` when no tile produced one.
    """
    from dataclasses import replace as _replace

    import shapely

    pieces = [r.dense for r in results if r.dense is not None]
    if not pieces:
        return None
    res = pieces[0].dz.grid.res
    out = GridSpec.covering(*grid.bounds, res, grid.crs)
    values = {k: np.full(out.shape, np.nan) for k in ("z1", "z2", "dz")}
    for p in pieces:
        rows, cols = window_slices(out, p.dz.grid)
        for k, v in values.items():
            part = getattr(p, k).values
            target = v[rows, cols]
            np.copyto(target, part, where=np.isfinite(part))
    x0, y0, x1, y1 = out.bounds
    cx = x0 + (np.arange(out.ncols) + 0.5) * res
    cy = y1 - (np.arange(out.nrows) + 0.5) * res
    xx, yy = np.meshgrid(cx, cy)
    inside = shapely.contains_xy(region_geometry, xx, yy)
    return _replace(pieces[0], **{k: Raster(np.where(inside, v, np.nan), out)
                                  for k, v in values.items()})

