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
import time
from pathlib import Path

from core.config import EPISTEMIC, METHODS, PRECISIONS
from core.errors import SubsidenceError

log = logging.getLogger("subsidence.cli")

EXIT_ERROR = 2
EXIT_INTERNAL = 1
EXIT_INTERRUPTED = 130


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


class ConsoleProgress:
    """Prints a progress line on stderr when the stage changes or every few seconds."""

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
            print(f"[{fraction * 100:5.1f} %] {message}", file=sys.stderr, flush=True)
            self._stage, self._last = stage, now


def _number(text: str) -> float:
    """A finite float; range checks are the engine's, so their messages are uniform."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if value != value or value in (float("inf"), float("-inf")):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every subcommand."""
    parser = argparse.ArgumentParser(
        prog="subsidence",
        description="Vertical ground displacement between two UAV point-cloud epochs.")
    parser.add_argument("--debug", action="store_true",
                        help="show tracebacks of unexpected errors")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    run = sub.add_parser("run", help="compute node displacements between two epochs",
                         description="Compute node displacements between two LAS/LAZ epochs "
                                     "and write displacement.csv, displacement.tif and run.json.")
    run.add_argument("epoch1", nargs="?", help="LAS/LAZ file of epoch 1")
    run.add_argument("epoch2", nargs="?", help="LAS/LAZ file of epoch 2")
    run.add_argument("--region", help="region polygon: GeoJSON, WKT, shapefile or GeoPackage "
                                      "(a path, or inline WKT)")
    run.add_argument("--out", required=True, type=Path, help="output folder")
    run.add_argument("--demo", action="store_true",
                     help="run on the built-in synthetic demo scene instead of files")
    run.add_argument("--method", choices=METHODS, default="unet",
                     help="unet (the paper's algorithm), none (no filtering), or the ground "
                          "filters smrf, csf, atin with their paper defaults; default unet")
    run.add_argument("--ulim", type=_number, default=0.20,
                     help="uncertainty limit in metres (default 0.20)")
    run.add_argument("--spacing", type=_number, default=10.0,
                     help="node spacing in metres (default 10)")
    run.add_argument("--origin", type=_number, nargs=2, metavar=("X", "Y"),
                     default=(0.0, 0.0), help="a point of the node lattice (default 0 0)")
    run.add_argument("--model", type=Path, help="U-Net checkpoint (default: the shipped model)")
    run.add_argument("--device", default="auto", help="auto, cpu, cuda, cuda:N or mps")
    run.add_argument("--batch-size", type=int, default=32, help="patches per forward pass")
    run.add_argument("--precision", choices=PRECISIONS, default="fp32",
                     help="network arithmetic; bf16 is faster on AMX CPUs and recent GPUs, "
                          "fp16 on GPUs")
    run.add_argument("--epistemic", choices=EPISTEMIC, default="tta",
                     help="tta (default): also run each patch in the 8 grid rotations and "
                          "reflections and add the spread of their corrections to u; none: one "
                          "pass, u as the network predicts it (8x faster inference)")
    run.add_argument("--crs", help="CRS of epochs whose files carry none, e.g. EPSG:2180")
    run.add_argument("--region-crs", help="CRS of the region polygon if its file has none")
    run.add_argument("--postfilter", choices=("iqr", "iqr-detrend"),
                     help="drop salt-and-pepper outliers with the moving-window IQR filter "
                          "(150 m windows, 10 m step; paper, Discussion); iqr-detrend judges "
                          "the residuals from a plane fitted in each window")
    scale = run.add_argument_group("large surveys (method unet)")
    scale.add_argument("--tile-size", type=_number, metavar="METRES",
                       help="process the nodes in tiles of this side; 0 for one tile (default: "
                            "one tile while the raster fits in memory, else 150 m tiles)")
    scale.add_argument("--halo", type=_number, default=10.0, metavar="METRES",
                       help="context beyond the margin of each tile (default 10; gaps narrower "
                            "than this are filled exactly as untiled)")
    scale.add_argument("--workers", type=int, metavar="N",
                       help="tiles processed in parallel (default: the machine's cores)")
    scale.add_argument("--scheduler", metavar="ADDRESS",
                       help="run the tiles on Dask: a scheduler address such as "
                            "tcp://host:8786, or 'local' for a LocalCluster")
    scale.add_argument("--dense", type=_number, metavar="METRES",
                       help="dense mode: also run the U-Net over whole tiles and write "
                            "displacement_dense.tif, the displacement of blocks of this side "
                            "(1 m up to 10 m) over the whole region")
    scale.add_argument("--scratch", type=Path, metavar="DIR",
                       help="folder for the tiled run's scratch rasters (default: the system's "
                            "temporary folder)")
    run.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    run.add_argument("-q", "--quiet", action="store_true", help="print only errors")
    run.add_argument("-v", "--verbose", action="store_true", help="print engine log messages")
    run.set_defaults(func=cmd_run)

    from app import calibrate_cmd, compare_cmd, demo_cmd, evaluate_cmd, synth_cmd, train_cmd
    from app.gui import command as gui_cmd

    calibrate_cmd.add_parser(sub)
    compare_cmd.add_parser(sub)
    demo_cmd.add_parser(sub)
    evaluate_cmd.add_parser(sub)
    gui_cmd.add_parser(sub)
    synth_cmd.add_parser(sub)
    train_cmd.add_parser(sub)
    return parser


def _demo_inputs(tmp: Path) -> tuple[Path, Path, Path]:
    from core.synthetic import SceneSpec, write_scene

    paths = write_scene(tmp, SceneSpec())
    return paths["epoch1"], paths["epoch2"], paths["region"]


def cmd_run(args: argparse.Namespace) -> int:
    """``subsidence run``."""
    from core import pipeline
    from core.config import PipelineConfig
    from core.errors import ParameterError
    from core.export import DENSE_TIFF_NAME, OUTPUT_NAMES, check_outputs, write_outputs
    from core.tiling import Tiling

    config = PipelineConfig(method=args.method, ulim=args.ulim, node_spacing=args.spacing,
                            node_origin=tuple(args.origin), device=args.device,
                            batch_size=args.batch_size, precision=args.precision,
                            epistemic=args.epistemic)
    tiling = Tiling(tile_size=args.tile_size, halo=args.halo, workers=args.workers,
                    scheduler=args.scheduler, scratch=args.scratch)
    names = OUTPUT_NAMES + ((DENSE_TIFF_NAME,) if args.dense is not None else ())
    check_outputs(args.out, args.overwrite, names)
    if args.demo:
        if args.epoch1 or args.epoch2 or args.region:
            raise ParameterError("--demo takes no epoch files and no --region")
    elif not (args.epoch1 and args.epoch2 and args.region):
        raise ParameterError("give EPOCH1 EPOCH2 and --region REGION (or --demo)")
    progress = ConsoleProgress(enabled=not args.quiet)
    with tempfile.TemporaryDirectory(prefix="subsidence-demo-") as tmp:
        if args.demo:
            progress(0.0, "Writing the synthetic demo scene")
            epoch1, epoch2, region = _demo_inputs(Path(tmp))
        else:
            epoch1, epoch2, region = args.epoch1, args.epoch2, args.region
        result = pipeline.run(epoch1, epoch2, region, config, model=args.model, crs=args.crs,
                              region_crs=args.region_crs, tiling=tiling, dense=args.dense,
                              progress=progress)
        displacement = result.displacement
        record = {**result.record, "command": sys.argv, "demo": bool(args.demo)}
        if args.postfilter is not None:
            from dataclasses import asdict

            from core.postfilter import IQRParams, postfilter_displacement

            params = IQRParams(detrend=args.postfilter == "iqr-detrend")
            displacement = postfilter_displacement(displacement, params)
            record["postfilter"] = {"name": "iqr", **asdict(params)}
            record["summary"] = displacement.summary()
        written = write_outputs(args.out, displacement, result.crs, record,
                                overwrite=args.overwrite,
                                dense=result.dense.dz if result.dense is not None else None)
    if not args.quiet:
        summary = record["summary"]
        parts = ", ".join(f"{k} {v}" for k, v in summary.items() if k != "nodes")
        print(f"{summary['nodes']} nodes ({parts}); wrote {', '.join(str(p) for p in written)}",
              file=sys.stderr)
    return 0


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
    parser = build_parser()
    args = parser.parse_args(argv)
    native = _isolate_native_stderr()
    previous = _interrupt_on_sigterm()
    try:
        return _dispatch(args)
    finally:
        _report_native_stderr(native, args.debug)
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _raise_interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def _interrupt_on_sigterm():
    """Make SIGTERM (a batch system's stop, ``kill``) unwind like Ctrl-C.

    The run then removes its scratch files and partial outputs on the way
    out instead of dying where it stands. Returns the previous handler, or
    ``None`` outside the main thread, where handlers cannot be installed.
    """
    import threading

    if threading.current_thread() is not threading.main_thread():
        return None
    return signal.signal(signal.SIGTERM, _raise_interrupt)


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
        print("subsidence: interrupted (runs leave no partial output; training keeps last.pt "
              "for --resume)", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as exc:  # the last line of defence: one line, never a traceback
        if args.debug:
            raise
        print(f"subsidence: internal error: {type(exc).__name__}: {_one_line(exc)} "
              "(rerun with --debug for the traceback)", file=sys.stderr)
        return EXIT_INTERNAL


if __name__ == "__main__":
    sys.exit(main())
