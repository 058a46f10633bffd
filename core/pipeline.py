"""One displacement run, from two LAS/LAZ epochs and a region to node results.

This module only orders the steps; each step lives in the module named after
it. Cheap checks (files, CRSs, region, overlap, model) run before any long
work, so bad input fails in well under a second.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import math
import platform
import tempfile
import time
from dataclasses import dataclass, field, replace
from importlib import metadata
from pathlib import Path

import numpy as np
from pyproj import CRS

import core
from core import gridding, memory, reading
from core.calibration import scale_of
from core.config import FILTER_METHODS, PipelineConfig, is_number
from core.correction import plan_unet_tiles, unet_tiles
from core.displacement import Displacement, baseline_displacement
from core.errors import EmptyDataError, ParameterError
from core.grid import GridSpec
from core.gridding import UniAccumulator
from core.inference import DEFAULT_MODEL, load_model
from core.memory import BYTES_PER_CELL, MEMORY_SHARE, UNTILED_BUDGET, available_memory, peak_rss
from core.nodes import NodeGrid, NodeSquares, Region, make_nodes, read_region
from core.progress import CancelCheck, Progress, ProgressCallback
from core.tiling import (DEFAULT_TILE_SIZE, CloudSource, FileStore, MemorySource, Tiling,
                         check_scratch_space)

log = logging.getLogger(__name__)


_VERSIONED = ("numpy", "scipy", "laspy", "lazrs", "pyproj", "shapely", "rasterio", "torch")


@dataclass(frozen=True)
class RunResult:
    """Everything a front end needs after a run.

    Attributes
    ----------
    displacement : Displacement
        Node results; re-threshold with :func:`core.displacement.rethreshold`.
    crs : pyproj.CRS or None
        Working horizontal CRS of the results.
    region : Region
    record : dict
        The run record (inputs, parameters, versions, model, timings).
    dense : core.dense.DenseDisplacement or None
        Dense mode's R-block displacement raster (``run(dense=R)``).
    """

    displacement: Displacement
    crs: CRS | None
    region: Region
    record: dict = field(repr=False)
    dense: object = None


class Timer:
    """Accumulates wall-clock seconds per named stage."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    @contextlib.contextmanager
    def __call__(self, name: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - t0


def versions() -> dict[str, str]:
    """Versions of the engine and the libraries that shape its results."""
    out = {"subsidence": core.__version__, "python": platform.python_version()}
    for name in _VERSIONED:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def raster_grid(nodes: NodeGrid, data_extent, config: PipelineConfig,
                crs: CRS | None, margin: float | None = None) -> GridSpec:
    """The ``uni`` grid: node squares plus the context margin, cut to the data.

    Cutting to the data (plus the margin) keeps empty ground beyond the cloud
    out of the raster, where it would only cost memory and inpainting time;
    nodes out there lie outside the data anyway. Edges fall on whole sparse
    cells so the 1 m blocks of outlier removal line up.
    """
    margin = config.margin if margin is None else margin
    pad = config.square_size / 2 + margin
    xmin = max(nodes.x.min() - pad, data_extent[0] - margin)
    ymin = max(nodes.y.min() - pad, data_extent[1] - margin)
    xmax = min(nodes.x.max() + pad, data_extent[2] + margin)
    ymax = min(nodes.y.max() + pad, data_extent[3] + margin)
    if xmin >= xmax or ymin >= ymax:
        raise EmptyDataError(
            f"no node of the region lies within {margin} m of the data ({_box(data_extent)})")
    return GridSpec.covering(xmin, ymin, xmax, ymax, config.cell_size, crs,
                             align=config.sparse_cell)


def tile_size_for(grid: GridSpec, config: PipelineConfig, tiling: Tiling) -> float | None:
    """The tile size a U-Net run uses: ``None`` (one tile) when the raster fits."""
    if tiling.tile_size is not None:
        return tiling.tile_size or None
    need = grid.nrows * grid.ncols * BYTES_PER_CELL
    if need <= min(UNTILED_BUDGET, MEMORY_SHARE * available_memory()):
        return None
    return DEFAULT_TILE_SIZE


def _overlap(a, b) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def check_epoch_overlap(extent1, extent2) -> tuple[float, float, float, float]:
    """Refuse epochs whose extents do not overlap; return the extent both cover."""
    if not _overlap(extent1, extent2):
        raise EmptyDataError(
            f"the epochs do not overlap: epoch 1 covers {_box(extent1)}, epoch 2 {_box(extent2)}")
    return (max(extent1[0], extent2[0]), max(extent1[1], extent2[1]),
            min(extent1[2], extent2[2]), min(extent1[3], extent2[3]))


def _check_coverage(extent1, extent2, region: Region) -> tuple[float, float, float, float]:
    """Refuse epochs that do not overlap, or a region outside the data, before reading.

    Returns the extent both epochs cover.
    """
    common = check_epoch_overlap(extent1, extent2)
    for i, ext in ((1, extent1), (2, extent2)):
        if not _overlap(ext, region.geometry.bounds):
            raise EmptyDataError(
                f"the region {_box(region.geometry.bounds)} lies outside the data of epoch {i} "
                f"({_box(ext)})")
    return common


def _box(b) -> str:
    return f"x {b[0]:.2f}..{b[2]:.2f}, y {b[1]:.2f}..{b[3]:.2f}"


def uncertainty_record(config: PipelineConfig, training: dict) -> dict:
    """What ``u`` means in a run: its parts, the test-time passes and the calibration factor."""
    from core.inference import frames

    passes = len(frames(config.epistemic))
    return {"epistemic": config.epistemic, "passes": passes,
            "u_scale": scale_of(training, config.epistemic),
            "formula": "u = u_scale * sqrt(mean exp(y2) + var(correction))" if passes > 1
            else "u = u_scale * sqrt(exp(y2))"}


def filter_parts(method: str, params=None):
    """The parameters (defaults when ``params`` is None) and ground filter of a method."""
    from core.ground_filters import FILTERS

    chosen = FILTERS[method]
    if params is None:
        params = chosen.params()
    elif not isinstance(params, chosen.params):
        raise ParameterError(
            f"method {method!r} takes {chosen.params.__name__}, got {type(params).__name__}")
    return params, chosen.ground


def filter_margin(config: PipelineConfig, params) -> float:
    """Margin a filter needs around the node squares (SMRF's largest window, if larger)."""
    return max(config.margin, float(getattr(params, "max_window", 0.0)))


def _grid_epoch(info, epoch_crs, grid: GridSpec, config: PipelineConfig, progress: Progress,
                owner: np.ndarray | None, keep_all: bool, label: str, store: FileStore | None):
    """Stream one epoch onto the grid, in memory or into a scratch ``store``.

    Also collects, for the square medians, the ``(node, z)`` of the points in
    node squares (``owner`` given) or every point ``(x, y, z)`` for a ground
    filter (``keep_all``). Returns ``(source, stats, square counts or None, points)``.
    """
    acc = UniAccumulator(grid) if store is None else store
    kept = []
    if keep_all:
        for x, y, z in reading.read_points(info, bbox=grid.bounds, target_crs=epoch_crs,
                                           chunk_points=config.chunk_points,
                                           progress=progress):
            acc.add(z, acc.cell_index(x, y))
            kept.append((x, y, z))
    else:
        # Without the coordinates, cells come straight from the stored integers.
        for flat, z in gridding.cloud_cells(info, grid, target_crs=epoch_crs,
                                            chunk_points=config.chunk_points,
                                            progress=progress):
            acc.add(z, flat)
            if owner is not None:
                who = owners_of(owner, flat)
                keep = who >= 0
                kept.append((who[keep], z[keep]))
    if store is None:
        uni = acc.result()
        source, on_grid, empty = MemorySource(uni.z.values, grid), uni.points, uni.empty
    else:
        store.finish()
        source, on_grid, empty = store.source, store.points, None
    if on_grid == 0:
        raise EmptyDataError(f"{label}: no point falls inside the region's raster {_box(grid.bounds)}")
    stats = {"points_on_grid": on_grid,
             "empty_cells_fraction": float(empty.mean()) if empty is not None
             else store.empty_fraction()}
    points = None
    if keep_all or owner is not None:
        width = 3 if keep_all else 2
        points = tuple(np.concatenate([k[i] for k in kept]) if kept else np.zeros(0)
                       for i in range(width))
    return source, stats, empty, points


def owners_of(owner: np.ndarray, flat: np.ndarray) -> np.ndarray:
    """Node owning each flat cell index (``-1`` for none or off the grid)."""
    who = np.full(flat.shape, -1, dtype=np.int32)
    inside = flat >= 0
    who[inside] = owner.ravel()[flat[inside]]
    return who


@dataclass(frozen=True)
class Prepared:
    """Both epochs read onto one grid: what every method starts from.

    Attributes
    ----------
    infos : (CloudInfo, CloudInfo)
    epochs : reading.EpochCRS
    region : Region
    nodes : NodeGrid
    grid : GridSpec
    squares : NodeSquares
    sources : (MemorySource or FileSource, ...)
        Each epoch's raw ``uni`` (``NaN``/``inf`` empty), read back per tile.
    stats : (dict, dict)
        Per epoch, ``points_on_grid`` and ``empty_cells_fraction``.
    cells : (ndarray, ndarray) or None
        Non-empty ``uni`` cells of each node square, per epoch (in-memory runs;
        tiled runs count them per tile).
    points : tuple or None
        Per epoch, ``(node, z)`` of the square points (method ``none``) or all
        points ``(x, y, z)`` (ground filters); ``None`` for the U-Net.
    """

    infos: tuple
    epochs: object
    region: Region
    nodes: NodeGrid
    grid: GridSpec
    squares: NodeSquares
    sources: tuple
    stats: tuple
    cells: tuple | None
    points: tuple | None

    @functools.cached_property
    def _owner(self) -> np.ndarray:
        return self.squares.owner()

    def square_points(self, x: np.ndarray, y: np.ndarray, z: np.ndarray,
                      keep: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``(node, z)`` of the points (those of the ``keep`` mask) in a node square (2.2).

        The ground filters' node elevation is the median of these per node.
        """
        if keep is not None:
            x, y, z = x[keep], y[keep], z[keep]
        who = owners_of(self._owner, gridding.flat_cells(self.grid, x, y))
        inside = who >= 0
        return who[inside], z[inside]


@dataclass(frozen=True)
class CheckedInputs:
    """What the cheap checks found, before any point is read.

    Attributes
    ----------
    infos : (reading.CloudInfo, reading.CloudInfo)
    epochs : reading.EpochCRS
        The working CRS and whether epoch 2 is reprojected.
    region : Region
    nodes : NodeGrid
    grid : GridSpec
        The ``uni`` raster covering the node squares and their context.
    """

    infos: tuple
    epochs: reading.EpochCRS
    region: Region
    nodes: NodeGrid
    grid: GridSpec


def check_inputs(epoch1, epoch2, region, config: PipelineConfig, *, crs=None, region_crs=None,
                 margin: float | None = None, check_memory: bool = True) -> CheckedInputs:
    """The cheap checks: headers, CRSs, region, overlap, nodes, raster and memory.

    Nothing is read beyond the headers. ``check_memory=False`` leaves the memory check to the caller (tiled runs
    check their tiles instead of the whole raster).
    """
    info1 = reading.inspect_cloud(epoch1, crs_override=crs)
    info2 = reading.inspect_cloud(epoch2, crs_override=crs)
    for i, info in ((1, info1), (2, info2)):
        if info.point_count == 0:
            raise EmptyDataError(f"epoch {i} ({info.path}) holds no points")
    epochs = reading.reconcile_crs(info1, info2)
    # Assumptions about the CRS are said at once, not only in run.json.
    for warning in epochs.warnings:
        log.warning(warning)
    reg = read_region(region, epochs.crs, region_crs)
    common = _check_coverage(reading.extent_in(info1, epochs.crs),
                             reading.extent_in(info2, epochs.crs), reg)
    nodes = make_nodes(reg, config)
    grid = raster_grid(nodes, common, config, epochs.crs, margin)
    if check_memory:
        memory.check_memory(grid, config)
    return CheckedInputs((info1, info2), epochs, reg, nodes, grid)


def prepare(checked: CheckedInputs, config: PipelineConfig, *, collect: str | None, progress: Progress,
            timer: Timer, scratch: Path | None = None) -> Prepared:
    """Read both epochs onto the grid of :func:`check_inputs`.

    ``collect`` is ``"squares"`` (points in node squares), ``"all"`` or ``None``.
    With a ``scratch`` folder (tiled U-Net runs, ``collect=None``), ``uni``
    goes to files there instead of memory, and COPC epochs are not read here
    at all: each tile reads its window from the file (:class:`CloudSource`).
    """
    infos, epochs, reg, nodes, grid = (checked.infos, checked.epochs, checked.region,
                                       checked.nodes, checked.grid)
    log.info("%d nodes in a %d x %d cell raster (%s)", len(nodes), grid.nrows, grid.ncols,
             epochs.crs.name if epochs.crs else "no CRS")
    if scratch is not None and collect is not None:
        raise ParameterError(f"a scratch-file run collects no points, got collect={collect!r}")
    squares = NodeSquares.of(nodes, grid, config)
    owner = squares.owner() if collect == "squares" else None
    sources, stats, cells, points = [], [], [], []
    for i, info in enumerate(infos, start=1):
        if scratch is not None and info.copc:
            sources.append(_copc_source(info, epochs.crs, grid, config, f"epoch {i}"))
            stats.append({"read_per_tile": True})
            continue
        store = None if scratch is None else FileStore(Path(scratch) / f"uni{i}.f64", grid)
        with timer(f"grid_epoch{i}"):
            source, stat, empty, pts = _grid_epoch(
                info, epochs.crs, grid, config, progress.sub((i - 1) / 2, i / 2), owner,
                collect == "all", f"epoch {i} ({info.path})", store)
        sources.append(source)
        stats.append(stat)
        points.append(pts)
        if empty is not None:
            cells.append((squares.take(~empty, False)).sum(axis=1))
    return Prepared(infos, epochs, reg, nodes, grid, squares, tuple(sources), tuple(stats),
                    tuple(cells) if cells else None, tuple(points) if collect else None)


def _copc_source(info, epoch_crs, grid: GridSpec, config: PipelineConfig,
                 label: str) -> CloudSource:
    """A COPC epoch to be read tile by tile, refused now if no point can reach the grid."""
    if reading.copc_points_in(info, grid.bounds, epoch_crs) == 0:
        raise EmptyDataError(f"{label} ({info.path}): no point falls inside the region's "
                             f"raster {_box(grid.bounds)}")
    return CloudSource(info, epoch_crs, config.chunk_points)


def filter_step(prep: Prepared, config: PipelineConfig, method: str, params,
                progress: Progress, timer: Timer) -> Displacement:
    """Median of the ground points of a filter in each node square (2.2)."""
    params, ground_fn = filter_parts(method, params)
    square_points = []
    for i, (x, y, z) in enumerate(prep.points, start=1):
        with timer(f"{method}_epoch{i}"):
            ground = ground_fn(x, y, z, params, progress.sub((i - 1) / 2, i / 2))
        square_points.append(prep.square_points(x, y, z, ground))
    with timer("displacement"):
        return baseline_displacement(prep.nodes, *prep.cells, *square_points, config, method)


def run(epoch1: str | Path, epoch2: str | Path, region: str | Path,
        config: PipelineConfig | None = None, *, model: str | Path | None = None,
        ground_filter=None, crs: str | None = None, region_crs: str | None = None,
        tiling: Tiling | None = None, dense: float | None = None,
        progress: ProgressCallback | None = None, cancelled: CancelCheck | None = None
        ) -> RunResult:
    """Compute node displacements between two epochs.

    Parameters
    ----------
    epoch1, epoch2 : path
        LAS or LAZ files of the two epochs.
    region : path or str
        Region polygon (see :func:`core.nodes.read_region`).
    config : PipelineConfig, optional
        Parameters; the paper's defaults when omitted. ``config.method`` picks
        the method.
    model : path, optional
        U-Net checkpoint; the shipped default when omitted (method ``unet`` only).
    ground_filter : SMRFParams, CSFParams or ATINParams, optional
        Settings of the ground filter of methods ``smrf``, ``csf``, ``atin``
        (their defaults when omitted).
    crs : str, optional
        CRS to assume for epochs whose files carry none (or override theirs).
    region_crs : str, optional
        CRS of the region polygon when its file does not say.
    tiling : Tiling, optional
        Tiles, workers and scheduler of a U-Net run (default: automatic tile
        size, one process). The other methods run untiled.
    dense : float, optional
        Dense mode (U-Net only): also run the network over whole tiles and
        return a displacement raster of ``dense`` × ``dense`` m blocks
        (:mod:`core.dense`), a whole multiple of the cell, 1 m to the margin.
    progress : callable, optional
        ``progress(fraction, message)``.
    cancelled : callable, optional
        Returns true to stop; the run then raises :class:`~core.errors.CancelledError`.

    Returns
    -------
    RunResult
    """
    config = config or PipelineConfig()
    tiling = tiling or Tiling()
    prog = Progress.of(progress, cancelled)
    timer = Timer()
    t_start = time.perf_counter()
    method = config.method
    params = filter_parts(method, ground_filter)[0] if method in FILTER_METHODS else None
    if dense is not None:
        _check_dense(dense, config)

    with timer("inspect"):
        prog.step(0.0, "Reading headers")
        checked = check_inputs(epoch1, epoch2, region, config, crs=crs, region_crs=region_crs,
                               margin=filter_margin(config, params) if params else None,
                               check_memory=method != "unet")
        loaded = device = tiled = tiles = None
        if method == "unet":
            nodes, grid = checked.nodes, checked.grid
            tiling = replace(tiling, tile_size=tile_size_for(grid, config, tiling))
            tiles = plan_unet_tiles(nodes, grid, config, tiling, dense)
            if tiling.tile_size is not None:
                tiled = Path(tiling.scratch or tempfile.gettempdir())
                check_scratch_space(tiled, grid, epochs=sum(not i.copc for i in checked.infos))
            loaded, device = load_model(model, config)

    collect = {"unet": None, "none": "squares"}.get(method, "all")
    read_share = 0.5 if method == "unet" else 0.8
    rest = prog.sub(read_share, 0.99)
    model_record = dense_result = None
    tiling_record: dict = {}
    with contextlib.ExitStack() as stack:
        scratch = None
        if tiled is not None:
            scratch = Path(stack.enter_context(
                tempfile.TemporaryDirectory(prefix="subsidence-", dir=tiled)))
        prep = prepare(checked, config, collect=collect, progress=prog.sub(0.02, read_share),
                       timer=timer, scratch=scratch)
        if method == "unet":
            model_path = Path(model) if model else DEFAULT_MODEL
            output = unet_tiles(prep, config, loaded, device, rest, timer, tiling, model_path,
                                dense, tiles)
            result, dense_result, tiling_record = output.displacement, output.dense, output.tiling
            model_record = {"path": str(model_path), **loaded.identity,
                            "architecture": loaded.architecture,
                            "input_convention": loaded.input_convention,
                            "training": loaded.training, "device": str(device),
                            "precision": config.precision,
                            "uncertainty": uncertainty_record(config, loaded.training)}
        elif method == "none":
            with timer("displacement"):
                result = baseline_displacement(prep.nodes, *prep.cells, *prep.points, config)
        else:
            result = filter_step(prep, config, method, params, rest, timer)
    prog.step(1.0, "Done")
    record = _record(prep, config, params, model_record, timer, t_start, result)
    record["tiling"] = tiling_record or None
    record["memory"] = {"peak_rss_bytes": max(peak_rss(),
                                              tiling_record.get("worker_peak_rss_bytes", 0))}
    if dense_result is not None:
        record["dense"] = {"resolution_m": dense, "ulim": dense_result.ulim,
                           "shape": list(dense_result.dz.grid.shape),
                           "determined_blocks": int(np.isfinite(dense_result.dz.values).sum())}
    return RunResult(result, prep.epochs.crs, prep.region, record, dense_result)


def _check_dense(resolution, config: PipelineConfig) -> None:
    """Refuse a dense-mode block side the tiles cannot produce."""
    if config.method != "unet":
        raise ParameterError(f"dense mode needs method unet, got {config.method!r}")
    number = is_number(resolution) and math.isfinite(resolution)
    ratio = resolution / config.cell_size if number else math.nan
    if not (number and config.square_size <= resolution <= config.margin
            and abs(ratio - round(ratio)) < 1e-9 * max(ratio, 1)):
        raise ParameterError(
            f"dense resolution must be a whole multiple of the {config.cell_size:g} m cell from "
            f"{config.square_size:g} to {config.margin:g} m, got {resolution!r}")


def _record(prep: Prepared, config: PipelineConfig, params, model_record, timer: Timer,
            t_start: float, result: Displacement) -> dict:
    """The run record: inputs, CRS decisions, parameters, versions, model, timings."""
    from dataclasses import asdict

    work_crs = prep.epochs.crs
    return {
        "engine": "subsidence",
        "inputs": {
            f"epoch{i}": {**info.to_record(), **stats}
            for i, (info, stats) in enumerate(zip(prep.infos, prep.stats), start=1)},
        "crs": {"working": work_crs.to_wkt() if work_crs else None,
                "name": work_crs.name if work_crs else None,
                "epsg": work_crs.to_epsg() if work_crs else None,
                "epoch2_reprojected": prep.epochs.transform_epoch2,
                "warnings": list(prep.epochs.warnings)},
        "region": {"source": prep.region.source, "area_m2": prep.region.area,
                   "warnings": list(prep.region.warnings), "wkt": prep.region.geometry.wkt},
        "grid": {"res": prep.grid.res, "bounds": list(prep.grid.bounds),
                 "shape": list(prep.grid.shape)},
        "parameters": {**config.to_dict(),
                       **({"ground_filter": {"name": config.method, **asdict(params)}}
                          if params is not None else {})},
        "model": model_record,
        "versions": versions(),
        "timings_s": {**timer.seconds, "total": time.perf_counter() - t_start},
        "summary": result.summary(),
    }
