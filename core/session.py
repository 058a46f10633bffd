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

A comparison (:func:`core.comparison.compare`) is saved the same way
(:func:`save_comparison`): every variant's node arrays, the per-cell
predictions of its U-Net variants once (they share them), the reference
values, the ranking, and the variants' specifications and post-filter
parameters. Evaluations are recomputed on loading from the stored reference
(:func:`core.evaluation.evaluate` is deterministic), so they equal the saved ones.
"""

from __future__ import annotations

import dataclasses
import json
import math
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import shapely
from pyproj import CRS

from core.comparison import Comparison, VariantSpec
from core.config import FILTER_METHODS, PipelineConfig
from core.displacement import Displacement, EpochCells
from core.errors import InputContentError, InputFileError, MissingFileError, ParameterError
from core.evaluation import EvaluationConfig, Reference, Variant, evaluate
from core.export import write_atomically
from core.nodes import NodeGrid, Region
from core.pipeline import RunResult
from core.postfilter import IQRParams

FORMAT = "subsidence-result"
VERSION = 1
COMPARISON_FORMAT = "subsidence-comparison"
COMPARISON_VERSION = 1

_NODE_ARRAYS = ("z1", "z2", "dz", "u1", "u2", "cells1", "cells2", "used1", "used2", "status")
_CELL_ARRAYS = ("uni", "correction", "log_variance")
#: Stored beside the cell arrays since test-time passes and calibration came
#: in; files without them read as a single uncalibrated pass.
_CELL_EXTRAS = ("epistemic", "u_scale")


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
            for name in _CELL_ARRAYS + _CELL_EXTRAS:
                arrays[f"epoch{i}_{name}"] = np.asarray(getattr(cells, name))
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


def _load_saved(path: Path, what: str, fmt: str, version: int, rebuild):
    """``rebuild(meta, arrays)`` of a saved ``.npz`` of format ``fmt`` and ``version``.

    Raises one-line errors naming ``what`` ("result", "comparison"):
    :class:`MissingFileError` when the file is absent, :class:`InputFileError`
    when it cannot be read, :class:`InputContentError` when it is not a saved
    ``.npz``, lacks metadata, is of another format or version, or is incomplete.
    """
    if not path.exists():
        raise MissingFileError(f"{path}: saved {what} does not exist")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {name: data[name] for name in data.files}
    except (ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise InputContentError(f"{path}: not a readable saved {what} ({exc})") from None
    except OSError as exc:
        raise InputFileError(f"{path}: cannot read the saved {what} ({exc})") from None
    try:
        meta = json.loads(str(arrays.pop("meta")))
    except (KeyError, json.JSONDecodeError) as exc:
        raise InputContentError(f"{path}: the saved {what} has no readable metadata ({exc})") \
            from None
    if meta.get("format") != fmt or meta.get("version") != version:
        raise InputContentError(
            f"{path}: expected a {fmt} file of version {version}, got "
            f"{meta.get('format')!r} version {meta.get('version')!r}")
    try:
        return rebuild(meta, arrays)
    except (KeyError, TypeError, ValueError, ParameterError) as exc:
        raise InputContentError(f"{path}: the saved {what} is incomplete or inconsistent "
                             f"({type(exc).__name__}: {exc})") from None


def load_result(path: str | Path) -> RunResult:
    """Read a result written by :func:`write_result`, rebuilding the re-threshold cache.

    Raises
    ------
    MissingFileError
        ``path`` does not exist.
    InputFileError
        The file is not a readable result of this format and version.
    """
    return _load_saved(Path(path), "result", FORMAT, VERSION, _rebuild)


def _config(values: dict) -> PipelineConfig:
    values = dict(values)
    values["node_origin"] = tuple(values["node_origin"])
    # Results saved before test-time passes existed ran one pass.
    values.setdefault("epistemic", "none")
    return PipelineConfig(**values)


def _nodes(meta: dict, arrays: dict[str, np.ndarray], crs: CRS | None) -> NodeGrid:
    return NodeGrid(arrays["ix"].astype(np.int64), arrays["iy"].astype(np.int64),
                    float(meta["spacing"]), tuple(meta["origin"]), crs)


def _displacement(nodes: NodeGrid, method: str, ulim, arrays: dict[str, np.ndarray],
                  prefix: str, config: PipelineConfig, predictions) -> Displacement:
    """A :class:`Displacement` from the node arrays named ``prefix + name``."""
    n = len(nodes)
    for name in _NODE_ARRAYS:
        if arrays[prefix + name].shape != (n,):
            raise ValueError(f"array {prefix + name!r} has shape {arrays[prefix + name].shape}, "
                             f"expected ({n},)")
    return Displacement(
        nodes, method, None if ulim is None or not math.isfinite(ulim) else float(ulim),
        **{name: arrays[prefix + name] for name in _NODE_ARRAYS if name != "status"},
        status=arrays[prefix + "status"].astype("<U12"), config=config, predictions=predictions)


def _predictions(arrays: dict[str, np.ndarray], prefix: str, config: PipelineConfig):
    """The two epochs' :class:`EpochCells` stored as ``prefix + epoch{i}_{name}``."""
    def cells(i: int) -> EpochCells:
        key = f"{prefix}epoch{i}_"
        return EpochCells.build(*(arrays[key + name] for name in _CELL_ARRAYS),
                                config.max_correction, arrays.get(key + "epistemic"),
                                float(arrays.get(key + "u_scale", 1.0)))

    return cells(1), cells(2)


def _rebuild(meta: dict, arrays: dict[str, np.ndarray]) -> RunResult:
    crs = _crs(meta["crs"])
    config = _config(meta["config"])
    nodes = _nodes(meta, arrays, crs)
    predictions = _predictions(arrays, "", config) if "epoch1_uni" in arrays else None
    displacement = _displacement(nodes, meta["method"], meta["ulim"], arrays, "", config,
                                 predictions)
    region = Region(shapely.from_wkt(meta["region"]["wkt"]), crs, meta["region"]["source"],
                    tuple(meta["region"]["warnings"]))
    return RunResult(displacement, crs, region, meta["record"])


# --------------------------------------------------------------------------- comparisons

@dataclass(frozen=True)
class SavedComparison:
    """A comparison with what it takes to use it again.

    Attributes
    ----------
    comparison : Comparison
        As :func:`core.comparison.compare` returned it.
    specs : tuple of VariantSpec
        The variants compared, in the order they were given.
    postfilter_params : IQRParams or None
        The post-filter parameters of the ``+ IQR`` variants (``None``: none were run).
    """

    comparison: Comparison
    specs: tuple[VariantSpec, ...]
    postfilter_params: IQRParams | None = None


def _spec_params(spec: VariantSpec):
    """A variant's parameters as JSON: ``None``, a number (``ulim``) or the filter's fields."""
    if dataclasses.is_dataclass(spec.params):
        return dataclasses.asdict(spec.params)
    return spec.params


def _spec(values: dict) -> VariantSpec:
    method, params = values["method"], values["params"]
    if method in FILTER_METHODS:
        from core.ground_filters import FILTERS

        cls = FILTERS[method].params
        params = cls(**params)
    elif params is not None:
        params = float(params)
    return VariantSpec(method, values["label"], params, bool(values["postfilter"]))


def write_saved_comparison(path: Path, saved: SavedComparison) -> None:
    """Write ``saved`` to ``path`` (any name; the caller makes it atomic).

    Raises
    ------
    ParameterError
        The variants do not share one node grid, or a variant has no
        specification or evaluation.
    """
    comp = saved.comparison
    specs = {s.label: s for s in saved.specs}
    labels = list(comp.results)
    missing = [label for label in labels if label not in specs or label not in comp.evaluations]
    if missing:
        raise ParameterError(f"comparison variants without a specification or evaluation: "
                             f"{', '.join(missing)}")
    first = comp.results[labels[0]]
    nodes = first.nodes
    arrays = {"ix": nodes.ix, "iy": nodes.iy,
              "reference_dz": comp.evaluations[labels[0]].reference}
    variants, prediction_sets = [], []
    for k, label in enumerate(labels):
        d = comp.results[label]
        if not (np.array_equal(d.nodes.ix, nodes.ix) and np.array_equal(d.nodes.iy, nodes.iy)):
            raise ParameterError(f"variant {label!r} has other nodes than {labels[0]!r}; "
                                 "expected every variant on one node grid")
        if not np.array_equal(comp.evaluations[label].reference, arrays["reference_dz"],
                              equal_nan=True):
            raise ParameterError(f"variant {label!r} was evaluated against another reference "
                                 f"than {labels[0]!r}; expected one reference for all")
        arrays.update({f"v{k}_{name}": getattr(d, name) for name in _NODE_ARRAYS})
        shared = None
        if d.predictions is not None:
            # U-Net variants re-threshold one network pass: store its cells once.
            shared = next((j for j, p in enumerate(prediction_sets) if p is d.predictions),
                          None)
            if shared is None:
                shared = len(prediction_sets)
                prediction_sets.append(d.predictions)
                for i, cells in enumerate(d.predictions, start=1):
                    for name in _CELL_ARRAYS + _CELL_EXTRAS:
                        arrays[f"p{shared}_epoch{i}_{name}"] = np.asarray(getattr(cells, name))
        variants.append({"label": label, "method": d.method, "ulim": d.ulim,
                         "config": d.config.to_dict(), "predictions": shared})
    ev = comp.evaluations[labels[0]]
    info = ev.reference_info
    meta = {
        "format": COMPARISON_FORMAT, "version": COMPARISON_VERSION,
        "spacing": nodes.spacing, "origin": list(nodes.origin),
        "crs": comp.crs.to_wkt() if comp.crs is not None else None,
        "reference": {"source": info.get("source", ""), "matching": info.get("matching", ""),
                      "unmatched": info.get("unmatched_rows", 0)},
        "evaluation_config": dataclasses.asdict(ev.config),
        "variants": variants,
        "specs": [{"method": s.method, "label": s.label, "params": _spec_params(s),
                   "postfilter": s.postfilter} for s in saved.specs],
        "ranked": [{"label": v.label, "tindex": v.tindex if math.isfinite(v.tindex) else None}
                   for v in comp.ranked],
        "best": [v.label for v in comp.best],
        "postfilter_params": (dataclasses.asdict(saved.postfilter_params)
                              if saved.postfilter_params is not None else None),
        "record": comp.record,
    }
    text = json.dumps(meta, default=_plain)
    with open(path, "wb") as f:
        np.savez_compressed(f, meta=np.array(text), **arrays)


def save_comparison(path: Path, saved: SavedComparison, overwrite: bool = False) -> Path:
    """Save ``saved`` atomically as ``path``; refuses to replace a file unless ``overwrite``."""
    path = Path(path)
    write_atomically(path.parent, {path.name: lambda p: write_saved_comparison(p, saved)},
                     overwrite)
    return path


def comparison_writer(saved: SavedComparison) -> Callable[[Path], None]:
    """A writer for :func:`core.export.write_atomically` that saves ``saved``."""
    return lambda p: write_saved_comparison(p, saved)


def load_comparison(path: str | Path) -> SavedComparison:
    """Read a comparison written by :func:`write_saved_comparison`.

    The U-Net variants get their re-threshold cache back (shared again), so a
    variant put on a map still follows ``ulim``.

    Raises
    ------
    MissingFileError
        ``path`` does not exist.
    InputFileError
        The file is not a readable comparison of this format and version.
    """
    return _load_saved(Path(path), "comparison", COMPARISON_FORMAT, COMPARISON_VERSION,
                       _rebuild_comparison)


def _rebuild_comparison(meta: dict, arrays: dict[str, np.ndarray]) -> SavedComparison:
    crs = _crs(meta["crs"])
    nodes = _nodes(meta, arrays, crs)
    ref = meta["reference"]
    reference = Reference(arrays["reference_dz"].astype(np.float64), ref["source"],
                          ref["matching"], int(ref["unmatched"]))
    if reference.dz.shape != (len(nodes),):
        raise ValueError(f"the reference has {reference.dz.size} values for {len(nodes)} nodes")
    eval_config = EvaluationConfig(**meta["evaluation_config"])
    results, evaluations, prediction_sets = {}, {}, {}
    for k, v in enumerate(meta["variants"]):
        config = _config(v["config"])
        shared = v["predictions"]
        if shared is not None and shared not in prediction_sets:
            prediction_sets[shared] = _predictions(arrays, f"p{shared}_", config)
        d = _displacement(nodes, v["method"], v["ulim"], arrays, f"v{k}_", config,
                          prediction_sets.get(shared))
        results[v["label"]] = d
        evaluations[v["label"]] = evaluate(d, reference, eval_config, label=v["label"])
    ranked = [Variant(r["label"], evaluations[r["label"]].metrics,
                      math.nan if r["tindex"] is None else float(r["tindex"]))
              for r in meta["ranked"]]
    by_label = {v.label: v for v in ranked}
    best = [by_label[label] for label in meta["best"]]
    params = meta["postfilter_params"]
    return SavedComparison(
        Comparison(results, evaluations, ranked, best, crs, meta["record"]),
        tuple(_spec(s) for s in meta["specs"]),
        IQRParams(**params) if params is not None else None)

