"""The map: terrain, region polygon, node dots, legend, colour bar and scale bar; and the
comparison's small multiples of error-class maps.

A pyqtgraph plot in the working CRS, north up with equal aspect. It knows
nothing of the engine: the view model hands it arrays (a terrain raster, the
region's parts and rings, a :class:`~app.gui.nodeview.NodeView`) and it
reports the user's gestures as signals (cursor position, a polygon drawn or
edited, a part removed, a node hovered or clicked).

Every ring of the region (the exterior and the holes of each part of a
multi-part region) is an editable :class:`RingROI`. Hovering picks the node
under the cursor at most every :data:`HOVER_INTERVAL_MS`, and not at all
while a mouse button is down, so panning and vertex drags never wait for it.

Nodes are one :class:`DotsItem`: every dot takes one of a few styles (a
palette of error classes, or a continuous map cut into :data:`COLOUR_STEPS`
steps, plus rings), each rendered once, and the dots are painted from
those sprites in a single ``drawPixmapFragments`` call, as pyqtgraph's own
scatter item paints. Restyling 10 000 dots for a ``ulim`` slider move is then
a few numpy operations (0.4 ms in ``bench/gui_slider.py``); ``ScatterPlotItem``
looks every dot's style up in Python whenever its data change (one item per
colour took 20 ms there).
"""

from __future__ import annotations

import html
import math

import numpy as np
import pyqtgraph as pg
import shiboken6
from pyqtgraph.graphicsItems.ScatterPlotItem import renderSymbol
from PySide6.QtCore import QPoint, QPointF, QRectF, Qt, QTimer, Signal
from PySide6.QtGui import (QColor, QImage, QKeyEvent, QMouseEvent, QPainter, QPainterPath,
                           QPixmap)

from app.gui.nodeview import CLASS_NAMES, UNDETERMINED_NAME, NodeView

#: Steps of the continuous colour maps (odd, so zero displacement has its own step).
COLOUR_STEPS = 17
DISPLACEMENT_MAP = "CET-D1A"      # diverging blue-white-red
UNCERTAINTY_MAP = "viridis"
ELEVATION_MAP = "CET-L8"
#: The paper's Figure 5 colours of the error classes: green, yellow, orange, red.
CLASS_COLOURS = ((0, 160, 0), (255, 215, 0), (255, 140, 0), (220, 0, 0))
DOT_SIZE = 9
#: Undetermined nodes (and planned ones without data): a white ring between two dark lines,
#: which shows on dark and light terrain alike and lets the terrain show through its middle.
RING_SYMBOL = QPainterPath()
RING_SYMBOL.addEllipse(QRectF(-0.5, -0.5, 1.0, 1.0))
RING_SYMBOL.addEllipse(QRectF(-0.28, -0.28, 0.56, 0.56))
RING_PEN, RING_FILL = (20, 20, 20), (255, 255, 255)
#: Stacking on the map: terrain, region (exterior, holes), nodes above the region's vertex
#: handles (a corner node stays visible), the region being drawn, the scale bar.
Z_TERRAIN, Z_REGION, Z_HOLES, Z_NODES, Z_DRAFT, Z_SCALE = -10, 15, 16, 17, 20, 30
#: Gap between the legend and the map's edge (px).
LEGEND_MARGIN = 10
#: The legend finds a free corner again this long after the view stopped moving (ms).
LEGEND_PLACE_MS = 150
#: Outline of filled dots, and the planned-grid crosses' outline and fill.
DOT_OUTLINE = (40, 40, 40, 160)
PLANNED_PEN, PLANNED_FILL, PLANNED_SIZE = (30, 30, 30), (100, 100, 150), 5
#: The comparison's small maps: dots, maps per row and least height of a row (px).
SMALL_DOT_SIZE, SMALL_MAP_COLUMNS, SMALL_MAP_HEIGHT = 5, 2, 170
SMALL_MAP_BORDER = (200, 200, 200)
#: How close (pixels) the cursor must be to a node to pick it.
PICK_PIXELS = 8
#: Live polygon edits are passed on at most this often (ms).
EDIT_INTERVAL_MS = 40
#: The node under the cursor is looked up at most this often (ms).
HOVER_INTERVAL_MS = 30
REGION_PEN = (200, 0, 120)


def configure_pyqtgraph() -> None:
    """Global pyqtgraph options of the application: a light map, antialiased."""
    pg.setConfigOptions(background="w", foreground="k", antialias=True)


def nice_length(target: float) -> float:
    """The largest 1, 2 or 5 × 10^k not above ``target`` (for the scale bar)."""
    if not target > 0:
        return 1.0
    decade = 10.0 ** math.floor(math.log10(target))
    return max(f * decade for f in (1.0, 2.0, 5.0) if f * decade <= target * (1 + 1e-9))


class AutoScaleBar(pg.ScaleBar):
    """A scale bar that keeps a round length of about a fifth of the view's width."""

    def __init__(self) -> None:
        super().__init__(size=10.0, width=6, brush="k", pen="k", suffix="m", offset=(-20, -30))
        self.text.setColor("k")

    def updateBar(self) -> None:  # noqa: N802 (pyqtgraph's name)
        view = self.parentItem()
        if view is None:
            return
        (x0, x1), _ = view.viewRange()
        self.size = nice_length((x1 - x0) / 5)
        self.text.setText(f"{self.size:g} m")
        super().updateBar()


def _brush(rgb, alpha: int = 255):
    return pg.mkBrush(QColor(int(rgb[0]), int(rgb[1]), int(rgb[2]), alpha))


def _canonical_ring(ring) -> np.ndarray:
    """A ring counter-clockwise from its lowest-x (then lowest-y) vertex."""
    a = np.asarray(ring, dtype=np.float64).reshape(-1, 2)
    if a.shape[0] < 3:
        return a
    twice_area = np.sum(a[:, 0] * np.roll(a[:, 1], -1) - np.roll(a[:, 0], -1) * a[:, 1])
    if twice_area < 0:
        a = a[::-1]
    key = np.round(a, 6)
    return np.roll(a, -int(np.lexsort((key[:, 1], key[:, 0]))[0]), axis=0)


def _canonical_parts(parts) -> list[list[np.ndarray]]:
    """Parts with canonical rings (holes sorted too), sorted by their first vertex."""
    out = []
    for rings in parts:
        rings = [_canonical_ring(r) for r in rings]
        holes = sorted(rings[1:], key=lambda r: tuple(np.round(r[0], 6)) if r.size else ())
        out.append([rings[0], *holes])
    return sorted(out, key=lambda p: tuple(np.round(p[0][0], 6)) if p[0].size else ())


class _Legend(pg.LegendItem):
    """The error-class legend; once the user has dragged it, it stays where it was put."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.placed_by_user = False

    def mouseDragEvent(self, ev) -> None:  # noqa: N802 (pyqtgraph's name)
        super().mouseDragEvent(ev)
        if ev.isAccepted():
            self.placed_by_user = True


class RingROI(pg.PolyLineROI):
    """One editable ring of the region: ``ring`` 0 is part ``part``'s exterior, others holes.

    Its context menu (right-click inside it) removes the part or the hole.
    """

    def __init__(self, vertices, part: int, ring: int) -> None:
        super().__init__(vertices, closed=True, movable=False, removable=True,
                         pen=pg.mkPen(*REGION_PEN, width=2,
                                      style=Qt.PenStyle.SolidLine if ring == 0
                                      else Qt.PenStyle.DashLine))
        self.part, self.ring = part, ring

    def getMenu(self):  # noqa: N802 (pyqtgraph's name)
        menu = super().getMenu()
        menu.remAct.setText("Remove this part of the region" if self.ring == 0
                            else "Remove this hole")
        return menu

    def vertices(self) -> list[tuple[float, float]]:
        """The ring's vertices in map coordinates."""
        return [(p.x(), p.y()) for p in
                (self.mapToParent(h["item"].pos()) for h in self.handles)]


class DotsItem(pg.GraphicsObject):
    """Dots of constant pixel size in a few styles, painted from one sprite per style.

    A style is ``(symbol, size, pen, brush)`` as pyqtgraph draws it; sprites are
    rendered with pyqtgraph's own symbol renderer, so dots look as a
    ``ScatterPlotItem``'s do. Styles are painted in the order given (later ones
    on top), the dots of one style in their order.
    """

    #: Floats of a ``QPainter.PixmapFragment``: x, y, source rect (4), scale (2),
    #: rotation, opacity.
    _FRAGMENT_FIELDS = 10

    def __init__(self) -> None:
        super().__init__()
        self._x = self._y = np.zeros(0)
        self._style = np.zeros(0, dtype=np.int16)
        self._counts = np.zeros(0, dtype=np.int64)
        self._styles: tuple = ()
        self._sprites: tuple | None = None       # (device pixel ratio, pixmap, rects)
        self._fragments = np.zeros((0, self._FRAGMENT_FIELDS))
        self._bounds: tuple[float, float, float, float] | None = None
        self._pad = 0.0

    def set_dots(self, x: np.ndarray, y: np.ndarray, style: np.ndarray, styles) -> None:
        """Draw dot ``i`` at ``(x[i], y[i])`` in ``styles[style[i]]``; negative: not drawn."""
        styles = tuple(styles)
        style = np.asarray(style)
        keep = style >= 0
        order = np.flatnonzero(keep)[np.argsort(style[keep], kind="stable")]
        self._x = np.asarray(x, dtype=np.float64)[order]
        self._y = np.asarray(y, dtype=np.float64)[order]
        self._style = style[order].astype(np.int16)
        self._counts = np.bincount(self._style, minlength=len(styles))
        if styles != self._styles:
            self._styles, self._sprites = styles, None
            self._pad = max((size + pen.widthF() for _, size, pen, _ in styles), default=0.0)
        bounds = ((float(self._x.min()), float(self._y.min()), float(self._x.max()),
                   float(self._y.max())) if self._x.size else None)
        if bounds != self._bounds:
            self.prepareGeometryChange()
            self._bounds = bounds
            self.informViewBoundsChanged()
        self.update()

    def counts(self) -> np.ndarray:
        """Dots drawn per style."""
        return self._counts.copy()

    def _sprites_for(self, dpr: float) -> tuple[QPixmap, np.ndarray]:
        """All styles side by side in one pixmap at ``dpr``, and each one's source rect."""
        if self._sprites is None or self._sprites[0] != dpr:
            images = [renderSymbol(*style, dpr=dpr) for style in self._styles]
            width = sum(i.width() for i in images)
            height = max(i.height() for i in images)
            sheet = QImage(width, height, QImage.Format.Format_ARGB32_Premultiplied)
            sheet.fill(Qt.GlobalColor.transparent)
            rects, left = [], 0
            p = QPainter(sheet)
            for image in images:
                image.setDevicePixelRatio(1.0)       # copy pixels one to one
                p.drawImage(left, 0, image)
                rects.append((left, 0, image.width(), image.height()))
                left += image.width()
            p.end()
            self._sprites = (dpr, QPixmap.fromImage(sheet), np.array(rects, dtype=np.float64))
        return self._sprites[1], self._sprites[2]

    def paint(self, painter: QPainter, option, widget=None) -> None:
        if not self._x.size:
            return
        view = self.viewRect()
        x, y, style = self._x, self._y, self._style
        if view is not None:
            # Dots off the view are not painted; the margin keeps half-visible ones.
            px, py = self.pixelVectors()
            mx = self._pad * (px.length() if px is not None else 0.0)
            my = self._pad * (py.length() if py is not None else 0.0)
            seen = ((x >= view.left() - mx) & (x <= view.right() + mx)
                    & (y >= view.top() - my) & (y <= view.bottom() + my))
            x, y, style = x[seen], y[seen], style[seen]
            if not x.size:
                return
        dpr = widget.devicePixelRatioF() if widget is not None else \
            painter.device().devicePixelRatioF()
        pixmap, rects = self._sprites_for(dpr)
        t = painter.transform()
        if self._fragments.shape[0] < x.size:
            self._fragments = np.zeros((x.size, self._FRAGMENT_FIELDS))
        f = self._fragments[:x.size]
        # Centres in device pixels (clipped: Qt misbehaves far outside its coordinate range).
        f[:, 0] = np.clip(t.m11() * x + t.m21() * y + t.dx(), -2.0 ** 30, 2.0 ** 30)
        f[:, 1] = np.clip(t.m12() * x + t.m22() * y + t.dy(), -2.0 ** 30, 2.0 ** 30)
        f[:, 2:6] = rects[style]
        f[:, 6:10] = (1.0 / dpr, 1.0 / dpr, 0.0, 1.0)
        painter.resetTransform()
        # PySide takes a pointer to the first of a C array of fragments and their count.
        first = shiboken6.wrapInstance(self._fragments.ctypes.data, QPainter.PixmapFragment)
        painter.drawPixmapFragments(first, x.size, pixmap)

    def boundingRect(self) -> QRectF:  # noqa: N802 (Qt's name)
        if self._bounds is None:
            return QRectF()
        xmin, ymin, xmax, ymax = self._bounds
        px, py = self.pixelVectors()
        mx = self._pad * (px.length() if px is not None else 0.0)
        my = self._pad * (py.length() if py is not None else 0.0)
        return QRectF(xmin - mx, ymin - my, xmax - xmin + 2 * mx, ymax - ymin + 2 * my)

    def dataBounds(self, ax: int, frac: float = 1.0, orthoRange=None):  # noqa: N802
        """The dots' extent along axis ``ax`` (for the view box's auto range)."""
        if self._bounds is None:
            return (None, None)
        return (self._bounds[ax], self._bounds[ax + 2])

    def pixelPadding(self) -> float:  # noqa: N802 (pyqtgraph's name)
        """Pixels the dots reach beyond their centres."""
        return self._pad / 2

    def viewTransformChanged(self) -> None:  # noqa: N802 (pyqtgraph's name)
        self.prepareGeometryChange()        # the pixel margin of the bounds changed
        super().viewTransformChanged()      # and the cached view rectangle is stale


class NodeLayer:
    """The node dots: coloured, rings (undetermined, or planned without data), or the
    planned grid's crosses.

    Pens and brushes are made once per colour and reused, so a recolouring
    that keeps the palette (every ``ulim`` step) never renders sprites again.
    """

    def __init__(self, plot: pg.PlotItem, size: int = DOT_SIZE) -> None:
        self._size = size
        self._dots = DotsItem()
        self._dots.setZValue(Z_NODES)
        plot.addItem(self._dots)
        self._outline = pg.mkPen(*DOT_OUTLINE)
        self._hollow = (RING_SYMBOL, size, pg.mkPen(*RING_PEN, width=1), pg.mkBrush(*RING_FILL))
        self._planned = ("+", PLANNED_SIZE, pg.mkPen(*PLANNED_PEN), pg.mkBrush(*PLANNED_FILL))
        self._filled: dict[tuple[int, int, int], tuple] = {}
        self.view: NodeView | None = None

    def _style(self, rgb) -> tuple:
        rgb = tuple(int(c) for c in rgb)
        if rgb not in self._filled:
            self._filled[rgb] = ("o", self._size, self._outline, _brush(rgb))
        return self._filled[rgb]

    def show(self, view: NodeView | None, colours: list[tuple[int, int, int]] | None = None,
             index: np.ndarray | None = None) -> None:
        """Draw ``view``; filled dots take ``colours[index]``, the others are hollow."""
        self.view = view
        if view is None:
            self._dots.set_dots(np.zeros(0), np.zeros(0), np.zeros(0, dtype=np.int16), ())
        elif view.mode == "planned":
            self._dots.set_dots(view.x, view.y, view.determined.astype(np.int16),
                                (self._hollow, self._planned))
        else:
            style = np.where(view.determined, np.asarray(index) + 1, 0)
            self._dots.set_dots(view.x, view.y, style,
                                (self._hollow, *(self._style(c) for c in colours)))

    def counts(self) -> tuple[int, list[int]]:
        """Dots drawn: hollow ones, and filled ones per colour (or planned crosses)."""
        c = self._dots.counts()
        return (int(c[0]) if c.size else 0), [int(v) for v in c[1:]]


class MapCanvas(pg.PlotWidget):
    """The map widget.

    Signals
    -------
    cursorMoved(float, float)
        Cursor position in the working CRS.
    polygonDrawn(object)
        A new polygon was drawn: list of ``(x, y)`` vertices.
    polygonEdited(object)
        The region's vertices changed (dragged, added, removed): its parts as
        ``[[exterior, hole, ...], ...]`` lists of ``(x, y)``.
    regionRemoved()
        The user removed the region's last part.
    nodeHovered(int), nodeClicked(int)
        Index of the node under the cursor (``-1`` for none).
    drawingChanged(bool)
        Drawing mode started or ended.
    """

    cursorMoved = Signal(float, float)
    polygonDrawn = Signal(object)
    polygonEdited = Signal(object)
    regionRemoved = Signal()
    nodeHovered = Signal(int)
    nodeClicked = Signal(int)
    drawingChanged = Signal(bool)

    def __init__(self, parent=None) -> None:
        super().__init__(parent)
        plot = self.getPlotItem()
        plot.setAspectLocked(True)        # equal aspect; pyqtgraph's y axis points up: north up
        plot.showGrid(x=True, y=True, alpha=0.15)
        for name, label in (("bottom", "Easting [m]"), ("left", "Northing [m]")):
            axis = plot.getAxis(name)
            axis.enableAutoSIPrefix(False)
            axis.setLabel(label)
        plot.hideButtons()
        self.setFocusPolicy(Qt.FocusPolicy.StrongFocus)
        self.setAcceptDrops(False)        # drops go to the main window
        # Help on request (Shift+F1), not as a tooltip: hovering a node shows that node.
        self.setWhatsThis("Scroll to zoom, drag to pan. Draw a region with the Draw tool; "
                          "drag a vertex to move it, click an edge to add one, right-click a "
                          "vertex to remove it, right-click inside a part to remove the part.")

        self._terrain = pg.ImageItem(axisOrder="row-major")
        self._terrain.setZValue(Z_TERRAIN)
        plot.addItem(self._terrain)
        self._rois: list[RingROI] = []
        self._draft = pg.PlotDataItem(pen=pg.mkPen(*REGION_PEN, width=2,
                                                   style=Qt.PenStyle.DashLine),
                                      symbol="o", symbolSize=6, symbolBrush=REGION_PEN)
        self._draft.setZValue(Z_DRAFT)
        plot.addItem(self._draft)
        # The segment from the last vertex to the cursor while a region is drawn.
        self._rubber = pg.PlotDataItem(pen=pg.mkPen(*REGION_PEN, width=1,
                                                    style=Qt.PenStyle.DashLine))
        self._rubber.setZValue(Z_DRAFT)
        plot.addItem(self._rubber)
        self._drawing = False
        self._draft_points: list[tuple[float, float]] = []

        self.nodes = NodeLayer(plot)
        self._legend = _Legend(offset=(LEGEND_MARGIN, LEGEND_MARGIN), labelTextSize="9pt",
                               brush=pg.mkBrush(255, 255, 255, 220), pen="k")
        self._legend.setParentItem(plot.vb)
        self._legend.hide()
        self._legend_samples = [pg.ScatterPlotItem(size=DOT_SIZE, brush=_brush(c),
                                                   pen=pg.mkPen(40, 40, 40))
                                for c in CLASS_COLOURS]
        self._legend_samples.append(pg.ScatterPlotItem(
            symbol=RING_SYMBOL, size=DOT_SIZE, brush=pg.mkBrush(*RING_FILL),
            pen=pg.mkPen(*RING_PEN, width=1)))
        self._legend_timer = QTimer(self, singleShot=True, interval=LEGEND_PLACE_MS)
        self._legend_timer.timeout.connect(self._place_legend)
        plot.vb.sigRangeChanged.connect(lambda *_: self._legend_timer.start())
        self._colour_bar = pg.ColorBarItem(values=(-1, 1), colorMap=DISPLACEMENT_MAP,
                                           interactive=False, width=14, colorMapMenu=False)
        plot.layout.addItem(self._colour_bar, 2, 5)
        self._colour_bar.hide()
        self._colour_bar_map = DISPLACEMENT_MAP
        self._scale_bar = AutoScaleBar()
        self._scale_bar.setParentItem(plot.vb)
        self._scale_bar.setZValue(Z_SCALE)

        self._edit_timer = QTimer(self, singleShot=True, interval=EDIT_INTERVAL_MS)
        self._edit_timer.timeout.connect(self._emit_edit)
        self._hover_timer = QTimer(self, singleShot=True, interval=HOVER_INTERVAL_MS)
        self._hover_timer.timeout.connect(self._pick_hovered)
        self._hover_pos: tuple[float, float] | None = None
        self._hovered: int | None = None
        self._buttons_down = False
        self.scene().sigMouseMoved.connect(self._on_mouse_moved)
        self.scene().sigMouseClicked.connect(self._on_mouse_clicked)

    # ------------------------------------------------------------------ view

    def zoom_to(self, bounds: tuple[float, float, float, float]) -> None:
        """Show ``(xmin, ymin, xmax, ymax)`` with a small margin."""
        xmin, ymin, xmax, ymax = bounds
        self.getPlotItem().vb.setRange(xRange=(xmin, xmax), yRange=(ymin, ymax), padding=0.04)

    def render_image(self) -> QImage:
        """The map as it is shown, axes, legend and bars included."""
        return self.grab().toImage()

    # ------------------------------------------------------------------ terrain

    def show_terrain(self, values: np.ndarray | None, bounds=None, kind: str = "hillshade") -> None:
        """Draw a north-up raster (row 0 north) covering ``bounds``; ``None`` clears it."""
        if values is None:
            self._terrain.clear()
            return
        image = np.ascontiguousarray(values[::-1], dtype=np.float32)   # row 0 at the bottom
        finite = image[np.isfinite(image)]
        if kind == "hillshade":
            levels, lut = (0.0, 1.0), pg.colormap.get("CET-L1").getLookupTable(nPts=256)
        else:
            lo, hi = (np.percentile(finite, [1, 99]) if finite.size else (0.0, 1.0))
            levels = (float(lo), float(hi) if hi > lo else float(lo) + 1.0)
            lut = pg.colormap.get(ELEVATION_MAP).getLookupTable(nPts=256)
        self._terrain.setImage(image, levels=levels, lut=lut, autoLevels=False)
        xmin, ymin, xmax, ymax = bounds
        self._terrain.setRect(QRectF(xmin, ymin, xmax - xmin, ymax - ymin))

    # ------------------------------------------------------------------ nodes

    def show_nodes(self, view: NodeView | None) -> None:
        """Draw the nodes and the matching legend or colour bar."""
        self._hovered = None            # the node under a resting cursor is reported afresh
        if self._hover_pos is not None and not self._hover_timer.isActive():
            self._hover_timer.start()
        if view is None or view.mode == "planned":
            self.nodes.show(view)
            self._legend.hide()
            self._colour_bar.hide()
            return
        if view.mode == "error":
            colours = [tuple(c) for c in CLASS_COLOURS]
            self.nodes.show(view, colours, np.maximum(view.classes, 0))
            self._show_legend(view)
            self._colour_bar.hide()
            return
        name = UNCERTAINTY_MAP if view.mode == "uncertainty" else DISPLACEMENT_MAP
        cmap = pg.colormap.get(name)
        steps = cmap.getLookupTable(0.5 / COLOUR_STEPS, 1 - 0.5 / COLOUR_STEPS,
                                    nPts=COLOUR_STEPS, alpha=False)
        lo, hi = view.levels
        with np.errstate(invalid="ignore"):
            t = (view.values - lo) / (hi - lo)
        index = np.clip(np.floor(np.nan_to_num(t) * COLOUR_STEPS), 0, COLOUR_STEPS - 1)
        self.nodes.show(view, [tuple(c) for c in steps], index.astype(np.int64))
        self._legend.hide()
        if name != self._colour_bar_map:
            self._colour_bar.setColorMap(cmap)
            self._colour_bar_map = name
        self._colour_bar.setLevels((lo * 100, hi * 100))
        self._colour_bar.axis.setLabel(view.title)
        self._colour_bar.show()

    def _place_legend(self) -> None:
        """Put the legend in the corner of the map where it hides the fewest nodes.

        Tried in the order top left, top right, bottom left (the scale bar has the
        bottom right); a legend the user moved stays put.
        """
        legend, view, plot = self._legend, self.nodes.view, self.getPlotItem()
        if legend.placed_by_user or not legend.isVisible() or view is None or plot is None:
            return          # (no plot: the widget was closed while the timer ran)
        vb = plot.vb
        box = vb.boundingRect()
        size = legend.boundingRect().size()
        # Node positions in the view box's pixels (the view maps axis-parallel).
        origin, unit = vb.mapFromView(QPointF(0.0, 0.0)), vb.mapFromView(QPointF(1.0, 1.0))
        px = origin.x() + (unit.x() - origin.x()) * view.x
        py = origin.y() + (unit.y() - origin.y()) * view.y
        m = LEGEND_MARGIN
        corners = (((0, 0), (0, 0), (m, m), box.left() + m, box.top() + m),
                   ((1, 0), (1, 0), (-m, m), box.right() - m - size.width(), box.top() + m),
                   ((0, 1), (0, 1), (m, -m), box.left() + m,
                    box.bottom() - m - size.height()))
        hidden = [int(np.count_nonzero((px >= left) & (px <= left + size.width())
                                       & (py >= top) & (py <= top + size.height())))
                  for *_, left, top in corners]
        item, parent, offset, *_ = corners[int(np.argmin(hidden))]
        legend.anchor(item, parent, offset)

    def _show_legend(self, view: NodeView) -> None:
        labels = [f"{name}: {n}" for name, n in zip(CLASS_NAMES, view.class_counts)]
        labels.append(f"{UNDETERMINED_NAME}: {view.n_undetermined}")
        if len(self._legend.items) != len(labels):
            self._legend.clear()
            for sample, label in zip(self._legend_samples, labels):
                self._legend.addItem(sample, label)
        else:
            for (_, label_item), text in zip(self._legend.items, labels):
                label_item.setText(text)
        self._legend.show()
        self._place_legend()

    def legend_texts(self) -> list[str]:
        """The legend's entries as shown (empty when hidden)."""
        if not self._legend.isVisible():
            return []
        return [label.text for _, label in self._legend.items]

    # ------------------------------------------------------------------ region

    def set_region(self, parts: list[list[list[tuple[float, float]]]]) -> None:
        """Show the region's ``parts`` (``[[exterior, hole, ...], ...]``) as editable rings."""
        if parts and self._same_parts(self.region_parts(), parts):
            return      # the change came from these handles; rebuilding them would end a drag
        plot = self.getPlotItem()
        for roi in self._rois:
            plot.removeItem(roi)
        self._rois = []
        for k, rings in enumerate(parts):
            for j, ring in enumerate(rings):
                roi = RingROI(ring, k, j)
                roi.setZValue(Z_HOLES if j else Z_REGION)   # holes above, for their menu
                roi.sigRegionChanged.connect(lambda: self._edit_timer.start())
                roi.sigRegionChangeFinished.connect(self._emit_edit)
                roi.sigRemoveRequested.connect(self._remove_requested)
                plot.addItem(roi)
                self._rois.append(roi)

    @staticmethod
    def _same(a, b) -> bool:
        return len(a) == len(b) and np.allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-6)

    @classmethod
    def _same_parts(cls, a, b) -> bool:
        """Whether two regions are the same shape, whatever their rings' start and direction.

        The engine's repair (a union) may reorder a multi-part region's parts
        and vertices; handles that already show the shape must not be rebuilt
        for that, or a drag would end at the first live update.
        """
        a, b = _canonical_parts(a), _canonical_parts(b)
        return len(a) == len(b) and all(
            len(ra) == len(rb) and all(cls._same(x, y) for x, y in zip(ra, rb))
            for ra, rb in zip(a, b))

    def region_parts(self) -> list[list[list[tuple[float, float]]]]:
        """The shown region as ``[[exterior, hole, ...], ...]`` in map coordinates."""
        parts: list[list[list[tuple[float, float]]]] = []
        for roi in self._rois:
            if roi.ring == 0:
                parts.append([])
            parts[-1].append(roi.vertices())
        return parts

    def ring_roi(self, part: int, ring: int = 0) -> RingROI:
        """The handles of one ring (for tests and the screenshot script)."""
        return next(r for r in self._rois if (r.part, r.ring) == (part, ring))

    def _emit_edit(self) -> None:
        self._edit_timer.stop()
        parts = self.region_parts()
        if parts and all(len(ring) >= 3 for rings in parts for ring in rings):
            self.polygonEdited.emit(parts)

    def _remove_requested(self, roi: RingROI) -> None:
        """Drop the part (or hole) of ``roi`` and report what is left."""
        parts = self.region_parts()
        if roi.ring:
            del parts[roi.part][roi.ring]
        else:
            del parts[roi.part]
        if parts:
            self.polygonEdited.emit(parts)
        else:
            self.regionRemoved.emit()

    # ------------------------------------------------------------------ drawing

    @property
    def drawing(self) -> bool:
        """Whether clicks add polygon vertices."""
        return self._drawing

    def start_drawing(self) -> None:
        """Clicks add vertices from now on; a double-click closes the polygon, Esc cancels."""
        self._drawing = True
        self._draft_points = []
        self._draft.clear()
        self.setCursor(Qt.CursorShape.CrossCursor)
        self.setFocus()
        self.drawingChanged.emit(True)

    def stop_drawing(self) -> None:
        """Leave drawing mode without changing the region."""
        self._drawing = False
        self._draft_points = []
        self._draft.clear()
        self._rubber.clear()
        self.unsetCursor()
        self.drawingChanged.emit(False)

    def add_draft_vertex(self, x: float, y: float) -> None:
        """Add a vertex to the polygon being drawn."""
        if self._draft_points and self._same([self._draft_points[-1]], [(x, y)]):
            return
        self._draft_points.append((x, y))
        xs, ys = zip(*self._draft_points)
        self._draft.setData(list(xs), list(ys))
        self.move_rubber_band(x, y)

    def move_rubber_band(self, x: float, y: float) -> None:
        """Stretch the segment from the last vertex drawn to ``(x, y)`` (the cursor).

        From the second vertex on it runs back to the first too, showing the
        polygon a double-click would close.
        """
        if not (self._drawing and self._draft_points):
            self._rubber.clear()
            return
        ends = [self._draft_points[-1], (x, y)]
        if len(self._draft_points) > 1:
            ends.append(self._draft_points[0])
        xs, ys = zip(*ends)
        self._rubber.setData(list(xs), list(ys))

    def rubber_band(self) -> list[tuple[float, float]]:
        """The rubber band's vertices as drawn (empty when there is none)."""
        xs, ys = self._rubber.getData()
        return [] if xs is None else list(zip(xs.tolist(), ys.tolist()))

    def finish_drawing(self) -> None:
        """Close the polygon being drawn and report it (needs three vertices)."""
        points = list(self._draft_points)
        self.stop_drawing()
        if len(points) >= 3:
            self.polygonDrawn.emit(points)

    def keyPressEvent(self, event: QKeyEvent) -> None:  # noqa: N802 (Qt's name)
        if self._drawing and event.key() == Qt.Key.Key_Escape:
            self.stop_drawing()
        elif self._drawing and event.key() in (Qt.Key.Key_Return, Qt.Key.Key_Enter):
            self.finish_drawing()
        elif self._drawing and event.key() == Qt.Key.Key_Backspace and self._draft_points:
            self._draft_points.pop()
            if self._draft_points:
                xs, ys = zip(*self._draft_points)
                self._draft.setData(list(xs), list(ys))
            else:
                self._draft.clear()
            self._rubber.clear()          # until the cursor moves again
        else:
            super().keyPressEvent(event)

    # ------------------------------------------------------------------ mouse

    def _view_pos(self, scene_pos) -> QPointF:
        return self.getPlotItem().vb.mapSceneToView(scene_pos)

    def mousePressEvent(self, event: QMouseEvent) -> None:  # noqa: N802 (Qt's name)
        self._buttons_down = True
        super().mousePressEvent(event)

    def mouseReleaseEvent(self, event: QMouseEvent) -> None:  # noqa: N802 (Qt's name)
        self._buttons_down = event.buttons() != Qt.MouseButton.NoButton
        super().mouseReleaseEvent(event)

    def _on_mouse_moved(self, scene_pos) -> None:
        if not self.getPlotItem().vb.sceneBoundingRect().contains(scene_pos):
            return
        p = self._view_pos(scene_pos)
        self.cursorMoved.emit(p.x(), p.y())
        if self._drawing:
            self.move_rubber_band(p.x(), p.y())
        if self._buttons_down:
            return          # panning or dragging a vertex: no node picking
        self._hover_pos = (p.x(), p.y())
        if not self._hover_timer.isActive():
            self._hover_timer.start()

    def _pick_hovered(self) -> None:
        if self._hover_pos is None or self._buttons_down:
            return
        i = self.node_at(*self._hover_pos)
        if i != self._hovered:
            self._hovered = i
            self.nodeHovered.emit(i)

    def leaveEvent(self, event) -> None:  # noqa: N802 (Qt's name)
        self._hover_timer.stop()
        self._hover_pos = None
        if self._hovered not in (None, -1):
            self._hovered = -1
            self.nodeHovered.emit(-1)
        super().leaveEvent(event)

    def _on_mouse_clicked(self, event) -> None:
        if event.button() != Qt.MouseButton.LeftButton:
            return
        p = self._view_pos(event.scenePos())
        if self._drawing:
            if event.double():
                self.finish_drawing()
            else:
                self.add_draft_vertex(p.x(), p.y())
            event.accept()
        else:
            self.nodeClicked.emit(self.node_at(p.x(), p.y()))

    def node_at(self, x: float, y: float) -> int:
        """Index of the node within :data:`PICK_PIXELS` of ``(x, y)``, or ``-1``."""
        view = self.nodes.view
        if view is None or view.x.size == 0:
            return -1
        px, py = self.getPlotItem().vb.viewPixelSize()
        d2 = ((view.x - x) / px) ** 2 + ((view.y - y) / py) ** 2
        i = int(np.argmin(d2))
        return i if d2[i] <= PICK_PIXELS ** 2 else -1


class SmallMaps(pg.GraphicsLayoutWidget):
    """Error-class maps of several variants side by side, as the paper's Figures 5 and 7.

    One small plot per variant, :data:`SMALL_MAP_COLUMNS` to a row, all on the
    same extent, with the nodes in the class colours (rings:
    undetermined) and the variant as title (method, then parameters). The maps
    do not pan or zoom; a click on one reports its label.

    Signals
    -------
    mapClicked(str)
        The label of the map clicked.
    """

    mapClicked = Signal(str)

    def __init__(self, parent=None) -> None:
        super().__init__(parent)
        self.setBackground("w")
        self.ci.layout.setSpacing(2)
        self.setToolTip("Click a map to show that variant on the main map")
        self._maps: list[tuple[str, pg.PlotItem, NodeLayer, _MapTitle]] = []
        self.scene().sigMouseClicked.connect(self._clicked)

    def show_maps(self, maps: list[tuple[str, NodeView]]) -> None:
        """Draw one map per ``(label, view)`` (error-class views), replacing the ones shown."""
        self.clear()
        self._maps = []
        colours = [tuple(c) for c in CLASS_COLOURS]
        x = np.concatenate([v.x for _, v in maps]) if maps else np.zeros(0)
        y = np.concatenate([v.y for _, v in maps]) if maps else np.zeros(0)
        for k, (label, view) in enumerate(maps):
            row, column = divmod(k, SMALL_MAP_COLUMNS)
            title = _MapTitle(label)
            self.addItem(title, row=2 * row, col=column)
            plot = self.addPlot(row=2 * row + 1, col=column)
            plot.vb.setBorder(pg.mkPen(*SMALL_MAP_BORDER))
            plot.setToolTip(f"{label}: click to show it on the main map")
            for axis in ("left", "bottom"):
                plot.hideAxis(axis)
            plot.setAspectLocked(True)
            plot.setMouseEnabled(False, False)
            plot.setMenuEnabled(False)
            plot.hideButtons()
            layer = NodeLayer(plot, size=SMALL_DOT_SIZE)
            layer.show(view, colours, np.maximum(view.classes, 0))
            plot.vb.setRange(xRange=(x.min(), x.max()), yRange=(y.min(), y.max()), padding=0.1)
            self._maps.append((label, plot, layer, title))
        for column in range(SMALL_MAP_COLUMNS):
            self.ci.layout.setColumnStretchFactor(column, 1)
        rows = -(-len(maps) // SMALL_MAP_COLUMNS)
        self.setMinimumHeight(rows * SMALL_MAP_HEIGHT)

    def labels(self) -> list[str]:
        """The variants shown, in order."""
        return [m[0] for m in self._maps]

    def layer(self, label: str) -> NodeLayer:
        """The dots of one map (for tests)."""
        return next(m[2] for m in self._maps if m[0] == label)

    def map_centre(self, label: str) -> QPoint:
        """The centre of one map's plot area, in the widget's pixels."""
        plot = next(m[1] for m in self._maps if m[0] == label)
        return self.mapFromScene(plot.vb.sceneBoundingRect().center())

    def _clicked(self, event) -> None:
        if event.button() != Qt.MouseButton.LeftButton:
            return
        for label, plot, _, title in self._maps:
            if any(item.sceneBoundingRect().contains(event.scenePos()) for item in (plot, title)):
                event.accept()
                self.mapClicked.emit(label)
                return


class _MapTitle(pg.LabelItem):
    """A small map's title in two short lines, which never widens its column.

    ``SMRF, st = 0.01 + IQR`` becomes ``SMRF`` over ``st = 0.01 + IQR``; every
    title has two lines, so the maps of a row line up. A title wider than its
    column is clipped (the map's tooltip has it whole).
    """

    def __init__(self, label: str) -> None:
        method, sep, rest = label.partition(", ")
        if not sep:
            method, sep, rest = label.partition(" + ")
            rest = f"+ {rest}" if sep else ""
        super().__init__(f"{html.escape(method)}<br>{html.escape(rest) or '&nbsp;'}",
                         size="8pt")
        self.setFlag(self.GraphicsItemFlag.ItemClipsChildrenToShape)
        self.setToolTip(f"{label}: click to show it on the main map")

    def updateMin(self) -> None:  # noqa: N802 (pyqtgraph's name)
        super().updateMin()
        # The text's width must not set the column's: the columns share the width evenly.
        self.setMinimumWidth(0)
        self.setPreferredWidth(0)
