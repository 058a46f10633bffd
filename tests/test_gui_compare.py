"""The Comparison dock: the paper's sweeps in the worker, the ranking, variants on the map.

Data: a 10 m square of bare ground (3 m of data around it) whose epoch 2 is lowered by
exactly 0.30 m and carries as many canopy points 0.6 m above the ground as ground
points; the reference CSV says -0.30 m at every node. So "w/o filtering" (the median
of all points) is far off, and a ground filter can be exact. The U-Net is the
constant ``zero_model``. The ground filters run in two fork-server processes, as in
the application.
"""

import dataclasses
import multiprocessing
import os
import shutil
import time

import numpy as np
import pytest
from gui_conftest import Button, dialogs, settings, window  # noqa: F401
from PySide6.QtCore import Qt, QTimer

from conftest import BARE
from core.synthetic import Scene, write_las

SMALL = dataclasses.replace(BARE, size=10.0, margin=3.0)
X0, Y0 = SMALL.origin
SPACING = 2.0


@pytest.fixture(scope="module")
def canopy_scene(tmp_path_factory):
    folder = tmp_path_factory.mktemp("gui-canopy")
    scene = Scene(SMALL)
    x, y, z = scene.points(1)
    write_las(folder / "e1.las", x, y, z, SMALL.crs)
    rng = np.random.default_rng(1)
    cx, cy = rng.uniform(x.min(), x.max(), x.size), rng.uniform(y.min(), y.max(), x.size)
    cz = scene.ground(cx, cy, 1) + 0.6 + rng.normal(0, 0.05, x.size)
    write_las(folder / "e2.las", np.r_[x, cx], np.r_[y, cy], np.r_[z, cz] - 0.30, SMALL.crs)
    return folder


@pytest.fixture
def forkserver():
    """Worker processes start as in the application (app.gui.main.use_forkserver)."""
    before = multiprocessing.get_start_method(allow_none=True)
    multiprocessing.set_start_method("forkserver", force=True)
    yield
    multiprocessing.set_start_method(before, force=True)


def _set_up(window, folder, zero_model):
    vm = window.vm
    assert window.open_epoch(1, folder / "e1.las") and window.open_epoch(2, folder / "e2.las")
    vm.set_region_vertices([(X0, Y0), (X0 + 10, Y0), (X0 + 10, Y0 + 10), (X0, Y0 + 10)])
    vm.set_spacing(SPACING)
    vm.set_model(zero_model)
    reference = folder / "reference.csv"
    reference.write_text("node_id,dz_m\n" + "".join(f"{i},-0.30\n" for i in vm.nodes.ids))
    assert vm.set_reference(str(reference))
    return vm


def _choose(panel, methods, iqr=False, workers=2):
    for m, box in panel.method_boxes.items():
        if m != "none":
            box.setChecked(m in methods)
    panel.with_iqr.setChecked(iqr)
    panel.workers.setValue(workers)


def test_compare_rank_show_variants_and_export(qtbot, window, dialogs, canopy_scene,
                                               zero_model, forkserver, tmp_path):
    vm, panel = _set_up(window, canopy_scene, zero_model), window.compare_panel
    _choose(panel, ("unet", "smrf", "csf"), iqr=True)
    stages = []
    vm.compareProgress.connect(lambda f, m: stages.append(m))
    with qtbot.waitSignal(vm.compare_job.finished, timeout=180_000):
        window.act_compare.trigger()
        assert panel.cancel_button.isEnabled()
    assert any("ground filters" in s for s in stages)
    assert not panel.cancel_button.isEnabled() and not dialogs.kinds("critical")

    comp = vm.compare_result
    labels = {v.label for v in comp.ranked}
    assert "w/o filtering" in labels and "SMRF, st = 0.01 + IQR" in labels
    assert len(labels) == 2 * (1 + 3 + 7 + 3)
    # the table is the best of each method, sorted by TIndex
    rows = panel.table_texts()
    assert [r[0] for r in rows] == [v.label for v in comp.best]
    tindex = [float(r[4]) for r in rows if r[4]]
    assert tindex == sorted(tindex, reverse=True)
    assert comp.ranked[0].metrics.rmse_cm < 0.5 and rows[0][4] == "1.000"
    nofilter = next(r for r in rows if r[0] == "w/o filtering")
    assert float(nofilter[1]) > 10                      # the canopy lifts the median
    panel.every.setChecked(True)
    assert [r[0] for r in panel.table_texts()] == [v.label for v in comp.ranked]

    # any variant goes on the main map, with its method and settings
    row = next(k for k, v in enumerate(panel.rows()) if v.label == "CSF, rig = 2")
    assert panel.show_row(row)
    assert vm.method == "csf" and not vm.result_stale and not vm.postfilter
    np.testing.assert_array_equal(vm.display.dz, comp.results["CSF, rig = 2"].dz)
    m = comp.evaluations["CSF, rig = 2"].metrics
    assert window.stats_panel.shown()["RMSE"] == f"{m.rmse_m * 100:.1f} cm"
    assert window.run_panel.method.currentData() == "csf"
    assert not window.run_panel.ulim_slider.isEnabled()          # a filter has no ulim
    row = next(k for k, v in enumerate(panel.rows()) if v.label == "U-Net, ulim = 15 cm")
    assert panel.show_row(row)
    assert vm.method == "unet" and vm.ulim == pytest.approx(0.15)
    assert window.run_panel.ulim_slider.value() == 15
    np.testing.assert_array_equal(vm.display.dz, comp.results["U-Net, ulim = 15 cm"].dz)
    # the slider re-thresholds the variant like any U-Net result
    window.run_panel.ulim_slider.setValue(25)
    qtbot.waitUntil(lambda: vm.display.ulim == pytest.approx(0.25))
    np.testing.assert_array_equal(vm.display.dz, comp.results["U-Net, ulim = 25 cm"].dz)
    # a post-filtered variant switches the post-filter on and matches once it has run
    row = next(k for k, v in enumerate(panel.rows()) if v.label == "SMRF, st = 0.01 + IQR")
    with qtbot.waitSignal(vm.postfilter_job.finished, timeout=10_000):
        assert panel.show_row(row)
    assert vm.postfilter and window.run_panel.postfilter.isChecked()
    assert vm.display_postfiltered
    np.testing.assert_array_equal(vm.display.status,
                                  comp.results["SMRF, st = 0.01 + IQR"].status)

    # export: tables, class maps and the HTML page; a second export asks first
    out = tmp_path / "comparison"
    with qtbot.waitSignal(vm._export_job.finished, timeout=60_000):
        assert window.export_comparison(out)
    names = {p.name for p in out.iterdir()}
    assert {"table.csv", "table.md", "variants.csv", "comparison.html", "map_1.png"} <= names
    dialogs.answers.append(Button.No)
    assert not window.export_comparison(out)
    assert dialogs.kinds("question")[-1][0] == "Replace files?"

    # changing an input makes the comparison out of date: nothing stale reaches the map
    vm.set_spacing(5.0)
    assert vm.compare_stale and not panel.show_button.isEnabled()
    assert "Out of date" in panel.note.text()
    assert not vm.show_variant("CSF, rig = 2")
    assert dialogs.kinds("critical")[-1][0] == "The comparison is out of date"


def test_the_ground_filters_run_outside_the_window_process(qtbot, window, canopy_scene,
                                                           zero_model, forkserver, monkeypatch):
    """CSF holds the GIL for each whole run, so it must not run in the window's process.

    The filters are booby-trapped here; the comparison still succeeds because
    its worker processes import their own, untouched, copies.
    """
    import core.csf
    import core.smrf

    def trap(*args, **kwargs):
        raise AssertionError("a ground filter ran in the window's process")

    monkeypatch.setattr(core.csf, "csf_ground", trap)
    monkeypatch.setattr(core.smrf, "smrf_ground", trap)
    vm, panel = _set_up(window, canopy_scene, zero_model), window.compare_panel
    _choose(panel, ("smrf", "csf"))
    assert panel.workers.value() >= 2              # the default
    with qtbot.waitSignal(vm.compare_job.finished, timeout=120_000):
        assert panel.start()
    assert {"CSF, rig = 1", "SMRF, st = 0.01"} <= set(vm.compare_result.results)


def test_the_window_thread_does_little_during_a_comparison(qtbot, window, canopy_scene,
                                                           zero_model, forkserver):
    """Starting a comparison returns at once and the window keeps running while it works.

    Everything else runs in the worker thread and processes: when ``start``
    returns the job is still busy, and a 5 ms heartbeat beats throughout.
    Durations are printed, not judged (``bench/gui_compare_loop.py`` measures
    them); no assertion here depends on how fast the machine is.
    """
    vm, panel = _set_up(window, canopy_scene, zero_model), window.compare_panel
    _choose(panel, ("csf",))
    beats = []
    heartbeat = QTimer(interval=5)
    heartbeat.timeout.connect(lambda: beats.append(time.perf_counter()))
    heartbeat.start()
    t = time.perf_counter()
    with qtbot.waitSignal(vm.compare_job.finished, timeout=120_000) as done:
        assert panel.start()
        started = time.perf_counter() - t
        assert vm.compare_job.busy              # the work is in the background
        n_before = len(beats)
    heartbeat.stop()
    assert len(beats) > n_before                # the loop ran while the job worked
    t = time.perf_counter()
    vm._on_compared(done.args[0])
    panel.every.setChecked(True)
    shown = time.perf_counter() - t
    assert panel.table.rowCount() == len(vm.compare_result.ranked) == 4
    gap = max(b - a for a, b in zip(beats, beats[1:]))
    print(f"comparison: start {started * 1000:.0f} ms, result shown in {shown * 1000:.0f} ms, "
          f"longest heartbeat gap {gap * 1000:.0f} ms")


def test_cancel_a_comparison(qtbot, window, canopy_scene, zero_model, forkserver):
    vm, panel = _set_up(window, canopy_scene, zero_model), window.compare_panel
    _choose(panel, ("smrf", "csf"))
    results = []
    vm.compare_job.finished.connect(results.append)
    vm.compare_job.progress.connect(lambda f, m: vm.cancel_comparison())
    with qtbot.waitSignal(vm.compare_job.cancelled, timeout=60_000):
        assert panel.start()
    qtbot.wait(200)
    assert results == [] and vm.compare_result is None and panel.table.rowCount() == 0
    assert not vm.compare_job.busy and not panel.cancel_button.isEnabled()


def test_a_comparison_needs_a_reference(window, dialogs, canopy_scene, zero_model):
    vm = _set_up(window, canopy_scene, zero_model)
    vm.set_reference("none")
    assert "Choose a reference" in window.compare_panel.note.text()
    assert not window.compare_panel.start()
    (title, text), = dialogs.kinds("critical")
    assert title == "Cannot compare yet" and "reference" in text
    assert not vm.compare_job.busy


def test_maps_of_the_best_variants_switch_the_map_and_are_saved_with_the_project(
        qtbot, window, canopy_scene, zero_model, tmp_path):
    """The Maps tab: one error-class map per method's best variant; a click shows it.

    The comparison (U-Net and w/o filtering, with IQR: no worker processes) is
    saved beside the project and reopened with it, out of date once an input
    file has changed.
    """
    for name in ("e1.las", "e2.las"):
        shutil.copy(canopy_scene / name, tmp_path / name)
    vm, panel = _set_up(window, tmp_path, zero_model), window.compare_panel
    _choose(panel, ("unet",), iqr=True, workers=1)
    with qtbot.waitSignal(vm.compare_job.finished, timeout=120_000):
        window.act_compare.trigger()
    comp = vm.compare_result
    assert vm.dirty                                   # a new comparison is unsaved work
    best = [v.label for v in comp.best]
    assert panel.maps.labels() == best and len(best) == 4
    for label in best:
        classes = comp.evaluations[label].classes
        assert panel.maps.layer(label).counts() == (
            int(np.count_nonzero(classes < 0)), list(comp.evaluations[label].metrics.class_counts))

    # a click on a map puts that variant on the main map and selects its row
    panel.tabs.setCurrentWidget(panel.maps_page)
    qtbot.waitExposed(panel.maps)
    target = "w/o filtering"
    assert vm.display is None or vm.method != "none"
    qtbot.mouseClick(panel.maps.viewport(), Qt.MouseButton.LeftButton,
                     pos=panel.maps.map_centre(target))
    qtbot.waitUntil(lambda: vm.display is not None and vm.method == "none")
    np.testing.assert_array_equal(vm.display.dz, comp.results[target].dz)
    assert target in panel.note.text()
    assert panel.table.item(panel.table.currentRow(), 0).text() == target

    # saved beside the project and reopened with it: the same table and maps, usable
    project = tmp_path / "site.subsidence"
    with qtbot.waitSignal(vm.projectSaved, timeout=60_000):
        vm.save_project(project)
    assert (tmp_path / "site.comparison.npz").exists() and not vm.dirty
    rows = panel.table_texts()
    vm.new_project()
    assert vm.compare_result is None and panel.maps.labels() == []
    with qtbot.waitSignal(vm._compare_load_job.finished, timeout=60_000):
        assert window.open_project(project)
    qtbot.waitUntil(lambda: not vm.busy_jobs(), timeout=60_000)    # the saved result too
    assert not vm.compare_stale and not vm.dirty
    assert panel.table_texts() == rows and panel.maps.labels() == best
    assert panel.show_button.isEnabled() and "ranked by TOPSIS" in panel.note.text()
    assert panel.show_label("U-Net, ulim = 20 cm")
    assert vm.has_uncertainty                          # the restored cache re-thresholds
    window.run_panel.ulim_slider.setValue(25)
    qtbot.waitUntil(lambda: vm.display.ulim == pytest.approx(0.25))
    np.testing.assert_array_equal(vm.display.dz, comp.results["U-Net, ulim = 25 cm"].dz)

    # an input changed since: reopened, but out of date and kept off the main map
    stat = (tmp_path / "e2.las").stat()
    os.utime(tmp_path / "e2.las", ns=(stat.st_atime_ns, stat.st_mtime_ns + 10**9))
    with qtbot.waitSignal(vm._compare_load_job.finished, timeout=60_000):
        assert window.open_project(project)
    assert vm.compare_result is not None and vm.compare_stale
    assert panel.maps.labels() == best and panel.table_texts() == rows
    assert "Out of date" in panel.note.text() and not panel.show_button.isEnabled()
