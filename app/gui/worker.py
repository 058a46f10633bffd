"""The one pattern for long work: a worker object in a QThread, one job per runner.

A :class:`JobRunner` lives in the GUI thread and runs at most one job at a
time. :meth:`JobRunner.start` cancels the job before it, moves a fresh
:class:`Worker` into a fresh :class:`~PySide6.QtCore.QThread` (``started →
run``, ``done → quit``; the worker goes back to the GUI thread, which drops
it once the thread has ended) and re-emits what the
worker reports as :attr:`JobRunner.progress`, :attr:`~JobRunner.finished`,
:attr:`~JobRunner.failed`, :attr:`~JobRunner.crashed` and
:attr:`~JobRunner.cancelled`.

A job is a plain function ``fn(progress, cancelled)`` taking the engine's
callbacks (:mod:`core.progress`), so engine code never sees Qt. Workers never
touch widgets: they only emit signals, which Qt queues to the GUI thread.
Every job gets a generation number that travels with its signals; the runner
drops signals of any generation but the current one, so a superseded or
cancelled job's result never arrives.

On Linux a runner can lower the scheduling priority of its jobs' threads
(``niceness``; the nice value is per thread there), and with it that of the
threads and processes they start (torch's thread pool, the comparison's
worker processes), so the window's thread wins the CPU on a busy machine.
"""

from __future__ import annotations

import gc
import logging
import os
import sys
import threading
import time
import traceback
from collections.abc import Callable
from typing import Any

from PySide6.QtCore import QCoreApplication, QObject, QThread, QTimer, Qt, Signal, Slot

from core.errors import CancelledError, SubsidenceError

log = logging.getLogger(__name__)

#: ``fn(progress, cancelled) -> result``.
JobFunction = Callable[[Callable[[float, str], None], Callable[[], bool]], Any]

#: Progress reports closer together than this are coalesced (unless the stage
#: text changes), so a fast loop cannot flood the GUI thread's event queue.
PROGRESS_INTERVAL_S = 0.04


class Worker(QObject):
    """Runs one job function in the thread it has been moved to.

    Signals carry the job's generation first, for :class:`JobRunner` to
    filter; ``done`` is always the last signal and ends the thread.
    """

    progress = Signal(int, float, str)
    finished = Signal(int, object)
    failed = Signal(int, str)
    crashed = Signal(int, str)
    cancelled = Signal(int)
    done = Signal()

    def __init__(self, fn: JobFunction, generation: int, cancel: threading.Event,
                 name: str, niceness: int = 0) -> None:
        super().__init__()
        self._fn = fn
        self._generation = generation
        self._cancel = cancel
        self._name = name
        self._niceness = niceness
        self._last_report = (0.0, "")

    def _report(self, fraction: float, message: str) -> None:
        now = time.monotonic()
        last_time, last_message = self._last_report
        if message != last_message or now - last_time >= PROGRESS_INTERVAL_S or fraction >= 1:
            self._last_report = (now, message)
            self.progress.emit(self._generation, float(fraction), message)

    @Slot()
    def run(self) -> None:
        """Run the job and report how it ended; never raises."""
        gen = self._generation
        if self._niceness and sys.platform.startswith("linux"):
            try:
                os.nice(self._niceness)         # this thread only (Linux threads)
            except OSError as exc:
                log.debug("%s: cannot lower the thread's priority (%s)", self._name, exc)
        try:
            result = self._fn(self._report, self._cancel.is_set)
        except CancelledError:
            self.cancelled.emit(gen)
        except SubsidenceError as exc:
            log.info("%s failed: %s", self._name, exc)
            self.failed.emit(gen, str(exc))
        except Exception:  # the worker's last line of defence: report, never die silently
            details = traceback.format_exc()
            log.error("%s crashed:\n%s", self._name, details)
            self.crashed.emit(gen, details)
        else:
            if self._cancel.is_set():
                self.cancelled.emit(gen)
            else:
                self.finished.emit(gen, result)
        finally:
            # Back to the GUI thread, which drops the worker once the thread has ended: a
            # worker deleted in its own thread calls into Python holding Qt's connection
            # locks, and deadlocks against a GUI thread connecting signals under the GIL.
            app = QCoreApplication.instance()
            if app is not None:
                self.moveToThread(app.thread())
            self.done.emit()


#: How often the GUI thread collects cyclic garbage while jobs run (ms).
GC_INTERVAL_MS = 500


class _GuiThreadCollector:
    """Cyclic garbage is collected in the GUI thread only, while any job runs.

    Python collects cycles in whichever thread happens to allocate. A worker
    thread that collects a cycle holding widgets destroys them outside the
    GUI thread, which deadlocks or crashes Qt (a comparison worker was found
    waiting on a Qt mutex the GUI thread held). So while jobs run, automatic
    collection is off and a timer in the GUI thread collects instead, with
    the thresholds automatic collection would have used.
    """

    def __init__(self) -> None:
        self._holders = 0
        self._restore = True
        self._timer: QTimer | None = None

    def hold(self) -> None:
        """A job starts (call in the GUI thread)."""
        if self._holders == 0:
            self._restore = gc.isenabled()
            gc.disable()
            if self._timer is None:
                self._timer = QTimer()
                self._timer.setInterval(GC_INTERVAL_MS)
                self._timer.timeout.connect(self.collect)
            self._timer.start()
        self._holders += 1

    def release(self) -> None:
        """A job's thread has finished."""
        self._holders -= 1
        if self._holders == 0:
            self._timer.stop()
            self.collect()
            if self._restore:
                gc.enable()

    @staticmethod
    def collect() -> None:
        """Collect the generations whose counts passed their thresholds."""
        (t0, t1, t2), (c0, c1, c2) = gc.get_threshold(), gc.get_count()
        if c0 > t0:
            gc.collect(2 if c1 > t1 and c2 > t2 else 1 if c1 > t1 else 0)


_COLLECTOR = _GuiThreadCollector()


class JobRunner(QObject):
    """Runs jobs one at a time in worker threads; a new job cancels the old one.

    Parameters
    ----------
    name : str
        For thread names and logs.
    parent : QObject, optional
    niceness : int
        Added to the nice value of each job's thread on Linux (0: unchanged).

    Signals (only ever for the current job)
    ---------------------------------------
    progress(float, str)
        Fraction done overall and the stage's message.
    finished(object)
        The job function's return value.
    failed(str)
        An engine error's message (:class:`~core.errors.SubsidenceError`).
    crashed(str)
        The traceback of an unexpected exception.
    cancelled()
        The job stopped on request and returned nothing.
    busyChanged(bool)
        Whether a job is running.
    """

    progress = Signal(float, str)
    finished = Signal(object)
    failed = Signal(str)
    crashed = Signal(str)
    cancelled = Signal()
    busyChanged = Signal(bool)

    def __init__(self, name: str, parent: QObject | None = None, niceness: int = 0) -> None:
        super().__init__(parent)
        self.name = name
        self.niceness = niceness
        self._generation = 0
        self._cancel: threading.Event | None = None
        self._busy = False
        #: Threads (with their workers) not yet finished; Python must keep them alive.
        self._threads: list[tuple[QThread, Worker]] = []

    @property
    def busy(self) -> bool:
        """Whether the current job is still running."""
        return self._busy

    @property
    def generation(self) -> int:
        """Number of the current (or last) job."""
        return self._generation

    def start(self, fn: JobFunction) -> int:
        """Cancel the running job, if any, and start ``fn`` in a new thread.

        Returns the new job's generation.
        """
        if self._cancel is not None:
            self._cancel.set()
        self._generation += 1
        self._cancel = threading.Event()
        worker = Worker(fn, self._generation, self._cancel, self.name, self.niceness)
        thread = QThread()
        thread.setObjectName(f"{self.name}-{self._generation}")
        worker.moveToThread(thread)
        thread.started.connect(worker.run)
        # quit() is thread-safe; calling it in the worker's thread ends the loop at once.
        worker.done.connect(thread.quit, Qt.ConnectionType.DirectConnection)
        thread.finished.connect(self._reap)
        worker.progress.connect(self._on_progress)
        worker.finished.connect(self._on_finished)
        worker.failed.connect(self._on_failed)
        worker.crashed.connect(self._on_crashed)
        worker.cancelled.connect(self._on_cancelled)
        self._threads.append((thread, worker))
        self._set_busy(True)
        _COLLECTOR.hold()
        thread.start()
        return self._generation

    def cancel(self) -> None:
        """Ask the current job to stop; ``cancelled`` follows when it has."""
        if self._cancel is not None and self._busy:
            self._cancel.set()

    def shutdown(self, timeout_ms: int = 10_000) -> bool:
        """Cancel everything and wait for all threads; returns whether they all ended."""
        if self._cancel is not None:
            self._cancel.set()
        self._generation += 1   # whatever still arrives is stale
        ok = all(thread.wait(timeout_ms) for thread, _ in self._threads)
        self._reap()
        self._set_busy(False)
        return ok

    def _set_busy(self, busy: bool) -> None:
        if busy != self._busy:
            self._busy = busy
            self.busyChanged.emit(busy)

    def _current(self, generation: int) -> bool:
        return generation == self._generation

    def _end(self, generation: int) -> bool:
        """Whether ``generation`` is current; if so the runner is idle from now on."""
        if not self._current(generation):
            return False
        self._cancel = None
        self._set_busy(False)
        return True

    @Slot(int, float, str)
    def _on_progress(self, generation: int, fraction: float, message: str) -> None:
        if self._current(generation):
            self.progress.emit(fraction, message)

    @Slot(int, object)
    def _on_finished(self, generation: int, result: object) -> None:
        # A cancel asked for after the worker finished still wins: no result arrives.
        was_cancelled = self._cancel is not None and self._cancel.is_set()
        if self._end(generation):
            if was_cancelled:
                self.cancelled.emit()
            else:
                self.finished.emit(result)

    @Slot(int, str)
    def _on_failed(self, generation: int, message: str) -> None:
        if self._end(generation):
            self.failed.emit(message)

    @Slot(int, str)
    def _on_crashed(self, generation: int, details: str) -> None:
        if self._end(generation):
            self.crashed.emit(details)

    @Slot(int)
    def _on_cancelled(self, generation: int) -> None:
        if self._end(generation):
            self.cancelled.emit()

    @Slot()
    def _reap(self) -> None:
        """Drop the references of threads that have finished."""
        alive = []
        for thread, worker in self._threads:
            if thread.isFinished():
                thread.wait()
                _COLLECTOR.release()
            else:
                alive.append((thread, worker))
        self._threads = alive
