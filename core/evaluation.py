"""Accuracy assessment and TOPSIS ranking of displacement results (paper, 2.3).

A result's node displacements are compared with a reference: zero (a stable
area, as for three of the paper's four sites), node values from a CSV, or a
raster of reference displacements sampled at the nodes. Per node the error is
``dz − reference`` and its class is one of the paper's four groups (≤ 15,
15–30, 30–45, > 45 cm; Figures 5 and 7). The summary :class:`Metrics` are the
three criteria of section 2.3 (RMSE without outliers, Equation 9; percentage
of nodes determined; percentage of outliers) plus the mean error and NMAD of
Figures 6 and 8. :func:`rank_variants` orders variants by the TOPSIS index of
Equation 10; :func:`write_evaluation` writes the per-node table, the metrics,
the paper-style ranking table and two figures, atomically.

The figures are drawn by :mod:`core.figures`.

Determined nodes are those of status ``ok`` with a finite ``dz``; the errors
of nodes without a reference value are not defined, and such nodes are left
out of every metric (and counted).
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
from pyproj import CRS
from pyproj.exceptions import CRSError as PyprojCRSError

from core import figures
from core.config import is_number
from core.crs import describe, same_horizontal, split_crs
from core.displacement import STATUS_OK
from core.csvtable import read_csv_table
from core.errors import (CRSError, EmptyDataError, InputContentError, InputFileError,
                         MissingFileError, ParameterError)
from core.export import CSV_NAME, RECORD_NAME, write_atomically, write_record
from core.grid import open_raster_file
from core.nodes import NodeGrid

log = logging.getLogger(__name__)

#: The CLI's word for the stable-area reference.
ZERO = "zero"
#: Reference files read as CSV (by suffix); anything else is opened as a raster.
CSV_SUFFIXES = (".csv", ".txt")
#: A CSV row sits on a node when both coordinates are within this of the node (1 mm).
POSITION_TOLERANCE_M = 0.001
#: Scale of the median absolute deviation that makes it estimate σ of a normal
#: distribution (1 / Φ⁻¹(3/4)).
NMAD_SCALE = 1.4826
#: Errors are rounded to this many decimals (nanometres) before they are compared
#: with class edges and the outlier limit, so a difference that prints as exactly
#: 0.15 m (e.g. 0.65 − 0.50, which is 0.15000000000000002 in binary) falls in the
#: class its printed value says.
COMPARE_DECIMALS = 9

#: Class codes of nodes that have no error class.
CLASS_UNDETERMINED = -1
CLASS_NO_REFERENCE = -2

#: TOPSIS criteria in table order, and whether higher values are better (2.3).
CRITERIA = ("rmse_cm", "determined_pct", "outliers_pct")
HIGHER_IS_BETTER = (False, True, False)

EVALUATION_CSV = "evaluation.csv"
METRICS_JSON = "metrics.json"
TABLE_MD = "table.md"
TABLE_CSV = "table.csv"
DENSITY_PNG = "errors_density.png"
BY_COVER_CSV = "by_land_cover.csv"
#: The reference CSV column that names each node's land cover.
LAND_COVER_COLUMN = "land_cover"
TABLE_HEADER = ("Method and Parameters", "RMSE [cm]", "Determined [%]", "Outliers [%]",
                "TIndex")


# --------------------------------------------------------------------------- configuration

@dataclass(frozen=True)
class EvaluationConfig:
    """Error classes and outlier limit, the paper's values as defaults.

    Attributes
    ----------
    class_edges : tuple of float
        Upper bounds of the error classes in metres, increasing: a node with
        ``|e| <= class_edges[0]`` is class 0, ``<= class_edges[1]`` class 1 and
        so on; larger errors fall in class ``len(class_edges)`` (3.1: 15, 30,
        45 cm).
    outlier_limit : float
        A determined node with ``|e| > outlier_limit`` is an outlier (gross
        error) and is left out of the RMSE, mean and NMAD (2.3: 45 cm).
    """

    class_edges: tuple[float, ...] = (0.15, 0.30, 0.45)
    outlier_limit: float = 0.45

    def __post_init__(self) -> None:
        edges = tuple(self.class_edges)
        if not edges or not all(is_number(v) and math.isfinite(v) and v > 0
                                for v in edges):
            raise ParameterError(
                f"class_edges must be one or more positive numbers of metres, got {edges!r}")
        if any(b <= a for a, b in zip(edges, edges[1:])):
            raise ParameterError(f"class_edges must increase strictly, got {edges!r}")
        limit = self.outlier_limit
        if not (is_number(limit) and math.isfinite(limit) and limit > 0):
            raise ParameterError(
                f"outlier_limit must be a positive number of metres, got {limit!r}")
        object.__setattr__(self, "class_edges", tuple(float(v) for v in edges))

    @property
    def n_classes(self) -> int:
        """Number of error classes (4 with the defaults)."""
        return len(self.class_edges) + 1

    def to_dict(self) -> dict:
        """Plain-JSON form."""
        return {"class_edges_m": list(self.class_edges), "outlier_limit_m": self.outlier_limit}


# --------------------------------------------------------------------------- plain tables

def _read_table(path: Path, what: str) -> tuple[list[str], list[list[str]]]:
    """Header (stripped, lower-case) and rows of a comma-separated file (see :mod:`core.csvtable`)."""
    table = read_csv_table(path, what)
    return table.header, [fields for _, fields in table.rows]


def _column(header: list[str], rows: list[list[str]], name: str) -> list[str]:
    k = header.index(name)
    return [r[k].strip() for r in rows]


def _floats(values: list[str], path: Path, column: str) -> np.ndarray:
    """Numbers of a column; empty fields and ``nan`` are missing (``NaN``)."""
    out = np.full(len(values), np.nan)
    for i, text in enumerate(values):
        if not text:
            continue
        try:
            v = float(text)
        except ValueError:
            v = math.inf
        if math.isinf(v):
            raise InputContentError(
                f"{path}: row {i + 2}, column {column}: expected a finite number, got {text!r}")
        out[i] = v
    return out


def _missing_columns(path: Path, what: str, header: list[str], need: str) -> InputContentError:
    found = ", ".join(header) if header else "none"
    return InputContentError(f"{path}: {what} needs columns {need}; found: {found}")


# --------------------------------------------------------------------------- stored results

@dataclass(frozen=True)
class NodeResult:
    """The node values of a finished run, read back from its output folder.

    Carries what evaluation needs from a :class:`core.displacement.Displacement`
    (``nodes``, ``dz``, ``status``, ``determined``), so either can be evaluated.

    Attributes
    ----------
    nodes : NodeGrid
    dz : ndarray of float64
        Displacement, metres; ``NaN`` where undetermined.
    status : ndarray of str
        The run's node status words.
    method : str
        ``"unet"`` or ``"none"``.
    ulim : float or None
        The run's uncertainty limit (``None`` for ``none``).
    source : str
        The folder it was read from.
    """

    nodes: NodeGrid
    dz: np.ndarray
    status: np.ndarray
    method: str
    ulim: float | None
    source: str

    @property
    def determined(self) -> np.ndarray:
        """Mask of nodes with a displacement."""
        return (self.status == STATUS_OK) & np.isfinite(self.dz)

    @property
    def crs(self) -> CRS | None:
        """The run's working CRS."""
        return self.nodes.crs


def default_label(method: str, ulim: float | None) -> str:
    """The paper's name of a variant: ``"U-Net, ulim = 15 cm"`` or ``"w/o filtering"``."""
    if method == "none":
        return "w/o filtering"
    if method == "unet" and ulim is not None:
        return f"U-Net, ulim = {ulim * 100:g} cm"
    return method


def _read_run_record(path: Path) -> dict:
    if not path.exists():
        raise MissingFileError(f"{path}: run record does not exist; expected the {RECORD_NAME} "
                               "that `subsidence run` writes beside the CSV")
    try:
        record = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise InputFileError(f"{path}: cannot read run record ({exc})") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputContentError(f"{path}: the run record is not valid JSON ({exc})") from None
    if not isinstance(record, dict) or not isinstance(record.get("parameters"), dict):
        raise InputContentError(f"{path}: run record has no 'parameters' object")
    return record


def read_result(result_dir: str | Path) -> NodeResult:
    """Read a run's ``displacement.csv`` and ``run.json`` back into a :class:`NodeResult`.

    The lattice (spacing, origin) and the CRS come from ``run.json``; node
    lattice indices from the ``node_id`` column (``"{ix}_{iy}"``), checked
    against the ``x``/``y`` columns.

    Parameters
    ----------
    result_dir : str or Path
        Output folder of ``subsidence run``.

    Returns
    -------
    NodeResult

    Raises
    ------
    MissingFileError
        The folder, its CSV or its run record does not exist.
    InputFileError
        Either file is unreadable.
    InputContentError
        A file lacks columns, holds a bad value or disagrees with the other.
    CRSError
        The record's CRS cannot be interpreted.
    """
    folder = Path(result_dir)
    if not folder.is_dir():
        raise MissingFileError(f"{folder}: result folder does not exist")
    record_path = folder / RECORD_NAME
    record = _read_run_record(record_path)
    params = record["parameters"]
    try:
        spacing = float(params["node_spacing"])
        origin = (float(params["node_origin"][0]), float(params["node_origin"][1]))
        method = str(params["method"])
        ulim = float(params["ulim"]) if method == "unet" else None
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise InputContentError(f"{record_path}: run record parameters lack node_spacing, "
                             f"node_origin, method or ulim ({exc!r})") from None
    wkt = (record.get("crs") or {}).get("working")
    try:
        crs = CRS.from_wkt(wkt) if wkt else None
    except PyprojCRSError as exc:
        raise CRSError(f"{record_path}: cannot interpret the working CRS ({exc})") from None

    csv_path = folder / CSV_NAME
    what = "displacement CSV"
    header, rows = _read_table(csv_path, what)
    need = ("node_id", "x", "y", "dz_m", "status")
    if not set(need) <= set(header):
        raise _missing_columns(csv_path, what, header, ", ".join(need))
    ids = _column(header, rows, "node_id")
    if not ids:
        raise EmptyDataError(f"{csv_path}: the displacement CSV holds no nodes")
    bad = next((i for i in ids if not _is_node_id(i)), None)
    if bad is not None:
        raise InputContentError(f"{csv_path}: node_id {bad!r} is not of the form IX_IY")
    ix, iy = np.array([i.split("_") for i in ids], dtype=np.int64).T
    nodes = NodeGrid(ix, iy, spacing, origin, crs)
    x = _floats(_column(header, rows, "x"), csv_path, "x")
    y = _floats(_column(header, rows, "y"), csv_path, "y")
    off = ~((np.abs(x - nodes.x) <= POSITION_TOLERANCE_M)
            & (np.abs(y - nodes.y) <= POSITION_TOLERANCE_M))
    if off.any():
        k = int(np.flatnonzero(off)[0])
        raise InputContentError(
            f"{csv_path}: node {ids[k]} is at ({x[k]}, {y[k]}), but run.json's lattice "
            f"(spacing {spacing}, origin {origin}) puts it at ({nodes.x[k]}, {nodes.y[k]})")
    dz = _floats(_column(header, rows, "dz_m"), csv_path, "dz_m")
    status = np.array(_column(header, rows, "status"))
    return NodeResult(nodes, dz, status, method, ulim, str(folder))


def _is_node_id(text: str) -> bool:
    parts = text.split("_")
    return len(parts) == 2 and all(p.lstrip("-").isdigit() for p in parts)


# --------------------------------------------------------------------------- references

@dataclass(frozen=True)
class Reference:
    """Reference displacement of each node.

    Attributes
    ----------
    dz : ndarray of float64
        Reference ``dz`` per node (metres), ``NaN`` where there is none.
    source : str
        ``"zero"`` or the file it came from.
    matching : str
        How values were assigned to nodes: ``"zero"``, ``"node_id"``,
        ``"position"`` (CSV) or ``"bilinear"`` (raster).
    unmatched : int
        CSV rows that matched no node (0 for other sources).
    land_cover : ndarray of str, optional
        Land-cover class of each node from the CSV's ``land_cover`` column
        (``""`` where a node has none); ``None`` when the reference has no such column.
    """

    dz: np.ndarray
    source: str
    matching: str
    unmatched: int = 0
    land_cover: np.ndarray | None = None

    def to_dict(self) -> dict:
        """Plain-JSON description (without the values)."""
        return {"source": self.source, "matching": self.matching,
                "nodes_with_reference": int(np.isfinite(self.dz).sum()),
                "unmatched_rows": self.unmatched,
                "land_cover": self.land_cover is not None}


def reference_zero(nodes: NodeGrid) -> Reference:
    """Zero displacement at every node: the paper's stable-area assessment."""
    return Reference(np.zeros(len(nodes)), ZERO, ZERO)


def reference_from_csv(path: str | Path, nodes: NodeGrid,
                       tolerance: float = POSITION_TOLERANCE_M) -> Reference:
    """Reference values from a CSV with ``dz_m`` and ``node_id``, or ``dz_m``, ``x``, ``y``.

    An optional ``land_cover`` column names each node's land cover, for
    metrics per class (:func:`metrics_by_land_cover`). With a ``node_id`` column rows match nodes by id (ids are lattice-based,
    ``"{ix}_{iy}"``); otherwise a row matches the node whose lattice position is
    within ``tolerance`` of its ``x`` and ``y``. Rows matching no node are
    counted; nodes matching no row, or a row with an empty ``dz_m``, have no
    reference. Column names are case-insensitive.

    Parameters
    ----------
    path : str or Path
    nodes : NodeGrid
        The result's nodes.
    tolerance : float
        Largest coordinate offset of a row from its node, metres (1 mm).

    Returns
    -------
    Reference

    Raises
    ------
    MissingFileError, InputFileError
        Missing or unreadable file.
    InputContentError
        Missing columns (the message lists the columns found), a non-numeric
        value, or two rows for one node.
    """
    path = Path(path)
    what = "reference CSV"
    header, rows = _read_table(path, what)
    columns = set(header)
    if "dz_m" not in columns or not ("node_id" in columns or {"x", "y"} <= columns):
        raise _missing_columns(path, what, header, "dz_m and node_id, or dz_m, x and y")
    values = _floats(_column(header, rows, "dz_m"), path, "dz_m")
    if "node_id" in columns:
        matching = "node_id"
        index = {node_id: i for i, node_id in enumerate(nodes.ids.tolist())}
        labels = _column(header, rows, "node_id")
        target = np.array([index.get(v, -1) for v in labels], dtype=np.int64)
    else:
        matching = "position"
        x = _floats(_column(header, rows, "x"), path, "x")
        y = _floats(_column(header, rows, "y"), path, "y")
        if np.isnan(x).any() or np.isnan(y).any():
            k = int(np.flatnonzero(np.isnan(x) | np.isnan(y))[0])
            raise InputContentError(f"{path}: row {k + 2} has no x or y")
        s, (ox, oy) = nodes.spacing, nodes.origin
        ix, iy = np.rint((x - ox) / s).astype(np.int64), np.rint((y - oy) / s).astype(np.int64)
        on_lattice = (np.abs(x - (ox + ix * s)) <= tolerance) \
            & (np.abs(y - (oy + iy * s)) <= tolerance)
        index = {(a, b): i for i, (a, b) in enumerate(zip(nodes.ix.tolist(), nodes.iy.tolist()))}
        target = np.array([index.get((a, b), -1) if ok else -1
                           for a, b, ok in zip(ix.tolist(), iy.tolist(), on_lattice.tolist())],
                          dtype=np.int64)
        labels = [f"({a}, {b})" for a, b in zip(x.tolist(), y.tolist())]
    hit = target >= 0
    taken, counts = np.unique(target[hit], return_counts=True)
    if (counts > 1).any():
        node = taken[counts > 1][0]
        rows_of = np.flatnonzero(target == node) + 2
        raise InputContentError(
            f"{path}: rows {', '.join(map(str, rows_of[:3]))} all give node "
            f"{nodes.ids[node]}; expected one reference value per node")
    dz = np.full(len(nodes), np.nan)
    dz[target[hit]] = values[hit]
    land_cover = None
    if LAND_COVER_COLUMN in columns:
        land_cover = np.full(len(nodes), "", dtype=object)
        named = np.array([v.strip() for v in _column(header, rows, LAND_COVER_COLUMN)],
                         dtype=object)
        land_cover[target[hit]] = named[hit]
    unmatched = int((~hit).sum())
    if unmatched:
        log.info("%s: %d of %d rows match no node (e.g. %s)", path, unmatched, len(rows),
                 labels[int(np.flatnonzero(~hit)[0])])
    if not hit.any():
        log.warning("%s: no row matches a node of the result (by %s)", path, matching)
    return Reference(dz, str(path), matching, unmatched, land_cover)


def _check_raster_crs(raster_wkt: str | None, crs: CRS | None, path: Path) -> None:
    """Refuse a raster whose horizontal CRS differs from the result's."""
    if raster_wkt is None or crs is None:
        if (raster_wkt is None) != (crs is None):
            log.warning("%s: %s carries no CRS; assumed to be in the same CRS as the %s", path,
                        "the raster" if raster_wkt is None else "the result",
                        "result" if raster_wkt is None else "raster")
        return
    try:
        raster_crs = CRS.from_wkt(raster_wkt)
    except PyprojCRSError as exc:
        raise CRSError(f"{path}: cannot interpret the raster's CRS ({exc})") from None
    a, b = split_crs(raster_crs)[0], split_crs(crs)[0]
    if a is None or b is None or not same_horizontal(a, b):
        raise CRSError(
            f"{path}: reference raster is in {describe(raster_crs)}, the result in "
            f"{describe(crs)}; reproject the raster to the result's CRS")


def reference_from_raster(path: str | Path, nodes: NodeGrid, crs: CRS | None) -> Reference:
    """Reference values sampled from band 1 of a raster, bilinearly, at the nodes.

    Pixel values are taken at pixel centres and interpolated bilinearly
    between the four centres around a node (a node on a centre gets that
    pixel's value exactly). A node gets no reference when it lies outside the
    raster, or when a pixel with non-zero weight is nodata, masked or NaN.
    Between the outermost centres and the raster edge the edge pixels'
    values are extended (the index is clamped). Values are taken as metres.

    Parameters
    ----------
    path : str or Path
        GeoTIFF or any raster GDAL reads.
    nodes : NodeGrid
    crs : pyproj.CRS or None
        The result's CRS; the raster's horizontal CRS must be the same.

    Returns
    -------
    Reference

    Raises
    ------
    MissingFileError, InputFileError
        Missing or unreadable raster.
    CRSError
        The raster is in another CRS.
    """
    from rasterio.errors import RasterioError
    from rasterio.windows import Window

    path = Path(path)
    with open_raster_file(path, "reference raster") as src:
        _check_raster_crs(src.crs.to_wkt() if src.crs else None, crs, path)
        if src.count > 1:
            log.info("%s: %d bands; band 1 is the reference", path, src.count)
        inv = ~src.transform
        col = inv.a * nodes.x + inv.b * nodes.y + inv.c
        row = inv.d * nodes.x + inv.e * nodes.y + inv.f
        inside = (col >= 0) & (col <= src.width) & (row >= 0) & (row <= src.height)
        dz = np.full(len(nodes), np.nan)
        if not inside.any():
            log.warning("%s: no node of the result lies on the raster", path)
            return Reference(dz, str(path), "bilinear")
        # Fractional positions relative to pixel centres, clamped onto the raster.
        c = np.clip(col[inside] - 0.5, 0, src.width - 1)
        r = np.clip(row[inside] - 0.5, 0, src.height - 1)
        c0, r0 = np.floor(c).astype(np.int64), np.floor(r).astype(np.int64)
        c1, r1 = np.minimum(c0 + 1, src.width - 1), np.minimum(r0 + 1, src.height - 1)
        fc, fr = c - c0, r - r0
        # Read only the window around the nodes.
        wc, wr = int(c0.min()), int(r0.min())
        window = Window(wc, wr, int(c1.max()) - wc + 1, int(r1.max()) - wr + 1)
        try:
            band = src.read(1, window=window, masked=True)
        except RasterioError as exc:
            raise InputFileError(f"{path}: cannot read reference raster ({exc})") from None
    values = np.ma.filled(band.astype(np.float64), np.nan)
    total = np.zeros(c.size)
    bad = np.zeros(c.size, dtype=bool)
    for rr, wy in ((r0, 1 - fr), (r1, fr)):
        for cc, wx in ((c0, 1 - fc), (c1, fc)):
            v = values[rr - wr, cc - wc]
            w = wy * wx
            bad |= (w > 0) & ~np.isfinite(v)
            total += np.where(w > 0, w * np.nan_to_num(v), 0.0)
    dz[inside] = np.where(bad, np.nan, total)
    return Reference(dz, str(path), "bilinear")


def load_reference(spec: str | Path, nodes: NodeGrid, crs: CRS | None) -> Reference:
    """The reference named on the command line: ``"zero"``, a CSV, or a raster.

    ``.csv`` and ``.txt`` files are read as CSV, anything else as a raster.
    A file literally named ``zero`` is reached as ``./zero``.
    """
    if str(spec) == ZERO:
        return reference_zero(nodes)
    path = Path(spec)
    if path.suffix.lower() in CSV_SUFFIXES:
        return reference_from_csv(path, nodes)
    return reference_from_raster(path, nodes, crs)


# --------------------------------------------------------------------------- metrics

def _for_comparison(error: np.ndarray) -> np.ndarray:
    return np.round(np.abs(error), COMPARE_DECIMALS)


def classify(error: np.ndarray, config: EvaluationConfig = EvaluationConfig()) -> np.ndarray:
    """Error class of each node: ``0`` for ``|e| <= class_edges[0]`` and so on.

    ``NaN`` errors get :data:`CLASS_UNDETERMINED`. Edges belong to the lower
    class (an error of exactly 0.15 m is class 0).
    """
    error = np.asarray(error, dtype=np.float64)
    classes = np.searchsorted(np.asarray(config.class_edges), _for_comparison(error),
                              side="left").astype(np.int64)
    classes[~np.isfinite(error)] = CLASS_UNDETERMINED
    return classes


@dataclass(frozen=True)
class Metrics:
    """Summary of one result against a reference (2.3, Figures 6 and 8).

    Percentages are of nodes *with a reference*; nodes without one count only
    in ``n_without_reference``.

    Attributes
    ----------
    n_nodes : int
        All nodes of the result.
    n_without_reference : int
        Nodes left out because they have no reference value.
    n_reference : int
        Nodes with a reference value, the base of ``determined_pct``.
    n_determined : int
        Of those, nodes with a displacement.
    n_outliers : int
        Determined nodes with ``|e| > outlier_limit``.
    rmse_m : float
        Equation 9 over determined non-outliers; ``NaN`` when there are none.
    determined_pct : float
        ``100 · n_determined / n_reference``.
    outliers_pct : float
        ``100 · n_outliers / n_determined``; ``NaN`` when nothing is determined.
    mean_error_m, nmad_m : float
        Mean and NMAD (``1.4826 · median |e − median e|``) of the errors of
        determined non-outliers, like the paper's Figure 6/8 statistics
        (which use only ``|e| < 0.45 m``); ``NaN`` when there are none.
    class_counts : tuple of int
        Determined nodes per error class.
    """

    n_nodes: int
    n_without_reference: int
    n_reference: int
    n_determined: int
    n_outliers: int
    rmse_m: float
    determined_pct: float
    outliers_pct: float
    mean_error_m: float
    nmad_m: float
    class_counts: tuple[int, ...]

    @property
    def rmse_cm(self) -> float:
        """RMSE in centimetres, as the paper's tables give it."""
        return self.rmse_m * 100.0

    @property
    def n_undetermined(self) -> int:
        """Nodes with a reference but no displacement."""
        return self.n_reference - self.n_determined

    def criteria(self) -> tuple[float, float, float]:
        """The TOPSIS criteria in :data:`CRITERIA` order."""
        return (self.rmse_cm, self.determined_pct, self.outliers_pct)

    def to_dict(self) -> dict:
        """Plain-JSON form (``NaN`` becomes ``null`` when written)."""
        return {**asdict(self), "class_counts": list(self.class_counts),
                "rmse_cm": self.rmse_cm, "n_undetermined": self.n_undetermined}


def compute_metrics(error: np.ndarray, has_reference: np.ndarray,
                    config: EvaluationConfig = EvaluationConfig()) -> Metrics:
    """Metrics from per-node errors.

    Parameters
    ----------
    error : ndarray of float
        ``dz − reference`` per node; ``NaN`` where the node is undetermined
        (or has no reference).
    has_reference : ndarray of bool
        Nodes with a reference value.
    config : EvaluationConfig

    Returns
    -------
    Metrics

    Raises
    ------
    EmptyDataError
        No node has a reference value.
    """
    error = np.asarray(error, dtype=np.float64)
    has_reference = np.asarray(has_reference, dtype=bool)
    if error.shape != has_reference.shape:
        raise ParameterError(
            f"error and has_reference differ in shape: {error.shape} vs {has_reference.shape}")
    n_reference = int(has_reference.sum())
    if n_reference == 0:
        raise EmptyDataError("no node has a reference value; expected the reference to cover "
                             "at least one node of the result")
    determined = has_reference & np.isfinite(error)
    e = error[determined]
    outlier = _for_comparison(e) > config.outlier_limit
    kept = e[~outlier]
    n_det, n_out = int(e.size), int(outlier.sum())
    nan = float("nan")
    if kept.size:
        rmse = float(np.sqrt(np.mean(kept ** 2)))
        mean = float(np.mean(kept))
        nmad = float(NMAD_SCALE * np.median(np.abs(kept - np.median(kept))))
    else:
        rmse = mean = nmad = nan
    counts = np.bincount(classify(e, config), minlength=config.n_classes)
    return Metrics(
        n_nodes=int(error.size), n_without_reference=int(error.size - n_reference),
        n_reference=n_reference, n_determined=n_det, n_outliers=n_out,
        rmse_m=rmse, determined_pct=100.0 * n_det / n_reference,
        outliers_pct=100.0 * n_out / n_det if n_det else nan,
        mean_error_m=mean, nmad_m=nmad, class_counts=tuple(int(c) for c in counts))


@dataclass(frozen=True)
class Evaluation:
    """One result compared with a reference.

    Attributes
    ----------
    label : str
        Method and parameters, e.g. ``"U-Net, ulim = 15 cm"``.
    nodes : NodeGrid
    dz, reference, error : ndarray of float64
        Per node; ``error = dz − reference``, ``NaN`` where either is missing.
    classes : ndarray of int
        Error class, :data:`CLASS_UNDETERMINED` or :data:`CLASS_NO_REFERENCE`.
    metrics : Metrics
    config : EvaluationConfig
    reference_info : dict
        :meth:`Reference.to_dict` of the reference used.
    source : str
        Where the result came from (its folder, or ``""``).
    land_cover : ndarray of str, optional
        The reference's land cover per node, if it has one.
    """

    label: str
    nodes: NodeGrid
    dz: np.ndarray
    reference: np.ndarray
    error: np.ndarray
    classes: np.ndarray
    metrics: Metrics
    config: EvaluationConfig
    reference_info: dict = field(default_factory=dict)
    source: str = ""
    land_cover: np.ndarray | None = None


def evaluate(result, reference: Reference, config: EvaluationConfig = EvaluationConfig(),
             label: str = "") -> Evaluation:
    """Compare a result with a reference.

    Parameters
    ----------
    result : Displacement or NodeResult
        Anything with ``nodes``, ``dz`` and a boolean ``determined`` mask.
    reference : Reference
        Built for ``result.nodes``.
    config : EvaluationConfig
    label : str
        Method and parameters for tables.

    Returns
    -------
    Evaluation

    Raises
    ------
    ParameterError
        The reference has another node count.
    EmptyDataError
        No node has a reference value.
    """
    n = len(result.nodes)
    ref = np.asarray(reference.dz, dtype=np.float64)
    if ref.shape != (n,):
        raise ParameterError(
            f"reference has {ref.size} values for a result of {n} nodes; build it for the "
            "result's nodes")
    has_ref = np.isfinite(ref)
    dz = np.asarray(result.dz, dtype=np.float64)
    determined = np.asarray(result.determined, dtype=bool) & np.isfinite(dz)
    error = np.where(determined & has_ref, dz - ref, np.nan)
    try:
        metrics = compute_metrics(error, has_ref, config)
    except EmptyDataError:
        raise EmptyDataError(
            f"{reference.source}: no node of the result"
            f"{' ' + repr(label) if label else ''} has a reference value; expected the "
            "reference to cover the result's nodes") from None
    classes = classify(error, config)
    classes[~has_ref] = CLASS_NO_REFERENCE
    return Evaluation(label, result.nodes, np.where(determined, dz, np.nan), ref, error,
                      classes, metrics, config, reference.to_dict(),
                      str(getattr(result, "source", "")), reference.land_cover)


@dataclass(frozen=True)
class CoverMetrics:
    """The metrics of the nodes of one land-cover class.

    Attributes
    ----------
    land_cover : str
    metrics : Metrics
    median_error_m : float
        Median error of the class's determined nodes, outliers included
        (``NaN`` when none is determined): the bias a crop leaves.
    """

    land_cover: str
    metrics: Metrics
    median_error_m: float

    def to_dict(self) -> dict:
        """Plain-JSON form."""
        return {"land_cover": self.land_cover, **self.metrics.to_dict(),
                "median_error_m": self.median_error_m}


def metrics_by_land_cover(ev: Evaluation) -> list[CoverMetrics]:
    """Metrics per land-cover class of an evaluation, classes in name order.

    Empty when the reference named no land cover. Nodes with an empty class
    name are left out.
    """
    if ev.land_cover is None:
        return []
    has_ref = np.isfinite(ev.reference)
    out = []
    for cover in sorted({c for c in ev.land_cover.tolist() if c}):
        of = ev.land_cover == cover
        if not (of & has_ref).any():
            continue
        e = ev.error[of]
        determined = np.isfinite(e)
        out.append(CoverMetrics(cover, compute_metrics(e, has_ref[of], ev.config),
                                float(np.median(e[determined])) if determined.any()
                                else float("nan")))
    return out


def worst_land_cover(rows: Sequence[CoverMetrics]) -> CoverMetrics | None:
    """The class whose median error is farthest from zero (``None`` if none has one)."""
    finite = [r for r in rows if math.isfinite(r.median_error_m)]
    return max(finite, key=lambda r: abs(r.median_error_m)) if finite else None


# --------------------------------------------------------------------------- TOPSIS

def topsis(table: np.ndarray, higher_is_better: Sequence[bool] = HIGHER_IS_BETTER
           ) -> np.ndarray:
    """TOPSIS index of each variant (Equation 10), equal weights, L2 normalisation.

    Each criterion column is divided by its Euclidean norm over all variants;
    the ideal best (worst) variant takes each column's best (worst) value;
    ``TIndex = dWorst / (dWorst + dBest)`` with Euclidean distances.

    Degenerate cases: a column of zeros stays zero (it cannot tell variants
    apart); a criterion on which all variants are equal adds nothing to either
    distance; a variant at the ideal best (``dBest = 0``, e.g. the only
    variant, or all variants equal) gets ``TIndex = 1``, the limit of
    Equation 10 as ``dBest → 0``.

    Parameters
    ----------
    table : array_like, shape (n_variants, n_criteria)
        Criterion values, finite.
    higher_is_better : sequence of bool
        Direction of each criterion (default: RMSE lower, % determined higher,
        % outliers lower).

    Returns
    -------
    ndarray of float64, shape (n_variants,)

    Raises
    ------
    ParameterError
        Wrong shape or non-finite values.
    """
    x = np.asarray(table, dtype=np.float64)
    benefit = np.asarray(higher_is_better, dtype=bool)
    if x.ndim != 2 or x.shape[0] == 0 or x.shape[1] != benefit.size:
        raise ParameterError(
            f"TOPSIS table must be (variants, {benefit.size}) with at least one variant, got "
            f"shape {x.shape}")
    if not np.isfinite(x).all():
        row = int(np.flatnonzero(~np.isfinite(x).all(axis=1))[0])
        raise ParameterError(f"TOPSIS criteria must be finite; variant {row} has {x[row].tolist()}")
    norm = np.linalg.norm(x, axis=0)
    r = np.divide(x, norm, out=np.zeros_like(x), where=norm > 0)
    best = np.where(benefit, r.max(axis=0), r.min(axis=0))
    worst = np.where(benefit, r.min(axis=0), r.max(axis=0))
    d_best = np.linalg.norm(r - best, axis=1)
    d_worst = np.linalg.norm(r - worst, axis=1)
    total = d_best + d_worst
    return np.divide(d_worst, total, out=np.ones_like(total), where=d_best > 0)


@dataclass(frozen=True)
class Variant:
    """A row of a ranking table.

    Attributes
    ----------
    label : str
        Method and parameters.
    metrics : Metrics
    tindex : float
        TOPSIS index; ``NaN`` until ranked, and for variants whose criteria
        are undefined (no determined node, or only outliers).
    """

    label: str
    metrics: Metrics
    tindex: float = float("nan")


def rank_variants(rows: Sequence[Variant]) -> list[Variant]:
    """Variants with their TIndex, best first (ties keep the given order).

    As in the paper, every variant given (the "w/o filtering" baseline
    included) enters the normalisation. Variants with an undefined criterion
    (no determined node, or every determined node an outlier, so no RMSE)
    cannot be placed by TOPSIS: they are left out of it and listed last with
    ``TIndex = NaN``.
    """
    if not rows:
        raise ParameterError("no variants to rank; expected at least one")
    table = np.array([v.metrics.criteria() for v in rows], dtype=np.float64)
    ok = np.isfinite(table).all(axis=1)
    for v in (v for v, good in zip(rows, ok) if not good):
        log.warning("%s: RMSE or outlier share undefined (%d determined nodes); ranked last",
                    v.label, v.metrics.n_determined)
    tindex = np.full(len(rows), np.nan)
    if ok.any():
        tindex[ok] = topsis(table[ok])
    ranked = [replace(v, tindex=float(t)) for v, t in zip(rows, tindex)]
    # NaN sorts after every number; the sort is stable, so ties keep input order.
    return sorted(ranked, key=lambda v: -v.tindex if math.isfinite(v.tindex) else math.inf)


def _number(value: float, decimals: int) -> str:
    return f"{value:.{decimals}f}" if math.isfinite(value) else ""


def table_rows(ranked: Sequence[Variant], decimals: tuple[int, ...] = (1, 1, 1, 3)
               ) -> list[tuple[str, ...]]:
    """Rows of the paper's Table 2/3 as text: label, RMSE [cm], % determined, % outliers, TIndex."""
    rows = []
    for v in ranked:
        values = (*v.metrics.criteria(), v.tindex)
        rows.append((v.label, *(_number(val, d) for val, d in zip(values, decimals))))
    return rows


def write_table_markdown(path: Path, ranked: Sequence[Variant]) -> None:
    """Write the ranking as a Markdown table rounded like the paper's."""
    lines = ["| " + " | ".join(TABLE_HEADER) + " |", "|" + "---|" * len(TABLE_HEADER)]
    for row in table_rows(ranked):
        lines.append("| " + " | ".join(c.replace("|", r"\|") for c in row) + " |")
    Path(path).write_text("\n".join(lines) + "\n", encoding="utf-8")


def write_table_csv(path: Path, ranked: Sequence[Variant]) -> None:
    """Write the ranking as CSV, with more decimals than the Markdown table."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(TABLE_HEADER)
    writer.writerows(table_rows(ranked, (3, 3, 3, 4)))
    Path(path).write_text(buf.getvalue(), encoding="utf-8")


# --------------------------------------------------------------------------- per-node CSV

def _fmt(values: np.ndarray, decimals: int) -> list[str]:
    return [_number(v, decimals) for v in values.tolist()]


def write_evaluation_csv(path: Path, evaluations: Sequence[Evaluation]) -> None:
    """One row per node: ``node_id,x,y,dz_m,reference_m,error_m,class``.

    ``class`` is empty where the node is undetermined or has no reference.
    With several evaluations a leading ``variant`` column holds each row's label.
    """
    several = len(evaluations) > 1
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow((("variant",) if several else ())
                    + ("node_id", "x", "y", "dz_m", "reference_m", "error_m", "class"))
    for ev in evaluations:
        classes = ["" if c < 0 else str(c) for c in ev.classes.tolist()]
        columns = [ev.nodes.ids.tolist(), _fmt(ev.nodes.x, 3), _fmt(ev.nodes.y, 3),
                   _fmt(ev.dz, 4), _fmt(ev.reference, 4), _fmt(ev.error, 4), classes]
        if several:
            columns.insert(0, [ev.label] * len(ev.nodes))
        writer.writerows(zip(*columns))
    Path(path).write_text(buf.getvalue(), encoding="utf-8")


# --------------------------------------------------------------------------- outputs

def class_map_name(k: int, n: int) -> str:
    """File name of the class map of variant ``k`` (0-based) of ``n``."""
    return "classes.png" if n == 1 else f"classes_{k + 1}.png"


def write_by_cover_csv(path: Path, evaluations: Sequence[Evaluation]) -> None:
    """One row per variant and land-cover class, with the paper's metrics and the median error."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(("variant", "land_cover", "nodes", "determined", "rmse_cm",
                     "determined_pct", "outliers_pct", "median_error_cm"))
    for ev in evaluations:
        for row in metrics_by_land_cover(ev):
            m = row.metrics
            writer.writerow((ev.label, row.land_cover, m.n_reference, m.n_determined,
                             _number(m.rmse_cm, 1), _number(m.determined_pct, 1),
                             _number(m.outliers_pct, 1), _number(100 * row.median_error_m, 1)))
    Path(path).write_text(buf.getvalue(), encoding="utf-8")


def output_names(n_results: int, land_cover: bool = False) -> tuple[str, ...]:
    """Files :func:`write_evaluation` writes for ``n_results`` results.

    ``land_cover``: the reference names land covers, so per-class metrics are written.
    """
    names = [EVALUATION_CSV, METRICS_JSON, DENSITY_PNG]
    if land_cover:
        names.append(BY_COVER_CSV)
    names += [class_map_name(k, n_results) for k in range(n_results)]
    if n_results > 1:
        names += [TABLE_MD, TABLE_CSV]
    return tuple(names)


def write_evaluation(out_dir: str | Path, evaluations: Sequence[Evaluation],
                     overwrite: bool = False) -> tuple[list[Path], list[Variant]]:
    """Write every output of an assessment atomically.

    Writes ``evaluation.csv``, ``metrics.json``, a class map per result
    (``classes.png``, or ``classes_1.png`` … in the given order) and
    ``errors_density.png``; with several results also ``table.md`` and
    ``table.csv``, ranked by TOPSIS; where the reference names land covers,
    ``by_land_cover.csv``.

    Parameters
    ----------
    out_dir : str or Path
    evaluations : sequence of Evaluation
        Labels must differ when there are several.
    overwrite : bool
        Replace existing outputs.

    Returns
    -------
    written : list of Path
    ranked : list of Variant
        Best first; a single result is not ranked (``TIndex`` NaN).

    Raises
    ------
    ParameterError
        No evaluations, or duplicate labels.
    OutputError
        Outputs exist (without ``overwrite``) or cannot be written.
    """
    if not evaluations:
        raise ParameterError("nothing to write; expected at least one evaluation")
    labels = [ev.label for ev in evaluations]
    if len(evaluations) > 1:
        dupes = sorted({v for v in labels if labels.count(v) > 1})
        if dupes:
            raise ParameterError(
                f"variant labels must differ to be ranked; {', '.join(map(repr, dupes))} "
                "occurs more than once (name them with --label)")
    configs = {ev.config for ev in evaluations}
    if len(configs) > 1:
        raise ParameterError(
            f"evaluations use different class edges or outlier limits "
            f"({', '.join(sorted(map(str, configs)))}); expected one EvaluationConfig")
    variants = [Variant(ev.label, ev.metrics) for ev in evaluations]
    n = len(evaluations)
    ranked = rank_variants(variants) if n > 1 else variants
    tindex = {v.label: v.tindex for v in ranked}
    record = {
        "config": evaluations[0].config.to_dict(),
        "criteria": {"rmse": "cm, determined non-outliers (Eq. 9)",
                     "determined_pct": "of nodes with a reference",
                     "outliers_pct": "of determined nodes",
                     "mean_error_m and nmad_m": "determined non-outliers"},
        "variants": [{"label": ev.label, "result": ev.source, "reference": ev.reference_info,
                      "metrics": ev.metrics.to_dict(), "tindex": tindex[ev.label],
                      "rank": next(i for i, v in enumerate(ranked, 1) if v.label == ev.label)
                      if n > 1 else None,
                      "class_map": class_map_name(k, n),
                      **({"by_land_cover": [r.to_dict() for r in metrics_by_land_cover(ev)]}
                         if ev.land_cover is not None else {})}
                     for k, ev in enumerate(evaluations)],
        "class_map": {"colours": dict(zip(figures.class_labels(evaluations[0].config.class_edges),
                                          figures.class_colours(evaluations[0].config.n_classes))),
                      "undetermined": "hollow grey", "no reference": "not drawn"},
    }
    writers = {
        EVALUATION_CSV: lambda p: write_evaluation_csv(p, evaluations),
        METRICS_JSON: lambda p: write_record(p, record),
        DENSITY_PNG: lambda p: figures.density_plot(
            p, [ev.error[ev.classes >= 0] for ev in evaluations], labels,
            evaluations[0].config.outlier_limit),
    }
    for k, ev in enumerate(evaluations):
        writers[class_map_name(k, n)] = lambda p, ev=ev: figures.class_map(
            p, ev.nodes.x, ev.nodes.y, ev.classes, ev.config.class_edges, ev.label,
            CLASS_UNDETERMINED)
    if any(ev.land_cover is not None for ev in evaluations):
        writers[BY_COVER_CSV] = lambda p: write_by_cover_csv(p, evaluations)
    if n > 1:
        writers[TABLE_MD] = lambda p: write_table_markdown(p, ranked)
        writers[TABLE_CSV] = lambda p: write_table_csv(p, ranked)
    return write_atomically(Path(out_dir), writers, overwrite), ranked
