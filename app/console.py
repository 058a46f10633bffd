"""What the ``subsidence`` subcommands share: console progress and the common flags.

Each flag that several subcommands take is declared here once, with one type
and one help text, so ``--spacing`` or ``--model`` mean the same everywhere.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from core.config import EPISTEMIC

#: Exit statuses: bad input (an engine error), an unexpected failure, an interrupt.
EXIT_ERROR = 2
EXIT_INTERNAL = 1
EXIT_INTERRUPTED = 130

class OneLineParser(argparse.ArgumentParser):
    """An argument parser whose errors are one line and exit 2, like the engine's.

    argparse would print the whole usage block first; a surveyor needs what was
    wrong and where to look.
    """

    def error(self, message: str):
        """Print ``subsidence: error: MESSAGE (see PROG --help)`` and exit 2."""
        self.exit(EXIT_ERROR, f"subsidence: error: {message} (see {self.prog} --help)\n")


def path_argument(text: str) -> Path:
    """A path given on the command line: never empty (an unset shell variable)."""
    if not text.strip():
        raise argparse.ArgumentTypeError(
            "expected a path, got an empty name (an unset shell variable?)")
    return Path(text)


class ConsoleProgress:
    """Prints a progress line on stderr when the stage changes or every few seconds.

    Best effort: when stderr cannot be written (a full disk, a closed pipe),
    progress goes quiet and the run goes on.
    """

    def __init__(self, enabled: bool, every_s: float = 2.0) -> None:
        self.enabled = enabled
        self.every_s = every_s
        self._stage = None
        self._last = 0.0

    def __call__(self, fraction: float, message: str) -> None:
        if not self.enabled:
            return
        stage = message.split(":")[0]
        now = time.monotonic()
        if stage != self._stage or now - self._last >= self.every_s:
            try:
                print(f"[{fraction * 100:5.1f} %] {message}", file=sys.stderr, flush=True)
            except (OSError, ValueError):
                self.enabled = False
            self._stage, self._last = stage, now


def number(text: str) -> float:
    """A finite float; range checks are the engine's, so their messages are uniform."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if value != value or value in (float("inf"), float("-inf")):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def add_quiet_flags(p: argparse.ArgumentParser) -> None:
    """``-q``/``--quiet`` and ``-v``/``--verbose``."""
    p.add_argument("-q", "--quiet", action="store_true", help="print only errors")
    p.add_argument("-v", "--verbose", action="store_true", help="print engine log messages")


def add_output_flags(p: argparse.ArgumentParser) -> None:
    """``--out`` (a folder), ``--overwrite`` and the quiet flags."""
    p.add_argument("--out", required=True, type=path_argument, help="output folder")
    p.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    add_quiet_flags(p)


def add_model_flags(p: argparse.ArgumentParser, epistemic: bool = True) -> None:
    """``--model``, ``--device`` and (for runs that threshold ``u``) ``--epistemic``."""
    p.add_argument("--model", type=Path, help="U-Net checkpoint (default: the shipped model)")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda, cuda:N or mps")
    if epistemic:
        p.add_argument("--epistemic", choices=EPISTEMIC, default="tta",
                       help="tta (default): also run each patch in the 8 grid rotations and "
                            "reflections and add the spread of their corrections to u; tta4: "
                            "the 4 rotations only (half the inference); none: one pass, u as "
                            "the network predicts it (8x faster inference)")


def add_crs_flags(p: argparse.ArgumentParser) -> None:
    """``--crs`` and ``--region-crs``, for inputs whose files carry no CRS."""
    p.add_argument("--crs", help="CRS of epochs whose files carry none, e.g. EPSG:2180")
    p.add_argument("--region-crs", help="CRS of the region polygon if its file has none")


def add_spacing(p: argparse.ArgumentParser, default: float = 10.0, what: str = "node") -> None:
    """``--spacing``: the node lattice's spacing in metres."""
    p.add_argument("--spacing", type=number, default=default,
                   help=f"{what} spacing in metres (default {default:g})")
