"""Entry point of the desktop application (``subsidence-gui [PROJECT]``).

Only this module configures logging handlers, the exception hook and how
worker processes start; it checks for a display before Qt can abort with its
misleading message about ``xcb-cursor0``, and it keeps torch and the
engine's heavy steps off the start-up path (they load when a run first
needs them).
"""

from __future__ import annotations

import argparse
import logging
import logging.handlers
import os
import sys
from pathlib import Path

EXIT_NO_DISPLAY = 2
LOG_NAME = "gui.log"

#: What Qt's xcb platform plugin loads, with the Debian/Ubuntu package of each
#: (read off ``ldd`` of PySide6's ``libqxcb.so`` and ``libQt6XcbQpa.so``).
XCB_LIBRARIES = {
    "libxcb.so.1": "libxcb1", "libxcb-cursor.so.0": "libxcb-cursor0",
    "libxcb-icccm.so.4": "libxcb-icccm4", "libxcb-image.so.0": "libxcb-image0",
    "libxcb-keysyms.so.1": "libxcb-keysyms1", "libxcb-randr.so.0": "libxcb-randr0",
    "libxcb-render.so.0": "libxcb-render0", "libxcb-render-util.so.0": "libxcb-render-util0",
    "libxcb-shape.so.0": "libxcb-shape0", "libxcb-shm.so.0": "libxcb-shm0",
    "libxcb-sync.so.1": "libxcb-sync1", "libxcb-util.so.1": "libxcb-util1",
    "libxcb-xfixes.so.0": "libxcb-xfixes0", "libxcb-xkb.so.1": "libxcb-xkb1",
    "libxkbcommon.so.0": "libxkbcommon0", "libxkbcommon-x11.so.0": "libxkbcommon-x11-0",
}


def display_problem(environ=os.environ, platform: str = sys.platform) -> str | None:
    """Why no window can open here, or ``None`` when one can (or we cannot tell)."""
    if not platform.startswith("linux"):
        return None
    if environ.get("QT_QPA_PLATFORM") or environ.get("DISPLAY") or environ.get("WAYLAND_DISPLAY"):
        return None
    return ("subsidence-gui: no display: neither DISPLAY nor WAYLAND_DISPLAY is set. Start it "
            "from a desktop session (or over ssh -X), or set QT_QPA_PLATFORM=offscreen to run "
            "it without a screen.")


def uses_xcb(environ=os.environ, platform: str = sys.platform) -> bool:
    """Whether Qt will open its window through the X11 (xcb) platform plugin."""
    if not platform.startswith("linux"):
        return False
    chosen = environ.get("QT_QPA_PLATFORM", "")
    if chosen:
        return chosen.split(":")[0] == "xcb"
    wayland = environ.get("WAYLAND_DISPLAY") and environ.get("XDG_SESSION_TYPE") == "wayland"
    return bool(environ.get("DISPLAY")) and not wayland


def missing_libraries(names=XCB_LIBRARIES, load=None) -> list[str]:
    """The shared libraries of ``names`` that the dynamic loader cannot find."""
    import ctypes

    load = load or ctypes.CDLL
    missing = []
    for name in names:
        try:
            load(name)
        except OSError:
            missing.append(name)
    return missing


def platform_problem(environ=os.environ, platform: str = sys.platform, load=None) -> str | None:
    """Why Qt's xcb plugin would abort here (a one-line message), or ``None``.

    Qt aborts the process, printing at best a hint about ``xcb-cursor0``, when
    a library its X11 plugin needs is missing; this finds them first and names
    the packages that provide them.
    """
    if not uses_xcb(environ, platform):
        return None
    missing = missing_libraries(load=load)
    if not missing:
        return None
    packages = " ".join(XCB_LIBRARIES[name] for name in missing)
    return (f"subsidence-gui: cannot open a window: Qt's X11 (xcb) platform needs "
            f"{', '.join(missing)}, not installed here; on Debian/Ubuntu: sudo apt install "
            f"{packages} (see the README for other systems), or set QT_QPA_PLATFORM=offscreen "
            "to run without a screen.")


def state_dir(environ=os.environ, platform: str = sys.platform) -> Path:
    """Folder for the log file: ``SUBSIDENCE_STATE_DIR``, else the platform's user state folder."""
    if environ.get("SUBSIDENCE_STATE_DIR"):
        return Path(environ["SUBSIDENCE_STATE_DIR"])
    home = Path.home()
    if platform.startswith("win"):
        return Path(environ.get("LOCALAPPDATA", home / "AppData" / "Local")) / "subsidence"
    if platform == "darwin":
        return home / "Library" / "Logs" / "subsidence"
    return Path(environ.get("XDG_STATE_HOME", home / ".local" / "state")) / "subsidence"


def configure_logging(verbose: bool = False) -> Path | None:
    """Log to a rotating file in :func:`state_dir` and warnings to stderr.

    Returns the log file's path, or ``None`` when the folder cannot be created
    (the application then logs to stderr only).
    """
    root = logging.getLogger()
    root.setLevel(logging.DEBUG if verbose else logging.INFO)
    console = logging.StreamHandler()
    console.setLevel(logging.INFO if verbose else logging.WARNING)
    console.setFormatter(logging.Formatter("subsidence-gui: %(levelname)s: %(message)s"))
    root.addHandler(console)
    # laspy logs every LAZ backend it tries; the engine's own errors say what failed.
    logging.getLogger("laspy").setLevel(logging.WARNING)
    folder = state_dir()
    try:
        folder.mkdir(parents=True, exist_ok=True)
        handler = logging.handlers.RotatingFileHandler(folder / LOG_NAME, maxBytes=1_000_000,
                                                       backupCount=3, encoding="utf-8")
    except OSError as exc:
        logging.getLogger(__name__).warning("cannot write a log file in %s (%s)", folder, exc)
        return None
    handler.setFormatter(logging.Formatter(
        "%(asctime)s %(levelname)s %(threadName)s %(name)s: %(message)s"))
    root.addHandler(handler)
    return folder / LOG_NAME


def use_forkserver(platform: str = sys.platform) -> None:
    """Start the comparison's worker processes from a fork server, not by forking the window.

    Forking a process that runs Qt's and OpenMP's threads (the U-Net and CSF
    use OpenMP) can leave the child waiting forever on a lock some other
    thread held; a fork server forks from a clean single-threaded process.
    Linux only: macOS and Windows spawn by default.
    """
    import multiprocessing

    if platform.startswith("linux") and multiprocessing.get_start_method(allow_none=True) is None:
        multiprocessing.set_start_method("forkserver")


def make_application():
    """The QApplication, with the names QSettings files are stored under."""
    from PySide6.QtWidgets import QApplication

    app = QApplication.instance() or QApplication([sys.argv[0] if sys.argv else "subsidence"])
    app.setOrganizationName("subsidence")
    app.setApplicationName("subsidence")
    app.setApplicationDisplayName("Subsidence")
    return app


def create_window(log_path: Path | None):
    """The main window with the crash reporter installed as the exception hook."""
    from app.gui.dialogs import CrashReporter, install_excepthook
    from app.gui.mainwindow import MainWindow

    reporter = CrashReporter(log_path)
    install_excepthook(reporter)
    window = MainWindow(reporter=reporter)
    reporter.setParent(window)
    return window


def run_gui(project: str | Path | None = None, verbose: bool = False) -> int:
    """Open the window (and ``project``), run the event loop, return the exit status."""
    problem = display_problem() or platform_problem()
    if problem:
        print(problem, file=sys.stderr)
        return EXIT_NO_DISPLAY
    log_path = configure_logging(verbose)
    use_forkserver()
    app = make_application()
    window = create_window(log_path)
    window.show()
    if project is not None:
        from PySide6.QtCore import QTimer

        # After the first paint, so the window is on screen while the project loads.
        QTimer.singleShot(0, lambda: window.open_project(project))
    return app.exec()


def build_parser() -> argparse.ArgumentParser:
    """Arguments of ``subsidence-gui``."""
    parser = argparse.ArgumentParser(prog="subsidence-gui",
                                     description="The subsidence desktop application.")
    add_arguments(parser)
    return parser


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The GUI's arguments, shared with ``subsidence gui``."""
    parser.add_argument("project", nargs="?", type=Path,
                        help="a project file (.subsidence) to open")
    parser.add_argument("-v", "--verbose", action="store_true",
                        help="log engine messages to stderr too")


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``subsidence-gui`` script."""
    args = build_parser().parse_args(argv)
    return run_gui(args.project, args.verbose)


if __name__ == "__main__":
    sys.exit(main())
