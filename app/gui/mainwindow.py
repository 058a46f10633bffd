"""The main window: composes the canvas and the panels around one view model.

The window owns the menus, the toolbar, the status bar, file dialogs and
message boxes; it forwards the canvas's gestures to the view model and
redraws the canvas when the view model says something changed. Settings
(window layout, recent files, last folders) persist through QSettings.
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
from app.gui.panels import DataPanel, RunPanel, StatsPanel
from app.gui.project import SUFFIX as PROJECT_SUFFIX
from app.gui.viewmodel import ViewModel

log = logging.getLogger(__name__)

CLOUD_FILTER = "Point clouds (*.las *.laz *.LAS *.LAZ);;All files (*)"
REGION_FILTER = ("Regions (*.geojson *.json *.wkt *.txt *.shp *.gpkg);;All files (*)")
PROJECT_FILTER = f"Subsidence projects (*{PROJECT_SUFFIX});;All files (*)"
MODEL_FILTER = "U-Net checkpoints (*.pt *.pth);;All files (*)"
REFERENCE_FILTER = "References (*.csv *.txt *.tif *.tiff);;All files (*)"
CLOUD_SUFFIXES = (".las", ".laz")
REGION_SUFFIXES = (".geojson", ".json", ".wkt", ".txt", ".shp", ".gpkg")
MAX_RECENT = 10
#: A size that leaves room for the panels on a 1366 × 768 screen.
DEFAULT_SIZE = (1340, 720)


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
        self.data_dock = self._dock("Data", self.data_panel, Qt.DockWidgetArea.LeftDockWidgetArea)
        self.stats_dock = self._dock("Statistics", self.stats_panel,
                                     Qt.DockWidgetArea.LeftDockWidgetArea)
        self.tabifyDockWidget(self.data_dock, self.stats_dock)
        self.data_dock.raise_()
        self.run_dock = self._dock("Run", self.run_panel, Qt.DockWidgetArea.RightDockWidgetArea)
        self.resizeDocks([self.data_dock, self.run_dock], [300, 340], Qt.Orientation.Horizontal)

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
        self._restore_layout()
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
        action.setToolTip(f"{tip or text} ({QKeySequence(shortcut).toString()})" if shortcut
                          else tip or text)
        action.setStatusTip(tip or text)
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

        menu = self.menuBar().addMenu("&File")
        for act in (self.act_new, self.act_open):
            menu.addAction(act)
        self.recent_menu = menu.addMenu("Open &recent")
        for act in (self.act_save, self.act_save_as, None, self.act_epoch1, self.act_epoch2,
                    self.act_demo, None, self.act_export, self.act_export_map,
                    self.act_export_stats, None, self.act_quit):
            menu.addSeparator() if act is None else menu.addAction(act)
        menu = self.menuBar().addMenu("&Region")
        for act in (self.act_draw, self.act_load_region, self.act_save_region,
                    self.act_clear_region):
            menu.addAction(act)
        menu = self.menuBar().addMenu("R&un")
        for act in (self.act_run, self.act_cancel, self.act_model):
            menu.addAction(act)
        menu = self.menuBar().addMenu("&View")
        menu.addAction(self.act_zoom)
        for dock in (self.data_dock, self.run_dock, self.stats_dock):
            menu.addAction(dock.toggleViewAction())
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
        for signal in (vm.nodesChanged, vm.resultChanged, vm.displayChanged):
            signal.connect(self._nodes_timer.start)
        vm.terrainChanged.connect(self._draw_terrain)
        vm.epochChanged.connect(self._epoch_opened)
        vm.dirtyChanged.connect(self._update_title)
        vm.projectPathChanged.connect(self._update_title)
        vm.runBusyChanged.connect(self._run_busy)
        vm.resultChanged.connect(self._result_arrived)
        self.run_panel.drawRequested.connect(self.toggle_drawing)
        self.run_panel.loadRegionRequested.connect(self.load_region_dialog)
        self.run_panel.saveRegionRequested.connect(self.save_region_dialog)
        self.run_panel.modelBrowseRequested.connect(self.choose_model_dialog)
        self.run_panel.referenceBrowseRequested.connect(self.choose_reference_dialog)
        self.data_panel.openRequested.connect(self.open_epoch_dialog)
        canvas.polygonDrawn.connect(lambda pts: vm.set_region_vertices(pts, "drawn"))
        canvas.polygonEdited.connect(lambda pts: vm.set_region_vertices(pts, "drawn"))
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
        self.canvas.set_region(self.vm.region_vertices(), self.vm.region_rings())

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

    def _run_busy(self, busy: bool) -> None:
        self.act_cancel.setEnabled(busy)
        self.act_run.setText("&Restart" if busy else "&Run")

    def _result_arrived(self) -> None:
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

    def _click(self, i: int) -> None:
        if i >= 0:
            QToolTip.showText(QCursor.pos(), self.vm.node_details(i).replace(", ", "\n"),
                              self.canvas)

    # ------------------------------------------------------------------ settings

    def _restore_layout(self) -> None:
        geometry = self.settings.value("window/geometry")
        if geometry is not None:
            self.restoreGeometry(geometry)
        state = self.settings.value("window/state")
        if state is not None:
            self.restoreState(state)

    def _remember(self, path: str | Path) -> None:
        path = str(Path(path).resolve())
        recent = [p for p in self._recent() if p != path]
        self.settings.setValue("recent", [path, *recent][:MAX_RECENT])
        self._fill_recent()

    def _recent(self) -> list[str]:
        value = self.settings.value("recent", [])
        return [value] if isinstance(value, str) else list(value or [])

    def _fill_recent(self) -> None:
        self.recent_menu.clear()
        for path in self._recent():
            act = self.recent_menu.addAction(path)
            act.triggered.connect(lambda _=False, p=path: self.open_path(p))
        self.recent_menu.setEnabled(bool(self._recent()))

    def _folder(self, key: str) -> str:
        return str(self.settings.value(f"folders/{key}", str(Path.home())))

    def _set_folder(self, key: str, path: str | Path) -> None:
        p = Path(path)
        self.settings.setValue(f"folders/{key}", str(p if p.is_dir() else p.parent))

    # ------------------------------------------------------------------ opening

    def _pick_open(self, title: str, key: str, filters: str) -> str | None:
        path, _ = QFileDialog.getOpenFileName(self, title, self._folder(key), filters)
        if not path:
            return None
        self._set_folder(key, path)
        return path

    def _pick_save(self, title: str, key: str, filters: str, default_name: str) -> Path | None:
        path, _ = QFileDialog.getSaveFileName(
            self, title, str(Path(self._folder(key)) / default_name), filters,
            options=QFileDialog.Option.DontConfirmOverwrite)
        if not path:
            return None
        self._set_folder(key, path)
        return Path(path)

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
            self._remember(path)
        return ok

    def open_path(self, path: str | Path) -> None:
        """Open a file by its kind: project, point cloud (first free epoch) or region."""
        p = Path(path)
        suffix = p.suffix.lower()
        if p.name.endswith(PROJECT_SUFFIX):
            self.open_project(p)
        elif suffix in CLOUD_SUFFIXES:
            slot = 1 if self.vm.epoch(1) is None else 2
            self.open_epoch(slot, p)
        elif suffix in REGION_SUFFIXES:
            self.vm.load_region(p)
        else:
            dialogs.show_error(self, "Unknown file type",
                               f"{p.name}: expected a .las/.laz point cloud, a region "
                               f"(GeoJSON, WKT, shapefile) or a {PROJECT_SUFFIX} project.")

    def dragEnterEvent(self, event) -> None:  # noqa: N802 (Qt's name)
        if event.mimeData().hasUrls():
            event.acceptProposedAction()

    def dropEvent(self, event) -> None:  # noqa: N802 (Qt's name)
        for url in event.mimeData().urls():
            if url.isLocalFile():
                self.open_path(url.toLocalFile())
        event.acceptProposedAction()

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
            self.vm.new_project()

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
            self._remember(path)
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
        self._remember(path)

    # ------------------------------------------------------------------ exports

    def export_results_dialog(self) -> None:
        """Ask for a folder and export the shown result there."""
        if self.vm.display is None:
            dialogs.show_error(self, "Nothing to export", "Run the computation first.")
            return
        folder = QFileDialog.getExistingDirectory(self, "Export results to", self._folder("out"))
        if folder:
            self._set_folder("out", folder)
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
        self.settings.setValue("window/geometry", self.saveGeometry())
        self.settings.setValue("window/state", self.saveState())
        self.vm.shutdown()
        event.accept()

    def _close_when_saved(self, _path: str) -> None:
        if self._close_after_save:
            self._close_after_save = False
            self.vm.projectSaved.disconnect(self._close_when_saved)
            self.close()
