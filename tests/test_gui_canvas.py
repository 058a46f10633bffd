"""The map canvas: drawing and editing the polygon with the mouse, picking nodes, the bars.

A bare canvas on a 100 m × 100 m view (no engine): clicks are sent at the
pixels of known map coordinates.
"""

import time

import numpy as np
import pytest
from gui_conftest import MAP_X0, MAP_Y0, canvas, map_pixel  # noqa: F401  (offscreen Qt)
from PySide6.QtCore import QPoint, Qt

from app.gui.canvas import configure_pyqtgraph, nice_length
from app.gui.nodeview import NodeView, planned

X0, Y0 = MAP_X0, MAP_Y0


def test_click_vertices_and_double_click_to_close(qtbot, canvas):
    drawn = []
    canvas.polygonDrawn.connect(drawn.append)
    canvas.start_drawing()
    corners = [(X0 + 20, Y0 + 20), (X0 + 80, Y0 + 20), (X0 + 80, Y0 + 70), (X0 + 20, Y0 + 70)]
    for x, y in corners[:-1]:
        qtbot.mouseClick(canvas.viewport(), Qt.MouseButton.LeftButton, pos=map_pixel(canvas, x, y))
        qtbot.wait(300)          # longer than a double-click interval
    last = map_pixel(canvas, *corners[-1])
    # What a real double-click sends: press, release, double-click, release.
    qtbot.mouseClick(canvas.viewport(), Qt.MouseButton.LeftButton, pos=last)
    qtbot.mouseDClick(canvas.viewport(), Qt.MouseButton.LeftButton, pos=last)
    qtbot.mouseRelease(canvas.viewport(), Qt.MouseButton.LeftButton, pos=last)
    assert len(drawn) == 1 and not canvas.drawing
    np.testing.assert_allclose(drawn[0], corners, atol=0.5)     # within a pixel or so


def test_escape_cancels_drawing(qtbot, canvas):
    drawn = []
    canvas.polygonDrawn.connect(drawn.append)
    canvas.start_drawing()
    qtbot.mouseClick(canvas.viewport(), Qt.MouseButton.LeftButton,
                     pos=map_pixel(canvas, X0 + 10, Y0 + 10))
    qtbot.keyClick(canvas, Qt.Key.Key_Escape)
    assert not canvas.drawing and drawn == []


def test_dragging_a_vertex_edits_the_polygon(qtbot, canvas):
    edits = []
    canvas.polygonEdited.connect(edits.append)
    square = [(X0 + 20, Y0 + 20), (X0 + 80, Y0 + 20), (X0 + 80, Y0 + 80), (X0 + 20, Y0 + 80)]
    canvas.set_region([[square]])
    start, end = map_pixel(canvas, X0 + 80, Y0 + 80), map_pixel(canvas, X0 + 90, Y0 + 90)
    qtbot.mousePress(canvas.viewport(), Qt.MouseButton.LeftButton, pos=start)
    for k in range(1, 6):
        step = start + (end - start) * (k / 5)
        qtbot.mouseMove(canvas.viewport(), pos=step)
        qtbot.wait(10)
    qtbot.mouseRelease(canvas.viewport(), Qt.MouseButton.LeftButton, pos=end)
    qtbot.waitUntil(lambda: edits != [])
    (moved,), = edits[-1]          # one part with one ring
    np.testing.assert_allclose(moved[2], (X0 + 90, Y0 + 90), atol=0.5)
    np.testing.assert_allclose(moved[0], square[0])
    # the same vertices coming back from the view model do not rebuild the handles
    roi = canvas.ring_roi(0)
    canvas.set_region([[moved]])
    assert canvas.ring_roi(0) is roi


def test_adding_a_vertex_on_an_edge(qtbot, canvas):
    square = [(X0 + 20, Y0 + 20), (X0 + 80, Y0 + 20), (X0 + 80, Y0 + 80), (X0 + 20, Y0 + 80)]
    canvas.set_region([[square]])
    edits = []
    canvas.polygonEdited.connect(edits.append)
    qtbot.mouseClick(canvas.viewport(), Qt.MouseButton.LeftButton,
                     pos=map_pixel(canvas, X0 + 50, Y0 + 20))
    qtbot.waitUntil(lambda: edits != [])
    assert len(edits[-1][0][0]) == 5


def test_nodes_are_picked_near_the_cursor(canvas):
    x = np.array([X0 + 10, X0 + 50])
    y = np.array([Y0 + 10, Y0 + 50])
    canvas.show_nodes(planned(x, y))
    assert canvas.node_at(X0 + 50.3, Y0 + 49.8) == 1
    assert canvas.node_at(X0 + 30, Y0 + 30) == -1


def test_error_classes_fill_the_legend_and_undetermined_are_hollow(canvas):
    x = X0 + np.arange(6.0) * 10
    view = NodeView(x, np.full(6, Y0 + 50), "error", np.array([1, 1, 1, 1, 1, 0], bool),
                    classes=np.array([0, 0, 1, 2, 3, -1]), class_counts=(2, 1, 1, 1),
                    title="Error")
    canvas.show_nodes(view)
    assert canvas.legend_texts() == ["≤ 15 cm: 2", "15–30 cm: 1", "30–45 cm: 1", "> 45 cm: 1",
                                     "undetermined: 1"]
    assert canvas.nodes.counts() == (1, [2, 1, 1, 1])         # hollow, then per class


def _colour_at(canvas, x, y) -> tuple[int, int, int]:
    """The rendered map's colour at map coordinates ``(x, y)``."""
    p = map_pixel(canvas, x, y)
    c = canvas.render_image().pixelColor(p.x(), p.y())
    return c.red(), c.green(), c.blue()


def test_dots_are_painted_in_their_colours_wherever_the_view_goes(qtbot, canvas):
    from app.gui.canvas import CLASS_COLOURS

    x = np.array([X0 + 25, X0 + 55, X0 + 85, X0 + 505])
    view = NodeView(x, np.full(4, Y0 + 45), "error", np.array([1, 1, 0, 1], bool),
                    classes=np.array([0, 3, -1, 1]), class_counts=(1, 1, 1, 0), title="Error")
    canvas.show_nodes(view)
    qtbot.wait(20)
    assert _colour_at(canvas, x[0], Y0 + 45) == CLASS_COLOURS[0]
    assert _colour_at(canvas, x[1], Y0 + 45) == CLASS_COLOURS[3]
    assert min(_colour_at(canvas, x[2], Y0 + 45)) > 200         # hollow: background inside
    assert min(_colour_at(canvas, X0 + 40, Y0 + 45)) > 200      # nothing between the dots
    # the dot outside the first view appears when the view moves to it
    canvas.zoom_to((X0 + 450, Y0, X0 + 550, Y0 + 100))
    qtbot.wait(20)
    assert _colour_at(canvas, x[3], Y0 + 45) == CLASS_COLOURS[1]
    # recolouring the same dots repaints them
    canvas.show_nodes(NodeView(x, view.y, "error", np.ones(4, bool),
                               classes=np.array([0, 3, 1, 2]), class_counts=(1, 1, 1, 1)))
    qtbot.wait(20)
    assert _colour_at(canvas, x[3], Y0 + 45) == CLASS_COLOURS[2]
    assert canvas.nodes.counts() == (0, [1, 1, 1, 1])


def test_dots_look_exactly_like_pyqtgraph_scatter_items(qtbot):
    """The node layer paints the same pixels as one ScatterPlotItem per colour would."""
    import pyqtgraph as pg

    from app.gui.canvas import (CLASS_COLOURS, DOT_OUTLINE, DOT_SIZE, RING_FILL, RING_PEN,
                                RING_SYMBOL, NodeLayer)

    configure_pyqtgraph()
    rng = np.random.default_rng(5)
    x, y = rng.uniform(0, 100, 300), rng.uniform(0, 100, 300)
    classes = rng.integers(-1, 4, 300)
    images = []
    for ours in (True, False):
        widget = pg.PlotWidget()
        qtbot.addWidget(widget)
        widget.resize(300, 300)
        widget.show()
        plot = widget.getPlotItem()
        plot.vb.setRange(xRange=(0, 100), yRange=(0, 100), padding=0)
        if ours:
            NodeLayer(plot).show(NodeView(x, y, "error", classes >= 0, classes=classes),
                                 list(CLASS_COLOURS), np.maximum(classes, 0))
        else:
            hollow = classes < 0
            plot.addItem(pg.ScatterPlotItem(x[hollow], y[hollow], symbol=RING_SYMBOL,
                                            size=DOT_SIZE, pen=pg.mkPen(*RING_PEN, width=1),
                                            brush=pg.mkBrush(*RING_FILL)))
            for k, rgb in enumerate(CLASS_COLOURS):
                plot.addItem(pg.ScatterPlotItem(x[classes == k], y[classes == k], size=DOT_SIZE,
                                                pen=pg.mkPen(*DOT_OUTLINE), brush=pg.mkBrush(*rgb)))
        qtbot.wait(20)
        images.append(widget.grab().toImage())
    assert images[0] == images[1]


def test_displacement_shows_a_colour_bar_in_cm(canvas):
    x = X0 + np.arange(3.0) * 10
    view = NodeView(x, np.full(3, Y0), "displacement", np.ones(3, bool),
                    values=np.array([-0.5, 0.0, 0.5]), levels=(-0.5, 0.5), title="dz [cm]")
    canvas.show_nodes(view)
    assert canvas._colour_bar.isVisible() and canvas.legend_texts() == []
    assert canvas._colour_bar.levels() == (-50.0, 50.0)


def test_scale_bar_keeps_a_round_length(qtbot, canvas):
    assert canvas._scale_bar.size == 20.0          # a fifth of ~108 m
    canvas.zoom_to((X0, Y0, X0 + 1000, Y0 + 1000))
    qtbot.wait(20)
    assert canvas._scale_bar.size == 200.0 and canvas._scale_bar.text.toPlainText() == "200 m"


@pytest.mark.parametrize("target, length", [(0.7, 0.5), (1, 1), (3.2, 2), (9.9, 5), (47, 20),
                                            (120, 100)])
def test_nice_length(target, length):
    assert nice_length(target) == pytest.approx(length)


def test_equal_aspect_and_north_up(canvas):
    vb = canvas.getPlotItem().vb
    assert vb.state["aspectLocked"] == 1.0
    assert not vb.state["yInverted"]


def _grid_view(n_side: int) -> NodeView:
    """``n_side``² planned nodes 1 m apart filling the 100 m view."""
    k = np.arange(n_side * n_side)
    step = 100.0 / n_side
    return planned(X0 + (k % n_side + 0.5) * step, Y0 + (k // n_side + 0.5) * step)


def test_hover_picks_the_node_under_a_resting_cursor(qtbot, canvas):
    view = _grid_view(100)                       # 10 000 nodes
    canvas.show_nodes(view)
    hovered = []
    canvas.nodeHovered.connect(hovered.append)
    target = 4321
    qtbot.mouseMove(canvas.viewport(), pos=map_pixel(canvas, view.x[target], view.y[target]))
    qtbot.waitUntil(lambda: hovered != [])
    assert hovered == [target]
    # moving within the same node reports nothing new
    qtbot.mouseMove(canvas.viewport(), pos=map_pixel(canvas, view.x[target] + 0.1, view.y[target]))
    qtbot.wait(3 * canvas._hover_timer.interval())
    assert hovered == [target]


def test_hover_picking_is_throttled_and_off_while_panning(qtbot, canvas, monkeypatch):
    view = _grid_view(100)
    canvas.show_nodes(view)
    qtbot.wait(3 * canvas._hover_timer.interval())
    picks = []
    real = canvas.node_at
    monkeypatch.setattr(canvas, "node_at", lambda x, y: picks.append((x, y)) or real(x, y))
    # 40 moves in one burst: the single-shot timer picks at most once per interval,
    # however long the burst takes on a loaded machine (no wall-clock assumption).
    interval = canvas._hover_timer.interval()
    t0 = time.monotonic()
    for k in range(40):
        qtbot.mouseMove(canvas.viewport(), pos=map_pixel(canvas, X0 + 10 + k, Y0 + 50))
    allowed = 1 + int(1000 * (time.monotonic() - t0) // interval)
    assert len(picks) <= min(allowed, 40)
    qtbot.wait(3 * interval)
    assert 1 <= len(picks) <= allowed + 1
    # a drag (panning) never picks
    picks.clear()
    start = map_pixel(canvas, X0 + 50, Y0 + 50)
    qtbot.mousePress(canvas.viewport(), Qt.MouseButton.LeftButton, pos=start)
    for k in range(1, 11):
        qtbot.mouseMove(canvas.viewport(), pos=start + QPoint(5 * k, 0))
        qtbot.wait(canvas._hover_timer.interval())
    assert picks == []
    qtbot.mouseRelease(canvas.viewport(), Qt.MouseButton.LeftButton, pos=start + QPoint(50, 0))
    qtbot.mouseMove(canvas.viewport(), pos=start + QPoint(51, 0))
    qtbot.waitUntil(lambda: picks != [])


def test_every_part_of_a_multipolygon_is_editable_and_removable(qtbot, canvas):
    west = [(X0 + 10, Y0 + 10), (X0 + 40, Y0 + 10), (X0 + 40, Y0 + 40), (X0 + 10, Y0 + 40)]
    east = [(X0 + 60, Y0 + 60), (X0 + 90, Y0 + 60), (X0 + 90, Y0 + 90), (X0 + 60, Y0 + 90)]
    hole = [(X0 + 70, Y0 + 70), (X0 + 80, Y0 + 70), (X0 + 80, Y0 + 80)]
    canvas.set_region([[west], [east, hole]])
    assert [len(p) for p in canvas.region_parts()] == [1, 2]
    edits, removed = [], []
    canvas.polygonEdited.connect(edits.append)
    canvas.regionRemoved.connect(lambda: removed.append(True))
    # drag the north-east corner of the east part
    start, end = map_pixel(canvas, X0 + 90, Y0 + 90), map_pixel(canvas, X0 + 95, Y0 + 95)
    qtbot.mousePress(canvas.viewport(), Qt.MouseButton.LeftButton, pos=start)
    for k in range(1, 6):
        qtbot.mouseMove(canvas.viewport(), pos=start + (end - start) * (k / 5))
        qtbot.wait(10)
    qtbot.mouseRelease(canvas.viewport(), Qt.MouseButton.LeftButton, pos=end)
    qtbot.waitUntil(lambda: edits != [])
    parts = edits[-1]
    np.testing.assert_allclose(parts[0][0], west)                  # untouched
    np.testing.assert_allclose(parts[1][0][2], (X0 + 95, Y0 + 95), atol=0.5)
    np.testing.assert_allclose(parts[1][1], hole)
    # the context menu of a part offers its removal; what is left is reported
    canvas.set_region(parts)
    menu = canvas.ring_roi(1, 1).getMenu()
    assert menu.remAct.text() == "Remove this hole"
    menu.remAct.trigger()
    qtbot.waitUntil(lambda: len(edits[-1][1]) == 1)
    assert len(edits[-1]) == 2
    canvas.set_region(edits[-1])         # as the view model sends it back
    menu = canvas.ring_roi(0).getMenu()
    assert menu.remAct.text() == "Remove this part of the region"
    n = len(edits)
    menu.remAct.trigger()
    qtbot.waitUntil(lambda: len(edits) > n)
    (east,), = edits[-1]
    np.testing.assert_allclose(east[0], (X0 + 60, Y0 + 60))
    canvas.set_region(edits[-1])
    canvas.ring_roi(0).getMenu().remAct.trigger()
    qtbot.waitUntil(lambda: removed == [True])


def test_the_same_shape_coming_back_reordered_keeps_the_handles(canvas):
    west = [(X0 + 10, Y0 + 10), (X0 + 40, Y0 + 10), (X0 + 40, Y0 + 40), (X0 + 10, Y0 + 40)]
    east = [(X0 + 60, Y0 + 60), (X0 + 90, Y0 + 60), (X0 + 90, Y0 + 90), (X0 + 60, Y0 + 90)]
    canvas.set_region([[west], [east]])
    roi = canvas.ring_roi(0)
    # what a union gives back: parts swapped, rings clockwise from another vertex
    canvas.set_region([[east[::-1]], [west[2:] + west[:2]][::-1]])
    assert canvas.ring_roi(0) is roi
    canvas.set_region([[west], [[(x + 1, y) for x, y in east]]])
    assert canvas.ring_roi(0) is not roi
