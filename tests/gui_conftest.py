"""Fixtures shared by the GUI tests: an offscreen Qt, recorded dialogs, a window.

Imported by the ``test_gui_*`` modules (``from gui_conftest import ...``), so
the GUI's fixtures stay out of the engine tests' ``conftest.py``. Message
boxes never open: :class:`Dialogs` records them and answers questions from a
queue (``No`` / ``Discard`` when the queue is empty), and file dialogs are
answered the same way.

Settings: every test gets its own INI file (the ``settings`` fixture), and
QSettings' default locations point into a scratch folder as soon as this
module is imported, so no test can read or write the user's real settings.
"""

import atexit
import os
import shutil
import tempfile
import warnings

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")

import pytest  # noqa: E402
from PySide6.QtCore import QMimeData, QPoint, QPointF, QSettings, Qt, QUrl  # noqa: E402
from PySide6.QtGui import QDragEnterEvent, QDropEvent  # noqa: E402
from PySide6.QtWidgets import QApplication, QFileDialog, QMessageBox  # noqa: E402

from app.gui import dialogs as app_dialogs  # noqa: E402

Button = QMessageBox.StandardButton
#: South-west corner of the 100 m square the ``canvas`` fixture shows.
MAP_X0, MAP_Y0 = 500_000.0, 300_000.0


@pytest.fixture
def canvas(qtbot):
    """A shown 600 x 600 map canvas zoomed to the 100 m square at ``MAP_X0, MAP_Y0``."""
    from app.gui.canvas import MapCanvas, configure_pyqtgraph

    configure_pyqtgraph()
    c = MapCanvas()
    qtbot.addWidget(c)
    c.resize(600, 600)
    c.show()
    qtbot.waitExposed(c)
    c.zoom_to((MAP_X0, MAP_Y0, MAP_X0 + 100, MAP_Y0 + 100))
    qtbot.wait(20)
    return c


def map_pixel(canvas, x, y) -> QPoint:
    """The widget pixel of map point ``(x, y)``."""
    return canvas.mapFromScene(canvas.getPlotItem().vb.mapViewToScene(QPointF(x, y)))

#: Where a QSettings() without a file name would go during the tests.
SETTINGS_SANDBOX = tempfile.mkdtemp(prefix="subsidence-test-settings-")
atexit.register(shutil.rmtree, SETTINGS_SANDBOX, ignore_errors=True)
for _format in (QSettings.Format.NativeFormat, QSettings.Format.IniFormat):
    for _scope in (QSettings.Scope.UserScope, QSettings.Scope.SystemScope):
        QSettings.setPath(_format, _scope, SETTINGS_SANDBOX)


class Dialogs:
    """Message boxes and file dialogs shown during a test, with scripted answers.

    Attributes
    ----------
    shown : list of (kind, title, text)
        Every message box, in order (``kind`` is ``critical``, ``question`` or ``crash``).
    answers : list of QMessageBox.StandardButton
        Answers to the next questions.
    choices : list of int or None
        Answers to the next multiple-choice questions (index of the option, ``None``:
        Cancel; Cancel when the queue is empty).
    files : list of str
        Answers to the next file dialogs.
    """

    def __init__(self) -> None:
        self.shown: list[tuple[str, str, str]] = []
        self.answers: list = []
        self.choices: list = []
        self.files: list[str] = []

    def kinds(self, kind: str) -> list[tuple[str, str]]:
        """``(title, text)`` of the boxes of one kind."""
        return [(t, x) for k, t, x in self.shown if k == kind]

    def critical(self, parent, title, text, *args, **kwargs):
        self.shown.append(("critical", title, text))
        return Button.Ok

    def question(self, parent, title, text, buttons=None, default=None):
        self.shown.append(("question", title, text))
        if self.answers:
            return self.answers.pop(0)
        return Button.Discard if buttons is not None and buttons & Button.Discard else Button.No

    def choose(self, parent, title, text, options):
        self.shown.append(("choice", title, text))
        return self.choices.pop(0) if self.choices else None

    def exec_box(self, box):
        self.shown.append(("crash", box.windowTitle(), box.text() + "\n" + box.detailedText()))
        return Button.Ok

    def file(self, *args, **kwargs):
        path = self.files.pop(0) if self.files else ""
        return path, ""

    def folder(self, *args, **kwargs):
        return self.files.pop(0) if self.files else ""


@pytest.fixture
def dialogs(monkeypatch):
    """Record message boxes and answer file dialogs instead of showing them."""
    rec = Dialogs()
    monkeypatch.setattr(QMessageBox, "critical", rec.critical)
    monkeypatch.setattr(QMessageBox, "question", rec.question)
    monkeypatch.setattr(QMessageBox, "exec", lambda box: rec.exec_box(box))
    monkeypatch.setattr(app_dialogs, "choose", rec.choose)
    monkeypatch.setattr(QFileDialog, "getOpenFileName", rec.file)
    monkeypatch.setattr(QFileDialog, "getSaveFileName", rec.file)
    monkeypatch.setattr(QFileDialog, "getExistingDirectory", rec.folder)
    return rec


@pytest.fixture
def settings(tmp_path):
    """QSettings in a scratch INI file, so tests never touch the user's settings."""
    return QSettings(str(tmp_path / "settings.ini"), QSettings.Format.IniFormat)


def make_window(qtbot, settings):
    """A main window registered with ``qtbot``; call ``vm.shutdown()`` when done."""
    from app.gui.mainwindow import MainWindow

    window = MainWindow(settings=settings)
    qtbot.addWidget(window)
    window.show()
    return window


@pytest.fixture
def window(qtbot, settings, dialogs):
    """A shown main window whose jobs are stopped at teardown."""
    w = make_window(qtbot, settings)
    yield w
    w.vm.shutdown()


@pytest.fixture
def ran(qtbot, window, bare_pair, zero_model):
    """The window after a U-Net run on the bare pair's 25 nodes (5 m apart) at ulim 20 cm.

    ``zero_model`` predicts no correction and u = 0.1 m, so every node is
    determined with dz = -0.30 m.
    """
    from conftest import BARE

    vm = window.vm
    x0, y0 = BARE.origin
    window.open_epoch(1, bare_pair["epoch1"])
    window.open_epoch(2, bare_pair["epoch2"])
    vm.set_region_vertices([(x0, y0), (x0 + 20, y0), (x0 + 20, y0 + 20), (x0, y0 + 20)])
    vm.set_spacing(5.0)
    vm.set_model(zero_model)
    with qtbot.waitSignal(vm.run_job.finished, timeout=60_000):
        assert vm.start_run()
    assert len(vm.display.nodes) == 25
    return window


def wait_previews(qtbot, vm, timeout=20_000):
    """Wait until every opened epoch has its terrain preview."""
    qtbot.waitUntil(lambda: all(vm.epoch(i) is None or vm.epoch(i).preview is not None
                                for i in (1, 2)), timeout=timeout)


def drop(window, paths) -> bool:
    """Drag local files onto ``window`` and drop them, as a file manager does.

    Returns whether the window accepted the drag (it then opens the files in
    the next pass of the event loop).
    """
    mime = QMimeData()
    mime.setUrls([QUrl(p) if str(p).startswith(("http:", "https:")) else
                  QUrl.fromLocalFile(str(p)) for p in paths])
    action, button = Qt.DropAction.CopyAction, Qt.MouseButton.LeftButton
    with warnings.catch_warnings():     # PySide marks the QPoint constructor, the only one
        warnings.simplefilter("ignore", DeprecationWarning)
        enter = QDragEnterEvent(QPoint(20, 20), action, mime, button,
                                Qt.KeyboardModifier.NoModifier)
    enter.ignore()
    QApplication.sendEvent(window, enter)
    if not enter.isAccepted():
        return False
    event = QDropEvent(QPointF(20, 20), action, mime, button, Qt.KeyboardModifier.NoModifier)
    QApplication.sendEvent(window, event)
    return True
