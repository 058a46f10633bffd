"""The one worker pattern: threads, cancellation, stale results, and a live event loop."""

import threading
import time

from gui_conftest import dialogs, settings, wait_previews, window  # noqa: F401
from PySide6.QtCore import QTimer

from app.gui.worker import JobRunner
from conftest import BARE
from core.errors import ParameterError


def _until_cancelled(progress, cancelled):
    """A job that reports progress until it is asked to stop."""
    from core.errors import CancelledError

    for k in range(2000):
        progress(k / 2000, "working")
        if cancelled():
            raise CancelledError("stopped")
        time.sleep(0.005)
    return "not cancelled"


def test_result_arrives_in_the_gui_thread(qtbot):
    runner = JobRunner("t")
    seen = {}

    def job(progress, cancelled):
        seen["thread"] = threading.current_thread()
        progress(0.5, "half")
        return 42

    with qtbot.waitSignal(runner.finished, timeout=5000) as blocker:
        runner.start(job)
    assert blocker.args == [42]
    assert seen["thread"] is not threading.main_thread()
    assert not runner.busy
    assert runner.shutdown()


class _Cycle:
    """A reference cycle that records the thread it is finalised in."""

    finalised_in: list = []

    def __init__(self) -> None:
        self.me = self

    def __del__(self) -> None:
        _Cycle.finalised_in.append(threading.current_thread())


def test_cyclic_garbage_of_a_job_is_collected_in_the_gui_thread(qtbot):
    """A worker thread that collected cycles holding widgets would destroy them outside
    the GUI thread: while a job runs, only the GUI thread collects."""
    import gc

    runner = JobRunner("t")
    _Cycle.finalised_in.clear()

    def job(progress, cancelled):
        for _ in range(50):
            _Cycle()
        # Enough new containers to trigger automatic collection many times over.
        junk = [[] for _ in range(200_000)]
        return len(junk)

    assert gc.isenabled()
    with qtbot.waitSignal(runner.finished, timeout=10_000):
        runner.start(job)
        assert not gc.isenabled()
    qtbot.waitUntil(lambda: not runner.busy and gc.isenabled(), timeout=5000)
    gc.collect()
    assert len(_Cycle.finalised_in) == 50
    assert all(t is threading.main_thread() for t in _Cycle.finalised_in)
    assert runner.shutdown()


def test_a_finished_worker_goes_back_to_the_gui_thread(qtbot):
    """Deleted in its own thread, a worker took Qt's locks and then waited for the GIL."""
    from PySide6.QtCore import QCoreApplication

    runner = JobRunner("t")
    with qtbot.waitSignal(runner.finished, timeout=5000):
        runner.start(lambda progress, cancelled: 1)
        thread, worker = runner._threads[-1]
    assert thread.wait(5000)
    assert worker.thread() is QCoreApplication.instance().thread()
    assert runner.shutdown()


def test_cancel_gives_cancelled_and_no_result(qtbot):
    runner = JobRunner("t")
    results = []
    runner.finished.connect(results.append)
    with qtbot.waitSignal(runner.progress, timeout=5000):
        runner.start(_until_cancelled)
    with qtbot.waitSignal(runner.cancelled, timeout=5000):
        runner.cancel()
    qtbot.wait(50)
    assert results == [] and not runner.busy
    assert runner.shutdown()


def test_a_new_job_cancels_the_old_one_and_its_result_never_arrives(qtbot):
    runner = JobRunner("t")
    results, cancels = [], []
    runner.finished.connect(results.append)
    runner.cancelled.connect(lambda: cancels.append(1))
    release = threading.Event()

    def slow(progress, cancelled):
        release.wait(5)            # finishes *after* being superseded, ignoring the cancel
        return "stale"

    runner.start(slow)
    with qtbot.waitSignal(runner.finished, timeout=5000) as blocker:
        runner.start(lambda progress, cancelled: "fresh")
    release.set()
    qtbot.wait(100)
    assert blocker.args == ["fresh"] and results == ["fresh"] and cancels == []
    assert runner.shutdown()


def test_engine_errors_fail_and_bugs_crash(qtbot):
    runner = JobRunner("t")

    def bad_parameter(progress, cancelled):
        raise ParameterError("spacing must be positive, got -1")

    with qtbot.waitSignal(runner.failed, timeout=5000) as blocker:
        runner.start(bad_parameter)
    assert blocker.args == ["spacing must be positive, got -1"]

    def bug(progress, cancelled):
        return 1 / 0

    with qtbot.waitSignal(runner.crashed, timeout=5000) as blocker:
        runner.start(bug)
    assert "ZeroDivisionError" in blocker.args[0]
    assert runner.shutdown()


def test_cancel_mid_run_in_the_window(qtbot, window, bare_pair):
    """A real run cancelled at its first progress report: cancelled fires, no result."""
    vm = window.vm
    vm.set_method("none")
    window.open_epoch(1, bare_pair["epoch1"])
    window.open_epoch(2, bare_pair["epoch2"])
    vm.set_region_vertices([(BARE.origin[0], BARE.origin[1]),
                            (BARE.origin[0] + 20, BARE.origin[1]),
                            (BARE.origin[0] + 20, BARE.origin[1] + 20)])
    results = []
    vm.run_job.finished.connect(results.append)
    vm.run_job.progress.connect(lambda f, m: vm.cancel_run())
    with qtbot.waitSignal(vm.run_job.cancelled, timeout=30_000):
        assert vm.start_run()
    qtbot.wait(300)
    assert results == [] and vm.result is None and vm.display is None
    assert not vm.run_job.busy and not window.run_panel.cancel_button.isEnabled()


def test_event_loop_keeps_running_during_a_run(qtbot, window, bare_pair, zero_model):
    """A U-Net run works in the background: ``start_run`` returns with the job busy,
    and a 5 ms heartbeat beats while it works.

    The longest gap is printed, not judged: on a shared machine another
    process can starve the loop (``bench/gui_slider.py`` and
    ``bench/gui_compare_loop.py`` measure responsiveness).
    """
    vm = window.vm
    window.open_epoch(1, bare_pair["epoch1"])
    window.open_epoch(2, bare_pair["epoch2"])
    wait_previews(qtbot, vm)
    x0, y0 = BARE.origin
    vm.set_region_vertices([(x0, y0), (x0 + 20, y0), (x0 + 20, y0 + 20), (x0, y0 + 20)])
    vm.set_spacing(5.0)
    vm.set_model(zero_model)
    busy_beats = []
    timer = QTimer(interval=5)
    timer.timeout.connect(lambda: busy_beats.append(time.perf_counter())
                          if vm.run_job.busy else None)
    timer.start()
    with qtbot.waitSignal(vm.run_job.finished, timeout=60_000):
        vm.start_run()
        assert vm.run_job.busy
    timer.stop()
    assert len(busy_beats) > 0
    gaps = [b - a for a, b in zip(busy_beats, busy_beats[1:])] or [0.0]
    print(f"{len(busy_beats)} beats during the run, longest gap {max(gaps) * 1000:.0f} ms")


def test_shutdown_waits_for_running_threads(qtbot):
    runners = [JobRunner(f"t{i}") for i in range(3)]
    for r in runners:
        r.start(_until_cancelled)
    assert all(r.shutdown(5000) for r in runners)
    assert not any(r.busy for r in runners)
