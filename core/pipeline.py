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


class _Timer:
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
                crs: CRS | None) -> GridSpec:
    """The ``uni`` grid: node squares plus the context margin, cut to the data.

    Cutting to the data (plus the margin) keeps empty ground beyond the cloud
    out of the raster, where it would only cost memory and inpainting time;
    nodes out there lie outside the data anyway. Edges fall on whole sparse
    cells so the 1 m blocks of outlier removal line up.
    """
    pad = config.square_size / 2 + config.margin
    xmin = max(nodes.x.min() - pad, data_extent[0] - config.margin)
    ymin = max(nodes.y.min() - pad, data_extent[1] - config.margin)
    xmax = min(nodes.x.max() + pad, data_extent[2] + config.margin)
    ymax = min(nodes.y.max() + pad, data_extent[3] + config.margin)
    if xmin >= xmax or ymin >= ymax:
        raise EmptyDataError(
            f"no node of the region lies within {config.margin} m of the data "
            f"({_box(data_extent)})")
    return GridSpec.covering(xmin, ymin, xmax, ymax, config.cell_size, crs,
                             align=config.sparse_cell)


#: Peak bytes held per ``uni`` cell, by method: the U-Net path keeps the raw and
#: cleaned ``uni`` (float64), counts, the inpainting workspace, ``hgauss`` and the
#: float32 ``hdgauss``; the baseline only ``uni``, counts and the square owners.
_BYTES_PER_CELL = {"unet": 64, "none": 24}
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


def _check_coverage(extent1, extent2, region: Region) -> tuple[float, float, float, float]:
    """Refuse epochs that do not overlap, or a region outside the data, before reading.

    Returns the extent both epochs cover.
    """
    if not _overlap(extent1, extent2):
        raise EmptyDataError(
            f"the epochs do not overlap: epoch 1 covers {_box(extent1)}, epoch 2 {_box(extent2)}")
    for i, ext in ((1, extent1), (2, extent2)):
        if not _overlap(ext, region.geometry.bounds):
            raise EmptyDataError(
                f"the region {_box(region.geometry.bounds)} lies outside the data of epoch {i} "
                f"({_box(ext)})")
    return (max(extent1[0], extent2[0]), max(extent1[1], extent2[1]),
            min(extent1[2], extent2[2]), min(extent1[3], extent2[3]))


def _box(b) -> str:
    return f"x {b[0]:.2f}..{b[2]:.2f}, y {b[1]:.2f}..{b[3]:.2f}"


def _load_model(path: Path | None, config: PipelineConfig):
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


def _grid_epoch(info, epoch_crs, grid: GridSpec, config: PipelineConfig, progress: Progress,
                owner: np.ndarray | None, label: str):
    """Stream one epoch onto the grid; also collect square points for the baseline."""
    acc = UniAccumulator(grid)
    node_idx, node_z = [], []
    for x, y, z in reading.read_points(info, bbox=grid.bounds, target_crs=epoch_crs,
                                       chunk_points=config.chunk_points,
                                       progress=progress):
        flat = acc.cell_index(x, y)
        acc.add(z, flat)
        if owner is not None:
            inside = flat >= 0
            who = np.full(flat.shape, -1, dtype=np.int32)
            who[inside] = owner.ravel()[flat[inside]]
            keep = who >= 0
            node_idx.append(who[keep])
            node_z.append(z[keep])
    uni = acc.result()
    if uni.points == 0:
        raise EmptyDataError(f"{label}: no point falls inside the region's raster {_box(grid.bounds)}")
    points = None
    if owner is not None:
        points = (np.concatenate(node_idx) if node_idx else np.zeros(0, np.int32),
                  np.concatenate(node_z) if node_z else np.zeros(0))
    return uni, points


def _square_counts(uni: Uni, squares: NodeSquares) -> np.ndarray:
    return (squares.take(uni.count, 0) > 0).sum(axis=1)


def run(epoch1: str | Path, epoch2: str | Path, region: str | Path,
        config: PipelineConfig | None = None, *, model: str | Path | None = None,
        crs: str | None = None, region_crs: str | None = None,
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
        Parameters; the paper's defaults when omitted.
    model : path, optional
        U-Net checkpoint; the shipped default when omitted (method ``unet`` only).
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
    timer = _Timer()
    t_start = time.perf_counter()

    with timer("inspect"):
        prog.step(0.0, "Reading headers")
        info1 = reading.inspect_cloud(epoch1, crs_override=crs)
        info2 = reading.inspect_cloud(epoch2, crs_override=crs)
        for i, info in ((1, info1), (2, info2)):
            if info.point_count == 0:
                raise EmptyDataError(f"epoch {i} ({info.path}) holds no points")
        epochs = reading.reconcile_crs(info1, info2)
        work_crs = epochs.crs
        reg = read_region(region, work_crs, region_crs)
        common = _check_coverage(reading.extent_in(info1, work_crs),
                                 reading.extent_in(info2, work_crs), reg)
        nodes = make_nodes(reg, config)
        grid = raster_grid(nodes, common, config, work_crs)
        _check_memory(grid, config)
        loaded = device = None
        if config.method == "unet":
            loaded, device = _load_model(model, config)
    log.info("%d nodes in a %d x %d cell raster (%s)", len(nodes), grid.nrows, grid.ncols,
             work_crs.name if work_crs else "no CRS")

    squares = NodeSquares.of(nodes, grid, config)
    owner = squares.owner() if config.method == "none" else None
    unet = config.method == "unet"
    spans = ((0.02, 0.30), (0.30, 0.58)) if unet else ((0.02, 0.50), (0.50, 0.98))
    unis, points = [], []
    for i, (info, span) in enumerate(zip((info1, info2), spans), start=1):
        with timer(f"grid_epoch{i}"):
            uni, pts = _grid_epoch(info, work_crs, grid, config, prog.sub(*span), owner,
                                   f"epoch {i} ({info.path})")
        unis.append(uni)
        points.append(pts)
    cells1, cells2 = (_square_counts(u, squares) for u in unis)

    model_record = None
    if unet:
        from core.inference import predict_squares
        from core.outliers import remove_outliers
        from core.smoothing import hdgauss

        limit = config.max_empty_fraction * config.output_cells ** 2
        which = squares.fits & ((config.output_cells ** 2 - cells1) < limit) & \
            ((config.output_cells ** 2 - cells2) < limit)
        cells = []
        for i, uni in enumerate(unis, start=1):
            base = 0.58 + (i - 1) * 0.20
            with timer(f"outliers_epoch{i}"):
                clean = remove_outliers(uni.z, config, prog.sub(base, base + 0.04))
            with timer(f"smoothing_epoch{i}"):
                prog.sub(base + 0.04, base + 0.05).step(0.0, f"Gaussian smoothing, epoch {i}")
                net_input = hdgauss(clean.uni.values, config)
            with timer(f"inference_epoch{i}"):
                corr, logvar = predict_squares(net_input, squares, which, loaded.model, config,
                                               device, prog.sub(base + 0.05, base + 0.20))
            cells.append(EpochCells.build(squares.take(clean.uni.values, np.nan), corr, logvar,
                                          config.max_correction))
            del net_input, clean
        with timer("displacement"):
            result = unet_displacement(nodes, cells1, cells2, tuple(cells), config)
        model_record = {"path": str(model or DEFAULT_MODEL), **loaded.identity,
                        "architecture": loaded.architecture,
                        "input_convention": loaded.input_convention,
                        "training": loaded.training, "device": str(device)}
    else:
        with timer("displacement"):
            result = baseline_displacement(nodes, cells1, cells2, points[0], points[1], config)
    prog.step(1.0, "Done")

    record = {
        "engine": "subsidence",
        "inputs": {
            f"epoch{i}": {**info.to_record(), "points_on_grid": u.points,
                          "empty_cells_fraction": float(u.empty.mean())}
            for i, (info, u) in enumerate(zip((info1, info2), unis), start=1)},
        "crs": {"working": work_crs.to_wkt() if work_crs else None,
                "name": work_crs.name if work_crs else None,
                "epsg": work_crs.to_epsg() if work_crs else None,
                "epoch2_reprojected": epochs.transform_epoch2,
                "warnings": list(epochs.warnings)},
        "region": {"source": reg.source, "area_m2": reg.area, "warnings": list(reg.warnings),
                   "wkt": reg.geometry.wkt},
        "grid": {"res": grid.res, "bounds": list(grid.bounds), "shape": list(grid.shape)},
        "parameters": config.to_dict(),
        "model": model_record,
        "versions": versions(),
        "timings_s": {**timer.seconds, "total": time.perf_counter() - t_start},
        "summary": result.summary(),
    }
    return RunResult(result, work_crs, reg, record)
