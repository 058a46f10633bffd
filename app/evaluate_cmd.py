"""``subsidence evaluate``: accuracy of run results against a reference, and their ranking.

Reads each result folder of ``subsidence run`` (``displacement.csv`` and
``run.json``), compares it with the reference (zero, a CSV of node values or
a raster), and writes ``evaluation.csv``, ``metrics.json``, class maps and an
error-density plot; with several results also ``table.md`` and ``table.csv``
ranked by TOPSIS (paper, 2.3). Engine errors print as one line on stderr and
return status 2, like the other subcommands. This module imports no Qt.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from app.console import EXIT_ERROR, add_output_flags
from core.errors import SubsidenceError



def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``evaluate`` subcommand to ``subparsers`` and return its parser."""
    parser = subparsers.add_parser(
        "evaluate", help="assess results against a reference and rank them (TOPSIS)",
        description="Compare the node displacements of one or more `subsidence run` output "
                    "folders with a reference, write per-node errors, metrics and figures, "
                    "and rank several results by TOPSIS as in the paper's Tables 2 and 3.")
    parser.add_argument("results", nargs="+", type=Path, metavar="RESULT_DIR",
                        help="output folder of `subsidence run`; repeat to compare variants")
    parser.add_argument("--reference", required=True, metavar="zero|CSV|RASTER",
                        help="'zero' for a stable area; a CSV with dz_m and node_id (or x, y); "
                             "or a raster (e.g. GeoTIFF) of reference dz in metres, sampled "
                             "bilinearly at the nodes (a file named zero: ./zero)")
    parser.add_argument("--label", action="append", metavar="NAME",
                        help="method and parameters of a result for the tables; give once per "
                             "RESULT_DIR, in order (default: from its run.json, e.g. "
                             "'U-Net, ulim = 20 cm')")
    add_output_flags(parser)
    parser.set_defaults(func=run)
    return parser


def _line(variant) -> str:
    m = variant.metrics
    tindex = f", TIndex {variant.tindex:.3f}" if math.isfinite(variant.tindex) else ""
    return (f"{variant.label}: RMSE {m.rmse_cm:.1f} cm, determined {m.determined_pct:.1f} %, "
            f"outliers {m.outliers_pct:.1f} % ({m.n_determined} of {m.n_reference} nodes with "
            f"a reference){tindex}")


def _evaluate(args: argparse.Namespace) -> int:
    from core import evaluation
    from core.errors import ParameterError
    from core.export import check_outputs

    if args.label is not None and len(args.label) != len(args.results):
        raise ParameterError(
            f"--label was given {len(args.label)} time(s) for {len(args.results)} result "
            "folder(s); give it once per RESULT_DIR, or not at all")
    pairs = []
    for folder in args.results:
        result = evaluation.read_result(folder)
        pairs.append((result, evaluation.load_reference(args.reference, result.nodes,
                                                        result.crs)))
    by_cover = any(ref.land_cover is not None for _, ref in pairs)
    check_outputs(args.out, args.overwrite,
                  evaluation.output_names(len(args.results), by_cover))
    evaluations = []
    for k, (result, reference) in enumerate(pairs):
        label = args.label[k] if args.label else evaluation.default_label(result.method,
                                                                          result.ulim)
        evaluations.append(evaluation.evaluate(result, reference, label=label))
    written, ranked = evaluation.write_evaluation(args.out, evaluations, args.overwrite)
    if not args.quiet:
        for variant in ranked:
            print(_line(variant))
        for ev in evaluations:
            worst = evaluation.worst_land_cover(evaluation.metrics_by_land_cover(ev))
            if worst is not None:
                print(f"{ev.label}: worst land cover {worst.land_cover}, median error "
                      f"{100 * worst.median_error_m:+.1f} cm over {worst.metrics.n_determined} "
                      "determined nodes")
        print(f"wrote {', '.join(str(p) for p in written)}", file=sys.stderr)
    return 0


def run(args: argparse.Namespace) -> int:
    """``subsidence evaluate``; returns the exit status (2 on engine errors)."""
    try:
        return _evaluate(args)
    except SubsidenceError as exc:
        print(f"subsidence: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return EXIT_ERROR
