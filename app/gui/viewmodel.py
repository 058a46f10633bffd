"""The application state, and the only place that calls the engine.

:class:`ViewModel` holds everything a session knows: the two epochs with
their header facts and terrain previews, the working CRS, the region, the
node grid, the method and model, ``ulim``, the reference, the result and the
project. Widgets read its properties and call its methods; it tells them
what changed through signals and never touches a widget. Long work runs in
:class:`~app.gui.worker.JobRunner` threads; engine errors come out as the
``error`` signal (a title and the engine's message) and unexpected ones as
``crashed`` (a traceback), for the window to show as dialogs.

Moving ``ulim`` re-thresholds the cached per-cell predictions with
:func:`core.displacement.rethreshold`; the network never runs again for it.
The optional IQR post-filter (:mod:`core.postfilter`) is a view step too,
applied after re-thresholding; it costs about 0.2 s for 10 000 nodes, so it
runs in a worker and the map follows when it is done.

The comparison of issue 5 (:func:`core.comparison.compare`) runs in its own
worker; any of its variants can be put on the main map, where it behaves as
the result of a run with that variant's method, ``ulim`` and post-filter. The
last comparison is saved beside the project (:func:`core.session.save_comparison`)
and reopened with it, out of date when its inputs have changed since.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import shapely
from PySide6.QtCore import QObject, Signal
from PySide6.QtGui import QImage

from app.gui import project as projectfile
from app.gui.modelinfo import ModelInfo, read_model_info
from app.gui.nodeview import (COLOUR_MODES, NodeView, class_names, node_uncertainty, planned,
                              result_view)
from app.gui.statistics import DisplacementSummary, summarize
from app.gui.worker import JobRunner
from core import reading
from core.config import METHODS, PipelineConfig
from core.crs import describe, parse_crs_text
from core.displacement import Displacement, check_ulim, rethreshold
from core.errors import CRSError, EmptyDataError, OutputError, ParameterError, SubsidenceError
from core.evaluation import (Evaluation, Reference, Variant, default_label, evaluate,
                             load_reference, rank_variants)
from core.nodes import NodeGrid, Region, make_nodes, read_region, region_geojson
from core.pipeline import RunResult, check_epoch_overlap
from core.postfilter import IQRParams
from core.progress import Progress

log = logging.getLogger(__name__)

#: Reference words besides a file path.
REFERENCE_NONE = "none"
REFERENCE_ZERO = "zero"
DEFAULT_SPACING = 10.0
DEFAULT_ULIM = 0.20
STATISTICS_CSV = "statistics.csv"
#: Region sources that are not files (a file region is re-read when the CRS changes).
DRAWN, EDITED, FROM_PROJECT = "drawn", "edited", "project"
#: Label suffix of post-filtered variants (as :func:`core.comparison.default_variants`).
IQR_SUFFIX = " + IQR"
#: Points read per chunk in the window's runs. Folding a chunk into ``uni`` holds Python's
#: GIL throughout (``numpy.minimum.at``), about 0.25 s per million points on a busy
#: machine; a quarter of the engine's default keeps the window's thread waiting less.
GUI_CHUNK_POINTS = 250_000
#: Nice value added to the threads of runs and comparisons (Linux), so the window stays first.
BACKGROUND_NICENESS = 5
#: The model card beside the shipped checkpoint.
MODEL_CARD_NAME = "MODEL_CARD.md"
#: Methods the comparison can sweep, in the order of the paper's tables.
COMPARE_METHODS = ("none", "unet", "smrf", "csf", "atin")


@dataclass
class Epoch:
    """One opened point cloud.

    Attributes
    ----------
    path : Path
    info : reading.CloudInfo
        Header facts.
    preview : core.preview.TerrainPreview or None
        Coarse terrain, once the worker has gridded it.
    preview_crs : str or None
        WKT of the CRS the preview was asked in (``None``: the file's own).
    """

    path: Path
    info: reading.CloudInfo
    preview: object | None = None
    preview_crs: str | None = None

    def facts(self) -> list[tuple[str, str]]:
        """Header facts as ``(label, text)`` rows for display."""
        info = self.info
        b = info.bounds
        date = info.creation_date.isoformat() if info.creation_date else "not stated"
        return [("File", self.path.name),
                ("Points", f"{info.point_count:,}"),
                ("Format", f"LAS {info.version}, point format {info.point_format}"
                           f"{', LAZ' if info.compressed else ''}"),
                ("CRS", describe(info.horizontal_crs)),
                ("Vertical", (describe(info.vertical_crs) if info.vertical_crs is not None
                              else "not stated") + f"; Z in {info.z_unit}"
                 + (" (converted to metre)" if info.z_to_metre != 1 else "")),
                ("X", f"{b[0]:.2f} … {b[3]:.2f}"),
                ("Y", f"{b[1]:.2f} … {b[4]:.2f}"),
                ("Z", f"{b[2]:.2f} … {b[5]:.2f}"),
                ("Date", date)]


def _file_identity(path: str | Path | None) -> list | None:
    """Path, size and modification time: enough to notice a replaced input file."""
    if path is None:
        return None
    p = Path(path)
    try:
        st = p.stat()
    except OSError:
        return [str(p.resolve()), None, None]
    return [str(p.resolve()), st.st_size, st.st_mtime_ns]


def _cm(v: float) -> str:
    return "–" if not math.isfinite(v) else f"{v * 100:.1f} cm"


def _m(v: float) -> str:
    return "–" if not math.isfinite(v) else f"{v:.3f} m"


def _wkt(crs) -> str | None:
    return crs.to_wkt() if crs is not None else None


class ViewModel(QObject):
    """All state of one window, and every call into :mod:`core`.

    Signals
    -------
    epochChanged(int)
        Epoch 1 or 2 was opened or closed.
    previewChanged(int)
        The terrain preview of an epoch is ready (or gone).
    crsChanged()
        The working CRS or its warnings changed.
    regionChanged()
        The region polygon changed.
    nodesChanged()
        The node grid changed (or became invalid).
    resultChanged()
        A result arrived or was dropped, or it became (out of) date.
    displayChanged()
        What the map and statistics show changed (``ulim``, reference, colouring).
    comparisonChanged()
        The variants compared with TOPSIS changed.
    settingsChanged()
        Method, model, spacing, origin, ``ulim``, reference or colouring was set
        (panels resynchronise their controls).
    runBusyChanged(bool), runProgress(float, str)
        State of the displacement run.
    backgroundProgress(float, str)
        Previews, loading and saving.
    projectSaved(str)
        A project save finished (its path).
    error(str, str)
        An engine error for a dialog: title and message.
    crashed(str)
        An unexpected exception's traceback, for the crash dialog.
    notice(str)
        A passing message for the status bar.
    dirtyChanged(bool)
        Whether there are unsaved changes.
    projectPathChanged()
        The project file was set.
    terrainChanged()
        The terrain raster to show changed (epoch, kind or a new preview).
    postfilterBusyChanged(bool)
        The IQR post-filter of the display is being computed.
    compareBusyChanged(bool), compareProgress(float, str)
        State of the comparison run.
    compareChanged()
        A comparison result arrived, was dropped or went out of date.
    modelInfoChanged()
        What the Model field shows changed (:attr:`model_info`, :attr:`model_problem`).
    """

    epochChanged = Signal(int)
    previewChanged = Signal(int)
    crsChanged = Signal()
    regionChanged = Signal()
    nodesChanged = Signal()
    resultChanged = Signal()
    displayChanged = Signal()
    comparisonChanged = Signal()
    settingsChanged = Signal()
    runBusyChanged = Signal(bool)
    runProgress = Signal(float, str)
    backgroundProgress = Signal(float, str)
    projectSaved = Signal(str)
    error = Signal(str, str)
    crashed = Signal(str)
    notice = Signal(str)
    dirtyChanged = Signal(bool)
    projectPathChanged = Signal()
    terrainChanged = Signal()
    postfilterBusyChanged = Signal(bool)
    compareBusyChanged = Signal(bool)
    compareProgress = Signal(float, str)
    compareChanged = Signal()
    modelInfoChanged = Signal()

    def __init__(self, parent: QObject | None = None) -> None:
        super().__init__(parent)
        self._epochs: dict[int, Epoch | None] = {1: None, 2: None}
        self.working_crs = None
        self.crs_warnings: tuple[str, ...] = ()
        self.crs_problem: str | None = None
        #: The user's CRS for the epochs (EPSG code, WKT, ...), as typed; ``None``: the files'.
        self.crs_override: str | None = None
        self.region: Region | None = None
        self.region_source: str | None = None
        self.spacing = DEFAULT_SPACING
        self.origin: tuple[float, float] | None = None
        self.nodes: NodeGrid | None = None
        self.nodes_problem: str | None = None
        self.method = "unet"
        self.model: Path | None = None
        self.ulim = DEFAULT_ULIM
        self.postfilter = False
        self.postfilter_params = IQRParams()
        self.reference_spec = REFERENCE_NONE
        self.colour_by = "auto"
        self.terrain_epoch = 1
        self.terrain_kind = "hillshade"
        self.result = None               # core.pipeline.RunResult
        self.result_inputs: dict | None = None
        self.display: Displacement | None = None
        self.evaluation: Evaluation | None = None
        self.summary: DisplacementSummary | None = None
        self._reference: Reference | None = None
        self._variants: dict[str, Displacement] = {}
        self._run_inputs: dict | None = None
        #: The unfiltered display the post-filter job is working on.
        self._unfiltered: Displacement | None = None
        #: The last post-filtered display: (unfiltered display, parameters, filtered display).
        self._filtered: tuple = (None, None, None)
        #: Keep the display as a variant once the post-filter is done (after a run or a load).
        self._keep_when_filtered = False
        self.compare_result = None       # core.comparison.Comparison
        self.compare_specs: dict = {}    # label -> core.comparison.VariantSpec
        self._compare_inputs: dict | None = None
        self._compare_request: tuple | None = None
        self._compare_params = IQRParams()
        self.dirty = False
        self.project_path: Path | None = None

        self.run_job = JobRunner("run", self, niceness=BACKGROUND_NICENESS)
        self.run_job.busyChanged.connect(self.runBusyChanged)
        self.run_job.progress.connect(self.runProgress)
        self.run_job.finished.connect(self._on_run_finished)
        self.run_job.cancelled.connect(lambda: self.notice.emit("Run cancelled"))
        self.run_job.failed.connect(lambda m: self.error.emit("The run stopped", m))
        self.run_job.crashed.connect(self.crashed)
        self._preview_jobs = {i: self._background(f"preview{i}") for i in (1, 2)}
        self._preview_jobs[1].finished.connect(lambda p: self._on_preview(1, p))
        self._preview_jobs[2].finished.connect(lambda p: self._on_preview(2, p))
        self._load_job = self._background("load")
        self._load_job.finished.connect(self._on_result_loaded)
        self._save_job = self._background("save")
        self._save_job.finished.connect(self._on_saved)
        self._demo_job = self._background("demo")
        self._demo_job.finished.connect(self._on_demo_written)
        self.postfilter_job = JobRunner("postfilter", self)
        self.postfilter_job.busyChanged.connect(self.postfilterBusyChanged)
        self.postfilter_job.finished.connect(self._on_postfiltered)
        self.postfilter_job.cancelled.connect(self._filter_pending)
        self.postfilter_job.failed.connect(lambda m: self.error.emit("The post-filter failed", m))
        self.postfilter_job.crashed.connect(self.crashed)
        self.compare_job = JobRunner("compare", self, niceness=BACKGROUND_NICENESS)
        self.compare_job.busyChanged.connect(self.compareBusyChanged)
        self.compare_job.progress.connect(self.compareProgress)
        self.compare_job.finished.connect(self._on_compared)
        self.compare_job.cancelled.connect(lambda: self.notice.emit("Comparison cancelled"))
        self.compare_job.failed.connect(lambda m: self.error.emit("The comparison stopped", m))
        self.compare_job.crashed.connect(self.crashed)
        self._compare_load_job = self._background("load-comparison")
        self._compare_load_job.finished.connect(self._on_comparison_loaded)
        self._export_job = self._background("export-comparison")
        self._export_job.finished.connect(
            lambda written: self.notice.emit(f"Comparison written: {len(written)} files"))
        #: The checkpoint a U-Net run would use, once read; why it cannot be used, if so.
        self.model_info: ModelInfo | None = None
        self.model_problem: str | None = None
        self._model_identity: list | None = None
        self._model_job = JobRunner("model-info", self)
        self._model_job.finished.connect(self._on_model_info)
        self._model_job.failed.connect(self._on_model_problem)
        self._model_job.crashed.connect(self.crashed)
        self.settingsChanged.connect(self._refresh_model_info)
        self._refresh_model_info()

    def _background(self, name: str) -> JobRunner:
        job = JobRunner(name, self)
        job.progress.connect(self.backgroundProgress)
        job.failed.connect(lambda m: self.error.emit("That did not work", m))
        job.crashed.connect(self.crashed)
        return job

    @property
    def jobs(self) -> tuple[JobRunner, ...]:
        """Every job runner, for shutdown and tests."""
        return (self.run_job, *self._preview_jobs.values(), self._load_job, self._save_job,
                self._demo_job, self.postfilter_job, self.compare_job, self._compare_load_job,
                self._export_job, self._model_job)

    def shutdown(self) -> None:
        """Cancel all jobs and wait for their threads (before the window goes)."""
        for job in self.jobs:
            job.shutdown()

    # ------------------------------------------------------------------ state helpers

    def _set_dirty(self, dirty: bool = True) -> None:
        if dirty != self.dirty:
            self.dirty = dirty
            self.dirtyChanged.emit(dirty)

    def _fail(self, title: str, exc: SubsidenceError) -> None:
        log.info("%s: %s", title, exc)
        self.error.emit(title, str(exc))

    def epoch(self, i: int) -> Epoch | None:
        """Epoch ``i`` (1 or 2), or ``None``."""
        return self._epochs[i]

    @property
    def config(self) -> PipelineConfig:
        """Parameters of the next run, from the current settings."""
        return PipelineConfig(method=self.method, ulim=self.ulim, node_spacing=self.spacing,
                              node_origin=self.origin or (0.0, 0.0),
                              chunk_points=GUI_CHUNK_POINTS)

    def inputs(self) -> dict:
        """Fingerprint of what a run depends on (``ulim`` and the reference do not count)."""
        return {"epoch1": _file_identity(self._epochs[1] and self._epochs[1].path),
                "epoch2": _file_identity(self._epochs[2] and self._epochs[2].path),
                "region": self.region.geometry.wkt if self.region else None,
                "spacing": self.spacing, "origin": list(self.origin) if self.origin else None,
                "crs": self.crs_override, "method": self.method,
                "model": _file_identity(self.model) if self.method == "unet" else None}

    @property
    def working_crs_name(self) -> str:
        """Short name of the working CRS for display."""
        return describe(self.working_crs)

    @property
    def result_stale(self) -> bool:
        """Whether the inputs changed since the result was computed."""
        return self.result is not None and self.inputs() != self.result_inputs

    # ------------------------------------------------------------------ epochs

    def open_epoch(self, i: int, path: str | Path) -> bool:
        """Read the header of ``path`` as epoch ``i``; grid its preview in the background.

        Returns whether it was opened; a refusal is reported through ``error``.
        """
        path = Path(path)
        try:
            info = self._inspect(path)
        except SubsidenceError as exc:
            self._fail(f"Epoch {i} cannot be opened", exc)
            return False
        self._epochs[i] = Epoch(path, info)
        log.info("epoch %d: %s, %d points", i, path, info.point_count)
        self.epochChanged.emit(i)
        self._reconcile()
        self._refresh_previews()
        self._after_input_change()
        return True

    def _inspect(self, path: Path) -> reading.CloudInfo:
        """Header facts of ``path`` under the CRS override; refuses empty or unusable clouds."""
        info = reading.inspect_cloud(path, crs_override=self.crs_override)
        if info.point_count == 0:
            raise EmptyDataError(f"{path}: the file holds no points")
        if info.crs_problem is not None:
            hint = ("" if self.crs_override else
                    " If the file's CRS statement is wrong, set the epochs' CRS in the Data "
                    "panel first.")
            raise CRSError(info.crs_problem + hint)
        return info

    def set_crs_override(self, text: str | None) -> bool:
        """Assume the CRS ``text`` (EPSG code, WKT, ...) for both epochs; empty: the files'.

        The epochs' headers are read again under the new CRS. A region read
        from a file is read again into the new working CRS (its own CRS, if
        it states one, still holds); a drawn region keeps its coordinates,
        which were drawn over the data. Returns whether the CRS was taken;
        a CRS pyproj does not know, or one the epochs cannot be used in, is
        refused with an ``error`` and changes nothing.
        """
        text = (text or "").strip() or None
        if text == self.crs_override:
            return True
        try:
            if text is not None:
                parse_crs_text(text, "The CRS")
            previous, self.crs_override = self.crs_override, text
            try:
                infos = {i: self._inspect(e.path) for i, e in self._epochs.items() if e}
            except SubsidenceError:
                self.crs_override = previous
                raise
        except SubsidenceError as exc:
            self._fail("The CRS cannot be used", exc)
            self.crsChanged.emit()
            return False
        for i, info in infos.items():
            e = self._epochs[i]
            self._epochs[i] = Epoch(e.path, info, e.preview, e.preview_crs)
            self.epochChanged.emit(i)
        self._reconcile()
        self._refresh_previews()
        self._reread_region()
        self._after_input_change()
        self.notice.emit(f"Epoch CRS: {self.working_crs_name}" if text else
                         "Epoch CRS: as stated in the files")
        return True

    def _reread_region(self) -> None:
        """Express the region in the (new) working CRS, as :meth:`set_crs_override` says."""
        if self.region is None:
            return
        source = self.region_source
        is_file = source not in (None, DRAWN, EDITED, FROM_PROJECT) and Path(source).exists()
        try:
            # A drawn or edited polygon is in the working CRS by construction.
            region = read_region(source if is_file else self.region.geometry.wkt,
                                 self.working_crs, None if is_file else self.working_crs)
        except SubsidenceError as exc:
            self._fail("The region cannot be used in the new CRS", exc)
            self.clear_region()
            return
        self._set_region(region, source)

    def close_epoch(self, i: int) -> None:
        """Forget epoch ``i``."""
        self._preview_jobs[i].cancel()
        self._epochs[i] = None
        self.epochChanged.emit(i)
        self.previewChanged.emit(i)
        self.terrainChanged.emit()
        self._reconcile()
        self._after_input_change()

    def _reconcile(self) -> None:
        """Decide the working CRS and check coverage as soon as both epochs are known."""
        e1, e2 = self._epochs[1], self._epochs[2]
        self.crs_problem, self.crs_warnings = None, ()
        first = e1 or e2
        self.working_crs = first.info.horizontal_crs if first else None
        if e1 and e2:
            try:
                epochs = reading.reconcile_crs(e1.info, e2.info)
                self.working_crs, self.crs_warnings = epochs.crs, epochs.warnings
                check_epoch_overlap(reading.extent_in(e1.info, epochs.crs),
                                    reading.extent_in(e2.info, epochs.crs))
            except SubsidenceError as exc:
                self.crs_problem = str(exc)
                self._fail("The epochs cannot be compared", exc)
        self.crsChanged.emit()

    def _preview_target(self, i: int):
        """The CRS epoch ``i``'s preview must be in: the working CRS if it differs."""
        e = self._epochs[i]
        if (e is None or self.crs_problem or self.working_crs is None
                or e.info.horizontal_crs is None
                or e.info.horizontal_crs.equals(self.working_crs, ignore_axis_order=True)):
            return None
        return self.working_crs

    def _refresh_previews(self) -> None:
        from core.preview import terrain_preview

        for i, e in self._epochs.items():
            if e is None:
                continue
            target = self._preview_target(i)
            wkt = _wkt(target)
            if e.preview is not None and e.preview_crs == wkt:
                continue
            e.preview, e.preview_crs = None, wkt
            info = e.info

            def job(progress, cancelled, info=info, target=target):
                return terrain_preview(info, target, progress=Progress.of(progress, cancelled))

            self._preview_jobs[i].start(job)

    def _on_preview(self, i: int, preview) -> None:
        e = self._epochs[i]
        if e is not None:
            e.preview = preview
        self.previewChanged.emit(i)
        if i == self.terrain_epoch or self.terrain() is None:
            self.terrainChanged.emit()

    def set_terrain(self, epoch: int, kind: str) -> None:
        """Which epoch's preview the map shows, as ``"hillshade"`` or ``"elevation"``."""
        if epoch not in (1, 2) or kind not in ("hillshade", "elevation"):
            raise ValueError(f"terrain must be epoch 1 or 2, hillshade or elevation; got "
                             f"{epoch!r}, {kind!r}")
        if (epoch, kind) != (self.terrain_epoch, self.terrain_kind):
            self.terrain_epoch, self.terrain_kind = epoch, kind
            self.terrainChanged.emit()

    def terrain(self) -> tuple[np.ndarray, tuple[float, float, float, float]] | None:
        """The raster to show and its bounds: the chosen epoch's, else the other's."""
        for i in (self.terrain_epoch, 3 - self.terrain_epoch):
            e = self._epochs[i]
            if e is not None and e.preview is not None:
                p = e.preview
                values = p.hillshade if self.terrain_kind == "hillshade" else p.elevation.values
                return values, p.grid.bounds
        return None

    def data_bounds(self) -> tuple[float, float, float, float] | None:
        """Union of the epochs' header extents in the working CRS, if any epoch is open."""
        boxes = []
        for e in self._epochs.values():
            if e is None:
                continue
            try:
                boxes.append(reading.extent_in(e.info, self.working_crs))
            except CRSError:
                b = e.info.bounds
                boxes.append((b[0], b[1], b[3], b[4]))
        if not boxes:
            return None
        b = np.array(boxes)
        return (b[:, 0].min(), b[:, 1].min(), b[:, 2].max(), b[:, 3].max())

    # ------------------------------------------------------------------ region and nodes

    def set_region_vertices(self, points, source: str = DRAWN) -> bool:
        """Set the region to the polygon through ``points`` (working CRS)."""
        return self.set_region_parts([[points]], source)

    def set_region_parts(self, parts, source: str = EDITED) -> bool:
        """Set the region to one polygon per part: ``[[exterior, hole, ...], ...]``.

        Rings are ``(x, y)`` vertices in the working CRS without the closing
        repeat. Overlapping parts are merged by the engine's repair. Returns
        whether the region changed; an unusable shape leaves it as it was.
        """
        polygons = []
        for rings in parts:
            rings = [[(float(x), float(y)) for x, y in ring] for ring in rings]
            if not rings or len(rings[0]) < 3:
                self.notice.emit("A region needs at least three vertices")
                return False
            polygons.append(shapely.Polygon(rings[0], [r for r in rings[1:] if len(r) >= 3]))
        if not polygons:
            self.notice.emit("A region needs at least three vertices")
            return False
        geometry = polygons[0] if len(polygons) == 1 else shapely.MultiPolygon(polygons)
        try:
            region = read_region(geometry.wkt, self.working_crs, self.working_crs)
        except SubsidenceError as exc:
            self.notice.emit(f"Region not changed: {exc}")
            return False
        self._set_region(region, source)
        return True

    def load_region(self, path: str | Path) -> bool:
        """Read a region polygon from GeoJSON, WKT, a shapefile or a GeoPackage."""
        try:
            region = read_region(path, self.working_crs)
        except SubsidenceError as exc:
            self._fail("The region cannot be read", exc)
            return False
        self._set_region(region, str(Path(path).resolve()))
        for warning in region.warnings:
            self.notice.emit(warning)
        return True

    def clear_region(self) -> None:
        """Remove the region (and with it the node grid)."""
        if self.region is None:
            return
        self.region, self.region_source = None, None
        self.regionChanged.emit()
        self._update_nodes()

    def _set_region(self, region: Region, source: str) -> None:
        self.region, self.region_source = region, source
        self.regionChanged.emit()
        self._update_nodes()

    def region_parts(self) -> list[list[list[tuple[float, float]]]]:
        """The region's polygons as ``[[exterior, hole, ...], ...]``, for the canvas to edit.

        Vertices are in the working CRS, without the closing repeat.
        """
        if self.region is None:
            return []

        def ring(r) -> list[tuple[float, float]]:
            return [(float(x), float(y)) for x, y in np.asarray(r.coords)[:-1, :2]]

        return [[ring(p.exterior), *(ring(h) for h in p.interiors)]
                for p in shapely.get_parts(self.region.geometry)]

    def save_region(self, path: str | Path, overwrite: bool = False) -> bool:
        """Save the region as GeoJSON (with a ``crs`` member naming the working CRS)."""
        from core.export import write_atomically

        if self.region is None:
            self.notice.emit("There is no region to save")
            return False
        data = region_geojson(self.region.geometry, self.working_crs,
                              {"source": self.region_source})
        text = json.dumps(data, indent=1)
        path = Path(path)
        try:
            write_atomically(path.parent, {
                path.name: lambda p: p.write_text(text, encoding="utf-8")}, overwrite)
        except SubsidenceError as exc:
            self._fail("The region cannot be saved", exc)
            return False
        self.notice.emit(f"Region saved as {path}")
        return True

    def set_spacing(self, spacing: float) -> None:
        """Node spacing in metres."""
        if spacing != self.spacing:
            self.spacing = float(spacing)
            self._update_nodes()

    def set_origin(self, origin: tuple[float, float] | None) -> None:
        """A lattice point, or ``None`` for the default (0, 0)."""
        origin = None if origin is None else (float(origin[0]), float(origin[1]))
        if origin != self.origin:
            self.origin = origin
            self._update_nodes()

    def _update_nodes(self) -> None:
        self.nodes, self.nodes_problem = None, None
        if self.region is not None:
            try:
                self.nodes = make_nodes(self.region, self.config)
            except SubsidenceError as exc:
                self.nodes_problem = str(exc)
        self.nodesChanged.emit()
        self._after_input_change()

    # ------------------------------------------------------------------ method, model

    def set_method(self, method: str) -> None:
        """One of :data:`core.config.METHODS`."""
        if method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {method!r}")
        if method != self.method:
            self.method = method
            self._after_input_change()

    def set_model(self, path: str | Path | None) -> None:
        """U-Net checkpoint, or ``None`` for the shipped default."""
        path = None if path in (None, "") else Path(path)
        if path != self.model:
            self.model = path
            self._refresh_model_info()
            self._after_input_change()

    def _refresh_model_info(self) -> None:
        """Read the chosen (or shipped) checkpoint's width and hash in the background.

        Only when the file is another one or has changed since it was last read.
        """
        from core import pipeline

        path = self.model or pipeline.DEFAULT_MODEL
        identity = _file_identity(path)
        if identity == self._model_identity:
            return
        self._model_identity = identity
        self.model_info = self.model_problem = None
        if self.model is None and not path.exists():
            self.model_problem = "No default model is installed: choose a checkpoint."
            self._model_job.cancel()
            self.modelInfoChanged.emit()
            return
        shipped = self.model is None
        card = path.parent / MODEL_CARD_NAME if shipped else None
        self.modelInfoChanged.emit()
        self._model_job.start(lambda progress, cancelled: read_model_info(path, shipped, card))

    def _on_model_info(self, info: ModelInfo) -> None:
        self.model_info = info
        self.modelInfoChanged.emit()

    def _on_model_problem(self, message: str) -> None:
        self.model_problem = message
        self.modelInfoChanged.emit()

    def _after_input_change(self) -> None:
        self._set_dirty()
        self.resultChanged.emit()
        self.displayChanged.emit()

    # ------------------------------------------------------------------ running

    def check_ready(self, methods: tuple[str, ...] | None = None) -> str | None:
        """Why a run of ``methods`` (the chosen one) cannot start now; ``None`` when it can."""
        from core.pipeline import DEFAULT_MODEL

        if self._epochs[1] is None or self._epochs[2] is None:
            return "Open both epochs first (File → Open epoch 1 / epoch 2)."
        if self.crs_problem:
            return self.crs_problem
        if self.region is None:
            return "Draw or load a region polygon first."
        if self.nodes is None:
            return self.nodes_problem or "The region holds no nodes."
        if "unet" in (methods or (self.method,)):
            if self.model is None and not DEFAULT_MODEL.exists():
                return ("No U-Net model is selected and no default model is installed. "
                        "Choose a checkpoint file (Run panel → Model → Browse…), "
                        "or use the method 'none'.")
            if self.model is not None and not self.model.exists():
                return f"The model file {self.model} does not exist."
        return None

    def start_run(self) -> bool:
        """Start a displacement run with the current settings (cancels a running one)."""
        problem = self.check_ready()
        if problem:
            self.error.emit("Cannot run yet", problem)
            return False
        p1, p2 = self._epochs[1].path, self._epochs[2].path
        wkt, config, model, crs = self.region.geometry.wkt, self.config, self.model, \
            self.crs_override
        # The polygon is held in the working CRS; saying so spares a "no CRS" warning.
        region_crs = self.working_crs

        def job(progress, cancelled):
            from core import pipeline

            return pipeline.run(p1, p2, wkt, config, model=model, crs=crs, region_crs=region_crs,
                                progress=progress, cancelled=cancelled)

        self._run_inputs = self.inputs()
        self.run_job.start(job)
        return True

    def cancel_run(self) -> None:
        """Ask the running job to stop."""
        self.run_job.cancel()

    def _on_run_finished(self, result) -> None:
        self.set_result(result, self._run_inputs)
        d = self.display
        self._keep_when_filtered = self.postfilter
        if not self.postfilter:
            self.add_variant()        # a post-filtered display is kept when the filter is done
        self.notice.emit(f"Run finished: {int(d.determined.sum())} of {len(d.nodes)} nodes "
                         "determined")

    def set_result(self, result, inputs: dict | None) -> None:
        """Show ``result`` (a :class:`core.pipeline.RunResult`) computed from ``inputs``."""
        self.result, self.result_inputs = result, inputs
        self._reference = self.display = self._unfiltered = None
        self._filtered = (None, None, None)
        self._load_reference()
        self._rethreshold()
        self._set_dirty()
        self.resultChanged.emit()

    def clear_result(self) -> None:
        """Drop the result."""
        self.postfilter_job.cancel()
        self.result = self.result_inputs = self.display = self._unfiltered = None
        self._filtered = (None, None, None)
        self.evaluation = self.summary = self._reference = None
        self.resultChanged.emit()
        self.displayChanged.emit()

    # ------------------------------------------------------------------ ulim, reference, view

    @property
    def has_uncertainty(self) -> bool:
        """Whether the result can be re-thresholded (U-Net with cached predictions)."""
        return self.result is not None and self.result.displacement.predictions is not None

    def set_ulim(self, ulim: float) -> None:
        """Uncertainty limit in metres; re-thresholds the result at once (no network)."""
        ulim = check_ulim(ulim)
        if ulim == self.ulim:
            return
        self.ulim = ulim
        self._set_dirty()
        if self.result is not None:
            self._rethreshold()
        else:
            self.displayChanged.emit()

    def _rethreshold(self) -> None:
        base = self.result.displacement
        display = rethreshold(base, self.ulim) if base.predictions is not None else base
        self._unfiltered = display
        if not self.postfilter:
            self.postfilter_job.cancel()
            self.display = display
            self._evaluate()
            return
        if self.display is None:
            self.display = display    # shown unfiltered until the filter is done
            self._evaluate()
        self._filter_pending()

    def _filter_pending(self) -> None:
        """Post-filter the latest display, unless that is done or a filter job still runs.

        The filter cannot be interrupted, so while one job runs (a slider
        drag) later requests wait and only the latest of them runs next: the
        machine never works on displays nobody will see.
        """
        source, params, _ = self._filtered
        done = source is self._unfiltered and params == self.postfilter_params
        if (not self.postfilter or self.result is None or self._unfiltered is None or done
                or self.postfilter_job.busy):
            return
        result, display, params = self.result, self._unfiltered, self.postfilter_params

        def job(progress, cancelled):
            from core.postfilter import postfilter_displacement

            progress(0.0, "IQR post-filter")
            return result, display, params, postfilter_displacement(display, params)

        self.postfilter_job.start(job)

    def _on_postfiltered(self, done) -> None:
        result, unfiltered, params, filtered = done
        if result is self.result and self.postfilter:
            # Possibly for an earlier ulim of this result: still a consistent view meanwhile.
            self._filtered = (unfiltered, params, filtered)
            self.display = filtered
            self._evaluate()
            removed = int(np.count_nonzero(unfiltered.determined & ~filtered.determined))
            self.notice.emit(f"IQR post-filter: {removed} of "
                             f"{int(unfiltered.determined.sum())} determined nodes removed")
            if self._keep_when_filtered and unfiltered is self._unfiltered:
                self._keep_when_filtered = False
                self.add_variant()
        self._filter_pending()

    @property
    def display_postfiltered(self) -> bool:
        """Whether the shown display has been through the IQR post-filter."""
        return self.display is not None and self.display is self._filtered[2]

    @property
    def postfilter_busy(self) -> bool:
        """Whether the post-filter of the display is still being computed."""
        return self.postfilter_job.busy

    def set_postfilter(self, enabled: bool, window: float | None = None,
                       step: float | None = None) -> bool:
        """Switch the IQR post-filter of the display on or off, with window and step (m).

        The filter runs on the re-thresholded result in a worker; no run is needed.
        Returns whether the setting was taken (bad parameters give an ``error``).
        """
        try:
            params = dataclasses.replace(
                self.postfilter_params,
                window=self.postfilter_params.window if window is None else float(window),
                step=self.postfilter_params.step if step is None else float(step))
        except ParameterError as exc:
            self._fail("The post-filter cannot be used", exc)
            self.settingsChanged.emit()
            return False
        enabled = bool(enabled)
        if (enabled, params) == (self.postfilter, self.postfilter_params):
            return True
        self.postfilter, self.postfilter_params = enabled, params
        self._set_dirty()
        if self.result is not None:
            self._rethreshold()
        return True

    def _evaluate(self) -> None:
        d = self.display
        self.summary = summarize(d.dz, d.determined, d.status)
        self.evaluation = evaluate(d, self._reference) if self._reference is not None else None
        self.displayChanged.emit()

    def set_reference(self, spec: str) -> bool:
        """``"none"``, ``"zero"`` (stable area) or a reference CSV or raster path."""
        spec = str(spec)
        if spec == self.reference_spec:
            return True
        previous = self.reference_spec
        self.reference_spec = spec
        if self.result is not None and not self._load_reference():
            self.reference_spec = previous
            self._load_reference()
            self.settingsChanged.emit()
            return False
        self._set_dirty()
        if self.result is not None:
            self._evaluate()
        self.comparisonChanged.emit()
        return True

    def _reference_for(self, nodes: NodeGrid) -> Reference | None:
        if self.reference_spec == REFERENCE_NONE:
            return None
        return load_reference(self.reference_spec, nodes, self.result.crs if self.result
                              else self.working_crs)

    def _load_reference(self) -> bool:
        try:
            self._reference = self._reference_for(self.result.displacement.nodes)
        except SubsidenceError as exc:
            self._reference = None
            self._fail("The reference cannot be used", exc)
            return False
        return True

    def set_colour_by(self, mode: str) -> None:
        """Map colouring, one of :data:`app.gui.nodeview.COLOUR_MODES`."""
        if mode not in COLOUR_MODES:
            raise ValueError(f"colour mode must be one of {COLOUR_MODES}, got {mode!r}")
        if mode != self.colour_by:
            self.colour_by = mode
            self._set_dirty()
            self.displayChanged.emit()

    def node_view(self) -> NodeView | None:
        """What the map draws for the nodes now."""
        if self.display is not None and not self.result_stale:
            return result_view(self.display, self.evaluation, self.colour_by)
        if self.nodes is not None:
            data = list(self.nodes_with_data().values())
            return planned(self.nodes.x, self.nodes.y,
                           np.logical_and.reduce(data) if data else None)
        return None

    def nodes_with_data(self) -> dict[int, np.ndarray]:
        """Per opened epoch, which nodes have points of it within their 1 m square.

        Read off the epoch's terrain preview (its cells under the square's
        centre and corners), or, until the preview is ready, its header extent;
        empty without nodes.
        """
        out: dict[int, np.ndarray] = {}
        if self.nodes is None:
            return out
        x, y = self.nodes.x, self.nodes.y
        half = 0.5 * self.config.output_cells * self.config.cell_size
        for i, e in self._epochs.items():
            if e is None:
                continue
            if e.preview is not None and e.preview_crs == _wkt(self._preview_target(i)):
                grid, values = e.preview.grid, e.preview.elevation.values
                has = np.zeros(x.shape, dtype=bool)
                for dx, dy in ((0, 0), (-half, -half), (half, -half), (-half, half),
                               (half, half)):
                    row, col = grid.cell_of(x + dx, y + dy)
                    inside = grid.contains_cells(row, col)
                    has[inside] |= np.isfinite(values[row[inside], col[inside]])
            else:
                try:
                    xmin, ymin, xmax, ymax = reading.extent_in(e.info, self.working_crs)
                except CRSError:
                    xmin, ymin, _, xmax, ymax, _ = e.info.bounds
                has = ((x + half >= xmin) & (x - half <= xmax)
                       & (y + half >= ymin) & (y - half <= ymax))
            out[i] = has
        return out

    def _shown_node(self, i: int) -> bool:
        d = self.display
        return d is not None and not self.result_stale and 0 <= i < len(d.nodes)

    def node_details(self, i: int) -> str:
        """One node of the shown result in words, its parts separated by ``"; "``.

        Its displacement and elevations, status, the 5 cm cells of its square
        that hold points, and what entered each epoch's median: for the U-Net
        the cells whose ``u`` is below ``ulim`` (gaps filled by interpolation
        among them, so they can outnumber the cells with points), for the
        other methods the points.
        """
        d = self.display
        if not self._shown_node(i):
            if self.nodes is not None and 0 <= i < len(self.nodes):
                return f"node {self.nodes.ids[i]} at {self.nodes.x[i]:.2f}, {self.nodes.y[i]:.2f}"
            return ""
        square = d.config.output_cells ** 2
        head = f"node {d.nodes.ids[i]}: dz {_cm(d.dz[i])}, {d.status[i]}"
        if self.evaluation is not None:
            head += f", error {_cm(self.evaluation.error[i])}"
        parts = [head, f"z1 {_m(d.z1[i])}, z2 {_m(d.z2[i])}"]
        if d.predictions is not None:
            parts.append(f"u {_cm(node_uncertainty(d)[i])}")
        parts.append(f"5 cm cells with points {d.cells1[i]} and {d.cells2[i]} of {square}")
        if d.predictions is not None:
            parts.append(f"cells in the median {d.used1[i]} and {d.used2[i]} (u < "
                         f"{d.ulim * 100:.0f} cm, filled gaps included)")
        else:
            parts.append(f"points in the median {d.used1[i]} and {d.used2[i]}")
        return "; ".join(parts)

    def node_tooltip(self, i: int) -> str:
        """A short line on node ``i`` for the map's tooltip (empty for no node)."""
        if not self._shown_node(i):
            return (f"node {self.nodes.ids[i]}" if self.nodes is not None
                    and 0 <= i < len(self.nodes) else "")
        return self.node_details(i).split("; ")[0]

    # ------------------------------------------------------------------ comparison

    def add_variant(self) -> None:
        """Keep the shown result at the current ``ulim`` as a variant for the comparison."""
        if self.display is None:
            return
        label = default_label(self.display.method, self.display.ulim)
        if self.display_postfiltered:
            label += IQR_SUFFIX
        self._variants[label] = self.display
        self.comparisonChanged.emit()

    def clear_variants(self) -> None:
        """Forget the compared variants."""
        self._variants.clear()
        self.comparisonChanged.emit()

    def comparison(self) -> list[Variant]:
        """Variants ranked by TOPSIS against the reference (empty without one)."""
        if self.reference_spec == REFERENCE_NONE or not self._variants:
            return []
        rows = []
        try:
            for label, d in self._variants.items():
                rows.append(Variant(label, evaluate(d, self._reference_for(d.nodes)).metrics))
        except SubsidenceError as exc:
            self.notice.emit(f"Comparison unavailable: {exc}")
            return []
        return rank_variants(rows) if len(rows) > 1 else rows

    @property
    def variant_count(self) -> int:
        """Number of variants kept for the comparison."""
        return len(self._variants)

    # ------------------------------------------------------------------ comparison run (issue 5)

    def _compare_fingerprint(self) -> dict:
        """What a comparison depends on: a run's inputs without the method, and the reference."""
        inputs = self.inputs()
        del inputs["method"]
        inputs["model"] = _file_identity(self.model)
        inputs["reference"] = self.reference_spec
        return inputs

    @property
    def compare_stale(self) -> bool:
        """Whether the inputs or the reference changed since the comparison ran."""
        return (self.compare_result is not None
                and self._compare_fingerprint() != self._compare_inputs)

    def start_comparison(self, methods=COMPARE_METHODS, postfilter: bool = False,
                         workers: int = 1) -> bool:
        """Run the paper's sweeps of ``methods`` (``none`` is always added) and rank them.

        ``postfilter`` adds every variant once more with the IQR post-filter;
        ``workers`` processes run the ground filters. Starting again cancels
        the comparison before. Returns whether it started; why not is an ``error``.
        """
        methods = tuple(m for m in COMPARE_METHODS if m == "none" or m in methods)
        problem = self.check_ready(methods)
        if problem is None and self.reference_spec == REFERENCE_NONE:
            problem = ("Choose a reference first (stable area or a reference file, in the Run "
                       "panel): the comparison ranks the variants by their errors.")
        if problem:
            self.error.emit("Cannot compare yet", problem)
            return False
        p1, p2 = self._epochs[1].path, self._epochs[2].path
        wkt, config, model, crs = self.region.geometry.wkt, self.config, self.model, \
            self.crs_override
        # The polygon is held in the working CRS; saying so spares a "no CRS" warning.
        region_crs = self.working_crs
        reference, params, workers = self.reference_spec, self.postfilter_params, int(workers)

        def job(progress, cancelled):
            # Here, not in the window's thread: the sweeps import the ground filters.
            from core.comparison import compare, default_variants

            variants = default_variants(methods, postfilter=postfilter)
            return variants, compare(p1, p2, wkt, reference, variants, config, model=model,
                                     crs=crs, region_crs=region_crs, workers=workers,
                                     postfilter_params=params,
                                     progress=progress, cancelled=cancelled)

        self._compare_request = (self._compare_fingerprint(), params)
        self._compare_load_job.cancel()       # a project's saved comparison must not follow
        self.compare_job.start(job)
        return True

    def cancel_comparison(self) -> None:
        """Ask the running comparison to stop."""
        self.compare_job.cancel()

    def _on_compared(self, done) -> None:
        variants, comp = done
        inputs, params = self._compare_request
        self.compare_result, self._compare_inputs = comp, inputs
        self.compare_specs = {v.label: v for v in variants}
        self._compare_params = params
        self._set_dirty()                     # the comparison is saved with the project
        self.compareChanged.emit()
        best = comp.best[0].label if comp.best else "none"
        self.notice.emit(f"Comparison finished: {len(comp.ranked)} variants, best {best}")

    def clear_comparison(self) -> None:
        """Forget the comparison (and stop one that runs or is being loaded)."""
        self.compare_job.cancel()
        self._compare_load_job.cancel()
        self.compare_result, self.compare_specs, self._compare_inputs = None, {}, None
        self.compareChanged.emit()

    def compare_maps(self) -> list[tuple[str, NodeView]]:
        """Error-class maps of the comparison's best variant per method, best first."""
        comp = self.compare_result
        if comp is None:
            return []
        return [(v.label, result_view(comp.results[v.label], comp.evaluations[v.label], "error"))
                for v in comp.best]

    def compare_rows(self, every_variant: bool = False) -> list[Variant]:
        """The comparison's best variant per method (or every variant), best first."""
        comp = self.compare_result
        if comp is None:
            return []
        return list(comp.ranked if every_variant else comp.best)

    def show_variant(self, label: str) -> bool:
        """Put a compared variant on the main map, as the result of a run with its settings.

        The method, ``ulim`` (U-Net) and post-filter switch to the variant's,
        so the statistics, ``ulim`` slider and exports follow it.
        """
        comp, spec = self.compare_result, self.compare_specs.get(label)
        if comp is None or spec is None:
            self.notice.emit(f"No compared variant {label!r}")
            return False
        if self.compare_stale:
            self.error.emit("The comparison is out of date",
                            "The inputs or the reference changed since the comparison ran; "
                            "run the comparison again.")
            return False
        base = comp.results[label.removesuffix(IQR_SUFFIX) if spec.postfilter else label]
        self.method, self.postfilter = spec.method, spec.postfilter
        if spec.postfilter:
            self.postfilter_params = self._compare_params
        if spec.method == "unet":
            self.ulim = spec.params
        params = (dataclasses.asdict(spec.params) if dataclasses.is_dataclass(spec.params)
                  else spec.params)
        record = {**comp.record,
                  "parameters": {**comp.record.get("parameters", {}), "method": spec.method},
                  "variant": {"label": label, "method": spec.method, "params": params,
                              "postfilter": spec.postfilter}}
        self._load_job.cancel()           # a project's saved result must not replace it
        self.set_result(RunResult(base, comp.crs, self.region, record), self.inputs())
        self.settingsChanged.emit()
        self.notice.emit(f"The map shows {label}")
        return True

    def export_comparison(self, folder: str | Path, overwrite: bool = False) -> bool:
        """Write the comparison's tables, maps and HTML page into ``folder`` (background)."""
        from core.comparison import write_comparison

        comp = self.compare_result
        if comp is None:
            self.notice.emit("There is no comparison to export")
            return False
        folder = Path(folder)

        def job(progress, cancelled):
            progress(0.0, f"Writing the comparison to {folder}")
            return write_comparison(folder, comp, overwrite=overwrite)

        self._export_job.start(job)
        return True

    @property
    def busy_exporting(self) -> bool:
        """Whether a comparison export is being written."""
        return self._export_job.busy

    # ------------------------------------------------------------------ remembered settings

    def apply_defaults(self, method: str | None, ulim: float | None,
                       spacing: float | None) -> None:
        """Start from remembered settings (not a user edit: nothing becomes unsaved).

        Values that are not valid any more are ignored.
        """
        if method in METHODS:
            self.method = method
        try:
            if ulim is not None:
                self.ulim = check_ulim(float(ulim))
        except (SubsidenceError, TypeError, ValueError):
            pass
        try:
            value = float(spacing) if spacing is not None else None
        except (TypeError, ValueError):
            value = None
        if value is not None and math.isfinite(value) and value >= 1.0:
            self.spacing = value
            self._update_nodes()
            self._set_dirty(False)
        self.settingsChanged.emit()

    # ------------------------------------------------------------------ exports

    def existing_outputs(self, folder: str | Path) -> list[str]:
        """Names of the result exports that already exist in ``folder``."""
        from core.export import OUTPUT_NAMES

        return [n for n in OUTPUT_NAMES if (Path(folder) / n).exists()]

    def _export_record(self) -> dict:
        d = self.display
        record = dict(self.result.record)
        record["parameters"] = {**record.get("parameters", {}),
                                **({"ulim": d.ulim} if d.ulim is not None else {})}
        record["summary"] = d.summary()
        record["reference"] = self.reference_spec
        if self.display_postfiltered:
            record["postfilter"] = {"name": "iqr", **dataclasses.asdict(self.postfilter_params)}
        if self.evaluation is not None:
            record["evaluation"] = self.evaluation.metrics.to_dict()
        return record

    def export_results(self, folder: str | Path, overwrite: bool = False) -> list[Path]:
        """Write the shown result's CSV, GeoTIFF and run record (atomic)."""
        from core.export import write_outputs

        if self.display is None:
            self.notice.emit("There is no result to export")
            return []
        if self.postfilter_busy:
            self.notice.emit("The post-filter is still running; export again in a moment")
            return []
        extra = None
        if self.evaluation is not None:
            extra = {"error_m": ["" if not math.isfinite(e) else f"{e:.4f}"
                                 for e in self.evaluation.error.tolist()],
                     "error_class": class_names(self.evaluation.classes)}
        try:
            written = write_outputs(Path(folder), self.display, self.result.crs,
                                    self._export_record(), overwrite=overwrite,
                                    extra_columns=extra)
        except SubsidenceError as exc:
            self._fail("The results cannot be exported", exc)
            return []
        self.notice.emit(f"Exported {', '.join(p.name for p in written)} to {folder}")
        return written

    def export_map(self, path: str | Path, image: QImage, overwrite: bool = False) -> bool:
        """Save a rendered map image as PNG (atomic)."""
        from core.export import write_atomically

        def write(p: Path) -> None:
            if not image.save(str(p), "PNG"):
                raise OutputError(f"{path}: the map image cannot be encoded as PNG")

        path = Path(path)
        try:
            write_atomically(path.parent, {path.name: write}, overwrite)
        except SubsidenceError as exc:
            self._fail("The map cannot be exported", exc)
            return False
        self.notice.emit(f"Map saved as {path}")
        return True

    def statistics_rows(self) -> list[tuple[str, str, str]]:
        """The statistics panel's figures as ``(quantity, value, unit)`` rows."""
        rows: list[tuple[str, str, str]] = []
        d = self.display
        if d is None:
            return rows

        def num(v, scale=1.0, decimals=2):
            return "" if v is None or not math.isfinite(v) else f"{v * scale:.{decimals}f}"

        rows.append(("method", d.method, ""))
        if d.ulim is not None:
            rows.append(("ulim", num(d.ulim, 100, 1), "cm"))
        if self.display_postfiltered:
            pf = self.postfilter_params
            rows += [("IQR window", num(pf.window, 1, 1), "m"), ("IQR step", num(pf.step, 1, 1), "m")]
        rows.append(("nodes", str(len(d.nodes)), ""))
        for word, count in sorted(self.summary.status_counts.items()):
            rows.append((f"nodes {word}", str(count), ""))
        s = self.summary
        rows += [("dz mean", num(s.mean, 100), "cm"), ("dz median", num(s.median, 100), "cm"),
                 ("dz std", num(s.std, 100), "cm"), ("dz min", num(s.minimum, 100), "cm"),
                 ("dz max", num(s.maximum, 100), "cm")]
        if self.evaluation is not None:
            mt = self.evaluation.metrics
            rows += [("reference", self.reference_spec, ""),
                     ("RMSE", num(mt.rmse_m, 100), "cm"),
                     ("determined", num(mt.determined_pct, 1, 1), "%"),
                     ("outliers", num(mt.outliers_pct, 1, 1), "%"),
                     ("mean error", num(mt.mean_error_m, 100), "cm"),
                     ("NMAD", num(mt.nmad_m, 100), "cm")]
            names = ("<= 15 cm", "15-30 cm", "30-45 cm", "> 45 cm")
            for name, count in zip(names, mt.class_counts):
                rows.append((f"error {name}", str(count), "nodes"))
        return rows

    def export_statistics(self, path: str | Path, overwrite: bool = False) -> bool:
        """Write :meth:`statistics_rows` as CSV (atomic)."""
        from core.export import write_atomically

        if self.display is None:
            self.notice.emit("There are no statistics to export")
            return False
        buf = io.StringIO()
        writer = csv.writer(buf, lineterminator="\n")
        writer.writerow(("quantity", "value", "unit"))
        writer.writerows(self.statistics_rows())
        text = buf.getvalue()
        path = Path(path)
        try:
            write_atomically(path.parent, {
                path.name: lambda p: p.write_text(text, encoding="utf-8")}, overwrite)
        except SubsidenceError as exc:
            self._fail("The statistics cannot be exported", exc)
            return False
        self.notice.emit(f"Statistics saved as {path}")
        return True

    # ------------------------------------------------------------------ projects

    def project_state(self) -> projectfile.Project:
        """The current setup as a :class:`~app.gui.project.Project`."""
        e1, e2 = self._epochs[1], self._epochs[2]
        return projectfile.Project(
            epoch1=str(e1.path) if e1 else None, epoch2=str(e2.path) if e2 else None,
            region_wkt=self.region.geometry.wkt if self.region else None,
            region_source=self.region_source, crs=self.crs_override, spacing=self.spacing,
            origin=list(self.origin) if self.origin else None, method=self.method,
            model=str(self.model) if self.model else None, ulim_cm=self.ulim * 100,
            postfilter=self.postfilter, postfilter_window=self.postfilter_params.window,
            postfilter_step=self.postfilter_params.step,
            reference=self.reference_spec, colour_by=self.colour_by)

    def save_project(self, path: str | Path) -> None:
        """Save the project with its result and comparison beside it (atomic, background)."""
        from core.export import write_atomically
        from core.session import SavedComparison, comparison_writer, result_writer

        path = Path(path)
        if not path.name.endswith(projectfile.SUFFIX):
            path = path.with_name(path.name + projectfile.SUFFIX)
        state = self.project_state()
        writers = {}
        if self.result is not None:
            state.result = projectfile.result_name(path)
            state.result_inputs = self.result_inputs
            writers[state.result] = result_writer(self.result)
        if self.compare_result is not None:
            state.comparison = projectfile.comparison_name(path)
            state.comparison_inputs = self._compare_inputs
            specs = tuple(self.compare_specs.values())
            filtered = any(spec.postfilter for spec in specs)
            writers[state.comparison] = comparison_writer(SavedComparison(
                self.compare_result, specs, self._compare_params if filtered else None))
        writers[path.name] = lambda p: projectfile.write_project(p, state, path)

        def job(progress, cancelled):
            progress(0.0, f"Saving {path.name}")
            write_atomically(path.parent, writers, overwrite=True)
            progress(1.0, f"Saved {path.name}")
            return path

        self._save_job.start(job)

    def _on_saved(self, path: Path) -> None:
        self.project_path = path
        self._set_dirty(False)
        self.projectPathChanged.emit()
        self.notice.emit(f"Project saved as {path}")
        self.projectSaved.emit(str(path))

    @property
    def busy_saving(self) -> bool:
        """Whether a project save is still being written."""
        return self._save_job.busy

    def new_project(self) -> None:
        """Start over with nothing open."""
        for job in self.jobs:
            job.cancel()
        self._epochs = {1: None, 2: None}
        self.region = self.region_source = self.crs_override = None
        self.spacing, self.origin, self.method, self.model = DEFAULT_SPACING, None, "unet", None
        self.ulim, self.reference_spec, self.colour_by = DEFAULT_ULIM, REFERENCE_NONE, "auto"
        self.postfilter, self.postfilter_params = False, IQRParams()
        self._variants.clear()
        self.clear_comparison()
        self.project_path = None
        for i in (1, 2):
            self.epochChanged.emit(i)
            self.previewChanged.emit(i)
        self.terrainChanged.emit()
        self._reconcile()
        self.regionChanged.emit()
        self._update_nodes()
        self.clear_result()
        self.settingsChanged.emit()
        self.comparisonChanged.emit()
        self.projectPathChanged.emit()
        self._set_dirty(False)

    def open_project(self, path: str | Path) -> bool:
        """Open a project file; its saved result is loaded in the background if still valid.

        Its saved comparison is loaded too, and shown as out of date if its
        inputs changed since it ran.
        """
        path = Path(path)
        try:
            state = projectfile.read_project(path)
        except SubsidenceError as exc:
            self._fail("The project cannot be opened", exc)
            return False
        self.new_project()
        if state.crs:
            try:
                parse_crs_text(state.crs, "The project's CRS")
                self.crs_override = state.crs
            except SubsidenceError as exc:
                self._fail("The project's CRS cannot be used", exc)
        missing = []
        for i, p in ((1, state.epoch1), (2, state.epoch2)):
            if p is None:
                continue
            if not Path(p).exists():
                missing.append(p)
            else:
                self.open_epoch(i, p)
        if missing:
            self.error.emit("Some project files are missing",
                            "These files of the project cannot be found:\n"
                            + "\n".join(missing))
        self.spacing = state.spacing
        self.origin = tuple(state.origin) if state.origin else None
        self.method = state.method if state.method in METHODS else "unet"
        self.model = Path(state.model) if state.model else None
        try:
            self.ulim = check_ulim(state.ulim_cm / 100)
        except SubsidenceError:
            self.ulim = DEFAULT_ULIM
        try:
            self.postfilter_params = IQRParams(window=state.postfilter_window,
                                               step=state.postfilter_step)
            self.postfilter = state.postfilter
        except SubsidenceError as exc:
            self._fail("The project's post-filter settings cannot be used", exc)
        self.reference_spec = state.reference or REFERENCE_NONE
        self.colour_by = state.colour_by if state.colour_by in COLOUR_MODES else "auto"
        if state.region_wkt:
            try:
                self._set_region(read_region(state.region_wkt, self.working_crs,
                                             self.working_crs),
                                 state.region_source or FROM_PROJECT)
            except SubsidenceError as exc:
                self._fail("The project's region cannot be used", exc)
        self.settingsChanged.emit()
        self.project_path = path
        self.projectPathChanged.emit()
        if state.result:
            self._open_saved_result(path.parent / state.result, state.result_inputs)
        if state.comparison:
            self._open_saved_comparison(path.parent / state.comparison, state.comparison_inputs)
        self._set_dirty(False)
        return True

    def _open_saved_result(self, result_path: Path, inputs: dict | None) -> None:
        if inputs != self.inputs():
            self.notice.emit("The saved result no longer matches its inputs; run again to "
                             "see a result")
            return
        if not result_path.exists():
            self.notice.emit(f"The saved result {result_path.name} is missing; run again")
            return
        from core.session import load_result

        self._load_in_background(self._load_job, load_result, result_path, inputs)

    def _open_saved_comparison(self, comparison_path: Path, inputs: dict | None) -> None:
        if not comparison_path.exists():
            self.notice.emit(f"The saved comparison {comparison_path.name} is missing")
            return
        from core.session import load_comparison

        self._load_in_background(self._compare_load_job, load_comparison, comparison_path,
                                 inputs)

    @staticmethod
    def _load_in_background(runner, load, path: Path, inputs: dict | None) -> None:
        """``load(path)`` in ``runner``'s worker thread; it finishes with ``(loaded, inputs)``."""
        def job(progress, cancelled):
            progress(0.0, f"Loading {path.name}")
            return load(path), inputs

        runner.start(job)

    def _on_comparison_loaded(self, loaded) -> None:
        saved, inputs = loaded
        self.compare_result, self._compare_inputs = saved.comparison, inputs
        self.compare_specs = {spec.label: spec for spec in saved.specs}
        self._compare_params = saved.postfilter_params or IQRParams()
        self.compareChanged.emit()
        self.notice.emit("Saved comparison loaded" + (" (out of date: the inputs changed)"
                                                      if self.compare_stale else ""))

    def _on_result_loaded(self, loaded) -> None:
        result, inputs = loaded
        dirty = self.dirty
        self.set_result(result, inputs)
        self._keep_when_filtered = self.postfilter
        if not self.postfilter:
            self.add_variant()
        self._set_dirty(dirty)
        self.notice.emit("Saved result loaded")

    # ------------------------------------------------------------------ demo

    def load_demo(self, folder: str | Path) -> None:
        """Write the synthetic demo scene into ``folder`` (in the background) and open it."""
        folder = Path(folder)

        def job(progress, cancelled):
            from core.synthetic import SceneSpec, write_scene

            progress(0.0, "Writing the synthetic demo scene")
            return write_scene(folder, SceneSpec())

        self._demo_job.start(job)

    def _on_demo_written(self, paths: dict) -> None:
        from core.pipeline import DEFAULT_MODEL

        if self.open_epoch(1, paths["epoch1"]) and self.open_epoch(2, paths["epoch2"]):
            self.load_region(paths["region"])
            if self.model is None and not DEFAULT_MODEL.exists():
                self.method = "none"
                self.settingsChanged.emit()
                self._after_input_change()
            self.notice.emit(f"Demo scene opened from {paths['epoch1'].parent}")

    def busy_jobs(self) -> list[str]:
        """Names of the jobs still running."""
        return [job.name for job in self.jobs if job.busy]

