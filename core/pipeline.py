"""One displacement run, from two LAS/LAZ epochs and a region to node results.

This module only orders the steps; each step lives in the module named after
it. Cheap checks (files, CRSs, region, overlap, model) run before any long
work, so bad input fails in well under a second.
"""

from __future__ import annotations

import logging
import os
import platform
import time
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path

import numpy as np
from pyproj import CRS

import core
from core import reading
from core.config import PipelineConfig
from core.displacement import Displacement, EpochCells, baseline_displacement, unet_displacement
from core.errors import EmptyDataError, ModelError, ParameterError
from core.grid import GridSpec
from core.gridding import Uni, UniAccumulator
from core.nodes import NodeGrid, NodeSquares, Region, make_nodes, read_region
from core.progress import CancelCheck, Progress, ProgressCallback

log = logging.getLogger(__name__)

#: Where the shipped default network lives (``resources/`` beside the packages).
DEFAULT_MODEL = Path(core.__file__).resolve().parent.parent / "resources" / "model" / "default.pt"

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
    """

    displacement: Displacement
    crs: CRS | None
    region: Region
    record: dict = field(repr=False)


class Timer:
    """Accumulates wall-clock seconds per named stage."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    def __call__(self, name: str):
        timer = self

        class _Stage:
            def __enter__(self):
                self.t0 = time.perf_counter()

            def __exit__(self, *exc):
                timer.seconds[name] = timer.seconds.get(name, 0.0) + time.perf_counter() - self.t0

        return _Stage()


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


#: Peak bytes held per ``uni`` cell, by method: the U-Net path keeps the raw and
#: cleaned ``uni`` (float64), counts, the inpainting workspace, ``hgauss`` and the
#: float32 ``hdgauss``; the baseline and the filters ``uni``, counts and the
#: square owners (the filters' own grids are coarser and their points are
#: accounted for by the filters themselves).
_BYTES_PER_CELL = {"unet": 64, "none": 24, "smrf": 24, "csf": 24, "atin": 24}
#: Share of the available memory a run may plan to use.
_MEMORY_SHARE = 0.8


def _available_memory() -> int:
    """Bytes of memory available to new allocations (``MemAvailable`` on Linux)."""
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")


def _check_memory(grid: GridSpec, config: PipelineConfig) -> None:
    """Refuse, before reading, a raster that would not fit in memory."""
    need = grid.nrows * grid.ncols * _BYTES_PER_CELL[config.method]
    have = _available_memory()
    if need > _MEMORY_SHARE * have:
        raise ParameterError(
            f"the region needs a {grid.nrows} x {grid.ncols} cell raster (about "
            f"{need / 2**30:.1f} GiB), more than the {have / 2**30:.1f} GiB of memory "
            "available; process a smaller region")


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


def load_model(path: Path | None, config: PipelineConfig):
    """Load a U-Net checkpoint (the shipped default when ``path`` is None) for ``config``."""
    from core import network

    path = DEFAULT_MODEL if path is None else Path(path)
    if not path.exists():
        if path == DEFAULT_MODEL:
            raise ModelError(
                f"no default model at {path}; pass --model PATH or use --method none")
        raise ModelError(f"{path}: model checkpoint does not exist")
    device = network.select_device(config.device)
    loaded = network.load_checkpoint(path, device=device,
                                     expect=network.expected_convention(config))
    # channels_last lets oneDNN pick its fastest convolution kernels.
    loaded.model.to(memory_format=network.torch.channels_last)
    return loaded, device


#: Ground filters of the paper's comparison: module, parameter class, filter function.
FILTERS = {"smrf": ("core.smrf", "SMRFParams", "smrf_ground"),
           "csf": ("core.csf", "CSFParams", "csf_ground"),
           "atin": ("core.atin", "ATINParams", "atin_ground")}


def filter_parts(method: str, params=None):
    """The parameters (defaults when ``params`` is None) and filter function of a method."""
    import importlib

    module_name, params_name, fn_name = FILTERS[method]
    module = importlib.import_module(module_name)
    cls = getattr(module, params_name)
    if params is None:
        params = cls()
    elif not isinstance(params, cls):
        raise ParameterError(
            f"method {method!r} takes {params_name}, got {type(params).__name__}")
    return params, getattr(module, fn_name)


def filter_margin(config: PipelineConfig, params) -> float:
    """Margin a filter needs around the node squares (SMRF's largest window, if larger)."""
    return max(config.margin, float(getattr(params, "max_window", 0.0)))


def _grid_epoch(info, epoch_crs, grid: GridSpec, config: PipelineConfig, progress: Progress,
                owner: np.ndarray | None, keep_all: bool, label: str):
    """Stream one epoch onto the grid.

    Also collects, for the square medians, the ``(node, z)`` of the points in
    node squares (``owner`` given) or every point ``(x, y, z)`` for a ground
    filter (``keep_all``).
    """
    acc = UniAccumulator(grid)
    kept = []
    for x, y, z in reading.read_points(info, bbox=grid.bounds, target_crs=epoch_crs,
                                       chunk_points=config.chunk_points,
                                       progress=progress):
        flat = acc.cell_index(x, y)
        acc.add(z, flat)
        if keep_all:
            kept.append((x, y, z))
        elif owner is not None:
            who = owners_of(owner, flat)
            keep = who >= 0
            kept.append((who[keep], z[keep]))
    uni = acc.result()
    if uni.points == 0:
        raise EmptyDataError(f"{label}: no point falls inside the region's raster {_box(grid.bounds)}")
    points = None
    if keep_all or owner is not None:
        width = 3 if keep_all else 2
        points = tuple(np.concatenate([k[i] for k in kept]) if kept else np.zeros(0)
                       for i in range(width))
    return uni, points


def owners_of(owner: np.ndarray, flat: np.ndarray) -> np.ndarray:
    """Node owning each flat cell index (``-1`` for none or off the grid)."""
    who = np.full(flat.shape, -1, dtype=np.int32)
    inside = flat >= 0
    who[inside] = owner.ravel()[flat[inside]]
    return who


def _square_counts(uni: Uni, squares: NodeSquares) -> np.ndarray:
    return (squares.take(uni.count, 0) > 0).sum(axis=1)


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
    unis : (Uni, Uni)
    cells : (ndarray, ndarray)
        Non-empty ``uni`` cells of each node square, per epoch.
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
    unis: tuple
    cells: tuple
    points: tuple | None


def check_inputs(epoch1, epoch2, region, config: PipelineConfig, *, crs=None, region_crs=None,
                 margin: float | None = None):
    """The cheap checks: headers, CRSs, region, overlap, nodes, raster and memory.

    Returns ``(infos, epochs, region, nodes, grid)`` without reading any point.
    """
    info1 = reading.inspect_cloud(epoch1, crs_override=crs)
    info2 = reading.inspect_cloud(epoch2, crs_override=crs)
    for i, info in ((1, info1), (2, info2)):
        if info.point_count == 0:
            raise EmptyDataError(f"epoch {i} ({info.path}) holds no points")
    epochs = reading.reconcile_crs(info1, info2)
    reg = read_region(region, epochs.crs, region_crs)
    common = _check_coverage(reading.extent_in(info1, epochs.crs),
                             reading.extent_in(info2, epochs.crs), reg)
    nodes = make_nodes(reg, config)
    grid = raster_grid(nodes, common, config, epochs.crs, margin)
    _check_memory(grid, config)
    return (info1, info2), epochs, reg, nodes, grid


def prepare(checked, config: PipelineConfig, *, collect: str | None, progress: Progress,
            timer: Timer) -> Prepared:
    """Read both epochs onto the grid of :func:`check_inputs`.

    ``collect`` is ``"squares"`` (points in node squares), ``"all"`` or ``None``.
    """
    infos, epochs, reg, nodes, grid = checked
    log.info("%d nodes in a %d x %d cell raster (%s)", len(nodes), grid.nrows, grid.ncols,
             epochs.crs.name if epochs.crs else "no CRS")
    squares = NodeSquares.of(nodes, grid, config)
    owner = squares.owner() if collect == "squares" else None
    unis, points = [], []
    for i, info in enumerate(infos, start=1):
        with timer(f"grid_epoch{i}"):
            uni, pts = _grid_epoch(info, epochs.crs, grid, config,
                                   progress.sub((i - 1) / 2, i / 2), owner, collect == "all",
                                   f"epoch {i} ({info.path})")
        unis.append(uni)
        points.append(pts)
    cells = tuple(_square_counts(u, squares) for u in unis)
    return Prepared(infos, epochs, reg, nodes, grid, squares, tuple(unis), cells,
                    tuple(points) if collect else None)


def unet_step(prep: Prepared, config: PipelineConfig, loaded, device, progress: Progress,
              timer: Timer) -> Displacement:
    """Outliers, smoothing and inference of both epochs, then node medians (2.1)."""
    from core.inference import predict_squares
    from core.outliers import remove_outliers
    from core.smoothing import hdgauss

    cells1, cells2 = prep.cells
    limit = config.max_empty_fraction * config.output_cells ** 2
    which = prep.squares.fits & ((config.output_cells ** 2 - cells1) < limit) & \
        ((config.output_cells ** 2 - cells2) < limit)
    cells = []
    for i, uni in enumerate(prep.unis, start=1):
        base = (i - 1) / 2
        with timer(f"outliers_epoch{i}"):
            clean = remove_outliers(uni.z, config, progress.sub(base, base + 0.15))
        with timer(f"smoothing_epoch{i}"):
            progress.sub(base + 0.15, base + 0.2).step(0.0, f"Gaussian smoothing, epoch {i}")
            net_input = hdgauss(clean.uni.values, config)
        with timer(f"inference_epoch{i}"):
            corr, logvar = predict_squares(net_input, prep.squares, which, loaded.model, config,
                                           device, progress.sub(base + 0.2, base + 0.5))
        cells.append(EpochCells.build(prep.squares.take(clean.uni.values, np.nan), corr, logvar,
                                      config.max_correction))
        del net_input, clean
    with timer("displacement"):
        return unet_displacement(prep.nodes, cells1, cells2, tuple(cells), config)


def filter_step(prep: Prepared, config: PipelineConfig, method: str, params,
                progress: Progress, timer: Timer) -> Displacement:
    """Median of the ground points of a filter in each node square (2.2)."""
    params, ground_fn = filter_parts(method, params)
    owner = prep.squares.owner()
    acc = UniAccumulator(prep.grid)
    square_points = []
    for i, (x, y, z) in enumerate(prep.points, start=1):
        with timer(f"{method}_epoch{i}"):
            ground = ground_fn(x, y, z, params, progress.sub((i - 1) / 2, i / 2))
        who = owners_of(owner, acc.cell_index(x[ground], y[ground]))
        keep = who >= 0
        square_points.append((who[keep], z[ground][keep]))
    with timer("displacement"):
        return baseline_displacement(prep.nodes, *prep.cells, *square_points, config, method)


def run(epoch1: str | Path, epoch2: str | Path, region: str | Path,
        config: PipelineConfig | None = None, *, model: str | Path | None = None,
        ground_filter=None, crs: str | None = None, region_crs: str | None = None,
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
    progress : callable, optional
        ``progress(fraction, message)``.
    cancelled : callable, optional
        Returns true to stop; the run then raises :class:`~core.errors.CancelledError`.

    Returns
    -------
    RunResult
    """
    config = config or PipelineConfig()
    prog = Progress.of(progress, cancelled)
    timer = Timer()
    t_start = time.perf_counter()
    method = config.method
    params = filter_parts(method, ground_filter)[0] if method in FILTERS else None

    with timer("inspect"):
        prog.step(0.0, "Reading headers")
        checked = check_inputs(epoch1, epoch2, region, config, crs=crs, region_crs=region_crs,
                               margin=filter_margin(config, params) if params else None)
        loaded = device = None
        if method == "unet":
            loaded, device = load_model(model, config)

    collect = {"unet": None, "none": "squares"}.get(method, "all")
    read_share = 0.5 if method == "unet" else 0.8
    prep = prepare(checked, config, collect=collect, progress=prog.sub(0.02, read_share),
                   timer=timer)
    rest = prog.sub(read_share, 0.99)
    model_record = None
    if method == "unet":
        result = unet_step(prep, config, loaded, device, rest, timer)
        model_record = {"path": str(model or DEFAULT_MODEL), **loaded.identity,
                        "architecture": loaded.architecture,
                        "input_convention": loaded.input_convention,
                        "training": loaded.training, "device": str(device),
                        "precision": config.precision}
    elif method == "none":
        with timer("displacement"):
            result = baseline_displacement(prep.nodes, *prep.cells, *prep.points, config)
    else:
        result = filter_step(prep, config, method, params, rest, timer)
    prog.step(1.0, "Done")
    return RunResult(result, prep.epochs.crs, prep.region,
                     _record(prep, config, params, model_record, timer, t_start, result))


def _record(prep: Prepared, config: PipelineConfig, params, model_record, timer: Timer,
            t_start: float, result: Displacement) -> dict:
    """The run record: inputs, CRS decisions, parameters, versions, model, timings."""
    from dataclasses import asdict

    work_crs = prep.epochs.crs
    return {
        "engine": "subsidence",
        "inputs": {
            f"epoch{i}": {**info.to_record(), "points_on_grid": u.points,
                          "empty_cells_fraction": float(u.empty.mean())}
            for i, (info, u) in enumerate(zip(prep.infos, prep.unis), start=1)},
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
