"""The ``subsidence gui [PROJECT]`` subcommand, for :mod:`app.cli` to register.

Kept apart from :mod:`app.cli` so the command line never imports Qt unless
the user asks for the window.
"""

from __future__ import annotations

import argparse


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add ``gui`` to the CLI's subparsers; its handler is :func:`run`."""
    from app.gui.main import add_arguments

    parser = subparsers.add_parser("gui", help="open the desktop application",
                                   description="Open the desktop application, optionally with "
                                               "a project file.")
    add_arguments(parser)
    parser.set_defaults(func=run)
    return parser


def run(args: argparse.Namespace) -> int:
    """Open the window; returns the exit status."""
    from app.gui.main import run_gui

    return run_gui(args.project, getattr(args, "verbose", False))
