"""The ``subsidence`` command line.

Engine errors print as one line on stderr and exit with status 2; an
interrupted run exits 130; anything unexpected prints one line (the traceback
only with ``--debug``) and exits 1. This module imports no Qt.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import tempfile
from pathlib import Path

from app.console import EXIT_ERROR, EXIT_INTERNAL, EXIT_INTERRUPTED, OneLineParser
from core.errors import SubsidenceError

log = logging.getLogger("subsidence.cli")


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every subcommand."""
    parser = OneLineParser(
        prog="subsidence",
        description="Vertical ground displacement between two UAV point-cloud epochs.")
    parser.add_argument("--debug", action="store_true",
                        help="show tracebacks of unexpected errors")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    from app import (calibrate_cmd, compare_cmd, demo_cmd, evaluate_cmd, run_cmd, synth_cmd,
                     train_cmd)
    from app.gui import command as gui_cmd

    run_cmd.add_parser(sub)
    calibrate_cmd.add_parser(sub)
    compare_cmd.add_parser(sub)
    demo_cmd.add_parser(sub)
    evaluate_cmd.add_parser(sub)
    gui_cmd.add_parser(sub)
    synth_cmd.add_parser(sub)
    train_cmd.add_parser(sub)
    return parser


def _isolate_native_stderr() -> Path | None:
    """Keep native libraries' stderr writes (e.g. Rust panic reports) off the terminal.

    Python's ``sys.stderr`` moves to a duplicate of the terminal, and file
    descriptor 2, which native code writes to directly, goes to a temporary
    file; ``--debug`` prints that file at exit. Does nothing when ``sys.stderr``
    is not file descriptor 2 (e.g. under a test's capture).
    """
    try:
        if sys.stderr.fileno() != 2:
            return None
    except (AttributeError, OSError, ValueError):
        return None
    sys.stderr.flush()
    terminal = os.dup(2)
    fd, path = tempfile.mkstemp(prefix="subsidence-native-", suffix=".log")
    os.dup2(fd, 2)
    os.close(fd)
    sys.stderr = os.fdopen(terminal, "w", buffering=1, encoding=sys.stderr.encoding,
                           errors="backslashreplace")
    return Path(path)


def _report_native_stderr(path: Path | None, show: bool) -> None:
    if path is None:
        return
    text = path.read_text(errors="replace").strip()
    if show and text:
        print(f"subsidence: native library output:\n{text}", file=sys.stderr)
    path.unlink(missing_ok=True)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``subsidence`` script; returns the exit status."""
    # Before the subcommands' imports: an interrupt there is one line too.
    previous = _interrupt_on_signals()
    try:
        try:
            args = build_parser().parse_args(argv)
        except KeyboardInterrupt:
            print(INTERRUPTED, file=sys.stderr)
            return EXIT_INTERRUPTED
        native = _isolate_native_stderr()
        try:
            return _dispatch(args)
        finally:
            _report_native_stderr(native, args.debug)
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


#: What an interrupted command prints.
INTERRUPTED = ("subsidence: interrupted (runs leave no partial output; training keeps last.pt "
               "for --resume)")
#: Signals that unwind like Ctrl-C: a batch system's stop or ``kill``, and a closed terminal.
_STOP_SIGNALS = ("SIGTERM", "SIGHUP")


def _raise_interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def _interrupt_on_signals() -> dict:
    """Make SIGTERM and SIGHUP unwind like Ctrl-C.

    The run then removes its scratch files and partial outputs on the way
    out instead of dying where it stands. Returns the previous handlers (none
    outside the main thread, where handlers cannot be installed).
    """
    import threading

    if threading.current_thread() is not threading.main_thread():
        return {}
    return {sig: signal.signal(sig, _raise_interrupt)
            for sig in (getattr(signal, name, None) for name in _STOP_SIGNALS) if sig is not None}


def _dispatch(args: argparse.Namespace) -> int:
    """Configure logging, run the subcommand and map failures to exit statuses."""
    level = logging.WARNING
    if getattr(args, "quiet", False):
        level = logging.ERROR
    elif getattr(args, "verbose", False) or args.debug:
        level = logging.INFO if not args.debug else logging.DEBUG
    logging.basicConfig(level=level, format="subsidence: %(levelname)s: %(message)s")
    if level > logging.INFO:
        # laspy logs each LAZ backend it tries and drops; our own error says what failed.
        logging.getLogger("laspy").setLevel(logging.CRITICAL)
    try:
        return args.func(args)
    except SubsidenceError as exc:
        print(f"subsidence: error: {_one_line(exc)}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print(INTERRUPTED, file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as exc:  # the last line of defence: one line, never a traceback
        if args.debug:
            raise
        print(f"subsidence: internal error: {type(exc).__name__}: {_one_line(exc)} "
              "(rerun with --debug for the traceback)", file=sys.stderr)
        return EXIT_INTERNAL


if __name__ == "__main__":
    sys.exit(main())
