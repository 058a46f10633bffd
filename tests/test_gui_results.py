"""Results in the window: references (zero, CSV, raster), TOPSIS of several variants,
the IQR post-filter, and what hovering a node tells.

Runs use the bare pair of conftest (epoch 2 = epoch 1 lowered by exactly 0.30 m) with
the constant ``zero_model`` (no correction, u = 0.1 m: every node determined with
dz = -0.30 m above ulim = 10 cm, none below). The post-filter tests use a synthetic
10 x 10 node result with one planted +1 m spike.
"""

import csv
import json

import numpy as np
import pytest
from gui_conftest import dialogs, ran, settings, window  # noqa: F401
from pyproj import CRS
from PySide6.QtCore import QPointF
from shapely.geometry import box

from conftest import BARE
from core.config import PipelineConfig
from core.displacement import baseline_displacement, rethreshold
from core.evaluation import Variant, evaluate, load_reference, rank_variants
from core.nodes import NodeGrid, Region
from core.pipeline import RunResult

X0, Y0 = BARE.origin


def _choose_reference_file(window, dialogs, path):
    dialogs.files.append(str(path))
    combo = window.run_panel.reference
    combo.setCurrentIndex(2)
    combo.activated.emit(2)


def _expected_metrics(vm, spec):
    d = vm.display
    return evaluate(d, load_reference(spec, d.nodes, vm.result.crs)).metrics


def test_a_reference_csv_chosen_in_the_dialog(ran, dialogs, tmp_path):
    vm = ran.vm
    ids = vm.display.nodes.ids
    path = tmp_path / "levelling.csv"
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["node_id", "dz_m"])
        for k, node in enumerate(ids):
            w.writerow([node, -0.10 if k == 7 else -0.30])       # one node 20 cm off
    _choose_reference_file(ran, dialogs, path)
    assert vm.reference_spec == str(path)
    m = _expected_metrics(vm, str(path))
    assert m.rmse_m == pytest.approx(np.sqrt(0.2 ** 2 / 25))
    shown = ran.stats_panel.shown()
    assert shown["RMSE"] == f"{m.rmse_m * 100:.1f} cm" == "4.0 cm"
    assert ran.run_panel.reference.itemText(2) == f"File: {path}"
    assert vm.node_view().class_counts == (24, 1, 0, 0)
    assert not dialogs.kinds("critical")


def test_a_reference_raster(ran, dialogs, tmp_path):
    import rasterio
    from rasterio.transform import Affine

    vm = ran.vm
    path = tmp_path / "dem_of_difference.tif"
    data = np.full((30, 30), -0.25, dtype=np.float32)
    with rasterio.open(path, "w", driver="GTiff", width=30, height=30, count=1,
                       dtype="float32", crs="EPSG:2180",
                       transform=Affine(1.0, 0.0, X0 - 5, 0.0, -1.0, Y0 + 25)) as dst:
        dst.write(data, 1)
    _choose_reference_file(ran, dialogs, path)
    m = _expected_metrics(vm, str(path))
    assert m.rmse_m == pytest.approx(0.05, abs=1e-6)
    assert ran.stats_panel.shown()["RMSE"] == "5.0 cm"
    assert ran.stats_panel.shown()["Determined"] == "100.0 %"


def test_a_bad_reference_file_is_refused_and_the_old_one_kept(ran, dialogs, tmp_path):
    vm = ran.vm
    ran.run_panel.reference.setCurrentIndex(1)
    ran.run_panel.reference.activated.emit(1)
    assert vm.reference_spec == "zero"
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b\n1,2\n")
    _choose_reference_file(ran, dialogs, bad)
    (title, text), = dialogs.kinds("critical")
    assert title == "The reference cannot be used" and "dz_m" in text
    assert vm.reference_spec == "zero" and vm.evaluation is not None
    assert ran.run_panel.reference.currentIndex() == 1


def test_several_variants_are_ranked_with_topsis(qtbot, ran):
    vm, panel = ran.vm, ran.stats_panel
    ran.run_panel.reference.setCurrentIndex(1)
    ran.run_panel.reference.activated.emit(1)
    for cm in (5, 15):                     # 5 cm: nothing determined; 15 cm: everything
        ran.run_panel.ulim_spin.setValue(cm)
        qtbot.waitUntil(lambda cm=cm: vm.ulim == pytest.approx(cm / 100))
        vm.add_variant()
    base = vm.result.displacement
    expected = rank_variants([
        Variant(f"U-Net, ulim = {u * 100:g} cm",
                evaluate(rethreshold(base, u), load_reference("zero", base.nodes, None)).metrics)
        for u in (0.20, 0.05, 0.15)])
    rows = [[panel.table.item(r, c).text() for c in range(5)]
            for r in range(panel.table.rowCount())]
    assert [r[0] for r in rows] == [v.label for v in expected]
    assert rows[-1][0] == "U-Net, ulim = 5 cm" and rows[-1][4] == ""     # not rankable
    assert [r[4] for r in rows[:2]] == [f"{v.tindex:.3f}" for v in expected[:2]]
    assert "3 variants ranked" in panel.compare_note.text()


def _spiked_result():
    """10 x 10 nodes 2 m apart, dz = 0 except one node at +1 m; all determined."""
    crs = CRS.from_epsg(2180)
    k = np.arange(100)
    nodes = NodeGrid(283_000 + k % 10, 122_000 + k // 10, 2.0, (0.0, 0.0), crs)
    z1 = np.full(100, 10.0)
    z2 = z1.copy()
    z2[37] += 1.0
    d = baseline_displacement(nodes, np.full(100, 400), np.full(100, 400), (k, z1), (k, z2),
                              PipelineConfig())
    region = Region(box(nodes.x.min() - 1, nodes.y.min() - 1, nodes.x.max() + 1,
                        nodes.y.max() + 1), crs, "test")
    return RunResult(d, crs, region, {"parameters": PipelineConfig().to_dict()})


def test_the_iqr_post_filter_removes_a_spike_without_a_new_run(qtbot, window, tmp_path):
    vm, panel = window.vm, window.run_panel
    vm.set_result(_spiked_result(), vm.inputs())
    assert vm.display.determined.all()
    with qtbot.waitSignal(vm.postfilter_job.finished, timeout=10_000):
        panel.postfilter.setChecked(True)
    assert vm.display_postfiltered and vm.run_job.generation == 0
    assert vm.display.status[37] == "postfiltered" and np.isnan(vm.display.dz[37])
    assert np.count_nonzero(~vm.display.determined) == 1
    assert window.stats_panel.shown()["Max dz"] == "0.0 cm"
    # the export records the filter and its parameters
    vm.export_results(tmp_path / "out")
    record = json.loads((tmp_path / "out" / "run.json").read_text())
    assert record["postfilter"]["name"] == "iqr" and record["postfilter"]["window"] == 150
    # windows of 3 x 3 nodes (fewer than the 20 a window needs) judge nothing: the spike stays.
    # The second change comes while the first is being filtered: it runs after it.
    panel.pf_step.setValue(2.0)
    panel.pf_window.setValue(6.0)
    qtbot.waitUntil(lambda: not vm.postfilter_busy, timeout=10_000)
    assert vm.postfilter_params.window == 6.0 and vm.display_postfiltered
    assert vm.display.determined.all()
    panel.postfilter.setChecked(False)
    assert not vm.display_postfiltered and vm.display.dz[37] == pytest.approx(1.0)
    assert not panel.pf_window.isEnabled()


def test_a_step_larger_than_the_window_is_refused(window, dialogs):
    vm, panel = window.vm, window.run_panel
    panel.postfilter.setChecked(True)
    panel.pf_step.setValue(200.0)
    (title, text), = dialogs.kinds("critical")
    assert title == "The post-filter cannot be used" and "step" in text
    assert vm.postfilter_params.step == 10.0 and panel.pf_step.value() == 10.0


def test_hovering_a_node_shows_its_figures(qtbot, window):
    vm, canvas = window.vm, window.canvas
    vm.set_result(_spiked_result(), vm.inputs())
    qtbot.waitExposed(window)
    qtbot.wait(100)                  # the docks settle, so the canvas keeps its size
    canvas.zoom_to(vm.result.region.geometry.bounds)
    qtbot.waitUntil(lambda: canvas.nodes.view is not None and canvas.nodes.view.mode != "planned")
    qtbot.wait(50)
    x, y = vm.display.nodes.x[37], vm.display.nodes.y[37]
    pos = canvas.mapFromScene(canvas.getPlotItem().vb.mapViewToScene(QPointF(x, y)))
    qtbot.mouseMove(canvas.viewport(), pos=pos)
    qtbot.waitUntil(lambda: window.node_info.text() != "")
    text = window.node_info.text()
    node = vm.display.nodes.ids[37]
    assert text == (f"node {node}: dz 100.0 cm, ok; z1 10.000 m, z2 11.000 m; 5 cm cells with "
                    "points 400 and 400 of 400; points in the median 1 and 1")
    assert canvas.toolTip() == f"node {node}: dz 100.0 cm, ok"


def test_a_slider_drag_filters_only_the_latest_display(qtbot, ran):
    from core.postfilter import postfilter_displacement

    vm = ran.vm
    vm.set_postfilter(True)
    qtbot.waitUntil(lambda: vm.display_postfiltered and not vm.postfilter_busy)
    first = vm.postfilter_job.generation
    for cm in (12, 14, 16, 18, 22):              # faster than one filter pass
        vm.set_ulim(cm / 100)
    qtbot.waitUntil(lambda: not vm.postfilter_busy, timeout=10_000)
    assert vm.postfilter_job.generation == first + 2          # the first and the latest
    expected = postfilter_displacement(rethreshold(vm.result.displacement, 0.22),
                                       vm.postfilter_params)
    assert vm.display.ulim == pytest.approx(0.22)
    np.testing.assert_array_equal(vm.display.status, expected.status)
    np.testing.assert_array_equal(vm.display.dz, expected.dz)
