"""Tiled, memory-bounded U-Net processing of a whole survey.

The node lattice is cut into square tiles of ``tile_size`` metres. A tile's
window is its node squares plus the context margin
(:attr:`core.config.PipelineConfig.margin`) plus a ``halo``, snapped outward
to whole sparse cells and cut to the run's ``uni`` grid, so it is a window of
that grid's lattice: the same cells with the same values. Each tile is
cleaned, smoothed and inferred on its own (:mod:`core.correction`); the node
rows are merged in node order.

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
import shutil
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
from pyproj import CRS

from core import gridding, reading
from core.config import PipelineConfig, is_count, is_number
from core.errors import EmptyDataError, OutputError, ParameterError
from core.grid import GridSpec
from core.nodes import NodeGrid
from core.progress import Progress

log = logging.getLogger(__name__)

#: Side of the tiles when the survey does not fit in memory as one: a
#: 191 m window, about 2.9 GB per worker, 1.6x the cells of its core.
DEFAULT_TILE_SIZE = 150.0
#: Context beyond the margin, so gaps up to this wide are filled as untiled.
DEFAULT_HALO = 10.0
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
        keeps it as one tile when its raster fits in :data:`core.memory.UNTILED_BUDGET`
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
                is_number(self.tile_size) and math.isfinite(self.tile_size)
                and self.tile_size >= 0):
            raise ParameterError(
                f"tile size must be a number of metres >= 0 (0: one tile), got "
                f"{self.tile_size!r}")
        if not (is_number(self.halo) and self.halo >= 0
                and float(self.halo).is_integer()):
            raise ParameterError(f"tile halo must be a whole number of metres >= 0, got {self.halo!r}")
        if self.workers is not None and not (is_count(self.workers) and self.workers > 0):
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


class TileJob(Protocol):
    """A tile's work as the executors see it (:class:`core.correction.TileTask`)."""

    config: PipelineConfig

    def run(self, model, device, progress: Progress):
        """Process the tile with ``model`` on ``device``; the result goes back to the caller."""


# Worker-process state: the model, loaded once per process, and the cancel flag.
_WORKER: dict = {}


def _init_worker(model_path: str, config: PipelineConfig, threads: int | None,
                 cancel_event) -> None:
    import torch

    from core.inference import load_model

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


def _run_in_worker(task: TileJob):
    cancel = _WORKER.get("cancel")
    progress = Progress.of(None, cancel.is_set if cancel is not None else None)
    return task.run(_WORKER["model"], _WORKER["device"], progress)


def _run_on_dask(task: TileJob, model_path: str, threads: int | None,
                 cancel_name: str):
    from distributed import Variable

    flag = Variable(cancel_name)

    def cancelled() -> bool:
        return bool(flag.get(timeout=5))

    model, device = _worker_model(model_path, task.config, threads)
    return task.run(model, device, Progress.of(None, cancelled))


def run_tiles(tasks: list[TileJob], tiling: Tiling, progress: Progress, *,
              model=None, device=None, model_path: Path | None = None) -> list:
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


def _run_processes(tasks, workers: int, progress: Progress, model_path) -> list:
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


def _run_dask(tasks, tiling: Tiling, progress: Progress, model_path) -> list:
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
