"""Where dialogs open, what an export asks and writes, and shortcuts after a dialog.

Runs use the bare pair of conftest (epoch 2 = epoch 1 lowered by exactly 0.30 m) with
the constant ``zero_model`` (every node determined with dz = -0.30 m at ulim 20 cm).
"""

import csv

import pytest
from gui_conftest import Button, dialogs, make_window, ran, settings, window  # noqa: F401
from PySide6.QtCore import Qt, QTimer
from PySide6.QtTest import QTest
from PySide6.QtWidgets import QApplication, QFileDialog

from app.gui import dialogs as app_dialogs
from core.evaluation import evaluate, load_reference


class StartFolders:
    """Records the folder each file dialog opens in, answering from ``answers``."""

    def __init__(self, monkeypatch) -> None:
        self.opened: list[str] = []
        self.answers: list[str] = []
        for name in ("getOpenFileName", "getSaveFileName"):
            monkeypatch.setattr(QFileDialog, name, self._file)
        monkeypatch.setattr(QFileDialog, "getExistingDirectory", self._folder)

    def _file(self, parent, title, start, *args, **kwargs):
        self.opened.append(start)
        return (self.answers.pop(0) if self.answers else ""), ""

    def _folder(self, parent, title, start, *args, **kwargs):
        self.opened.append(start)
        return self.answers.pop(0) if self.answers else ""


def test_dialogs_open_where_the_user_last_was(qtbot, window, bare_pair, monkeypatch, tmp_path):
    folders = StartFolders(monkeypatch)
    epochs = bare_pair["epoch1"].parent
    # epochs opened by drop or from the recent list still set the epochs' folder
    window.open_epoch(1, bare_pair["epoch1"])
    window.act_epoch2.trigger()
    window.act_load_region.trigger()         # a region: no folder of its own yet
    assert folders.opened == [str(epochs), str(epochs)]

    # a saved project's folder is where projects and exports open next
    project_dir = tmp_path / "site"
    project_dir.mkdir()
    folders.answers.append(str(project_dir / "survey.subsidence"))
    window.act_save_as.trigger()
    qtbot.waitUntil(lambda: window.vm.project_path is not None, timeout=10_000)
    window.act_save_as.trigger()
    window.compare_panel.exportRequested.emit()      # nothing to export: no dialog
    assert folders.opened[2:] == [str(epochs / "project.subsidence"),
                                  str(project_dir / "project.subsidence")]
    # and the epoch dialog still opens among the epochs
    window.act_epoch1.trigger()
    assert folders.opened[-1] == str(epochs)


def test_an_export_needs_an_explicit_folder(qtbot, ran, dialogs, tmp_path, settings):
    """A bare Enter in the folder dialog is not taken as a choice of where to write."""
    window = ran
    start = window._folder("out")
    dialogs.files.append(start)                      # the folder the dialog opened in
    window.act_export.trigger()                      # and "No" to the question
    (title, text), = dialogs.kinds("question")
    assert title == "Export here?" and start in text
    assert window.vm.existing_outputs(start) == []

    chosen = tmp_path / "results"
    chosen.mkdir()
    dialogs.files.append(str(chosen))                # a folder picked: no question
    window.act_export.trigger()
    assert len(dialogs.kinds("question")) == 1
    assert sorted(window.vm.existing_outputs(chosen)) == ["displacement.csv",
                                                          "displacement.tif", "run.json"]
    assert window._folder("out") == str(chosen)     # where the dialog opens next


def test_an_export_creates_its_folder_and_asks_before_replacing(ran, dialogs, tmp_path):
    window = ran
    folder = tmp_path / "new" / "results"
    assert [p.name for p in window.export_results(folder)] == ["displacement.csv",
                                                                "displacement.tif", "run.json"]
    csv_path = folder / "displacement.csv"
    csv_path.write_text("kept")
    assert window.export_results(folder) == []       # "No" to the question
    (title, text), = dialogs.kinds("question")
    assert title == "Replace results?" and "displacement.csv" in text
    assert csv_path.read_text() == "kept"
    dialogs.answers.append(Button.Yes)
    assert len(window.export_results(folder)) == 3
    assert csv_path.read_text().startswith("node_id,")


def _rows(path):
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def test_the_csv_has_error_columns_with_a_reference(qtbot, ran, dialogs, tmp_path):
    window, vm = ran, ran.vm
    plain = tmp_path / "plain"
    window.export_results(plain)
    assert "error_m" not in _rows(plain / "displacement.csv")[0]

    ids = vm.display.nodes.ids
    ref = tmp_path / "levelling.csv"
    offsets = {0: 0.0, 1: 0.20, 2: 0.40, 3: 0.60}          # errors of 0, 20, 40, 60 cm
    with open(ref, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["node_id", "dz_m"])
        for k, node in enumerate(ids[:-1]):                  # the last node has none
            w.writerow([node, f"{-0.30 - offsets.get(k, 0.0):.2f}"])
    assert vm.set_reference(str(ref))
    folder = tmp_path / "with-reference"
    window.export_results(folder)
    rows = _rows(folder / "displacement.csv")
    expected = evaluate(vm.display, load_reference(str(ref), vm.display.nodes,
                                                   vm.result.crs))
    assert [r["node_id"] for r in rows] == ids.tolist()
    for r, e in zip(rows, expected.error.tolist()):
        assert (r["error_m"] == "") if e != e else float(r["error_m"]) == pytest.approx(e,
                                                                                         abs=1e-4)
    assert [r["error_class"] for r in rows[:4]] == ["≤ 15 cm", "15–30 cm", "30–45 cm",
                                                    "> 45 cm"]
    assert rows[-1]["error_class"] == "no reference" and rows[-1]["error_m"] == ""

    vm.set_ulim(0.05)                                         # u = 10 cm: none determined
    folder = tmp_path / "undetermined"
    window.export_results(folder)
    assert {r["error_class"] for r in _rows(folder / "displacement.csv")[:-1]} == {
        "undetermined"}


def _close_modal_soon():
    """Close the next modal dialog once it is up, as a user pressing Escape would."""
    def close():
        modal = QApplication.activeModalWidget()
        if modal is None:
            QTimer.singleShot(20, close)
        else:
            modal.reject()

    QTimer.singleShot(20, close)


def test_ctrl_s_works_after_a_dialog_has_closed(qtbot, settings, monkeypatch):
    """Real dialogs: once one has gone, the window's shortcuts work without a click."""
    w = make_window(qtbot, settings)
    try:
        QTest.qWaitForWindowActive(w, 2000)
        saves = []
        monkeypatch.setattr(w, "save_project_as", lambda: saves.append("save"))

        def real_file_dialog(parent, title, start, filters="", *args, **kwargs):
            box = QFileDialog(parent, title, start, filters)
            box.setOption(QFileDialog.Option.DontUseNativeDialog)
            _close_modal_soon()
            box.exec()
            return "", ""

        monkeypatch.setattr(QFileDialog, "getOpenFileName", real_file_dialog)
        w.act_epoch1.trigger()                                  # opened and cancelled
        qtbot.waitUntil(lambda: QApplication.activeWindow() is w, timeout=2000)
        QTest.keyClick(w, Qt.Key.Key_S, Qt.KeyboardModifier.ControlModifier)
        assert saves == ["save"]

        _close_modal_soon()
        app_dialogs.show_error(w, "Something", "A message box over the window")
        qtbot.waitUntil(lambda: QApplication.activeWindow() is w, timeout=2000)
        QTest.keyClick(w, Qt.Key.Key_S, Qt.KeyboardModifier.ControlModifier)
        assert saves == ["save", "save"]
    finally:
        w.vm.shutdown()
