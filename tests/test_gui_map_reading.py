"""The map reads at any zoom and on any terrain: dots, rings, corner nodes, the rubber band,
the legend, and the node tooltip.

A bare canvas on a 100 m × 100 m view (no engine), as in ``test_gui_canvas``; pixels are
read back from the rendered widget.
"""

import numpy as np
import pytest
from gui_conftest import MAP_X0, MAP_Y0, canvas, map_pixel  # noqa: F401  (offscreen Qt)
from PySide6.QtCore import QPointF, Qt

from app.gui.canvas import CLASS_COLOURS, DOT_SIZE
from app.gui.nodeview import NodeView

X0, Y0 = MAP_X0, MAP_Y0


def _patch(canvas, x, y, half=8) -> np.ndarray:
    """The rendered RGB pixels within ``half`` of map point ``(x, y)``."""
    image = canvas.render_image()
    p = map_pixel(canvas, x, y)
    return np.array([[image.pixelColor(p.x() + i, p.y() + j).getRgb()[:3]
                      for i in range(-half, half + 1)] for j in range(-half, half + 1)])


def _error_view(x, y, classes):
    classes = np.asarray(classes)
    counts = tuple(int(np.count_nonzero(classes == k)) for k in range(4))
    return NodeView(np.asarray(x, float), np.asarray(y, float), "error", classes >= 0,
                    classes=classes, class_counts=counts, title="Error")


def test_dots_keep_their_size_in_pixels_at_every_zoom(qtbot, canvas):
    x, y = X0 + 53.37, Y0 + 46.71                       # off the map's grid lines
    canvas.show_nodes(_error_view([x], [y], [3]))
    red = np.array(CLASS_COLOURS[3])
    widths = []
    for side in (2.0, 100.0, 20_000.0):                # 2 m to 20 km across
        canvas.zoom_to((x - side / 2, y - side / 2, x + side / 2, y + side / 2))
        qtbot.wait(20)
        reddish = np.abs(_patch(canvas, x, y) - red).sum(axis=2) < 120
        columns = np.flatnonzero(reddish.any(axis=0))
        widths.append(int(columns[-1] - columns[0] + 1) if columns.size else 0)
    # the same few pixels across (antialiasing may add one)
    assert min(widths) >= DOT_SIZE - 2 and max(widths) - min(widths) <= 1


@pytest.mark.parametrize("shade", [0.0, 0.5, 1.0])
def test_undetermined_nodes_show_on_any_hillshade(qtbot, canvas, shade):
    terrain = np.full((50, 50), shade, dtype=np.float32)
    canvas.show_terrain(terrain, (X0, Y0, X0 + 100, Y0 + 100), "hillshade")
    x, y = X0 + 53.37, Y0 + 46.71                       # off the map's grid lines
    canvas.show_nodes(_error_view([x], [y], [-1]))
    qtbot.wait(20)
    patch = _patch(canvas, x, y).astype(int)
    background = _patch(canvas, X0 + 73.3, Y0 + 66.7).astype(int)[0, 0]
    assert (patch[8, 8] == background).all()            # the terrain shows inside the ring
    assert np.abs(patch - background).sum(axis=2).max() >= 300   # and the ring stands out


def test_a_node_on_a_region_corner_is_drawn_over_its_handle(qtbot, canvas):
    corner = (X0 + 33.3, Y0 + 26.7)                     # off the map's grid lines
    canvas.set_region([[[corner, (X0 + 70, Y0 + 30), (X0 + 70, Y0 + 70), (X0 + 30, Y0 + 70)]]])
    canvas.show_nodes(_error_view([corner[0]], [corner[1]], [0]))
    qtbot.wait(20)
    assert tuple(_patch(canvas, *corner, half=0)[0, 0]) == CLASS_COLOURS[0]
    # the handle under it still drags
    edits = []
    canvas.polygonEdited.connect(edits.append)
    start, end = map_pixel(canvas, *corner), map_pixel(canvas, X0 + 23.3, Y0 + 16.7)
    qtbot.mousePress(canvas.viewport(), Qt.MouseButton.LeftButton, pos=start)
    for k in range(1, 6):
        qtbot.mouseMove(canvas.viewport(), pos=start + (end - start) * (k / 5))
        qtbot.wait(10)
    qtbot.mouseRelease(canvas.viewport(), Qt.MouseButton.LeftButton, pos=end)
    qtbot.waitUntil(lambda: edits != [])
    moved = min(edits[-1][0][0], key=lambda v: v[0] + v[1])
    np.testing.assert_allclose(moved, (X0 + 23.3, Y0 + 16.7), atol=0.5)


def test_a_rubber_band_follows_the_cursor_while_drawing(qtbot, canvas):
    canvas.start_drawing()
    assert canvas.rubber_band() == []
    qtbot.mouseClick(canvas.viewport(), Qt.MouseButton.LeftButton,
                     pos=map_pixel(canvas, X0 + 20, Y0 + 20))
    qtbot.mouseMove(canvas.viewport(), pos=map_pixel(canvas, X0 + 60, Y0 + 40))
    qtbot.waitUntil(lambda: len(canvas.rubber_band()) == 2)
    first, cursor = canvas.rubber_band()
    np.testing.assert_allclose(first, (X0 + 20, Y0 + 20), atol=0.5)
    np.testing.assert_allclose(cursor, (X0 + 60, Y0 + 40), atol=0.5)
    qtbot.wait(300)                                      # not a double-click
    qtbot.mouseClick(canvas.viewport(), Qt.MouseButton.LeftButton,
                     pos=map_pixel(canvas, X0 + 60, Y0 + 40))
    qtbot.mouseMove(canvas.viewport(), pos=map_pixel(canvas, X0 + 70, Y0 + 80))
    # from the last vertex to the cursor, and back to the first: the polygon a close gives
    qtbot.waitUntil(lambda: len(canvas.rubber_band()) == 3)
    np.testing.assert_allclose(canvas.rubber_band(), [(X0 + 60, Y0 + 40), (X0 + 70, Y0 + 80),
                                                      (X0 + 20, Y0 + 20)], atol=0.5)
    canvas.stop_drawing()
    assert canvas.rubber_band() == []


def _covered(canvas, view) -> int:
    """How many of ``view``'s nodes lie under the legend, as drawn."""
    rect = canvas._legend.sceneBoundingRect()
    vb = canvas.getPlotItem().vb
    return sum(rect.contains(vb.mapViewToScene(QPointF(x, y)))
               for x, y in zip(view.x.tolist(), view.y.tolist()))


@pytest.mark.parametrize("quarter", [(0, 1), (1, 1), (0, 0)])
def test_the_legend_keeps_off_the_nodes(qtbot, canvas, quarter):
    """Nodes filling one corner of the map: the legend goes to a free one."""
    i, j = quarter                                       # (0, 1): the north-west quarter
    g = np.arange(2.0, 48.0, 2.0)
    x, y = np.meshgrid(X0 + 50 * i + g, Y0 + 50 * j + g)
    view = _error_view(x.ravel(), y.ravel(), np.zeros(x.size, int))
    canvas.show_nodes(view)
    qtbot.wait(20)
    assert canvas.legend_texts() and _covered(canvas, view) == 0
    vb_rect = canvas.getPlotItem().vb.sceneBoundingRect()
    assert vb_rect.contains(canvas._legend.sceneBoundingRect())


def test_a_legend_the_user_moved_stays_there(qtbot, canvas):
    g = np.arange(2.0, 48.0, 2.0)
    x, y = np.meshgrid(X0 + g, Y0 + 50 + g)               # north-west: legend goes elsewhere
    view = _error_view(x.ravel(), y.ravel(), np.zeros(x.size, int))
    canvas.show_nodes(view)
    qtbot.wait(20)
    legend = canvas._legend
    start = canvas.mapFromScene(legend.sceneBoundingRect().center())
    end = map_pixel(canvas, X0 + 50, Y0 + 50)
    qtbot.mousePress(canvas.viewport(), Qt.MouseButton.LeftButton, pos=start)
    for k in range(1, 6):
        qtbot.mouseMove(canvas.viewport(), pos=start + (end - start) * (k / 5))
        qtbot.wait(10)
    qtbot.mouseRelease(canvas.viewport(), Qt.MouseButton.LeftButton, pos=end)
    assert legend.placed_by_user
    where = legend.sceneBoundingRect().center()
    canvas.show_nodes(view)                              # a ulim step redraws the nodes
    canvas.zoom_to((X0, Y0, X0 + 120, Y0 + 120))
    qtbot.wait(300)
    assert legend.sceneBoundingRect().center() == where


def test_the_map_has_no_generic_tooltip(canvas):
    assert canvas.toolTip() == ""
    assert "drag a vertex" in canvas.whatsThis()
