"""Multi-part regions on the map, and a CRS set by the user for epochs that state none.

Data: the bare-ground pair of conftest (a 20 m square at ``BARE.origin``, EPSG:2180),
and the same points written without any CRS statement.
"""

import json

import numpy as np
import pytest
import shapely
from gui_conftest import dialogs, settings, window  # noqa: F401
from PySide6.QtCore import QPointF, Qt
from pyproj import CRS, Transformer

from conftest import BARE
from core.nodes import read_region
from core.synthetic import epoch_points, write_las

X0, Y0 = BARE.origin


def _square(x, y, size):
    return [[x, y], [x + size, y], [x + size, y + size], [x, y + size], [x, y]]


def _geojson(path, coordinates, kind="MultiPolygon", epsg=2180):
    data = {"type": kind, "coordinates": coordinates}
    if epsg:
        data["crs"] = {"type": "name", "properties": {"name": f"EPSG:{epsg}"}}
    path.write_text(json.dumps(data))
    return path


def _pixel(canvas, x, y):
    return canvas.mapFromScene(canvas.getPlotItem().vb.mapViewToScene(QPointF(x, y)))


def _drag(qtbot, canvas, start_xy, end_xy):
    start, end = _pixel(canvas, *start_xy), _pixel(canvas, *end_xy)
    qtbot.mousePress(canvas.viewport(), Qt.MouseButton.LeftButton, pos=start)
    for k in range(1, 6):
        qtbot.mouseMove(canvas.viewport(), pos=start + (end - start) * (k / 5))
        qtbot.wait(10)
    qtbot.mouseRelease(canvas.viewport(), Qt.MouseButton.LeftButton, pos=end)


def test_a_multipolygon_region_is_shown_edited_and_saved_whole(qtbot, window, bare_pair,
                                                                tmp_path):
    vm, canvas = window.vm, window.canvas
    window.open_epoch(1, bare_pair["epoch1"])
    window.open_epoch(2, bare_pair["epoch2"])
    window.resize(1200, 760)
    window.canvas.zoom_to((X0, Y0, X0 + 30, Y0 + 30))
    qtbot.wait(50)
    source = _geojson(tmp_path / "fields.geojson",
                      [[_square(X0, Y0, 8)], [_square(X0 + 12, Y0 + 12, 8)]])
    assert vm.load_region(source)
    vm.set_spacing(2.0)
    assert vm.region.geometry.geom_type == "MultiPolygon" and vm.region.area == 128
    assert len(canvas.region_parts()) == 2
    before = len(vm.nodes)
    # drag the north-east corner of the east field 6 m further out
    _drag(qtbot, canvas, (X0 + 20, Y0 + 20), (X0 + 26, Y0 + 26))
    qtbot.waitUntil(lambda: vm.region_source == "edited"
                    and vm.region.geometry.bounds[2] > X0 + 25.9)
    west, east = shapely.get_parts(vm.region.geometry)
    assert west.equals(shapely.Polygon(_square(X0, Y0, 8)))
    assert east.area > 64
    np.testing.assert_allclose(east.bounds, (X0 + 12, Y0 + 12, X0 + 26, Y0 + 26), atol=0.05)
    assert len(vm.nodes) > before
    # saving keeps both parts
    saved = tmp_path / "saved.geojson"
    assert vm.save_region(saved)
    back = read_region(saved, vm.working_crs)
    assert back.geometry.geom_type == "MultiPolygon"
    assert back.geometry.equals(vm.region.geometry)
    # removing the west field through its context menu leaves the east one
    canvas.ring_roi(0).getMenu().remAct.trigger()
    qtbot.waitUntil(lambda: vm.region.geometry.geom_type == "Polygon")
    assert vm.region.geometry.equals(east)
    assert len(canvas.region_parts()) == 1
    assert np.all(vm.nodes.x > X0 + 10)
    # and removing the last part removes the region
    canvas.ring_roi(0).getMenu().remAct.trigger()
    qtbot.waitUntil(lambda: vm.region is None)
    assert canvas.region_parts() == [] and vm.nodes is None


def test_holes_are_rings_of_their_part(qtbot, window, bare_pair):
    vm = window.vm
    window.open_epoch(1, bare_pair["epoch1"])
    outer = [(X0, Y0), (X0 + 20, Y0), (X0 + 20, Y0 + 20), (X0, Y0 + 20)]
    hole = [(X0 + 5, Y0 + 5), (X0 + 15, Y0 + 5), (X0 + 15, Y0 + 15), (X0 + 5, Y0 + 15)]
    assert vm.set_region_parts([[outer, hole]])
    assert vm.region.area == pytest.approx(300)
    assert [len(r) for r in window.canvas.region_parts()[0]] == [4, 4]
    window.canvas.ring_roi(0, 1).getMenu().remAct.trigger()
    qtbot.waitUntil(lambda: vm.region.area == pytest.approx(400))
    assert not vm.region.geometry.interiors


@pytest.fixture(scope="module")
def crs_less_pair(tmp_path_factory):
    """The bare pair's points in files that state no CRS."""
    folder = tmp_path_factory.mktemp("nocrs")
    x, y, z = epoch_points(BARE, 1)
    write_las(folder / "e1.las", x, y, z, None)
    write_las(folder / "e2.las", x, y, z - 0.30, None)
    return folder / "e1.las", folder / "e2.las"


def test_epochs_without_a_crs_get_one_from_the_user(qtbot, window, dialogs, crs_less_pair,
                                                    tmp_path):
    vm, panel = window.vm, window.data_panel
    window.open_epoch(1, crs_less_pair[0])
    window.open_epoch(2, crs_less_pair[1])
    assert vm.working_crs is None and "state no CRS" in panel.crs_label.text()
    region_file = _geojson(tmp_path / "r.geojson", [_square(X0, Y0, 20)], "Polygon")
    vm.load_region(region_file)
    np.testing.assert_allclose(vm.region.geometry.bounds, (X0, Y0, X0 + 20, Y0 + 20))

    # typed in the Data panel and applied with Enter
    panel.crs_edit.setText("EPSG:2180")
    qtbot.keyClick(panel.crs_edit, Qt.Key.Key_Return)
    assert vm.crs_override == "EPSG:2180" and vm.working_crs.to_epsg() == 2180
    assert all(vm.epoch(i).info.horizontal_crs.to_epsg() == 2180 for i in (1, 2))
    assert "(set here)" in panel.crs_label.text()
    np.testing.assert_allclose(vm.region.geometry.bounds, (X0, Y0, X0 + 20, Y0 + 20))

    # another CRS: the region file (which states EPSG:2180) is read again into it
    assert vm.set_crs_override("EPSG:2177")
    to_2177 = Transformer.from_crs(2180, 2177, always_xy=True)
    expected = shapely.transform(shapely.Polygon(_square(X0, Y0, 20)), lambda xy: np.column_stack(
        to_2177.transform(xy[:, 0], xy[:, 1])))
    assert vm.region.geometry.equals_exact(expected, 1e-6)
    assert vm.region.crs.equals(CRS.from_epsg(2177))

    # a drawn region keeps its coordinates: it was drawn over the data
    vm.set_region_vertices([(X0, Y0), (X0 + 20, Y0), (X0 + 20, Y0 + 20), (X0, Y0 + 20)])
    assert vm.set_crs_override("EPSG:2180")
    np.testing.assert_allclose(vm.region.geometry.bounds, (X0, Y0, X0 + 20, Y0 + 20))
    assert not dialogs.kinds("critical")


def test_a_bad_crs_is_refused_and_changes_nothing(window, dialogs, crs_less_pair):
    vm = window.vm
    window.open_epoch(1, crs_less_pair[0])
    assert not vm.set_crs_override("EPSG:999999")
    assert not vm.set_crs_override("EPSG:4326")          # degrees: no 5 cm cells
    titles = [t for t, _ in dialogs.kinds("critical")]
    texts = [x for _, x in dialogs.kinds("critical")]
    assert titles == ["The CRS cannot be used"] * 2
    assert "EPSG:999999" in texts[0] and "geographic" in texts[1]
    assert vm.crs_override is None and vm.working_crs is None
    assert window.data_panel.crs_edit.text() == ""


def test_the_crs_reaches_the_run_and_the_project(qtbot, window, crs_less_pair, tmp_path,
                                                 settings):
    from gui_conftest import make_window

    vm = window.vm
    vm.set_method("none")
    assert vm.set_crs_override("EPSG:2180")            # before any epoch is open
    window.open_epoch(1, crs_less_pair[0])
    window.open_epoch(2, crs_less_pair[1])
    vm.set_region_vertices([(X0, Y0), (X0 + 20, Y0), (X0 + 20, Y0 + 20), (X0, Y0 + 20)])
    with qtbot.waitSignal(vm.run_job.finished, timeout=60_000):
        assert vm.start_run()
    assert vm.result.crs.to_epsg() == 2180
    np.testing.assert_allclose(vm.display.dz[vm.display.determined], -0.30, atol=1e-9)
    project = tmp_path / "p.subsidence"
    with qtbot.waitSignal(vm.projectSaved, timeout=30_000):
        vm.save_project(project)
    other = make_window(qtbot, settings)
    try:
        assert other.open_project(project)
        assert other.vm.crs_override == "EPSG:2180" and other.vm.working_crs.to_epsg() == 2180
        qtbot.waitUntil(lambda: other.vm.display is not None, timeout=30_000)
        assert not other.vm.result_stale
        # changing the CRS makes the result out of date
        other.vm.set_crs_override("EPSG:2177")
        assert other.vm.result_stale
    finally:
        other.vm.shutdown()


def _plain(label) -> str:
    from PySide6.QtGui import QTextDocument

    doc = QTextDocument()
    doc.setHtml(label.text())
    return doc.toPlainText()


def test_a_region_beside_the_data_says_which_nodes_have_data(qtbot, window, bare_pair):
    """A region 1 km off the data: counted, drawn as rings, and one click brings it into view."""
    from gui_conftest import wait_previews

    vm, canvas, panel = window.vm, window.canvas, window.run_panel
    window.open_epoch(1, bare_pair["epoch1"])
    window.open_epoch(2, bare_pair["epoch2"])
    far = X0 + 1000.0
    vm.set_region_vertices([(far, Y0), (far + 20, Y0), (far + 20, Y0 + 20), (far, Y0 + 20)])
    n = len(vm.nodes)
    # at once, from the header extents
    assert (f"{n} nodes inside the region; 0 with data in epoch 1, 0 in epoch 2"
            in _plain(panel.nodes_label))
    wait_previews(qtbot, vm)
    assert (f"{n} nodes inside the region; 0 with data in epoch 1, 0 in epoch 2"
            in _plain(panel.nodes_label))
    assert "Rings: nodes without data" in _plain(panel.nodes_label)
    qtbot.waitUntil(lambda: canvas.nodes.view is not None and canvas.nodes.view.x.size == n)
    assert canvas.nodes.counts() == (n, [0])          # all hollow, no crosses

    panel.zoom_region.click()
    (x0, x1), (y0, y1) = canvas.getPlotItem().vb.viewRange()
    assert x0 <= far and far + 20 <= x1 and y0 <= Y0 and Y0 + 20 <= y1
    assert x1 - x0 < 100                               # the region fills the view

    # a region over the data's east edge: the nodes east of the points have none
    xmax = vm.epoch(1).info.bounds[3]
    vm.set_spacing(5.0)
    vm.set_region_vertices([(X0 + 10, Y0), (xmax + 15, Y0), (xmax + 15, Y0 + 10),
                            (X0 + 10, Y0 + 10)])
    inside = vm.nodes.x + 0.5 < xmax                   # square wholly over the points
    outside = vm.nodes.x - 0.5 > xmax + 1.0            # square clear of them
    assert inside.any() and outside.any()
    has = vm.nodes_with_data()
    for i in (1, 2):
        assert has[i][inside].all() and not has[i][outside].any()
    k = int(np.count_nonzero(has[1]))
    assert (f"{len(vm.nodes)} nodes inside the region; {k} with data in epoch 1, "
            f"{int(np.count_nonzero(has[2]))} in epoch 2" in _plain(panel.nodes_label))
    qtbot.waitUntil(lambda: canvas.nodes.view.x.size == len(vm.nodes))
    assert canvas.nodes.counts() == (len(vm.nodes) - k, [k])
