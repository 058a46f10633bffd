"""The side panels: data (epochs, CRS, terrain), run (region, grid, method, ulim,
post-filter), statistics, and the comparison of methods.

Each panel reads the :class:`~app.gui.viewmodel.ViewModel` and calls its
setters; requests that need a file dialog are signals for the main window.
Panels resynchronise their controls from the view model on
``settingsChanged`` with their own signals blocked, so a project load does not
echo back as user edits.
"""

from __future__ import annotations

import html
import math
import os

import numpy as np
import pyqtgraph as pg
from PySide6.QtCore import QRect, QSignalBlocker, QSize, Qt, QTimer, QUrl, Signal
from PySide6.QtGui import QDesktopServices, QPainter, QPalette, QPen
from PySide6.QtWidgets import (QCheckBox, QComboBox, QDoubleSpinBox, QFormLayout, QGroupBox,
                               QHBoxLayout, QHeaderView, QLabel, QLineEdit, QProgressBar,
                               QPushButton, QSizePolicy, QSlider, QSpinBox, QStyle,
                               QStyleOptionSlider, QTableWidget, QTableWidgetItem, QTabWidget,
                               QToolButton, QVBoxLayout, QWidget)

from app.gui.canvas import SmallMaps
from app.gui.statistics import error_histogram, histogram
from app.gui.viewmodel import COMPARE_METHODS, REFERENCE_NONE, REFERENCE_ZERO, ViewModel

#: ``ulim`` range of the spin box, of the slider (where the paper's three values can be told
#: apart on a narrow panel), and the paper's values (cm).
ULIM_RANGE_CM = (1, 100)
ULIM_SLIDER_RANGE_CM = (1, 50)
ULIM_MARKS_CM = (15, 20, 25)
#: Slider moves are applied at most once per event-loop pass, the latest value winning.
ULIM_COALESCE_MS = 0
#: Processes for the comparison's ground filters: at least two, so that they never run in
#: the window's process (CSF holds Python's GIL for its whole run and would freeze the UI).
DEFAULT_COMPARE_WORKERS = max(2, min(4, os.cpu_count() or 1))
#: Least width of an origin spin box and of a post-filter window or step box (px).
ORIGIN_SPIN_WIDTH = 80
PF_SPIN_WIDTH = 70
COMPARE_METHOD_NAMES = {"none": "w/o filtering", "unet": "U-Net", "smrf": "SMRF",
                        "csf": "CSF", "atin": "ATIN"}


def _compact(combo: QComboBox) -> QComboBox:
    """A combo box whose width does not follow its longest entry."""
    combo.setSizeAdjustPolicy(QComboBox.SizeAdjustPolicy.AdjustToMinimumContentsLengthWithIcon)
    combo.setMinimumContentsLength(10)
    return combo


def _wrapping(form: QFormLayout) -> QFormLayout:
    """A form whose fields move under their labels when the dock is narrow."""
    form.setRowWrapPolicy(QFormLayout.RowWrapPolicy.WrapLongRows)
    return form


def _wrap(label: QLabel) -> QLabel:
    label.setWordWrap(True)
    label.setTextInteractionFlags(Qt.TextInteractionFlag.TextSelectableByMouse)
    return label


def _cm(v: float, decimals: int = 1) -> str:
    return "–" if v is None or not math.isfinite(v) else f"{v * 100:.{decimals}f} cm"


def _pct(v: float) -> str:
    return "–" if v is None or not math.isfinite(v) else f"{v:.1f} %"


def _ranking_table() -> QTableWidget:
    """A read-only TOPSIS table whose figures keep their width and whose labels take the rest."""
    table = QTableWidget(0, 5)
    headers = (("Variant", "Method and parameters"), ("RMSE", "Root-mean-square error [cm]"),
               ("Det. %", "Nodes determined [%]"), ("Outl. %", "Errors over 45 cm [%]"),
               ("TIndex", "TOPSIS index: 1 best, 0 worst"))
    for c, (text, tip) in enumerate(headers):
        item = QTableWidgetItem(text)
        item.setToolTip(tip)
        table.setHorizontalHeaderItem(c, item)
    header = table.horizontalHeader()
    header.setSectionResizeMode(0, QHeaderView.ResizeMode.Stretch)
    for c in range(1, 5):
        header.setSectionResizeMode(c, QHeaderView.ResizeMode.ResizeToContents)
    table.verticalHeader().hide()
    table.setEditTriggers(QTableWidget.EditTrigger.NoEditTriggers)
    table.setWordWrap(False)
    return table


class UlimSlider(QSlider):
    """A horizontal slider in centimetres with labelled marks at the paper's 15/20/25 cm."""

    def __init__(self, parent=None) -> None:
        super().__init__(Qt.Orientation.Horizontal, parent)
        self.setRange(*ULIM_SLIDER_RANGE_CM)
        self.setPageStep(5)

    def _label_height(self) -> int:
        return self.fontMetrics().height()

    def sizeHint(self) -> QSize:  # noqa: N802 (Qt's name)
        size = super().sizeHint()
        return QSize(size.width(), size.height() + self._label_height() + 4)

    def initStyleOption(self, option: QStyleOptionSlider) -> None:  # noqa: N802 (Qt's name)
        # Groove and handle in the upper part (for painting and for the mouse alike), the
        # marks' labels below them.
        super().initStyleOption(option)
        option.rect = self.rect().adjusted(0, 0, 0, -self._label_height() - 4)

    def mark_positions(self) -> list[tuple[int, int]]:
        """``(cm, x)`` of each mark, ``x`` in the widget's pixels."""
        opt = QStyleOptionSlider()
        self.initStyleOption(opt)
        groove = self.style().subControlRect(QStyle.ComplexControl.CC_Slider, opt,
                                             QStyle.SubControl.SC_SliderGroove, self)
        handle = self.style().subControlRect(QStyle.ComplexControl.CC_Slider, opt,
                                             QStyle.SubControl.SC_SliderHandle, self)
        span = groove.width() - handle.width()
        return [(mark, int(groove.x() + handle.width() / 2 + QStyle.sliderPositionFromValue(
            self.minimum(), self.maximum(), mark, span))) for mark in ULIM_MARKS_CM]

    def paintEvent(self, event) -> None:  # noqa: N802 (Qt's name)
        super().paintEvent(event)
        label = self._label_height()
        bottom = self.height() - label - 4
        painter = QPainter(self)
        painter.setPen(QPen(Qt.GlobalColor.darkRed, 2))
        for _, x in self.mark_positions():
            painter.drawLine(x, bottom - 6, x, bottom)
        painter.setPen(self.palette().color(QPalette.ColorRole.WindowText))
        for mark, x in self.mark_positions():
            painter.drawText(QRect(x - 20, bottom + 2, 40, label),
                             Qt.AlignmentFlag.AlignHCenter | Qt.AlignmentFlag.AlignTop, str(mark))
        painter.end()


class CountAxis(pg.AxisItem):
    """An axis of counts: ticks on whole numbers only, labelled without decimals."""

    def tickSpacing(self, minVal, maxVal, size):  # noqa: N802, N803 (pyqtgraph's names)
        levels = [(spacing, offset) for spacing, offset in super().tickSpacing(minVal, maxVal,
                                                                                size)
                  if spacing >= 1 and float(spacing).is_integer()]
        return levels or [(1.0, 0.0)]

    def tickStrings(self, values, scale, spacing):  # noqa: N802 (pyqtgraph's name)
        return [f"{round(v * scale):d}" for v in values]


class _Panel(QWidget):
    """A side panel that asks its scroll area only for the height its controls need.

    A scroll area gives a resizable widget the height it prefers for the width,
    and the plots and tables prefer far more than they need: on a 768-pixel
    screen that meant a scroll bar though every control fitted.
    """

    def heightForWidth(self, width: int) -> int:  # noqa: N802 (Qt's name)
        return self.layout().totalMinimumHeightForWidth(width)


class DataPanel(_Panel):
    """Epoch header facts, the working CRS and the terrain layer choice.

    Signals
    -------
    openRequested(int)
        The user asked to open epoch 1 or 2.
    """

    openRequested = Signal(int)

    def __init__(self, vm: ViewModel, parent=None) -> None:
        super().__init__(parent)
        self.vm = vm
        layout = QVBoxLayout(self)
        self._facts: dict[int, QLabel] = {}
        for i in (1, 2):
            box = QGroupBox(f"Epoch {i}")
            inner = QVBoxLayout(box)
            facts = _wrap(QLabel("Not opened"))
            facts.setTextFormat(Qt.TextFormat.RichText)
            button = QPushButton(f"Open epoch {i}…")
            button.setToolTip(f"Open the LAS/LAZ point cloud of epoch {i} (Ctrl+{i})")
            button.clicked.connect(lambda _=False, i=i: self.openRequested.emit(i))
            inner.addWidget(facts)
            inner.addWidget(button)
            layout.addWidget(box)
            self._facts[i] = facts
        crs = QGroupBox("Coordinate reference system")
        cl = QVBoxLayout(crs)
        self.crs_label = _wrap(QLabel())
        self.crs_label.setTextFormat(Qt.TextFormat.RichText)
        cl.addWidget(self.crs_label)
        row = QHBoxLayout()
        self.crs_edit = QLineEdit(placeholderText="as the files state, e.g. EPSG:2180")
        self.crs_edit.setToolTip("A CRS for both epochs when their files state none or a wrong "
                                 "one: an EPSG code, WKT or a PROJ string. Enter applies it; "
                                 "a region read from a file is read again in it.")
        self.crs_edit.returnPressed.connect(self._crs_entered)
        set_crs = QToolButton(text="Set", toolTip="Use this CRS for both epochs")
        set_crs.clicked.connect(self._crs_entered)
        files_crs = QToolButton(text="Files'", toolTip="Use the CRS the files state")
        files_crs.clicked.connect(lambda: vm.set_crs_override(None))
        row.addWidget(self.crs_edit, 1)
        row.addWidget(set_crs)
        row.addWidget(files_crs)
        cl.addLayout(row)
        layout.addWidget(crs)

        terrain = QGroupBox("Terrain")
        form = QFormLayout(terrain)
        self.terrain_epoch = _compact(QComboBox())
        self.terrain_epoch.addItems(["Epoch 1", "Epoch 2"])
        self.terrain_epoch.setToolTip("Which epoch's coarse terrain the map shows")
        self.terrain_kind = _compact(QComboBox())
        self.terrain_kind.addItems(["Hillshade", "Elevation"])
        self.terrain_kind.setToolTip("Relief shading or elevation colours")
        form.addRow("Show", self.terrain_epoch)
        form.addRow("As", self.terrain_kind)
        layout.addWidget(terrain)
        layout.addStretch(1)
        for combo in (self.terrain_epoch, self.terrain_kind):
            combo.currentIndexChanged.connect(self._terrain_chosen)

        vm.epochChanged.connect(self._show_epoch)
        vm.previewChanged.connect(self._show_epoch)
        vm.crsChanged.connect(self._show_crs)
        for i in (1, 2):
            self._show_epoch(i)
        self._show_crs()

    def _terrain_chosen(self) -> None:
        self.vm.set_terrain(self.terrain_epoch.currentIndex() + 1,
                            "hillshade" if self.terrain_kind.currentIndex() == 0 else "elevation")

    def _show_epoch(self, i: int) -> None:
        e = self.vm.epoch(i)
        if e is None:
            self._facts[i].setText("Not opened")
            return
        rows = "".join(f"<tr><td><b>{k}</b>&nbsp;</td><td>{html.escape(v)}</td></tr>"
                       for k, v in e.facts())
        # Tight rows, and a line only while the terrain is still coming: the panel must fit
        # a 768-pixel screen with both epochs open.
        state = "" if e.preview is not None else "<i>gridding the terrain…</i>"
        self._facts[i].setText(f"<table cellspacing='0' cellpadding='0'>{rows}</table>{state}")

    def _crs_entered(self) -> None:
        self.vm.set_crs_override(self.crs_edit.text())

    def _show_crs(self) -> None:
        vm = self.vm
        self.crs_edit.setText(vm.crs_override or "")
        if vm.crs_problem:
            self.crs_label.setText(f"<span style='color:#b00'>{vm.crs_problem}</span>")
        elif vm.epoch(1) or vm.epoch(2):
            text = f"Working CRS: {vm.working_crs_name}"
            if vm.crs_override:
                text += " (set here)"
            elif vm.working_crs is None:
                text += ("<br><span style='color:#b00'>The files state no CRS: set one "
                         "below.</span>")
            if vm.crs_warnings:
                text += "<br><i>" + "<br>".join(vm.crs_warnings) + "</i>"
            self.crs_label.setText(text)
        else:
            self.crs_label.setText("Set a CRS here if the files state none or a wrong one."
                                   if not vm.crs_override else
                                   f"Epochs will be read in {vm.crs_override}")

    def facts_text(self, i: int) -> str:
        """The shown facts of epoch ``i`` (plain text)."""
        from PySide6.QtGui import QTextDocument

        doc = QTextDocument()
        doc.setHtml(self._facts[i].text())
        return doc.toPlainText()


class RunPanel(_Panel):
    """Region, node grid, method and model, the run itself, ``ulim``, reference and colouring.

    Signals
    -------
    drawRequested(), zoomRegionRequested(), loadRegionRequested(), saveRegionRequested()
    modelBrowseRequested(), referenceBrowseRequested()
        Requests that need a file dialog or the canvas.
    """

    drawRequested = Signal()
    zoomRegionRequested = Signal()
    loadRegionRequested = Signal()
    saveRegionRequested = Signal()
    modelBrowseRequested = Signal()
    referenceBrowseRequested = Signal()

    def __init__(self, vm: ViewModel, parent=None) -> None:
        super().__init__(parent)
        self.vm = vm
        layout = QVBoxLayout(self)

        region = QGroupBox("Region")
        rl = QVBoxLayout(region)
        self.region_label = _wrap(QLabel("No region"))
        self.zoom_region = QToolButton(text="Zoom", toolTip="Show the whole region on the map "
                                                            "(Ctrl+9)")
        self.zoom_region.clicked.connect(self.zoomRegionRequested)
        label_row = QHBoxLayout()
        label_row.addWidget(self.region_label, 1)
        label_row.addWidget(self.zoom_region, 0, Qt.AlignmentFlag.AlignTop)
        rl.addLayout(label_row)
        row = QHBoxLayout()
        for text, tip, signal in (
                ("Draw", "Click vertices on the map, double-click to close (D)",
                 self.drawRequested),
                ("Load…", "Load a polygon from GeoJSON, WKT or a shapefile (Ctrl+G)",
                 self.loadRegionRequested),
                ("Save…", "Save the polygon as GeoJSON (Ctrl+Shift+G)", self.saveRegionRequested)):
            button = QToolButton(text=text, toolTip=tip)
            button.clicked.connect(signal)
            row.addWidget(button)
        clear = QToolButton(text="Clear", toolTip="Remove the region")
        clear.clicked.connect(vm.clear_region)
        row.addWidget(clear)
        row.addStretch(1)
        rl.addLayout(row)
        layout.addWidget(region)

        grid = QGroupBox("Node grid")
        gl = QFormLayout(grid)
        _wrapping(gl)
        self.spacing = QDoubleSpinBox(decimals=2, minimum=1.0, maximum=1000.0, singleStep=1.0,
                                      suffix=" m", value=vm.spacing)
        self.spacing.setToolTip("Distance between nodes (a multiple of 5 cm; at least the 1 m "
                                "node square)")
        self.custom_origin = QCheckBox("Origin")
        self.custom_origin.setToolTip("Anchor the lattice at a point of your own (X, Y); by "
                                      "default nodes sit at multiples of the spacing")
        self.origin_x = QDoubleSpinBox(decimals=2, minimum=-1e8, maximum=1e8, singleStep=0.05)
        self.origin_y = QDoubleSpinBox(decimals=2, minimum=-1e8, maximum=1e8, singleStep=0.05)
        # One full-width row (label and fields never wrap apart on a narrow dock).
        origin = QHBoxLayout()
        origin.addWidget(self.custom_origin)
        for w in (self.origin_x, self.origin_y):
            w.setEnabled(False)
            # Their range (±1e8 m) would otherwise widen the whole panel.
            w.setMinimumWidth(ORIGIN_SPIN_WIDTH)
            origin.addWidget(w)
        self.nodes_label = _wrap(QLabel("No nodes"))
        self.nodes_label.setTextFormat(Qt.TextFormat.RichText)
        gl.addRow("Spacing", self.spacing)
        gl.addRow(origin)
        gl.addRow(self.nodes_label)
        layout.addWidget(grid)
        self.spacing.valueChanged.connect(self._spacing_changed)
        self.custom_origin.toggled.connect(self._origin_changed)
        self.origin_x.valueChanged.connect(self._origin_changed)
        self.origin_y.valueChanged.connect(self._origin_changed)

        method = QGroupBox("Method")
        ml = QFormLayout(method)
        _wrapping(ml)
        self.method = _compact(QComboBox())
        self.method.addItem("U-Net (the paper's method)", "unet")
        self.method.addItem("None (median of all points, w/o filtering)", "none")
        self.method.addItem("SMRF ground filter (paper defaults)", "smrf")
        self.method.addItem("CSF ground filter (paper defaults)", "csf")
        self.method.addItem("ATIN ground filter (paper defaults)", "atin")
        self.method.setToolTip("U-Net corrects vegetation with a trained network; 'none' is the "
                               "unfiltered baseline")
        self.model = _wrap(QLabel("Reading the model…"))
        self.model.setTextFormat(Qt.TextFormat.RichText)
        self.model.setTextInteractionFlags(Qt.TextInteractionFlag.TextBrowserInteraction)
        self.model.linkActivated.connect(
            lambda link: QDesktopServices.openUrl(QUrl(link)))
        browse = QToolButton(text="Browse…", toolTip="Choose a U-Net checkpoint (Ctrl+M)")
        browse.clicked.connect(self.modelBrowseRequested)
        self.model_default = QToolButton(text="Default",
                                         toolTip="Use the shipped default model again")
        self.model_default.clicked.connect(self._default_model)
        model_row = QHBoxLayout()
        model_row.addWidget(browse)
        model_row.addWidget(self.model_default)
        model_row.addStretch(1)
        ml.addRow("Method", self.method)
        ml.addRow("Model", model_row)
        ml.addRow(self.model)
        layout.addWidget(method)
        self.method.currentIndexChanged.connect(
            lambda: vm.set_method(self.method.currentData()))

        run_row = QHBoxLayout()
        self.run_button = QPushButton("Run")
        self.run_button.setToolTip("Compute the displacements (F5)")
        self.run_button.clicked.connect(vm.start_run)
        self.cancel_button = QPushButton("Cancel")
        self.cancel_button.setToolTip("Stop the running job (Shift+F5)")
        self.cancel_button.setEnabled(False)
        self.cancel_button.clicked.connect(vm.cancel_run)
        self.progress = QProgressBar(minimum=0, maximum=1000, textVisible=False)
        run_row.addWidget(self.run_button)
        run_row.addWidget(self.cancel_button)
        run_row.addWidget(self.progress, 1)
        layout.addLayout(run_row)
        # Shown only while they have something to say, so the panel fits a small screen.
        self.stage = _wrap(QLabel(""))
        self.stage.hide()
        self.result_label = _wrap(QLabel(""))
        self.result_label.setTextFormat(Qt.TextFormat.RichText)
        self.result_label.hide()
        layout.addWidget(self.stage)
        layout.addWidget(self.result_label)

        view = QGroupBox("Result view")
        vl = QFormLayout(view)
        _wrapping(vl)
        ulim_row = QHBoxLayout()
        self.ulim_slider = UlimSlider()
        self.ulim_slider.setToolTip("Uncertainty limit ulim: only cells with a correction "
                                    "uncertainty below it count (marks at the paper's 15, 20 "
                                    "and 25 cm; the box beside takes up to 100 cm)")
        self.ulim_spin = QSpinBox(minimum=ULIM_RANGE_CM[0], maximum=ULIM_RANGE_CM[1],
                                  suffix=" cm")
        self.ulim_spin.setToolTip(self.ulim_slider.toolTip())
        ulim_row.addWidget(self.ulim_spin)
        ulim_row.addStretch(1)
        self.reference = _compact(QComboBox())
        self.reference.addItem("No reference", REFERENCE_NONE)
        self.reference.addItem("Stable area (zero displacement)", REFERENCE_ZERO)
        self.reference.addItem("Reference file…", "file")
        self.reference.setToolTip("What the displacements are compared with")
        self.colour = _compact(QComboBox())
        for text, mode in (("Automatic", "auto"), ("Displacement", "displacement"),
                           ("Uncertainty", "uncertainty"), ("Error class", "error")):
            self.colour.addItem(text, mode)
        self.colour.setToolTip("How the nodes are coloured (automatic: error classes with a "
                               "reference, else displacement)")
        self.postfilter = QCheckBox("IQR post-filter")
        self.postfilter.setToolTip("Remove salt-and-pepper outliers from the displacements: "
                                   "moving square windows and the IQR rule (the paper's "
                                   "Discussion); no new run is needed")
        self.pf_window = QDoubleSpinBox(decimals=0, minimum=1.0, maximum=10_000.0,
                                        singleStep=10.0, suffix=" m")
        self.pf_window.setToolTip("Side of the moving window (paper: 150 m)")
        self.pf_step = QDoubleSpinBox(decimals=1, minimum=0.5, maximum=10_000.0,
                                      singleStep=1.0, suffix=" m")
        self.pf_step.setToolTip("Step of the moving window (paper: 10 m)")
        pf_row = QHBoxLayout()           # one full-width row, as the origin's
        pf_row.addWidget(QLabel("Window, step"))
        for w in (self.pf_window, self.pf_step):
            w.setMinimumWidth(PF_SPIN_WIDTH)        # not as wide as their 10 km range
            pf_row.addWidget(w)
        self.pf_state = _wrap(QLabel("Post-filtering…"))
        vl.addRow("ulim", ulim_row)
        vl.addRow(self.ulim_slider)         # the whole width, so its marks' labels fit
        vl.addRow("Reference", self.reference)
        vl.addRow("Colour by", self.colour)
        vl.addRow(self.postfilter)
        vl.addRow(pf_row)
        vl.addRow(self.pf_state)
        layout.addWidget(view)
        layout.addStretch(1)
        self.postfilter.toggled.connect(self._postfilter_changed)
        self.pf_window.valueChanged.connect(self._postfilter_changed)
        self.pf_step.valueChanged.connect(self._postfilter_changed)
        vl.setRowVisible(self.pf_state, False)      # a row only while the filter works
        vm.postfilterBusyChanged.connect(lambda busy: vl.setRowVisible(self.pf_state, busy))

        self._ulim_timer = QTimer(self, singleShot=True, interval=ULIM_COALESCE_MS)
        self._ulim_timer.timeout.connect(self._apply_ulim)
        self.ulim_slider.valueChanged.connect(self._ulim_moved)
        self.ulim_spin.valueChanged.connect(self._ulim_moved)
        self.reference.activated.connect(self._reference_chosen)
        self.colour.currentIndexChanged.connect(
            lambda: vm.set_colour_by(self.colour.currentData()))

        vm.regionChanged.connect(self._show_region)
        vm.regionChanged.connect(
            lambda: self.zoom_region.setEnabled(vm.region is not None))
        for signal in (vm.nodesChanged, vm.previewChanged, vm.epochChanged, vm.crsChanged):
            signal.connect(self._show_nodes)
        vm.resultChanged.connect(self._show_result_state)
        vm.runBusyChanged.connect(self._busy)
        vm.runProgress.connect(self._progress)
        vm.settingsChanged.connect(self.sync)
        vm.modelInfoChanged.connect(self._show_model)
        self.sync()
        self._show_region()
        self.zoom_region.setEnabled(vm.region is not None)
        self._show_nodes()
        self._show_model()

    # ------------------------------------------------------------------ from the view model

    def sync(self) -> None:
        """Set every control from the view model without echoing edits back."""
        vm = self.vm
        widgets = (self.spacing, self.custom_origin, self.origin_x, self.origin_y, self.method,
                   self.ulim_slider, self.ulim_spin, self.reference, self.colour,
                   self.postfilter, self.pf_window, self.pf_step)
        blockers = [QSignalBlocker(w) for w in widgets]
        self.spacing.setValue(vm.spacing)
        self.custom_origin.setChecked(vm.origin is not None)
        for w, v in zip((self.origin_x, self.origin_y), vm.origin or (0.0, 0.0)):
            w.setValue(v)
            w.setEnabled(vm.origin is not None)
        self.method.setCurrentIndex(self.method.findData(vm.method))
        cm = int(round(vm.ulim * 100))
        self.ulim_slider.setValue(cm)
        self.ulim_spin.setValue(cm)
        spec = vm.reference_spec
        self.reference.setCurrentIndex(self.reference.findData(spec)
                                       if spec in (REFERENCE_NONE, REFERENCE_ZERO) else 2)
        self.reference.setItemText(2, "Reference file…" if spec in (REFERENCE_NONE, REFERENCE_ZERO)
                                   else f"File: {spec}")
        self.colour.setCurrentIndex(self.colour.findData(vm.colour_by))
        self.postfilter.setChecked(vm.postfilter)
        self.pf_window.setValue(vm.postfilter_params.window)
        self.pf_step.setValue(vm.postfilter_params.step)
        for w in (self.pf_window, self.pf_step):
            w.setEnabled(vm.postfilter)
        del blockers

    def _show_model(self) -> None:
        vm = self.vm
        info = vm.model_info
        self.model_default.setEnabled(vm.model is not None)
        if vm.model_problem:
            self.model.setText(f"<span style='color:#b00'>{html.escape(vm.model_problem)}</span>")
            self.model.setToolTip(str(vm.model) if vm.model else "")
        elif info is None:
            self.model.setText("Reading the model…")
        else:
            text = html.escape(info.summary())
            if info.card is not None:
                card = QUrl.fromLocalFile(str(info.card)).toString()
                text += f" (<a href='{card}'>model card</a>)"
            self.model.setText(text)
            self.model.setToolTip(f"{info.path}\nsha256 {info.sha256}")

    def _default_model(self) -> None:
        self.vm.set_model(None)
        self.vm.settingsChanged.emit()

    def _show_region(self) -> None:
        r = self.vm.region
        if r is None:
            self.region_label.setText("No region: draw one on the map or load a file")
            return
        source = self.vm.region_source or ""
        # A file by its name (the whole path in the tooltip): long paths crowded the panel.
        self.region_label.setText(f"Area {r.area:,.0f} m² ({r.area / 1e4:.2f} ha), "
                                  f"{os.path.basename(source) or source}")
        self.region_label.setToolTip(source)

    def _show_nodes(self) -> None:
        vm = self.vm
        if vm.nodes is not None:
            n = len(vm.nodes)
            text = f"{n:,} nodes inside the region"
            data = vm.nodes_with_data()
            counts = [(i, int(np.count_nonzero(has))) for i, has in sorted(data.items())]
            if counts:
                text += "; " + ", ".join(f"{c:,} with data in epoch {i}" if k == 0 else
                                         f"{c:,} in epoch {i}"
                                         for k, (i, c) in enumerate(counts))
            if any(c < n for _, c in counts):
                text += ("<br><span style='color:#b00'>Rings: nodes without data, which "
                         "cannot be determined.</span>")
            self.nodes_label.setText(text)
        elif vm.nodes_problem:
            self.nodes_label.setText(f"<span style='color:#b00'>{vm.nodes_problem}</span>")
        else:
            self.nodes_label.setText("No nodes")

    def _show_result_state(self) -> None:
        vm = self.vm
        self.result_label.setVisible(vm.result is not None)
        if vm.result is None:
            self.result_label.setText("")
        elif vm.result_stale:
            self.result_label.setText("<span style='color:#b00'>The result is out of date: "
                                      "the inputs changed. Run again.</span>")
        else:
            d = vm.result.displacement
            self.result_label.setText(f"Result: {d.method}, {len(d.nodes):,} nodes")
        self.ulim_slider.setEnabled(vm.result is None or vm.has_uncertainty)
        self.ulim_spin.setEnabled(vm.result is None or vm.has_uncertainty)

    def _busy(self, busy: bool) -> None:
        # One run at a time: Cancel stops it, and Run is there again.
        self.run_button.setEnabled(not busy)
        self.cancel_button.setEnabled(busy)
        self.stage.setVisible(busy)
        if not busy:
            self.progress.setValue(0)
            self.stage.setText("")

    def _progress(self, fraction: float, message: str) -> None:
        self.progress.setValue(int(fraction * 1000))
        self.stage.setText(message)

    # ------------------------------------------------------------------ to the view model

    def _spacing_changed(self, value: float) -> None:
        # Nodes must fall on the 5 cm cell corners.
        snapped = round(value / 0.05) * 0.05
        self.vm.set_spacing(round(snapped, 2))

    def _origin_changed(self) -> None:
        custom = self.custom_origin.isChecked()
        for w in (self.origin_x, self.origin_y):
            w.setEnabled(custom)
        if custom:
            self.vm.set_origin((round(round(self.origin_x.value() / 0.05) * 0.05, 2),
                                round(round(self.origin_y.value() / 0.05) * 0.05, 2)))
        else:
            self.vm.set_origin(None)

    def _ulim_moved(self, cm: int) -> None:
        with QSignalBlocker(self.ulim_slider), QSignalBlocker(self.ulim_spin):
            self.ulim_slider.setValue(cm)
            self.ulim_spin.setValue(cm)
        if not self._ulim_timer.isActive():
            self._ulim_timer.start()

    def _apply_ulim(self) -> None:
        self.vm.set_ulim(self.ulim_spin.value() / 100)

    def _postfilter_changed(self) -> None:
        on = self.postfilter.isChecked()
        for w in (self.pf_window, self.pf_step):
            w.setEnabled(on)
        self.vm.set_postfilter(on, self.pf_window.value(), self.pf_step.value())

    def _reference_chosen(self, index: int) -> None:
        data = self.reference.itemData(index)
        if data == "file":
            self.referenceBrowseRequested.emit()
            self.sync()
        else:
            self.vm.set_reference(data)


class StatsPanel(_Panel):
    """Figures of the shown result, a histogram, and the TOPSIS comparison of variants."""

    def __init__(self, vm: ViewModel, parent=None) -> None:
        super().__init__(parent)
        self.vm = vm
        layout = QVBoxLayout(self)
        self.title = QLabel("No result yet")
        self.title.setStyleSheet("font-weight: bold")
        layout.addWidget(self.title)
        self.form = QFormLayout()
        layout.addLayout(self.form)
        self.values: dict[str, QLabel] = {}
        self.plot = pg.PlotWidget(axisItems={"left": CountAxis("left")})
        self.plot.setMinimumHeight(130)
        self.plot.setSizePolicy(QSizePolicy.Policy.Expanding, QSizePolicy.Policy.Expanding)
        self.plot.setMenuEnabled(False)
        self.plot.setMouseEnabled(False, False)
        self.plot.getAxis("left").setLabel("nodes")
        self._bars = pg.BarGraphItem(x=[], height=[], width=1.0, brush=(60, 110, 180))
        self.plot.addItem(self._bars)
        layout.addWidget(self.plot, 1)

        compare = QGroupBox("Comparison (TOPSIS)")
        cl = QVBoxLayout(compare)
        self.table = _ranking_table()
        self.table.setMinimumHeight(90)
        self.compare_note = _wrap(QLabel(""))
        row = QHBoxLayout()
        add = QToolButton(text="Add current", toolTip="Keep the shown result at this ulim as a "
                                                      "variant")
        add.clicked.connect(vm.add_variant)
        clear = QToolButton(text="Clear", toolTip="Forget the variants")
        clear.clicked.connect(vm.clear_variants)
        row.addWidget(add)
        row.addWidget(clear)
        row.addStretch(1)
        cl.addWidget(self.table)
        cl.addWidget(self.compare_note)
        cl.addLayout(row)
        layout.addWidget(compare)

        vm.displayChanged.connect(self.refresh)
        vm.resultChanged.connect(self.refresh)
        vm.comparisonChanged.connect(self.refresh_comparison)
        self.refresh()
        self.refresh_comparison()

    def _set_rows(self, rows: list[tuple[str, str]]) -> None:
        names = [n for n, _ in rows]
        if names != list(self.values):
            while self.form.rowCount():
                self.form.removeRow(0)
            self.values = {}
            for name in names:
                label = QLabel()
                label.setTextInteractionFlags(Qt.TextInteractionFlag.TextSelectableByMouse)
                self.form.addRow(name, label)
                self.values[name] = label
        for name, text in rows:
            self.values[name].setText(text)

    def shown(self) -> dict[str, str]:
        """The figures as displayed, by name (for tests and the screenshot check)."""
        return {name: label.text() for name, label in self.values.items()}

    def refresh(self) -> None:
        """Show the figures of the current display."""
        vm = self.vm
        d = vm.display
        if d is None:
            self.title.setText("No result yet")
            self._set_rows([])
            self._bars.setOpts(x=[], height=[])
            return
        s = vm.summary
        stale = " (out of date)" if vm.result_stale else ""
        ulim = f", ulim {d.ulim * 100:.0f} cm" if d.ulim is not None else ""
        self.title.setText(f"{d.method}{ulim}{stale}")
        if vm.evaluation is not None:
            m = vm.evaluation.metrics
            rows = [("RMSE", _cm(m.rmse_m)), ("Determined", _pct(m.determined_pct)),
                    ("Outliers (> 45 cm)", _pct(m.outliers_pct)),
                    ("Mean error", _cm(m.mean_error_m)), ("NMAD", _cm(m.nmad_m)),
                    ("Nodes", f"{m.n_determined:,} of {m.n_reference:,} determined")]
            hist = error_histogram(vm.evaluation)
            self.plot.getAxis("bottom").setLabel("error [cm]")
        else:
            rows = [("Determined", f"{s.n_determined:,} of {s.n_nodes:,} "
                                   f"({_pct(s.determined_pct)})"),
                    ("Mean dz", _cm(s.mean)), ("Median dz", _cm(s.median)),
                    ("Std dz", _cm(s.std)), ("Min dz", _cm(s.minimum)),
                    ("Max dz", _cm(s.maximum))]
            hist = histogram(d.dz[d.determined])
            self.plot.getAxis("bottom").setLabel("dz [cm]")
        self._set_rows(rows)
        if hist.counts.size:
            centres = 50 * (hist.edges[:-1] + hist.edges[1:])
            self._bars.setOpts(x=centres, height=hist.counts,
                               width=100 * float(np.diff(hist.edges)[0]))
        else:
            self._bars.setOpts(x=[], height=[])

    def refresh_comparison(self) -> None:
        """Rank the kept variants against the reference."""
        ranked = self.vm.comparison()
        self.table.setRowCount(len(ranked))
        for r, v in enumerate(ranked):
            m = v.metrics
            cells = (v.label, f"{m.rmse_cm:.1f}", f"{m.determined_pct:.1f}",
                     f"{m.outliers_pct:.1f}", "" if not math.isfinite(v.tindex)
                     else f"{v.tindex:.3f}")
            for c, text in enumerate(cells):
                item = QTableWidgetItem(text)
                if not c:
                    item.setToolTip(text)
                self.table.setItem(r, c, item)
        n = self.vm.variant_count
        if self.vm.reference_spec == REFERENCE_NONE:
            self.compare_note.setText(f"{n} variant(s) kept; choose a reference to rank them.")
        elif n < 2:
            self.compare_note.setText("Run or add at least two variants to rank them.")
        else:
            self.compare_note.setText(f"{n} variants ranked, best first.")


class ComparePanel(_Panel):
    """The paper's comparison: which methods, run and cancel, the ranking, a variant on the map.

    The ranking is a table (the best variant of each method, or every variant)
    and, on a second tab, the error-class maps of each method's best variant
    side by side; double-clicking a row or clicking a map puts that variant on
    the main map.

    Signals
    -------
    exportRequested()
        The user asked to write the comparison (a folder dialog).
    """

    exportRequested = Signal()

    def __init__(self, vm: ViewModel, parent=None) -> None:
        super().__init__(parent)
        self.vm = vm
        layout = QVBoxLayout(self)

        methods = QGroupBox("Methods and their sweeps")
        ml = QVBoxLayout(methods)
        self.method_boxes: dict[str, QCheckBox] = {}
        tips = {"none": "Always included: the paper's TOPSIS normalisation needs it",
                "unet": "ulim 15, 20 and 25 cm from one network pass",
                "smrf": "slope threshold 0.001 to 0.15 (7 variants)",
                "csf": "rigidness 1, 2, 3",
                "atin": "12 angle and distance settings; slow on large clouds"}
        for m in COMPARE_METHODS:
            box = QCheckBox(COMPARE_METHOD_NAMES[m] + (" (always)" if m == "none" else ""))
            box.setToolTip(tips[m])
            box.setChecked(m != "atin")
            box.setEnabled(m != "none")
            ml.addWidget(box)
            self.method_boxes[m] = box
        self.with_iqr = QCheckBox("Each also with the IQR post-filter")
        self.with_iqr.setToolTip("Adds every variant once more, post-filtered with the Run "
                                 "panel's window and step")
        ml.addWidget(self.with_iqr)
        form = QFormLayout()
        self.workers = QSpinBox(minimum=1, maximum=max(2, os.cpu_count() or 1),
                                value=DEFAULT_COMPARE_WORKERS)
        self.workers.setToolTip("Processes for the ground filters; with 1 they run in the "
                                "window's process and CSF can make it stutter")
        form.addRow("Processes", self.workers)
        ml.addLayout(form)
        layout.addWidget(methods)

        row = QHBoxLayout()
        self.run_button = QPushButton("Compare")
        self.run_button.setToolTip("Run every variant against the reference and rank them "
                                   "with TOPSIS (F6)")
        self.run_button.clicked.connect(self.start)
        self.cancel_button = QPushButton("Cancel")
        self.cancel_button.setEnabled(False)
        self.cancel_button.clicked.connect(vm.cancel_comparison)
        row.addWidget(self.run_button)
        row.addWidget(self.cancel_button)
        layout.addLayout(row)
        self.progress = QProgressBar(minimum=0, maximum=1000, textVisible=False)
        self.stage = _wrap(QLabel(""))
        layout.addWidget(self.progress)
        layout.addWidget(self.stage)

        self.note = _wrap(QLabel(""))
        self.note.setTextFormat(Qt.TextFormat.RichText)
        layout.addWidget(self.note)
        self.every = QCheckBox("Every variant")
        self.every.setToolTip("List every variant, not only the best of each method")
        self.every.toggled.connect(self.refresh)
        self.table = _ranking_table()
        self.table.setSelectionBehavior(QTableWidget.SelectionBehavior.SelectRows)
        self.table.setSelectionMode(QTableWidget.SelectionMode.SingleSelection)
        self.table.setMinimumHeight(160)
        self.table.setToolTip("Double-click a variant to show it on the map")
        self.table.cellDoubleClicked.connect(lambda r, _c: self.show_row(r))
        table_page = QWidget()
        tl = QVBoxLayout(table_page)
        tl.setContentsMargins(0, 0, 0, 0)
        tl.addWidget(self.every)
        tl.addWidget(self.table, 1)
        self.maps = SmallMaps()
        self.maps.mapClicked.connect(self.show_label)
        self.maps_page = QWidget()
        pl = QVBoxLayout(self.maps_page)
        pl.setContentsMargins(0, 0, 0, 0)
        pl.addWidget(self.maps, 1)
        pl.addWidget(_wrap(QLabel("Best variant of each method. Errors: green ≤ 15 cm, yellow "
                                  "15–30 cm, orange 30–45 cm, red > 45 cm; rings: "
                                  "undetermined. Click a map to show it on the main map.")))
        self.tabs = QTabWidget()
        self.tabs.addTab(table_page, "Table")
        self.tabs.addTab(self.maps_page, "Maps")
        self.tabs.setTabToolTip(1, "Error-class maps of each method's best variant, side by side")
        layout.addWidget(self.tabs, 1)
        row = QHBoxLayout()
        self.show_button = QPushButton("Show on map")
        self.show_button.setToolTip("Put the selected variant on the main map, with its method, "
                                    "ulim and post-filter")
        self.show_button.clicked.connect(lambda: self.show_row(self.table.currentRow()))
        self.export_button = QPushButton("Export…")
        self.export_button.setToolTip("Write the tables (CSV, Markdown), class maps and an HTML "
                                      "page")
        self.export_button.clicked.connect(self.exportRequested)
        row.addWidget(self.show_button)
        row.addWidget(self.export_button)
        row.addStretch(1)
        layout.addLayout(row)

        vm.compareBusyChanged.connect(self._busy)
        vm.compareProgress.connect(self._progress)
        vm.compareChanged.connect(self.refresh)
        vm.compareChanged.connect(self._draw_maps)
        for signal in (vm.resultChanged, vm.settingsChanged, vm.comparisonChanged):
            signal.connect(self._show_state)     # inputs or the reference may have changed
        self.refresh()
        self._draw_maps()

    def chosen_methods(self) -> tuple[str, ...]:
        """The methods ticked (``none`` always)."""
        return tuple(m for m, box in self.method_boxes.items() if box.isChecked())

    def start(self) -> bool:
        """Run the comparison with the choices shown."""
        return self.vm.start_comparison(self.chosen_methods(), self.with_iqr.isChecked(),
                                        self.workers.value())

    def rows(self):
        """The variants listed, in table order."""
        return self.vm.compare_rows(self.every.isChecked())

    def show_row(self, row: int) -> bool:
        """Put the variant of table row ``row`` on the main map."""
        rows = self.rows()
        if not 0 <= row < len(rows):
            return False
        return self.show_label(rows[row].label)

    def show_label(self, label: str) -> bool:
        """Put the compared variant ``label`` on the main map, and select its table row."""
        if not self.vm.show_variant(label):
            return False
        self.note.setText(f"The map shows <b>{label}</b>.")
        labels = [v.label for v in self.rows()]
        if label in labels:
            self.table.selectRow(labels.index(label))
        return True

    def _draw_maps(self) -> None:
        self.maps.show_maps(self.vm.compare_maps())

    def refresh(self) -> None:
        """Fill the table from the view model's comparison."""
        rows = self.rows()
        self.table.setRowCount(len(rows))
        for r, v in enumerate(rows):
            m = v.metrics
            cells = (v.label, _num(m.rmse_cm, 1), _num(m.determined_pct, 1),
                     _num(m.outliers_pct, 1), _num(v.tindex, 3))
            for c, text in enumerate(cells):
                item = QTableWidgetItem(text)
                if c:
                    item.setTextAlignment(Qt.AlignmentFlag.AlignRight
                                          | Qt.AlignmentFlag.AlignVCenter)
                else:
                    item.setToolTip(text)         # the column may be too narrow for it
                self.table.setItem(r, c, item)
        self._show_state()

    def table_texts(self) -> list[list[str]]:
        """The table as shown (for tests)."""
        return [[self.table.item(r, c).text() for c in range(self.table.columnCount())]
                for r in range(self.table.rowCount())]

    def _show_state(self) -> None:
        vm = self.vm
        has = vm.compare_result is not None
        self.show_button.setEnabled(has and not vm.compare_stale)
        self.export_button.setEnabled(has)
        if vm.compare_job.busy:
            return
        if has and vm.compare_stale:
            self.note.setText("<span style='color:#b00'>Out of date: the inputs or the "
                              "reference changed since the comparison ran.</span>")
        elif has:
            n = len(vm.compare_result.ranked)
            self.note.setText(f"{n} variants ranked by TOPSIS, best first.")
        elif vm.reference_spec == REFERENCE_NONE:
            self.note.setText("Choose a reference in the Run panel (stable area or a file): "
                              "the comparison ranks the variants by their errors.")
        else:
            self.note.setText("")

    def _busy(self, busy: bool) -> None:
        self.run_button.setEnabled(not busy)
        self.cancel_button.setEnabled(busy)
        if not busy:
            self.progress.setValue(0)
            self.stage.setText("")
            self._show_state()

    def _progress(self, fraction: float, message: str) -> None:
        self.progress.setValue(int(fraction * 1000))
        self.stage.setText(message)


def _num(value: float, decimals: int) -> str:
    return "" if value is None or not math.isfinite(value) else f"{value:.{decimals}f}"
