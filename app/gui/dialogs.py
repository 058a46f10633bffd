"""Dialogs in plain words, and the last line of defence against unexpected exceptions.

Engine errors (:class:`~core.errors.SubsidenceError`) carry messages written
for users, so they are shown as they are. Anything unexpected is logged with
its traceback and shown in a crash dialog that keeps the window alive;
:func:`install_excepthook` routes exceptions that escape Qt slots (which
PySide hands to ``sys.excepthook``) and other threads to it.
"""

from __future__ import annotations

import logging
import sys
import threading
import traceback
from pathlib import Path

from PySide6.QtCore import QObject, Qt, Signal
from PySide6.QtWidgets import QApplication, QMessageBox, QWidget

log = logging.getLogger(__name__)


def refocus(parent: QWidget | None) -> None:
    """Make ``parent``'s window active again after a dialog over it has closed.

    Without a window manager (and under some), no window is active once a
    dialog has gone, and the window's keyboard shortcuts (Ctrl+S) would do
    nothing until the user clicked into it.
    """
    if parent is not None and QApplication.activeModalWidget() is None:
        parent.window().activateWindow()


def show_error(parent: QWidget | None, title: str, message: str) -> None:
    """A modal error dialog with the engine's message."""
    QMessageBox.critical(parent, title, message)
    refocus(parent)


def ask(parent: QWidget | None, title: str, question: str) -> bool:
    """A Yes/No question; ``True`` for Yes (No is the default button)."""
    answer = QMessageBox.question(parent, title, question,
                                  QMessageBox.StandardButton.Yes | QMessageBox.StandardButton.No,
                                  QMessageBox.StandardButton.No)
    refocus(parent)
    return answer == QMessageBox.StandardButton.Yes


def ask_save(parent: QWidget | None, question: str) -> QMessageBox.StandardButton:
    """Save / Discard / Cancel; returns the button chosen."""
    answer = QMessageBox.question(
        parent, "Unsaved changes", question,
        QMessageBox.StandardButton.Save | QMessageBox.StandardButton.Discard
        | QMessageBox.StandardButton.Cancel, QMessageBox.StandardButton.Save)
    refocus(parent)
    return answer


def choose(parent: QWidget | None, title: str, question: str, options: list[str]) -> int | None:
    """A question with one button per option (and Cancel); the index chosen, ``None`` for Cancel."""
    box = QMessageBox(QMessageBox.Icon.Question, title, question,
                      QMessageBox.StandardButton.Cancel, parent)
    buttons = [box.addButton(text, QMessageBox.ButtonRole.AcceptRole) for text in options]
    box.setDefaultButton(buttons[0])
    box.exec()
    refocus(parent)
    clicked = box.clickedButton()
    return buttons.index(clicked) if clicked in buttons else None


def show_crash(parent: QWidget | None, details: str, log_path: Path | None) -> None:
    """The crash dialog: what happened, where the log is, the traceback on request."""
    box = QMessageBox(parent)
    box.setIcon(QMessageBox.Icon.Critical)
    box.setWindowTitle("Unexpected error")
    where = f" The details were written to {log_path}." if log_path else ""
    box.setText("Something went wrong inside the program. The window stays open and your "
                f"project is not lost; save your work and report the problem.{where}")
    box.setDetailedText(details)
    box.setTextInteractionFlags(Qt.TextInteractionFlag.TextSelectableByMouse)
    box.exec()
    refocus(parent)


class CrashReporter(QObject):
    """Receives unexpected exceptions from any thread and shows them in the GUI thread.

    Signals
    -------
    crashed(str)
        A traceback; connected (queued across threads) to the dialog.
    """

    crashed = Signal(str)

    def __init__(self, log_path: Path | None, parent: QObject | None = None) -> None:
        super().__init__(parent)
        self.log_path = log_path
        self._showing = False
        self.crashed.connect(self._show)

    def report(self, details: str) -> None:
        """Log ``details`` and show the crash dialog (safe from any thread)."""
        log.error("unexpected exception:\n%s", details)
        self.crashed.emit(details)

    def _show(self, details: str) -> None:
        if self._showing:         # an error inside the dialog must not open a cascade
            return
        self._showing = True
        try:
            show_crash(QApplication.activeWindow(), details, self.log_path)
        finally:
            self._showing = False


def install_excepthook(reporter: CrashReporter) -> None:
    """Send uncaught exceptions (GUI thread and others) to ``reporter``."""

    def hook(kind, value, tb) -> None:
        if issubclass(kind, KeyboardInterrupt):
            sys.__excepthook__(kind, value, tb)
            return
        reporter.report("".join(traceback.format_exception(kind, value, tb)))

    def thread_hook(args) -> None:
        hook(args.exc_type, args.exc_value, args.exc_traceback)

    sys.excepthook = hook
    threading.excepthook = thread_hook
