"""``subsidence compare``: the paper's comparison of methods on one epoch pair.

Runs "w/o filtering", the U-Net at 15, 20 and 25 cm and the SMRF, CSF and
ATIN sweeps of section 2.2 (or the methods given), evaluates every variant
against the reference and ranks them by TOPSIS; writes the best variant of
each method as the paper's tables (Markdown, CSV), every variant's metrics,
class maps and an HTML page with the maps side by side.
"""

from __future__ import annotations

import argparse
import sys


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``compare`` on the CLI's subparsers."""
    from app.console import add_crs_flags, add_model_flags, add_output_flags, add_spacing
    from core.comparison import METHOD_NAMES

    p = subparsers.add_parser("compare", help="rank methods and parameter sweeps by TOPSIS",
                              description=__doc__.splitlines()[0])
    p.add_argument("epoch1", help="LAS/LAZ file of epoch 1")
    p.add_argument("epoch2", help="LAS/LAZ file of epoch 2")
    p.add_argument("--region", required=True, help="region polygon (GeoJSON, WKT, shapefile)")
    p.add_argument("--reference", required=True, metavar="zero|CSV|RASTER",
                   help="'zero' for a stable area, a CSV of node dz_m, or a raster")
    p.add_argument("--methods", default=",".join(METHOD_NAMES),
                   help=f"comma-separated subset of {','.join(METHOD_NAMES)} (default: all)")
    p.add_argument("--postfilter", choices=("iqr", "iqr-detrend"),
                   help="also rank every variant with the moving-window IQR post-filter "
                        "(iqr-detrend: on residuals from a plane fitted per window)")
    add_model_flags(p)
    add_spacing(p)
    p.add_argument("--workers", type=int, default=1, help="processes for the ground filters")
    add_crs_flags(p)
    add_output_flags(p)
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    """Run ``subsidence compare``."""
    from app.console import ConsoleProgress
    from core import comparison, evaluation
    from core.config import PipelineConfig
    from core.export import check_outputs
    from core.postfilter import IQRParams

    check_outputs(args.out, args.overwrite, ("table.md", "table.csv", "variants.csv",
                                             "comparison.json", "comparison.html"))
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    variants = comparison.default_variants(methods, postfilter=args.postfilter is not None)
    config = PipelineConfig(node_spacing=args.spacing, device=args.device,
                            epistemic=args.epistemic)
    comp = comparison.compare(args.epoch1, args.epoch2, args.region, args.reference, variants,
                              config, model=args.model, crs=args.crs,
                              region_crs=args.region_crs, workers=args.workers,
                              postfilter_params=IQRParams(detrend=args.postfilter == "iqr-detrend"),
                              progress=ConsoleProgress(enabled=not args.quiet))
    comparison.write_comparison(args.out, comp, overwrite=args.overwrite)
    print("| " + " | ".join(evaluation.TABLE_HEADER) + " |")
    print("|---|---|---|---|---|")
    for row in evaluation.table_rows(comp.best):
        print("| " + " | ".join(row) + " |")
    if not args.quiet:
        print(f"outputs in {args.out}", file=sys.stderr)
    return 0
