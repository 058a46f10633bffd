"""The main window: composes the canvas and the panels around one view model.

The window owns the menus, the toolbar, the status bar, file dialogs and
message boxes; it forwards the canvas's gestures to the view model and
redraws the canvas when the view model says something changed. Settings
(window layout, recent projects and point clouds, last folders, and the
method, ``ulim`` and spacing a new project starts with) persist through
QSettings. Files dropped on the window, or picked from File ▸ Open recent,
open by their kind: a project, a point cloud (epoch 1, then epoch 2, then a
question), or a region.
"""

from __future__ import annotations

import logging
import tempfile
from pathlib import Path

from PySide6.QtCore import QSettings, Qt, QTimer
from PySide6.QtGui import QAction, QCloseEvent, QCursor, QKeySequence
from PySide6.QtWidgets import (QDockWidget, QFileDialog, QLabel, QMainWindow, QMessageBox,
                               QScrollArea, QToolTip, QWidget)

from app.gui import dialogs
from app.gui.canvas import MapCanvas, configure_pyqtgraph
from app.gui.panels import ComparePanel, DataPanel, RunPanel, StatsPanel
from app.gui.project import SUFFIX as PROJECT_SUFFIX, looks_like_project
from app.gui.viewmodel import DRAWN, EDITED, ViewModel

log = logging.getLogger(__name__)

CLOUD_FILTER = "Point clouds (*.las *.laz *.LAS *.LAZ);;All files (*)"
REGION_FILTER = ("Regions (*.geojson *.json *.wkt *.txt *.shp *.gpkg);;All files (*)")
PROJECT_FILTER = f"Subsidence projects (*{PROJECT_SUFFIX});;All files (*)"
MODEL_FILTER = "U-Net checkpoints (*.pt *.pth);;All files (*)"
REFERENCE_FILTER = "References (*.csv *.txt *.tif *.tiff);;All files (*)"
CLOUD_SUFFIXES = (".las", ".laz")
REGION_SUFFIXES = (".geojson", ".json", ".wkt", ".txt", ".shp", ".gpkg")
MAX_RECENT = 10
#: Recent-file lists in the settings, by kind of file.
RECENT_KEYS = {"project": "recent/projects", "cloud": "recent/clouds"}
#: A size that leaves room for the panels on a 1366 × 768 screen.
DEFAULT_SIZE = (1340, 720)
#: Widths of the left and right docks at the default size.
DOCK_WIDTHS = (300, 340)


def file_kind(path: str | Path) -> str | None:
    """``"project"``, ``"cloud"`` or ``"region"`` by a file's name (and, for .json, content).

    ``None`` for a file the window cannot open.
    """
    p = Path(path)
    suffix = p.suffix.lower()
    if looks_like_project(p):
        return "project"
    if suffix in CLOUD_SUFFIXES:
        return "cloud"
    if suffix in REGION_SUFFIXES:
        return "region"
    return None


def _scrolled(widget: QWidget) -> QScrollArea:
    area = QScrollArea()
    area.setWidget(widget)
    area.setWidgetResizable(True)
    # Panels reflow to the dock's width instead of scrolling sideways.
    area.setHorizontalScrollBarPolicy(Qt.ScrollBarPolicy.ScrollBarAlwaysOff)
    area.setFrameShape(QScrollArea.Shape.NoFrame)
    return area


class MainWindow(QMainWindow):
    """The application window.

    Parameters
    ----------
    settings : QSettings, optional
        Where layout and recent files persist; the application's default when omitted.
    reporter : dialogs.CrashReporter, optional
        Shows and logs unexpected exceptions; a plain crash dialog when omitted.
    """

    def __init__(self, settings: QSettings | None = None,
                 reporter: dialogs.CrashReporter | None = None) -> None:
        super().__init__()
        configure_pyqtgraph()
        self.settings = settings or QSettings()
        self.reporter = reporter
        self.vm = ViewModel(self)
        self._zoomed_to_data = False
        self._close_after_save = False

        self.canvas = MapCanvas()
        self.setCentralWidget(self.canvas)
        self.data_panel = DataPanel(self.vm)
        self.run_panel = RunPanel(self.vm)
        self.stats_panel = StatsPanel(self.vm)
        self.compare_panel = ComparePanel(self.vm)
        self.data_dock = self._dock("Data", self.data_panel, Qt.DockWidgetArea.LeftDockWidgetArea)
        self.stats_dock = self._dock("Statistics", self.stats_panel,
                                     Qt.DockWidgetArea.LeftDockWidgetArea)
        self.compare_dock = self._dock("Comparison", self.compare_panel,
                                       Qt.DockWidgetArea.LeftDockWidgetArea)
        self.tabifyDockWidget(self.data_dock, self.stats_dock)
        self.tabifyDockWidget(self.stats_dock, self.compare_dock)
        self.data_dock.raise_()
        self.run_dock = self._dock("Run", self.run_panel, Qt.DockWidgetArea.RightDockWidgetArea)
        self.resizeDocks([self.data_dock, self.run_dock], list(DOCK_WIDTHS),
                         Qt.Orientation.Horizontal)

        self.coords = QLabel("")
        self.coords.setMinimumWidth(260)
        self.node_info = QLabel("")
        self.statusBar().addWidget(self.node_info, 1)
        self.statusBar().addPermanentWidget(self.coords)

        self._nodes_timer = QTimer(self, singleShot=True, interval=0)
        self._nodes_timer.timeout.connect(self._draw_nodes)
        self._make_actions()
        self._connect()
        self.setAcceptDrops(True)
        self.resize(*DEFAULT_SIZE)
        self._default_layout = self.saveState()
        self._restore_layout()
        self._apply_remembered()
        self._update_title()

    # ------------------------------------------------------------------ construction

    def _dock(self, title: str, widget: QWidget, area) -> QDockWidget:
        dock = QDockWidget(title, self)
        dock.setObjectName(f"dock-{title.lower()}")
        dock.setWidget(_scrolled(widget))
        self.addDockWidget(area, dock)
        return dock

    def _action(self, text: str, slot, shortcut=None, tip: str = "", checkable=False) -> QAction:
        action = QAction(text, self)
        if shortcut is not None:
            action.setShortcut(QKeySequence(shortcut))
            # Any window of the program: a floating dock, or the window a dialog gave back.
            action.setShortcutContext(Qt.ShortcutContext.ApplicationShortcut)
        words = tip or text.replace("&", "")        # "&" marks the menu's access key only
        action.setToolTip(f"{words} ({QKeySequence(shortcut).toString()})" if shortcut
                          else words)
        action.setStatusTip(words)
        action.setCheckable(checkable)
        action.triggered.connect(slot)
        return action

    def _make_actions(self) -> None:
        a = self._action
        self.act_new = a("&New project", self.new_project, QKeySequence.StandardKey.New)
        self.act_open = a("&Open project…", self.open_project_dialog, QKeySequence.StandardKey.Open)
        self.act_save = a("&Save project", self.save_project, QKeySequence.StandardKey.Save)
        self.act_save_as = a("Save project &as…", self.save_project_as,
                             QKeySequence.StandardKey.SaveAs)
        self.act_epoch1 = a("Open epoch &1…", lambda: self.open_epoch_dialog(1), "Ctrl+1",
                            "Open the point cloud of epoch 1")
        self.act_epoch2 = a("Open epoch &2…", lambda: self.open_epoch_dialog(2), "Ctrl+2",
                            "Open the point cloud of epoch 2")
        self.act_demo = a("Open the &demo scene", self.open_demo, None,
                          "Write and open a small synthetic subsidence scene")
        self.act_export = a("&Export results…", self.export_results_dialog, "Ctrl+E",
                            "displacement.csv, displacement.tif and run.json")
        self.act_export_map = a("Export &map as PNG…", self.export_map_dialog, "Ctrl+Shift+E")
        self.act_export_stats = a("Export &statistics as CSV…", self.export_statistics_dialog,
                                  "Ctrl+Alt+E")
        self.act_quit = a("&Quit", self.close, QKeySequence.StandardKey.Quit)
        self.act_draw = a("&Draw region", self.toggle_drawing, "D",
                          "Click vertices on the map, double-click (or Enter) to close, Esc to "
                          "cancel", checkable=True)
        self.act_load_region = a("&Load region…", self.load_region_dialog, "Ctrl+G")
        self.act_save_region = a("&Save region as GeoJSON…", self.save_region_dialog,
                                 "Ctrl+Shift+G")
        self.act_clear_region = a("&Clear region", self.vm.clear_region)
        self.act_run = a("&Run", self.vm.start_run, "F5", "Compute the displacements")
        self.act_cancel = a("&Cancel", self.vm.cancel_run, "Shift+F5", "Stop the running job")
        self.act_cancel.setEnabled(False)
        self.act_model = a("Choose &model…", self.choose_model_dialog, "Ctrl+M",
                           "Choose a U-Net checkpoint")
        self.act_zoom = a("&Zoom to data", self.zoom_to_data, "Ctrl+0")
        self.act_zoom_region = a("Zoom to &region", self.zoom_to_region, "Ctrl+9",
                                 "Show the whole region on the map")
        self.act_compare = a("Co&mpare methods", self.start_comparison, "F6",
                             "Run the paper's method comparison and rank it with TOPSIS")
        self.act_reset_layout = a("&Reset layout", self.reset_layout, None,
                                  "Put the panels back where they start")

        menu = self.menuBar().addMenu("&File")
        for act in (self.act_new, self.act_open):
            menu.addAction(act)
        self.recent_menu = menu.addMenu("Open &recent")
        self.recent_menu.aboutToShow.connect(self._fill_recent)
        for act in (self.act_save, self.act_save_as, None, self.act_epoch1, self.act_epoch2,
                    self.act_demo, None, self.act_export, self.act_export_map,
                    self.act_export_stats, None, self.act_quit):
            menu.addSeparator() if act is None else menu.addAction(act)
        menu = self.menuBar().addMenu("&Region")
        for act in (self.act_draw, self.act_load_region, self.act_save_region,
                    self.act_clear_region):
            menu.addAction(act)
        menu = self.menuBar().addMenu("R&un")
        for act in (self.act_run, self.act_cancel, self.act_model, self.act_compare):
            menu.addAction(act)
        menu = self.menuBar().addMenu("&View")
        menu.addAction(self.act_zoom)
        menu.addAction(self.act_zoom_region)
        for dock in (self.data_dock, self.run_dock, self.stats_dock, self.compare_dock):
            menu.addAction(dock.toggleViewAction())
        menu.addSeparator()
        menu.addAction(self.act_reset_layout)
        self._fill_recent()

        bar = self.addToolBar("Main")
        bar.setObjectName("toolbar-main")
        for act in (self.act_epoch1, self.act_epoch2, None, self.act_draw, self.act_load_region,
                    None, self.act_run, self.act_cancel, None, self.act_export, self.act_zoom):
            bar.addSeparator() if act is None else bar.addAction(act)

    def _connect(self) -> None:
        vm, canvas = self.vm, self.canvas
        vm.error.connect(lambda title, msg: dialogs.show_error(self, title, msg))
        vm.crashed.connect(self._crash)
        vm.notice.connect(lambda msg: self.statusBar().showMessage(msg, 8000))
        vm.backgroundProgress.connect(
            lambda f, msg: self.statusBar().showMessage(f"{msg} ({f * 100:.0f} %)", 3000))
        vm.regionChanged.connect(self._draw_region)
        for signal in (vm.nodesChanged, vm.resultChanged, vm.displayChanged, vm.previewChanged,
                       vm.epochChanged):
            signal.connect(self._nodes_timer.start)
        vm.terrainChanged.connect(self._draw_terrain)
        vm.epochChanged.connect(self._epoch_opened)
        vm.dirtyChanged.connect(self._update_title)
        vm.projectPathChanged.connect(self._update_title)
        vm.runBusyChanged.connect(self._run_busy)
        vm.compareBusyChanged.connect(lambda busy: self.act_compare.setEnabled(not busy))
        vm.run_job.finished.connect(self._result_arrived)
        self.run_panel.drawRequested.connect(self.toggle_drawing)
        self.run_panel.zoomRegionRequested.connect(self.zoom_to_region)
        self.run_panel.loadRegionRequested.connect(self.load_region_dialog)
        self.run_panel.saveRegionRequested.connect(self.save_region_dialog)
        self.run_panel.modelBrowseRequested.connect(self.choose_model_dialog)
        self.run_panel.referenceBrowseRequested.connect(self.choose_reference_dialog)
        self.data_panel.openRequested.connect(self.open_epoch_dialog)
        self.compare_panel.exportRequested.connect(self.export_comparison_dialog)
        canvas.polygonDrawn.connect(lambda pts: vm.set_region_vertices(pts, DRAWN))
        canvas.polygonEdited.connect(lambda parts: vm.set_region_parts(parts, EDITED))
        canvas.regionRemoved.connect(vm.clear_region)
        canvas.cursorMoved.connect(self._cursor)
        canvas.nodeHovered.connect(self._hover)
        canvas.nodeClicked.connect(self._click)
        canvas.drawingChanged.connect(self.act_draw.setChecked)

    # ------------------------------------------------------------------ view updates

    def _crash(self, details: str) -> None:
        if self.reporter is not None:
            self.reporter.report(details)
        else:
            log.error("unexpected exception:\n%s", details)
            dialogs.show_crash(self, details, None)

    def _draw_region(self) -> None:
        self.canvas.set_region(self.vm.region_parts())

    def _draw_nodes(self) -> None:
        self.canvas.show_nodes(self.vm.node_view())

    def _draw_terrain(self) -> None:
        terrain = self.vm.terrain()
        if terrain is None:
            self.canvas.show_terrain(None)
        else:
            self.canvas.show_terrain(terrain[0], terrain[1], self.vm.terrain_kind)

    def _epoch_opened(self, _i: int) -> None:
        if not self._zoomed_to_data and self.vm.data_bounds() is not None:
            self.zoom_to_data()
            self._zoomed_to_data = True

    def zoom_to_data(self) -> None:
        """Fit the view to the epochs' extent (or the region's)."""
        bounds = self.vm.data_bounds()
        if bounds is None and self.vm.region is not None:
            bounds = self.vm.region.geometry.bounds
        if bounds is not None:
            self.canvas.zoom_to(bounds)

    def zoom_to_region(self) -> None:
        """Fit the view to the region."""
        if self.vm.region is not None:
            self.canvas.zoom_to(self.vm.region.geometry.bounds)

    def _run_busy(self, busy: bool) -> None:
        self.act_cancel.setEnabled(busy)
        self.act_run.setEnabled(not busy)

    def _result_arrived(self, _result) -> None:
        if self.vm.display is not None and not self.vm.result_stale:
            self.stats_dock.raise_()

    def _update_title(self) -> None:
        name = self.vm.project_path.name if self.vm.project_path else "Untitled"
        self.setWindowTitle(f"{name}[*] — Subsidence")
        self.setWindowModified(self.vm.dirty)

    def _cursor(self, x: float, y: float) -> None:
        crs = self.vm.working_crs_name if self.vm.working_crs is not None else "no CRS"
        self.coords.setText(f"E {x:,.2f}  N {y:,.2f}  ({crs})")

    def _hover(self, i: int) -> None:
        self.node_info.setText(self.vm.node_details(i) if i >= 0 else "")
        self.canvas.setToolTip(self.vm.node_tooltip(i) if i >= 0 else "")

    def _click(self, i: int) -> None:
        if i >= 0:
            QToolTip.showText(QCursor.pos(), self.vm.node_details(i).replace("; ", "\n"),
                              self.canvas)

    # ------------------------------------------------------------------ settings

    def _restore_layout(self) -> None:
        geometry = self.settings.value("window/geometry")
        if geometry is None or not self.restoreGeometry(geometry):
            self._fit_to_screen()
        state = self.settings.value("window/state")
        if state is not None:
            self.restoreState(state)

    def _fit_to_screen(self) -> None:
        """The default size, shrunk to a smaller screen, centred on it."""
        screen = self.screen()
        if screen is None:
            return
        area = screen.availableGeometry()
        frame = self.frameGeometry().size() - self.geometry().size()
        width = min(DEFAULT_SIZE[0], area.width() - frame.width())
        height = min(DEFAULT_SIZE[1], area.height() - frame.height())
        self.resize(width, height)
        self.move(area.x() + (area.width() - width - frame.width()) // 2,
                  area.y() + (area.height() - height - frame.height()) // 2)
        self._size_docks()

    @staticmethod
    def _dock_need(*docks: QDockWidget) -> int:
        """Width the widest panel of ``docks`` needs to show every control."""
        need = 0
        for dock in docks:
            area = dock.widget()
            need = max(need, area.widget().minimumSizeHint().width()
                       + area.verticalScrollBar().sizeHint().width() + 2 * area.frameWidth())
        return need

    def _size_docks(self) -> None:
        """Dock widths for the window's width: narrower docks in a narrow window.

        A dock is never made narrower than its panel needs.
        """
        left, right = DOCK_WIDTHS
        spare = self.width() * 0.6
        if left + right > spare:
            left, right = (round(w * spare / (left + right)) for w in (left, right))
        left = max(left, self._dock_need(self.data_dock, self.stats_dock, self.compare_dock))
        right = max(right, self._dock_need(self.run_dock))
        self.resizeDocks([self.data_dock, self.run_dock], [left, right],
                         Qt.Orientation.Horizontal)

    def reset_layout(self) -> None:
        """Put the docks and the toolbar back in their first arrangement."""
        self.restoreState(self._default_layout)
        for dock in (self.data_dock, self.run_dock, self.stats_dock, self.compare_dock):
            dock.show()
        self.data_dock.raise_()
        self._size_docks()

    def _apply_remembered(self) -> None:
        """Start with the method, ``ulim`` and spacing of the last session."""
        value = self.settings.value
        self.vm.apply_defaults(value("run/method"), value("run/ulim"), value("run/spacing"))

    def _remember_settings(self) -> None:
        vm = self.vm
        self.settings.setValue("run/method", vm.method)
        self.settings.setValue("run/ulim", vm.ulim)
        self.settings.setValue("run/spacing", vm.spacing)

    def _remember(self, path: str | Path, kind: str) -> None:
        """Put ``path`` first in the recent list of its ``kind`` (``project`` or ``cloud``)."""
        path = str(Path(path).resolve())
        recent = [p for p in self.recent(kind) if p != path]
        self.settings.setValue(RECENT_KEYS[kind], [path, *recent][:MAX_RECENT])
        self._fill_recent()

    def _forget(self, paths: list[str]) -> None:
        for kind, key in RECENT_KEYS.items():
            self.settings.setValue(key, [p for p in self.recent(kind) if p not in paths])
        self._fill_recent()

    def recent(self, kind: str) -> list[str]:
        """The recent files of ``kind`` (``project`` or ``cloud``), most recent first."""
        value = self.settings.value(RECENT_KEYS[kind], [])
        return [value] if isinstance(value, str) else [str(v) for v in value or []]

    def _fill_recent(self) -> None:
        """Rebuild File ▸ Open recent; files that have gone are greyed out."""
        menu = self.recent_menu
        menu.clear()
        missing = []
        for kind, title in (("project", "Projects"), ("cloud", "Point clouds")):
            paths = self.recent(kind)
            if not paths:
                continue
            menu.addSection(title)
            for path in paths:
                exists = Path(path).exists()
                act = menu.addAction(path if exists else f"{path} (missing)")
                act.setData(path)
                act.setEnabled(exists)
                if not exists:
                    act.setToolTip("The file is no longer there")
                    missing.append(path)
                act.triggered.connect(lambda _=False, p=path, k=kind: self.open_recent(p, k))
        if menu.isEmpty():
            menu.addAction("No recent files").setEnabled(False)
            return
        menu.addSeparator()
        forget = menu.addAction("Remove missing files", lambda: self._forget(missing))
        forget.setEnabled(bool(missing))
        menu.addAction("Clear the list", lambda: self._forget(
            self.recent("project") + self.recent("cloud")))

    def open_recent(self, path: str, kind: str) -> None:
        """Open a recent file; one that has gone is taken off the list, with a message."""
        if not Path(path).exists():
            self._forget([path])
            dialogs.show_error(self, "The file is gone",
                               f"{path} no longer exists; it was removed from the recent "
                               "files.")
            return
        if kind == "project":
            if self._settle_unsaved():
                self.open_project(path)
        else:
            self.open_paths([path])

    def _remembered(self, key: str) -> Path | None:
        value = self.settings.value(f"folders/{key}")
        return Path(value) if value and Path(value).is_dir() else None

    def _folder(self, key: str) -> str:
        """Where a dialog of ``key`` opens: the folder the user last worked in for it.

        Projects and exports open in the project's folder; the others where that
        kind of file last came from. Until then, the epochs' or the project's
        folder, and the home folder only when there is neither.
        """
        vm = self.vm
        project = vm.project_path.parent if vm.project_path else None
        epochs = next((vm.epoch(i).path.parent for i in (1, 2) if vm.epoch(i)), None)
        if key in ("projects", "out"):
            order = (project, self._remembered(key), epochs)
        elif key == "clouds":
            order = (self._remembered(key), epochs, project)
        else:
            order = (self._remembered(key), project, epochs)
        return str(next((p for p in order if p is not None and p.is_dir()), Path.home()))

    def _set_folder(self, key: str, path: str | Path) -> None:
        p = Path(path)
        self.settings.setValue(f"folders/{key}", str(p if p.is_dir() else p.parent))

    # ------------------------------------------------------------------ opening

    def _pick_open(self, title: str, key: str, filters: str) -> str | None:
        path, _ = QFileDialog.getOpenFileName(self, title, self._folder(key), filters)
        dialogs.refocus(self)
        if not path:
            return None
        self._set_folder(key, path)
        return path

    def _pick_save(self, title: str, key: str, filters: str, default_name: str) -> Path | None:
        path, _ = QFileDialog.getSaveFileName(
            self, title, str(Path(self._folder(key)) / default_name), filters,
            options=QFileDialog.Option.DontConfirmOverwrite)
        dialogs.refocus(self)
        if not path:
            return None
        self._set_folder(key, path)
        return Path(path)

    def _pick_folder(self, title: str) -> Path | None:
        """Ask for an export folder; one the dialog merely opened in must be confirmed.

        A bare Enter accepts the folder a folder dialog shows, so an export
        there is taken only if the user exported there before or says so.
        """
        start = self._folder("out")
        folder = QFileDialog.getExistingDirectory(self, title, start)
        dialogs.refocus(self)
        if not folder:
            return None
        folder = Path(folder)
        if folder == Path(start) and folder != self._remembered("out") and not dialogs.ask(
                self, "Export here?", f"Write the files into {folder}?\n\nThe dialog opened "
                                      "in this folder; choose No to pick another one (the "
                                      "dialog can also create a new folder)."):
            return None
        self._set_folder("out", folder)
        return folder

    def _may_replace(self, paths: list[Path]) -> bool | None:
        """``False`` when nothing exists, ``True`` when the user agrees to replace, else ``None``."""
        existing = [p for p in paths if p.exists()]
        if not existing:
            return False
        names = "\n".join(str(p) for p in existing)
        return True if dialogs.ask(self, "Replace files?",
                                   f"These files already exist:\n{names}\n\nReplace them?") \
            else None

    def open_epoch_dialog(self, i: int) -> None:
        """Ask for a point cloud and open it as epoch ``i``."""
        path = self._pick_open(f"Open epoch {i}", "clouds", CLOUD_FILTER)
        if path:
            self.open_epoch(i, path)

    def open_epoch(self, i: int, path: str | Path) -> bool:
        """Open ``path`` as epoch ``i`` and remember it."""
        ok = self.vm.open_epoch(i, path)
        if ok:
            self._remember(path, "cloud")
            self._set_folder("clouds", path)
        return ok

    def _epoch_slot(self, name: str) -> int | None:
        """Epoch 1 if free, else 2 if free, else the one the user picks (``None``: neither)."""
        for i in (1, 2):
            if self.vm.epoch(i) is None:
                return i
        k = dialogs.choose(self, "Replace an epoch?",
                           f"Both epochs are open. Which one should {name} replace?",
                           ["Epoch 1", "Epoch 2"])
        return None if k is None else k + 1

    def open_paths(self, paths) -> None:
        """Open files by their kind, as a drop does (see :func:`file_kind`).

        A project wins over everything else and asks about unsaved changes
        first. Two point clouds become epoch 1 and epoch 2; one takes the
        first free epoch, or asks which to replace. A region is loaded. Files
        of another kind are named in one message and change nothing.
        """
        paths = [Path(p) for p in paths]
        kinds = {p: file_kind(p) for p in paths}
        unknown = [p for p in paths if kinds[p] is None]
        if unknown:
            names = "\n".join(p.name for p in unknown)
            dialogs.show_error(self, "These files cannot be opened",
                               f"{names}\n\nThe window opens LAS/LAZ point clouds, regions "
                               f"(GeoJSON, WKT, shapefile, GeoPackage) and projects "
                               f"({PROJECT_SUFFIX}). Nothing was changed.")
        by_kind = {k: [p for p in paths if kinds[p] == k] for k in ("project", "cloud", "region")}
        if by_kind["project"]:
            first = by_kind["project"][0]
            ignored = [p.name for p in paths if p != first and kinds[p] is not None]
            if ignored:
                self.statusBar().showMessage(
                    f"Opened the project only; not opened: {', '.join(ignored)}", 8000)
            if self._settle_unsaved():
                self.open_project(first)
            return
        clouds = by_kind["cloud"]
        if len(clouds) >= 2:
            for i, p in zip((1, 2), clouds):
                self.open_epoch(i, p)
            if len(clouds) > 2:
                self.statusBar().showMessage(
                    f"Only two epochs: {', '.join(p.name for p in clouds[2:])} not opened", 8000)
        elif clouds:
            slot = self._epoch_slot(clouds[0].name)
            if slot is not None:
                self.open_epoch(slot, clouds[0])
        if by_kind["region"]:
            self.vm.load_region(by_kind["region"][0])

    def dragEnterEvent(self, event) -> None:  # noqa: N802 (Qt's name)
        if any(url.isLocalFile() for url in event.mimeData().urls()):
            event.acceptProposedAction()

    def dragMoveEvent(self, event) -> None:  # noqa: N802 (Qt's name)
        if any(url.isLocalFile() for url in event.mimeData().urls()):
            event.acceptProposedAction()

    def dropEvent(self, event) -> None:  # noqa: N802 (Qt's name)
        paths = [url.toLocalFile() for url in event.mimeData().urls() if url.isLocalFile()]
        event.acceptProposedAction()
        if paths:
            # After the drop returns, so the source application is not held up by dialogs.
            QTimer.singleShot(0, lambda: self.open_paths(paths))

    def load_region_dialog(self) -> None:
        """Ask for a region file and load it."""
        path = self._pick_open("Load region", "regions", REGION_FILTER)
        if path:
            self.vm.load_region(path)

    def save_region_dialog(self) -> None:
        """Ask where to save the region as GeoJSON."""
        path = self._pick_save("Save region", "regions", "GeoJSON (*.geojson)", "region.geojson")
        if path is None:
            return
        replace = self._may_replace([path])
        if replace is not None:
            self.vm.save_region(path, overwrite=replace)

    def toggle_drawing(self) -> None:
        """Start or stop drawing a region on the canvas."""
        if self.canvas.drawing:
            self.canvas.stop_drawing()
        else:
            self.canvas.start_drawing()
            self.statusBar().showMessage("Click the region's vertices; double-click or Enter "
                                         "closes it, Esc cancels", 10000)

    def choose_model_dialog(self) -> None:
        """Ask for a U-Net checkpoint."""
        path = self._pick_open("Choose a U-Net checkpoint", "models", MODEL_FILTER)
        if path:
            self.vm.set_model(path)
            self.vm.settingsChanged.emit()

    def choose_reference_dialog(self) -> None:
        """Ask for a reference CSV or raster."""
        path = self._pick_open("Choose a reference", "references", REFERENCE_FILTER)
        if path:
            self.vm.set_reference(path)
        self.vm.settingsChanged.emit()

    def open_demo(self) -> None:
        """Write the synthetic demo scene to a temporary folder and open it."""
        self.vm.load_demo(tempfile.mkdtemp(prefix="subsidence-demo-"))

    # ------------------------------------------------------------------ projects

    def _settle_unsaved(self) -> bool:
        """Ask about unsaved changes; ``True`` when it is fine to go on."""
        if not self.vm.dirty:
            return True
        answer = dialogs.ask_save(self, "The project has unsaved changes. Save them first?")
        if answer == QMessageBox.StandardButton.Cancel:
            return False
        if answer == QMessageBox.StandardButton.Save:
            self.save_project()
            return False        # the save runs in the background; the user acts again after
        return True

    def new_project(self) -> None:
        """Start an empty project (after asking about unsaved changes)."""
        if self._settle_unsaved():
            self._remember_settings()
            self.vm.new_project()
            self._apply_remembered()

    def open_project_dialog(self) -> None:
        """Ask for a project file and open it."""
        if not self._settle_unsaved():
            return
        path = self._pick_open("Open project", "projects", PROJECT_FILTER)
        if path:
            self.open_project(path)

    def open_project(self, path: str | Path) -> bool:
        """Open a project file and remember it."""
        ok = self.vm.open_project(path)
        if ok:
            self._remember(path, "project")
            self._set_folder("projects", path)
            self.zoom_to_data()
        return ok

    def save_project(self) -> None:
        """Save to the project's file, or ask for one."""
        if self.vm.project_path is None:
            self.save_project_as()
        else:
            self.vm.save_project(self.vm.project_path)

    def save_project_as(self) -> None:
        """Ask for a project file name and save."""
        path = self._pick_save("Save project", "projects", PROJECT_FILTER,
                               f"project{PROJECT_SUFFIX}")
        if path is None:
            return
        if not path.name.endswith(PROJECT_SUFFIX):
            path = path.with_name(path.name + PROJECT_SUFFIX)
        if path != self.vm.project_path and self._may_replace([path]) is None:
            return
        self.vm.save_project(path)
        self._remember(path, "project")

    # ------------------------------------------------------------------ exports

    def export_results_dialog(self) -> None:
        """Ask for a folder and export the shown result there."""
        if self.vm.display is None:
            dialogs.show_error(self, "Nothing to export", "Run the computation first.")
            return
        folder = self._pick_folder("Export results to")
        if folder is not None:
            self.export_results(folder)

    def export_results(self, folder: str | Path) -> list[Path]:
        """Export to ``folder``, asking before replacing existing outputs."""
        existing = self.vm.existing_outputs(folder)
        overwrite = False
        if existing:
            if not dialogs.ask(self, "Replace results?",
                               f"{', '.join(existing)} already exist in {folder}.\n\n"
                               "Replace them?"):
                return []
            overwrite = True
        return self.vm.export_results(folder, overwrite)

    def export_map_dialog(self) -> None:
        """Ask for a PNG file name and save the map."""
        path = self._pick_save("Export map", "out", "PNG images (*.png)", "map.png")
        if path is not None:
            self.export_map(path)

    def export_map(self, path: str | Path) -> bool:
        """Save the map as PNG, asking before replacing a file."""
        replace = self._may_replace([Path(path)])
        if replace is None:
            return False
        return self.vm.export_map(path, self.canvas.render_image(), replace)

    def export_statistics_dialog(self) -> None:
        """Ask for a CSV file name and save the statistics."""
        path = self._pick_save("Export statistics", "out", "CSV (*.csv)", "statistics.csv")
        if path is not None:
            self.export_statistics(path)

    def export_statistics(self, path: str | Path) -> bool:
        """Save the statistics as CSV, asking before replacing a file."""
        replace = self._may_replace([Path(path)])
        if replace is None:
            return False
        return self.vm.export_statistics(path, replace)

    # ------------------------------------------------------------------ comparison

    def start_comparison(self) -> None:
        """Run the comparison with the Comparison panel's choices."""
        self.compare_dock.show()
        self.compare_dock.raise_()
        self.compare_panel.start()

    def export_comparison_dialog(self) -> None:
        """Ask for a folder and write the comparison's tables, maps and HTML there."""
        if self.vm.compare_result is None:
            dialogs.show_error(self, "Nothing to export", "Run the comparison first.")
            return
        folder = self._pick_folder("Write the comparison to")
        if folder is not None:
            self.export_comparison(folder)

    def export_comparison(self, folder: str | Path) -> bool:
        """Write the comparison into ``folder``, asking first if the folder holds files."""
        folder = Path(folder)
        overwrite = False
        if folder.is_dir() and any(folder.iterdir()):
            if not dialogs.ask(self, "Replace files?",
                               f"{folder} is not empty; files of the same names (table.csv, "
                               "comparison.html, map_1.png, …) will be replaced. Go on?"):
                return False
            overwrite = True
        return self.vm.export_comparison(folder, overwrite)

    # ------------------------------------------------------------------ closing

    def closeEvent(self, event: QCloseEvent) -> None:  # noqa: N802 (Qt's name)
        if self.vm.run_job.busy and not dialogs.ask(
                self, "A run is in progress", "A run is in progress. Stop it and close?"):
            event.ignore()
            return
        if self.vm.dirty:
            answer = dialogs.ask_save(self, "The project has unsaved changes. Save them "
                                            "before closing?")
            if answer == QMessageBox.StandardButton.Cancel:
                event.ignore()
                return
            if answer == QMessageBox.StandardButton.Save:
                event.ignore()
                self.vm.projectSaved.connect(self._close_when_saved)
                self._close_after_save = True
                self.save_project()
                return
        if self.vm.compare_job.busy and not dialogs.ask(
                self, "A comparison is in progress", "A comparison is in progress. Stop it "
                                                     "and close?"):
            event.ignore()
            return
        self.settings.setValue("window/geometry", self.saveGeometry())
        self.settings.setValue("window/state", self.saveState())
        self._remember_settings()
        self.settings.sync()
        self.vm.shutdown()
        event.accept()

    def _close_when_saved(self, _path: str) -> None:
        if self._close_after_save:
            self._close_after_save = False
            self.vm.projectSaved.disconnect(self._close_when_saved)
            self.close()
