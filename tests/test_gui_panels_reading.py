"""The panels read clearly: histogram axes, the ulim marks, status texts, the Run button
while a run goes, the panels on a 1366 × 768 screen, and what a node's line says.

Runs use ``ran`` (gui_conftest): the bare pair with the constant ``zero_model``, 25 nodes
determined with dz = -0.30 m at ulim 20 cm.
"""

import json
import threading

import numpy as np
import pytest
from gui_conftest import dialogs, ran, settings, window  # noqa: F401
from PySide6.QtCore import QPointF
from PySide6.QtGui import QColor

from app.gui.panels import ULIM_MARKS_CM, UlimSlider


def test_the_histogram_has_an_x_label_and_whole_counts(ran):
    panel = ran.stats_panel
    plot = panel.plot.getPlotItem()
    bottom, left = plot.getAxis("bottom"), plot.getAxis("left")
    assert bottom.label.isVisible() and bottom.labelText == "dz [cm]"
    assert left.labelText == "nodes"
    (y0, y1) = plot.vb.viewRange()[1]
    assert max(panel._bars.opts["height"]) == 25                 # one bar: all 25 nodes
    for low in (0.0, 25.0 - 3):                                  # also a range of a few counts
        ticks = [v for _, values in left.tickValues(low, y1, left.height()) for v in values]
        assert ticks and all(float(v).is_integer() for v in ticks)
        assert left.tickStrings(ticks, 1.0, 1.0) == [str(int(v)) for v in ticks]


def test_the_ulim_slider_labels_the_papers_values(qtbot):
    slider = UlimSlider()
    qtbot.addWidget(slider)
    slider.resize(300, slider.sizeHint().height())
    slider.setValue(slider.minimum())
    slider.show()
    qtbot.waitExposed(slider)
    image = slider.grab().toImage()
    text = slider.palette().color(slider.foregroundRole())
    label_top = slider.height() - slider.fontMetrics().height() - 2
    marks = slider.mark_positions()
    assert [cm for cm, _ in marks] == list(ULIM_MARKS_CM)
    xs = [x for _, x in marks]
    assert min(np.diff(xs)) > slider.fontMetrics().horizontalAdvance("25")   # apart

    def inked(x0, x1):
        return any(_near(QColor(image.pixelColor(x, y)), text)
                   for x in range(x0, x1) for y in range(label_top, slider.height()))

    for x in xs:
        assert inked(x - 6, x + 6)                                 # a label under each mark
    assert not inked(xs[-1] + 20, slider.width() - 10)           # and nothing elsewhere


def _near(a: QColor, b: QColor, tolerance: int = 90) -> bool:
    return abs(a.red() - b.red()) + abs(a.green() - b.green()) + abs(a.blue() - b.blue()) \
        <= tolerance


def test_no_status_text_shows_a_menu_ampersand(window):
    actions = [a for a in window.findChildren(type(window.act_run)) if a.text()]
    assert window.act_run in actions and window.act_zoom_region in actions
    for action in actions:
        assert "&" not in action.statusTip().replace("&&", ""), action.text()
        assert "&" not in action.toolTip().replace("&&", ""), action.text()


def test_run_stays_run_while_a_run_goes(qtbot, window):
    vm, panel = window.vm, window.run_panel
    release = threading.Event()

    def job(progress, cancelled):
        while not (cancelled() or release.wait(0.01)):
            pass

    with qtbot.waitSignal(vm.runBusyChanged):
        vm.run_job.start(job)
    assert panel.run_button.text() == "Run" and not panel.run_button.isEnabled()
    assert window.act_run.text() == "&Run" and not window.act_run.isEnabled()
    assert panel.cancel_button.isEnabled() and window.act_cancel.isEnabled()
    with qtbot.waitSignal(vm.runBusyChanged):
        panel.cancel_button.click()
    assert panel.run_button.isEnabled() and window.act_run.isEnabled()
    assert panel.run_button.text() == "Run"
    release.set()


def _scroll_needed(window) -> dict[str, int]:
    """Per dock, how far its panel would have to scroll (0: it fits)."""
    need = {}
    for dock in (window.data_dock, window.stats_dock, window.compare_dock, window.run_dock):
        dock.raise_()
        area = dock.widget()
        area.widget().updateGeometry()
        need[dock.windowTitle()] = area.verticalScrollBar().maximum()
    return need


@pytest.mark.parametrize("with_result", [False, True])
def test_the_panels_fit_a_1366_by_768_screen(qtbot, window, request, tmp_path, with_result):
    """Empty, and with every text a result can bring: a reference, a region from a file in a
    long path reaching off the data (warnings), a result out of date."""
    if with_result:
        window = request.getfixturevalue("ran")
        vm = window.vm
        vm.set_reference("zero")
        x0, y0 = vm.region.geometry.bounds[:2]
        folder = tmp_path / "survey of the northern fields, second epoch, processed"
        folder.mkdir()
        ring = [[x0, y0], [x0 + 60, y0], [x0 + 60, y0 + 20], [x0, y0 + 20], [x0, y0]]
        (folder / "region.geojson").write_text(json.dumps({
            "type": "Polygon", "coordinates": [ring],
            "crs": {"type": "name", "properties": {"name": "EPSG:2180"}}}))
        assert vm.load_region(folder / "region.geojson")
        assert "Rings" in window.run_panel.nodes_label.text() and vm.result_stale
    window.resize(1366, 768)
    window.reset_layout()
    qtbot.wait(200)
    _scroll_needed(window)                  # every panel raised once, so each is laid out
    qtbot.wait(100)
    assert _scroll_needed(window) == {"Data": 0, "Statistics": 0, "Comparison": 0, "Run": 0}


def test_a_node_says_its_cells_in_words_with_the_right_numbers(qtbot, ran):
    vm, canvas = ran.vm, ran.canvas
    d, i = vm.display, 12
    text = vm.node_details(i)
    assert text.startswith(f"node {d.nodes.ids[i]}: dz -30.0 cm, ok; z1 ")
    assert (f"5 cm cells with points {d.cells1[i]} and {d.cells2[i]} of 400" in text)
    assert (f"cells in the median {d.used1[i]} and {d.used2[i]} (u < 20 cm, filled gaps "
            "included)" in text)
    assert "used" not in text
    # u = 10 cm everywhere: below ulim 20 cm every cell of the square counts, above none
    assert d.used1[i] == d.used2[i] == 400
    vm.set_ulim(0.05)
    assert "cells in the median 0 and 0 (u < 5 cm" in vm.node_details(i)

    # hovering shows the short line as the map's tooltip, the whole one in the status bar
    vm.set_ulim(0.20)
    ran.resize(1200, 760)
    canvas.zoom_to(vm.result.region.geometry.bounds)
    qtbot.waitUntil(lambda: canvas.nodes.view is not None and canvas.nodes.view.mode != "planned")
    qtbot.wait(50)
    pos = canvas.mapFromScene(canvas.getPlotItem().vb.mapViewToScene(
        QPointF(d.nodes.x[i], d.nodes.y[i])))
    qtbot.mouseMove(canvas.viewport(), pos=pos)
    qtbot.waitUntil(lambda: canvas.toolTip() != "")
    assert canvas.toolTip() == f"node {d.nodes.ids[i]}: dz -30.0 cm, ok"
    assert ran.node_info.text() == vm.node_details(i)
