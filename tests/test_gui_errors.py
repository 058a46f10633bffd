"""Bad input gives a dialog in plain words, bugs a crash dialog and a log; never a dead window."""

import logging
import subprocess
import sys
import threading
from pathlib import Path

import pytest
from gui_conftest import dialogs, settings, window  # noqa: F401

from app.gui.dialogs import CrashReporter, install_excepthook
from app.gui.main import display_problem, state_dir
from conftest import BARE


def test_a_file_that_is_not_a_point_cloud_gives_a_dialog(window, dialogs, tmp_path):
    bad = tmp_path / "notes.las"
    bad.write_text("this is not a point cloud\n" * 40)
    assert not window.open_epoch(1, bad)
    (title, text), = dialogs.kinds("critical")
    assert title == "Epoch 1 cannot be opened" and "notes.las" in text
    assert window.vm.epoch(1) is None and window.isVisible()


def test_a_missing_file_gives_a_dialog(window, dialogs, tmp_path):
    assert not window.open_epoch(2, tmp_path / "gone.laz")
    (title, text), = dialogs.kinds("critical")
    assert "does not exist" in text


def test_a_truncated_cloud_fails_in_the_worker_with_a_dialog(qtbot, window, dialogs, bare_pair,
                                                             tmp_path):
    """The header is fine, the points are cut off: the preview job reports it."""
    data = bare_pair["epoch1"].read_bytes()
    cut = tmp_path / "cut.las"
    cut.write_bytes(data[: len(data) // 2])
    window.open_epoch(1, cut)
    qtbot.waitUntil(lambda: dialogs.kinds("critical") != [], timeout=20_000)
    title, text = dialogs.kinds("critical")[0]
    assert "cut.las" in text


def test_bad_region_and_project_files_give_dialogs(window, dialogs, tmp_path):
    region = tmp_path / "region.geojson"
    region.write_text("{ not json")
    assert not window.vm.load_region(region)
    project = tmp_path / "p.subsidence"
    project.write_text("[1, 2, 3]")
    assert not window.open_project(project)
    titles = [t for t, _ in dialogs.kinds("critical")]
    assert titles == ["The region cannot be read", "The project cannot be opened"]


def test_epochs_that_do_not_overlap_are_reported_before_any_run(window, dialogs, tmp_path,
                                                                bare_pair):
    from core.synthetic import epoch_points, write_las

    x, y, z = epoch_points(BARE, 1)
    far = tmp_path / "far.las"
    write_las(far, x[:1000] + 5000, y[:1000], z[:1000], BARE.crs)
    window.open_epoch(1, bare_pair["epoch1"])
    window.open_epoch(2, far)
    (title, text), = dialogs.kinds("critical")
    assert title == "The epochs cannot be compared" and "do not overlap" in text
    assert window.vm.check_ready() is not None


def test_unet_without_a_model_explains_what_to_do(window, dialogs, bare_pair, monkeypatch,
                                                  tmp_path):
    """An installation whose default model is missing (the user chose none either)."""
    import core.pipeline

    monkeypatch.setattr(core.pipeline, "DEFAULT_MODEL", tmp_path / "missing.pt")
    vm = window.vm
    window.open_epoch(1, bare_pair["epoch1"])
    window.open_epoch(2, bare_pair["epoch2"])
    x0, y0 = BARE.origin
    vm.set_region_vertices([(x0, y0), (x0 + 20, y0), (x0 + 20, y0 + 20)])
    assert vm.method == "unet" and vm.model is None
    assert not vm.start_run()
    (title, text), = dialogs.kinds("critical")
    assert "Choose a checkpoint file" in text and "'none'" in text
    assert not vm.run_job.busy


def test_an_unusable_checkpoint_fails_the_run_with_a_dialog(qtbot, window, dialogs, bare_pair,
                                                            tmp_path):
    vm = window.vm
    window.open_epoch(1, bare_pair["epoch1"])
    window.open_epoch(2, bare_pair["epoch2"])
    x0, y0 = BARE.origin
    vm.set_region_vertices([(x0, y0), (x0 + 20, y0), (x0 + 20, y0 + 20)])
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    vm.set_model(junk)
    with qtbot.waitSignal(vm.run_job.failed, timeout=60_000):
        vm.start_run()
    title, text = dialogs.kinds("critical")[-1]
    assert title == "The run stopped" and "junk.pt" in text


def test_an_unexpected_exception_in_a_job_shows_the_crash_dialog(qtbot, window, dialogs):
    def bug(progress, cancelled):
        raise RuntimeError("a bug")

    with qtbot.waitSignal(window.vm.crashed, timeout=5000):
        window.vm.run_job.start(bug)
    (title, text), = dialogs.kinds("crash")
    assert title == "Unexpected error" and "RuntimeError: a bug" in text
    assert window.isVisible()


def test_the_exception_hook_logs_and_shows_the_crash_dialog(qtbot, dialogs, tmp_path,
                                                            monkeypatch, caplog):
    monkeypatch.setattr(sys, "excepthook", sys.excepthook)
    monkeypatch.setattr(threading, "excepthook", threading.excepthook)
    reporter = CrashReporter(tmp_path / "gui.log")
    install_excepthook(reporter)
    with caplog.at_level(logging.ERROR):
        try:
            raise ValueError("escaped a slot")
        except ValueError:
            sys.excepthook(*sys.exc_info())
        worker = threading.Thread(target=lambda: 1 / 0)
        worker.start()
        worker.join()
        qtbot.waitUntil(lambda: len(dialogs.kinds("crash")) == 2)
    texts = [t for _, t in dialogs.kinds("crash")]
    assert "ValueError: escaped a slot" in texts[0] and str(tmp_path / "gui.log") in texts[0]
    assert "ZeroDivisionError" in texts[1]
    assert "escaped a slot" in caplog.text


def test_no_display_gives_a_clear_message_not_a_qt_abort():
    assert "DISPLAY" in display_problem({}, "linux")
    assert display_problem({"DISPLAY": ":0"}, "linux") is None
    assert display_problem({"QT_QPA_PLATFORM": "offscreen"}, "linux") is None
    assert display_problem({}, "win32") is None
    env = {"PATH": "/usr/bin:/bin", "HOME": "/tmp"}
    out = subprocess.run([sys.executable, "-m", "app.gui.main"], env=env, capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 2
    assert "no display" in out.stderr and "xcb" not in out.stderr


@pytest.mark.parametrize("platform, env, tail", [
    ("linux", {"XDG_STATE_HOME": "/x/state"}, "/x/state/subsidence"),
    ("linux", {"SUBSIDENCE_STATE_DIR": "/y"}, "/y"),
])
def test_log_folder(platform, env, tail):
    assert str(state_dir(env, platform)) == tail


@pytest.mark.parametrize("platform, already, expected", [
    ("linux", None, ["forkserver"]), ("linux", "spawn", []), ("darwin", None, [])])
def test_worker_processes_start_from_a_fork_server_on_linux(monkeypatch, platform, already,
                                                            expected):
    import multiprocessing

    from app.gui.main import use_forkserver

    chosen = []
    monkeypatch.setattr(multiprocessing, "get_start_method", lambda allow_none=False: already)
    monkeypatch.setattr(multiprocessing, "set_start_method", chosen.append)
    use_forkserver(platform)
    assert chosen == expected


def test_missing_xcb_libraries_are_named_with_their_packages():
    from app.gui.main import platform_problem, uses_xcb

    assert uses_xcb({"DISPLAY": ":0"}, "linux") and not uses_xcb({"DISPLAY": ":0"}, "darwin")
    assert not uses_xcb({"DISPLAY": ":0", "QT_QPA_PLATFORM": "offscreen"}, "linux")
    assert uses_xcb({"QT_QPA_PLATFORM": "xcb:display=:1"}, "linux")
    assert not uses_xcb({"DISPLAY": ":0", "WAYLAND_DISPLAY": "w", "XDG_SESSION_TYPE": "wayland"},
                        "linux")

    def load(name):
        if name in ("libxcb-icccm.so.4", "libxcb-cursor.so.0"):
            raise OSError(f"{name}: cannot open shared object file")

    message = platform_problem({"DISPLAY": ":0"}, "linux", load=load)
    assert message.count("\n") == 0
    assert "libxcb-cursor.so.0, libxcb-icccm.so.4" in message
    assert "sudo apt install libxcb-cursor0 libxcb-icccm4 " in message
    assert platform_problem({"DISPLAY": ":0"}, "linux", load=lambda name: None) is None
    assert platform_problem({"QT_QPA_PLATFORM": "offscreen"}, "linux", load=load) is None


def test_gui_command_exits_with_one_line_when_a_platform_library_is_missing(tmp_path):
    # A loader path that hides nothing, and a fake DISPLAY: the check runs before Qt loads.
    probe = ("import sys, app.gui.main as m\n"
             "m.missing_libraries = lambda names=m.XCB_LIBRARIES, load=None: ['libxcb-icccm.so.4']\n"
             "sys.exit(m.main([]))\n")
    env = {"PATH": "/usr/bin:/bin", "HOME": str(tmp_path), "DISPLAY": ":97"}
    out = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True,
                         timeout=60, cwd=Path(__file__).resolve().parents[1])
    assert out.returncode == 2
    assert out.stderr.strip().count("\n") == 0 and "libxcb-icccm4" in out.stderr
