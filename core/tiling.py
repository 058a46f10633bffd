"""Tiled, memory-bounded U-Net processing of a whole survey.

The node lattice is cut into square tiles of ``tile_size`` metres. A tile's
window is its node squares plus the context margin
(:attr:`core.config.PipelineConfig.margin`) plus a ``halo``, snapped outward
to whole sparse cells and cut to the run's ``uni`` grid, so it is a window of
that grid's lattice: the same cells with the same values. Each tile is
cleaned, smoothed and inferred on its own; the node rows are merged in node
order.

Every step is local except harmonic inpainting, whose fill of a gap depends
on the whole gap. A tile's result therefore equals the untiled one wherever
no gap in ``uni`` (a hole in the cloud, or the strip beyond the data's edge)
reaches from a node's context across the tile window's edge, i.e. for gaps
narrower than the halo; the large-gap solver's tolerance (1e-10 relative)
bounds the remaining difference to well below a micrometre.

Epochs reach the tiles through *sources*: an in-memory ``uni`` (one read of
a small survey, or :func:`core.comparison.compare`), a scratch file on
disk holding the survey's ``uni`` raster, filled in one streaming pass per
epoch and read back one window at a time, or, for COPC files, the file
itself, each window gridded from the octree nodes it overlaps. Either way
peak memory is set by the tile size and not by the survey size. Tiles run
in this process, in a pool of worker processes, or as Dask tasks.
"""

from __future__ import annotations

import logging
import math
import os
import resource
import shutil
import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pyproj import CRS

from core import gridding, reading
from core.config import PipelineConfig
from core.errors import EmptyDataError, OutputError, ParameterError
from core.grid import GridSpec, Raster
from core.nodes import NodeGrid, NodeSquares
from core.progress import Progress

log = logging.getLogger(__name__)

#: Side of the tiles when the survey does not fit in memory as one: a
#: 191 m window, about 2.9 GB per worker, 1.6x the cells of its core.
DEFAULT_TILE_SIZE = 150.0
#: Context beyond the margin, so gaps up to this wide are filled as untiled.
DEFAULT_HALO = 10.0
#: Peak resident bytes per window cell of one tile: both epochs' raw ``uni``
#: plus the outlier removal, inpainting and smoothing workspace of one epoch at
#: a time (measured: about 110 B traced by tracemalloc, 196 B of resident
#: memory per raster cell for a whole untiled run, allocator slack included).
BYTES_PER_CELL = 200
#: Extra bytes per window cell in dense mode: both epochs' cleaned ``uni``,
#: observed mask, dense correction and ``ln σ²``.
DENSE_BYTES_PER_CELL = 40
#: An automatic run stays untiled while its raster needs at most this much.
UNTILED_BUDGET = 4 * 2**30
#: Rows of the scratch raster written or scanned at once.
_ROW_BLOCK_BYTES = 64 * 2**20


@dataclass(frozen=True)
class Tiling:
    """How a run is cut into tiles and where the tiles run.

    Attributes
    ----------
    tile_size : float or None
        Side of a tile in metres, a whole multiple of the node spacing
        (rounded down to one); ``0`` keeps the survey as one tile; ``None``
        keeps it as one tile when its raster fits in :data:`UNTILED_BUDGET`
        and available memory, and uses :data:`DEFAULT_TILE_SIZE` otherwise.
    halo : float
        Context beyond the margin, in whole metres.
    workers : int or None
        Worker processes (or Dask workers of a ``"local"`` cluster); ``None``
        means the machine's cores. One runs the tiles in this process.
    scheduler : str or None
        ``None`` for local processes; ``"local"`` for a Dask ``LocalCluster``;
        otherwise the address of a Dask scheduler. Dask workers must see the
        scratch folder and the model at the same paths.
    scratch : path or None
        Folder for the scratch rasters of a tiled run (default: the system's
        temporary folder).
    """

    tile_size: float | None = None
    halo: float = DEFAULT_HALO
    workers: int | None = 1
    scheduler: str | None = None
    scratch: Path | None = None

    def __post_init__(self) -> None:
        if self.tile_size is not None and not (
                isinstance(self.tile_size, (int, float)) and math.isfinite(self.tile_size)
                and self.tile_size >= 0):
            raise ParameterError(
                f"tile size must be a number of metres >= 0 (0: one tile), got "
                f"{self.tile_size!r}")
        if not (isinstance(self.halo, (int, float)) and self.halo >= 0
                and float(self.halo).is_integer()):
            raise ParameterError(f"tile halo must be a whole number of metres >= 0, got {self.halo!r}")
        if self.workers is not None and not (isinstance(self.workers, int) and self.workers > 0):
            raise ParameterError(f"workers must be a positive integer, got {self.workers!r}")

    @property
    def worker_count(self) -> int:
        """Workers to start (the machine's cores when not set)."""
        return self.workers or os.cpu_count() or 1

    def to_record(self) -> dict:
        """Plain-JSON form for the run record."""
        return {"tile_size": self.tile_size, "halo": self.halo, "workers": self.worker_count,
                "scheduler": self.scheduler}


@dataclass(frozen=True)
class Tile:
    """One tile: its nodes (indices into the run's nodes), its window and its core.

    The cores (the area of the tile's node block, ``(xmin, ymin, xmax, ymax)``)
    partition the plane, so each dense-mode block belongs to one tile.
    """

    index: int
    nodes: np.ndarray
    window: GridSpec
    core: tuple[float, float, float, float]


def plan_tiles(nodes: NodeGrid, grid: GridSpec, config: PipelineConfig,
               tile_size: float | None, halo: float = DEFAULT_HALO) -> list[Tile]:
    """Cut the nodes into tiles with windows on ``grid``'s lattice.

    ``tile_size`` ``None`` or ``0`` gives one tile whose window is the whole
    grid (the untiled run). Tiles are ordered north to south, then west to east; tiles
    without nodes are dropped.
    """
    if not tile_size:
        return [Tile(0, np.arange(len(nodes)), grid, (-math.inf, -math.inf, math.inf, math.inf))]
    per_tile = max(1, int(math.floor(tile_size / nodes.spacing + 1e-9)))
    tx, ty = np.floor_divide(nodes.ix, per_tile), np.floor_divide(nodes.iy, per_tile)
    keys, owner = np.unique(np.stack([-ty, tx], axis=1), axis=0, return_inverse=True)
    owner = owner.ravel()
    f = config.sparse_factor
    reach = config.square_size / 2 + config.margin + halo
    tiles = []
    span = per_tile * nodes.spacing
    for t, (neg_ty, key_x) in enumerate(keys):
        members = np.flatnonzero(owner == t)
        x, y = nodes.x[members], nodes.y[members]
        # Snap outward to whole sparse cells (global indices), then cut to the grid.
        c0 = math.floor((x.min() - reach) / config.sparse_cell + 1e-9) * f
        c1 = math.ceil((x.max() + reach) / config.sparse_cell - 1e-9) * f
        r_south = math.floor((y.min() - reach) / config.sparse_cell + 1e-9) * f
        r_north = math.ceil((y.max() + reach) / config.sparse_cell - 1e-9) * f
        c0, c1 = max(c0, grid.col0), min(c1, grid.col0 + grid.ncols)
        r_south = max(r_south, grid.row0 + 1 - grid.nrows)
        r_north = min(r_north, grid.row0 + 1)
        if c0 >= c1 or r_south >= r_north:
            continue
        window = GridSpec(grid.res, c0, r_north - 1, c1 - c0, r_north - r_south, grid.crs)
        west = nodes.origin[0] + (key_x * per_tile - 0.5) * nodes.spacing
        south = nodes.origin[1] + (-neg_ty * per_tile - 0.5) * nodes.spacing
        tiles.append(Tile(len(tiles), members, window, (west, south, west + span, south + span)))
    return tiles


def window_slices(grid: GridSpec, window: GridSpec) -> tuple[slice, slice]:
    """Array slices ``(rows, cols)`` of ``window`` inside ``grid`` (same lattice)."""
    r0, c0 = grid.row0 - window.row0, window.col0 - grid.col0
    if r0 < 0 or c0 < 0 or r0 + window.nrows > grid.nrows or c0 + window.ncols > grid.ncols:
        raise ParameterError(f"window {window.bounds} does not lie on grid {grid.bounds}")
    return slice(r0, r0 + window.nrows), slice(c0, c0 + window.ncols)


@dataclass(frozen=True)
class MemorySource:
    """An epoch's ``uni`` held in memory (``NaN`` marks empty cells)."""

    values: np.ndarray
    grid: GridSpec

    def window(self, window: GridSpec, progress: Progress | None = None) -> np.ndarray:
        """A copy of the window's cells."""
        return self.values[window_slices(self.grid, window)].copy()


@dataclass(frozen=True)
class FileSource:
    """An epoch's ``uni`` in a scratch file: float64, row-major, ``+inf`` when empty.

    Only the path and grid travel to worker processes; each window is read
    with a short-lived memory map, so a process keeps no pages of the survey
    mapped between windows.
    """

    path: Path
    grid: GridSpec

    def _map(self, mode: str) -> np.memmap:
        return np.memmap(self.path, dtype=np.float64, mode=mode, shape=self.grid.shape)

    def window(self, window: GridSpec, progress: Progress | None = None) -> np.ndarray:
        """A copy of the window's cells, ``NaN`` where empty."""
        mapped = self._map("r")
        try:
            out = np.array(mapped[window_slices(self.grid, window)])
        finally:
            del mapped
        out[np.isinf(out)] = np.nan
        return out


@dataclass(frozen=True)
class CloudSource:
    """An epoch read from its COPC file one window at a time, with no scratch raster.

    Each window decodes only the octree nodes that overlap it (laspy's COPC
    hierarchy), so a worker reads its own tile straight from the file and the
    survey is never gridded as a whole. Only the file's description travels
    to worker processes.
    """

    info: reading.CloudInfo
    target_crs: CRS | None
    chunk_points: int

    def window(self, window: GridSpec, progress: Progress | None = None) -> np.ndarray:
        """The window's lowest point per cell, ``NaN`` where empty.

        ``progress`` is stepped (and its cancel check made) once per chunk.
        """
        try:
            return gridding.grid_cloud(self.info, window, target_crs=self.target_crs,
                                       chunk_points=self.chunk_points, progress=progress).z.values
        except EmptyDataError:
            # No point in this window: an empty tile, not an empty survey.
            return np.full(window.shape, np.nan)


class FileStore:
    """Builds a :class:`FileSource` from streamed point chunks (scatter-min to disk).

    Parameters
    ----------
    path : path
        File to create (overwritten).
    grid : GridSpec
        The run's ``uni`` grid.
    """

    def __init__(self, path: Path, grid: GridSpec) -> None:
        self.source = FileSource(Path(path), grid)
        self.points = 0
        rows = max(1, _ROW_BLOCK_BYTES // (8 * grid.ncols))
        block = np.full((rows, grid.ncols), np.inf)
        with open(path, "wb") as f:
            for start in range(0, grid.nrows, rows):
                f.write(block[:min(rows, grid.nrows - start)].tobytes())

    def add(self, z: np.ndarray, flat: np.ndarray) -> None:
        """Fold points with flat cell indices ``flat`` (``-1`` for off the grid)."""
        keep = flat >= 0
        mapped = self.source._map("r+")
        try:
            np.minimum.at(mapped.reshape(-1), flat[keep], z[keep])
        finally:
            # Unmapping leaves the writes in the page cache; :meth:`finish` syncs them once.
            del mapped
        self.points += int(np.count_nonzero(keep))

    def finish(self) -> None:
        """Write the raster through to the disk, for workers that read it over a network."""
        with open(self.source.path, "rb+") as f:
            os.fsync(f.fileno())

    def empty_fraction(self) -> float:
        """Share of the grid's cells that received no point."""
        grid = self.source.grid
        rows = max(1, _ROW_BLOCK_BYTES // (8 * grid.ncols))
        mapped = self.source._map("r")
        try:
            empty = sum(int(np.count_nonzero(np.isinf(mapped[s:s + rows])))
                        for s in range(0, grid.nrows, rows))
        finally:
            del mapped
        return empty / (grid.nrows * grid.ncols)


def check_scratch_space(folder: Path, grid: GridSpec, epochs: int = 2) -> None:
    """Refuse a tiled run whose scratch rasters would not fit on the disk."""
    need = epochs * 8 * grid.nrows * grid.ncols
    try:
        free = shutil.disk_usage(folder).free
    except OSError as exc:
        raise OutputError(f"scratch folder {folder}: {exc.strerror or exc}") from None
    if need > free:
        raise OutputError(
            f"the scratch rasters need {need / 2**30:.1f} GiB in {folder}, which has "
            f"{free / 2**30:.1f} GiB free; pass --scratch DIR on a larger disk")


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


def _libc():
    """glibc through ctypes, or ``None`` elsewhere (then the allocator is left alone)."""
    global _LIBC
    if _LIBC is None:
        import ctypes
        import ctypes.util

        try:
            _LIBC = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
            _LIBC.malloc_trim.argtypes = [ctypes.c_size_t]
            _LIBC.mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
        except (OSError, AttributeError):
            _LIBC = False
    return _LIBC or None


_LIBC = None
#: glibc's ``M_MMAP_THRESHOLD`` parameter number.
_M_MMAP_THRESHOLD = -3


def bound_allocator() -> None:
    """Keep freed tile rasters from piling up in the heap (glibc; once per process).

    glibc serves blocks below an adaptive threshold (up to 32 MB) from its
    heap and keeps them after they are freed; with rasters of varying sizes
    tile after tile the heap fragments and resident memory creeps up (to 3x
    the traced peak here). A fixed 1 MiB threshold maps every raster-sized
    block on its own, so it goes back to the system when freed.
    """
    global _BOUNDED
    libc = _libc()
    if libc is not None and not _BOUNDED:
        libc.mallopt(_M_MMAP_THRESHOLD, 1 << 20)
        _BOUNDED = True


_BOUNDED = False


def release_freed_memory() -> None:
    """Return the heap's free pages to the system after a tile (glibc)."""
    libc = _libc()
    if libc is not None:
        libc.malloc_trim(0)


def peak_rss() -> int:
    """High-water resident memory of this process's own address space, bytes.

    Linux's ``VmHWM``: ``getrusage``'s ``ru_maxrss`` also keeps the high-water
    mark of the process that forked this one (a GUI, a benchmark that has
    just written a survey), which says nothing about the run.
    """
    hwm = proc_bytes("/proc/self/status", "VmHWM")
    return hwm if hwm is not None else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def proc_bytes(path: str, key: str) -> int | None:
    """The ``key: N kB`` field of a Linux ``/proc`` file in bytes; ``None`` if unreadable."""
    try:
        with open(path, encoding="ascii") as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def determinable(cells1: np.ndarray, cells2: np.ndarray, fits: np.ndarray,
                 config: PipelineConfig) -> np.ndarray:
    """Nodes that some ``ulim`` could determine: patch on the grid, squares not half empty."""
    full = config.output_cells ** 2
    limit = config.max_empty_fraction * full
    return fits & ((full - cells1) < limit) & ((full - cells2) < limit)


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
    from core.outliers import remove_outliers
    from core.smoothing import hdgauss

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
        t0 = time.perf_counter()
        clean = remove_outliers(Raster(z, tile.window), config, progress.sub(base, base + 0.15))
        t1 = time.perf_counter()
        progress.sub(base + 0.15, base + 0.2).step(0.0, f"Gaussian smoothing, epoch {i}")
        net_input = hdgauss(clean.uni.values, config)
        t2 = time.perf_counter()
        c, lv, ep = predict_squares(net_input, squares, which, model, config, device,
                                progress.sub(base + 0.2, base + 0.5 if dense is None else 0.35))
        t3 = time.perf_counter()
        uni.append(squares.take(clean.uni.values, np.nan))
        corr.append(c)
        logvar.append(lv)
        epi.append(ep)
        for name, dt in (("outliers", t1 - t0), ("smoothing", t2 - t1), ("inference", t3 - t2)):
            seconds[f"{name}_epoch{i}"] = dt
        if dense is not None:
            from core.dense import DenseEpoch, predict_dense

            dc, dlv = predict_dense(Raster(net_input, tile.window), model, config, device,
                                    progress.sub(base + 0.35, base + 0.5))
            dense_epochs.append(DenseEpoch(clean.uni, np.isfinite(z), dc, dlv))
            seconds[f"dense_inference_epoch{i}"] = time.perf_counter() - t3
        del net_input, clean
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


# Worker-process state: the model, loaded once per process, and the cancel flag.
_WORKER: dict = {}


def _init_worker(model_path: str, config: PipelineConfig, threads: int | None,
                 cancel_event) -> None:
    import torch

    from core.pipeline import load_model

    if threads is not None:
        torch.set_num_threads(threads)
    loaded, device = load_model(Path(model_path), config)
    _WORKER.update(model=loaded.model, device=device, cancel=cancel_event,
                   key=(model_path, config.device))


def _worker_model(model_path: str, config: PipelineConfig, threads: int | None):
    """The model of this worker process, loading it on first use (Dask workers)."""
    if _WORKER.get("key") != (model_path, config.device):
        _init_worker(model_path, config, threads, None)
    return _WORKER["model"], _WORKER["device"]


def _run_in_worker(task: TileTask) -> TileResult:
    cancel = _WORKER.get("cancel")
    progress = Progress.of(None, cancel.is_set if cancel is not None else None)
    return task.run(_WORKER["model"], _WORKER["device"], progress)


def _run_on_dask(task: TileTask, model_path: str, threads: int | None,
                 cancel_name: str) -> TileResult:
    from distributed import Variable

    flag = Variable(cancel_name)

    def cancelled() -> bool:
        return bool(flag.get(timeout=5))

    model, device = _worker_model(model_path, task.config, threads)
    return task.run(model, device, Progress.of(None, cancelled))


def run_tiles(tasks: list[TileTask], tiling: Tiling, progress: Progress, *,
              model=None, device=None, model_path: Path | None = None,
              on_result: Callable[[TileResult], None] | None = None) -> list[TileResult]:
    """Run tile tasks serially, in worker processes, or on Dask.

    Serial runs use ``model`` on ``device``; parallel runs load the
    checkpoint at ``model_path`` once per worker. Progress counts finished
    tiles; a cancel request stops the pending tiles and the running ones at
    their next step.
    """
    workers = min(tiling.worker_count, len(tasks))
    if tiling.scheduler is not None:
        return _run_dask(tasks, tiling, progress, model_path)
    if workers <= 1:
        results = []
        for i, task in enumerate(tasks):
            sub = progress.sub(i / len(tasks), (i + 1) / len(tasks))
            results.append(task.run(model, device, sub))
        return results
    return _run_processes(tasks, workers, progress, model_path)


def _threads_per_worker(workers: int) -> int:
    return max(1, (os.cpu_count() or 1) // workers)


def _report(progress: Progress, done: int, total: int) -> None:
    progress.step(done / total, f"U-Net: {done} of {total} tiles done")


def _run_processes(tasks, workers: int, progress: Progress, model_path) -> list[TileResult]:
    import multiprocessing

    # spawn: a forked child would inherit torch's thread pools in an unusable state.
    ctx = multiprocessing.get_context("spawn")
    cancel = ctx.Event()
    results = []
    pool = ProcessPoolExecutor(
        workers, mp_context=ctx, initializer=_init_worker,
        initargs=(str(model_path), tasks[0].config, _threads_per_worker(workers), cancel))
    try:
        pending = {pool.submit(_run_in_worker, t) for t in tasks}
        _report(progress, 0, len(tasks))
        while pending:
            done, pending = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
            for future in done:
                results.append(future.result())
            if done:
                _report(progress, len(results), len(tasks))
            else:
                progress.check()
    except BaseException:
        cancel.set()
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    pool.shutdown(wait=True)
    return results


def _dask_client(tiling: Tiling):
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise ParameterError(
            f"--scheduler {tiling.scheduler} needs Dask: pip install -e \".[dask]\"") from None
    if tiling.scheduler == "local":
        cluster = LocalCluster(n_workers=tiling.worker_count, threads_per_worker=1,
                               processes=True, dashboard_address=None)
        return Client(cluster), cluster
    try:
        return Client(tiling.scheduler, timeout="10s"), None
    except OSError as exc:
        raise ParameterError(
            f"cannot reach the Dask scheduler at {tiling.scheduler!r}: {exc}") from None


def _run_dask(tasks, tiling: Tiling, progress: Progress, model_path) -> list[TileResult]:
    import uuid

    from distributed import Variable, as_completed

    client, cluster = _dask_client(tiling)
    try:
        flag = Variable(f"subsidence-cancel-{uuid.uuid4().hex}", client=client)
        flag.set(False)
        # A LocalCluster shares this machine's cores; remote workers keep torch's default.
        threads = _threads_per_worker(tiling.worker_count) if cluster is not None else None
        futures = client.map(_run_on_dask, tasks, model_path=str(model_path), threads=threads,
                             cancel_name=flag.name, pure=False)
        results = []
        _report(progress, 0, len(tasks))
        try:
            for future in as_completed(futures):
                results.append(future.result())
                _report(progress, len(results), len(tasks))
        except BaseException:
            flag.set(True)
            client.cancel(futures)
            raise
        return results
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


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

