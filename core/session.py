"""Saving a run's result, with its cached per-cell predictions, and loading it back.

A front end that reopens a project must show the result without running
the network again and must still re-threshold ``ulim`` cheaply, so the file
keeps the node arrays and, for the U-Net, each epoch's per-cell ``uni``,
correction and ``ln σ²``. The sorted views that make
:func:`core.displacement.rethreshold` cheap are rebuilt on loading
(:meth:`~core.displacement.EpochCells.build` is deterministic), which keeps
the file at half the size of the cache in memory.

The format is a NumPy ``.npz`` archive read without pickle: plain arrays plus
one JSON string with the metadata (CRS, region, parameters, run record).
"""

from __future__ import annotations

import json
import math
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import shapely
from pyproj import CRS

from core.config import PipelineConfig
from core.displacement import Displacement, EpochCells
from core.errors import InputFileError, MissingFileError, ParameterError
from core.export import write_atomically
from core.nodes import NodeGrid, Region
from core.pipeline import RunResult

FORMAT = "subsidence-result"
VERSION = 1

_NODE_ARRAYS = ("z1", "z2", "dz", "u1", "u2", "cells1", "cells2", "used1", "used2", "status")
_CELL_ARRAYS = ("uni", "correction", "log_variance")


def _plain(value):
    """JSON ``default`` hook: numpy scalars and arrays become Python values."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def _metadata(result: RunResult) -> dict:
    d = result.displacement
    return {
        "format": FORMAT, "version": VERSION,
        "method": d.method, "ulim": d.ulim,
        "spacing": d.nodes.spacing, "origin": list(d.nodes.origin),
        "crs": result.crs.to_wkt() if result.crs is not None else None,
        "region": {"wkt": result.region.geometry.wkt, "source": result.region.source,
                   "warnings": list(result.region.warnings)},
        "config": d.config.to_dict(),
        "record": result.record,
    }


def write_result(path: Path, result: RunResult) -> None:
    """Write ``result`` to ``path`` (any name; the caller makes it atomic).

    Use :func:`save_result` for a complete atomic save; this is the writer to
    pass to :func:`core.export.write_atomically` together with other files.
    """
    d = result.displacement
    arrays = {"ix": d.nodes.ix, "iy": d.nodes.iy,
              **{name: getattr(d, name) for name in _NODE_ARRAYS}}
    if d.predictions is not None:
        for i, cells in enumerate(d.predictions, start=1):
            for name in _CELL_ARRAYS:
                arrays[f"epoch{i}_{name}"] = getattr(cells, name)
    meta = json.dumps(_metadata(result), default=_plain)
    # A file object, not a name: np.savez would append ".npz" to a temporary name.
    with open(path, "wb") as f:
        np.savez_compressed(f, meta=np.array(meta), **arrays)


def save_result(path: Path, result: RunResult, overwrite: bool = False) -> Path:
    """Save ``result`` atomically as ``path``; refuses to replace a file unless ``overwrite``."""
    path = Path(path)
    write_atomically(path.parent, {path.name: lambda p: write_result(p, result)}, overwrite)
    return path


def result_writer(result: RunResult) -> Callable[[Path], None]:
    """A writer for :func:`core.export.write_atomically` that saves ``result``."""
    return lambda p: write_result(p, result)


def _crs(wkt: str | None) -> CRS | None:
    return CRS.from_wkt(wkt) if wkt else None


def load_result(path: str | Path) -> RunResult:
    """Read a result written by :func:`write_result`, rebuilding the re-threshold cache.

    Raises
    ------
    MissingFileError
        ``path`` does not exist.
    InputFileError
        The file is not a readable result of this format and version.
    """
    path = Path(path)
    if not path.exists():
        raise MissingFileError(f"{path}: saved result does not exist")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {name: data[name] for name in data.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise InputFileError(f"{path}: not a readable saved result ({exc})") from None
    try:
        meta = json.loads(str(arrays.pop("meta")))
    except (KeyError, json.JSONDecodeError) as exc:
        raise InputFileError(f"{path}: the saved result has no readable metadata ({exc})") from None
    if meta.get("format") != FORMAT or meta.get("version") != VERSION:
        raise InputFileError(
            f"{path}: expected a {FORMAT} file of version {VERSION}, got "
            f"{meta.get('format')!r} version {meta.get('version')!r}")
    try:
        return _rebuild(meta, arrays)
    except (KeyError, TypeError, ValueError, ParameterError) as exc:
        raise InputFileError(f"{path}: the saved result is incomplete or inconsistent "
                             f"({type(exc).__name__}: {exc})") from None


def _rebuild(meta: dict, arrays: dict[str, np.ndarray]) -> RunResult:
    crs = _crs(meta["crs"])
    config_values = dict(meta["config"])
    config_values["node_origin"] = tuple(config_values["node_origin"])
    config = PipelineConfig(**config_values)
    nodes = NodeGrid(arrays["ix"].astype(np.int64), arrays["iy"].astype(np.int64),
                     float(meta["spacing"]), tuple(meta["origin"]), crs)
    n = len(nodes)
    for name in _NODE_ARRAYS:
        if arrays[name].shape != (n,):
            raise ValueError(f"array {name!r} has shape {arrays[name].shape}, expected ({n},)")
    predictions = None
    if "epoch1_uni" in arrays:
        predictions = tuple(
            EpochCells.build(*(arrays[f"epoch{i}_{name}"] for name in _CELL_ARRAYS),
                             config.max_correction)
            for i in (1, 2))
    ulim = meta["ulim"]
    displacement = Displacement(
        nodes, meta["method"], None if ulim is None or not math.isfinite(ulim) else float(ulim),
        **{name: arrays[name] for name in _NODE_ARRAYS if name != "status"},
        status=arrays["status"].astype("<U12"), config=config, predictions=predictions)
    region = Region(shapely.from_wkt(meta["region"]["wkt"]), crs, meta["region"]["source"],
                    tuple(meta["region"]["warnings"]))
    return RunResult(displacement, crs, region, meta["record"])

