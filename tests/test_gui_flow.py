"""The whole GUI flow on the tiny bare-ground pair, driven through the window.

Data: ``bare_pair`` (conftest) is a 20 m square of bare ground whose epoch 2
is epoch 1 lowered by exactly 0.30 m; ``zero_model`` predicts no correction
and u = 0.1 m everywhere, so at ulim > 10 cm every node is determined with
dz = -0.30 m and below 10 cm none is.
"""

import csv
import json

import numpy as np
import pytest
from gui_conftest import Button, dialogs, make_window, settings, wait_previews, window  # noqa: F401

from conftest import BARE
from core.displacement import rethreshold
from core.evaluation import evaluate, reference_zero


def _expected(vm, ulim):
    """What the statistics must show for ``ulim``, straight from the engine."""
    d = rethreshold(vm.result.displacement, ulim)
    return d, evaluate(d, reference_zero(d.nodes)).metrics


def _draw_square(canvas, x0, y0, size):
    canvas.start_drawing()
    for x, y in ((x0, y0), (x0 + size, y0), (x0 + size, y0 + size), (x0, y0 + size)):
        canvas.add_draft_vertex(x, y)
    canvas.finish_drawing()


def test_whole_flow(qtbot, window, dialogs, bare_pair, zero_model, tmp_path, settings):
    vm = window.vm
    # 1. open both epochs (epoch 2 through the file dialog)
    assert window.open_epoch(1, bare_pair["epoch1"])
    dialogs.files.append(str(bare_pair["epoch2"]))
    window.act_epoch2.trigger()
    wait_previews(qtbot, vm)
    facts = window.data_panel.facts_text(1)
    assert f"{vm.epoch(1).info.point_count:,}" in facts and "EPSG:2180" in facts
    assert vm.working_crs.to_epsg() == 2180 and vm.crs_problem is None
    assert vm.terrain() is not None

    # 2. set a polygon by drawing it; its nodes appear at once
    x0, y0 = BARE.origin
    _draw_square(window.canvas, x0, y0, BARE.size)
    assert vm.region.area == pytest.approx(400.0)
    assert len(vm.nodes) == 9
    assert "400 m²" in window.run_panel.region_label.text()

    # 3. spacing: 5 m gives a 5 x 5 grid, shown live
    window.run_panel.spacing.setValue(5.0)
    assert len(vm.nodes) == 25
    assert "25 nodes" in window.run_panel.nodes_label.text()
    qtbot.waitUntil(lambda: window.canvas.nodes.view is not None
                    and window.canvas.nodes.view.x.size == 25)

    # 4. run the U-Net with the tiny constant model, chosen in the model dialog
    dialogs.files.append(str(zero_model))
    window.act_model.trigger()
    assert vm.model == zero_model
    with qtbot.waitSignal(vm.run_job.finished, timeout=60_000):
        window.act_run.trigger()
    # 5. the result is shown: all determined, dz = -30 cm
    assert not dialogs.kinds("critical")
    shown = window.stats_panel.shown()
    assert shown["Determined"] == "25 of 25 (100.0 %)"
    assert shown["Mean dz"] == "-30.0 cm"

    # with the stable-area reference the map shows error classes and a legend
    window.run_panel.reference.setCurrentIndex(1)
    window.run_panel.reference.activated.emit(1)
    d, m = _expected(vm, 0.20)
    qtbot.waitUntil(lambda: window.canvas.legend_texts() != [])
    assert window.stats_panel.shown()["RMSE"] == f"{m.rmse_m * 100:.1f} cm"
    assert window.stats_panel.shown()["Determined"] == "100.0 %"
    assert sum(int(t.split(": ")[1]) for t in window.canvas.legend_texts()) == 25

    # 6. the slider re-thresholds: statistics follow rethreshold's prediction
    window.run_panel.ulim_slider.setValue(5)
    qtbot.waitUntil(lambda: vm.ulim == pytest.approx(0.05))
    d, m = _expected(vm, 0.05)
    assert m.n_determined == 0
    assert window.stats_panel.shown()["Determined"] == "0.0 %"
    assert window.run_panel.ulim_spin.value() == 5
    qtbot.waitUntil(lambda: window.canvas.legend_texts()[-1] == "undetermined: 25")
    window.run_panel.ulim_spin.setValue(15)
    qtbot.waitUntil(lambda: vm.ulim == pytest.approx(0.15))
    d, m = _expected(vm, 0.15)
    assert window.stats_panel.shown()["Determined"] == f"{m.determined_pct:.1f} %" == "100.0 %"
    np.testing.assert_array_equal(vm.display.dz, d.dz)

    # 7. export: the engine's files at the current ulim; a second export asks first
    out = tmp_path / "out"
    assert {p.name for p in window.export_results(out)} == {
        "displacement.csv", "displacement.tif", "run.json"}
    with open(out / "displacement.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 25 and {r["status"] for r in rows} == {"ok"}
    assert json.loads((out / "run.json").read_text())["parameters"]["ulim"] == 0.15
    before = (out / "displacement.csv").stat().st_mtime_ns
    dialogs.answers.append(Button.No)
    assert window.export_results(out) == []
    assert (out / "displacement.csv").stat().st_mtime_ns == before
    assert dialogs.kinds("question")[-1][0] == "Replace results?"
    assert window.export_map(tmp_path / "map.png")
    assert (tmp_path / "map.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert window.export_statistics(tmp_path / "stats.csv")
    stats = {r[0]: r[1] for r in csv.reader((tmp_path / "stats.csv").open())}
    assert stats["RMSE"] == f"{m.rmse_m * 100:.2f}" and stats["ulim"] == "15.0"

    # 8. save the project with its result, reopen it in a new window: no re-run needed
    project = tmp_path / "site.subsidence"
    with qtbot.waitSignal(vm.projectSaved, timeout=30_000):
        vm.save_project(project)
    assert not vm.dirty
    assert (tmp_path / "site.result.npz").exists()
    other = make_window(qtbot, settings)
    try:
        assert other.open_project(project)
        qtbot.waitUntil(lambda: other.vm.display is not None, timeout=30_000)
        assert other.vm.run_job.generation == 0          # the network never ran here
        assert other.vm.ulim == pytest.approx(0.15) and other.vm.reference_spec == "zero"
        assert len(other.vm.nodes) == 25 and not other.vm.result_stale
        assert other.stats_panel.shown() == window.stats_panel.shown()
        assert other.run_panel.ulim_slider.value() == 15
        other.run_panel.ulim_slider.setValue(5)
        qtbot.waitUntil(lambda: other.vm.ulim == pytest.approx(0.05))
        assert other.stats_panel.shown()["Determined"] == "0.0 %"
        assert not other.vm.dirty or other.vm.ulim == pytest.approx(0.05)
    finally:
        other.vm.shutdown()


def test_changed_inputs_mark_the_result_out_of_date(qtbot, window, bare_pair):
    vm = window.vm
    vm.set_method("none")
    window.open_epoch(1, bare_pair["epoch1"])
    window.open_epoch(2, bare_pair["epoch2"])
    x0, y0 = BARE.origin
    _draw_square(window.canvas, x0, y0, BARE.size)
    with qtbot.waitSignal(vm.run_job.finished, timeout=60_000):
        vm.start_run()
    np.testing.assert_allclose(vm.display.dz, -0.30, atol=1e-9)
    qtbot.waitUntil(lambda: window.canvas.nodes.view.mode == "displacement")
    vm.set_spacing(5.0)
    assert vm.result_stale
    assert "out of date" in window.run_panel.result_label.text()
    qtbot.waitUntil(lambda: window.canvas.nodes.view.mode == "planned")
    vm.set_spacing(10.0)
    assert not vm.result_stale
