"""``subsidence run``: node displacements between two epochs, written as CSV, GeoTIFF and JSON."""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

from app.console import (ConsoleProgress, add_crs_flags, add_model_flags, add_output_flags,
                         add_spacing, number)
from core.config import METHODS, PRECISIONS


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``run`` on the CLI's subparsers."""
    run = subparsers.add_parser("run", help="compute node displacements between two epochs",
                                description=__doc__.splitlines()[0])
    run.add_argument("epoch1", nargs="?", help="LAS/LAZ file of epoch 1")
    run.add_argument("epoch2", nargs="?", help="LAS/LAZ file of epoch 2")
    run.add_argument("--region", help="region polygon: GeoJSON, WKT, shapefile or GeoPackage "
                                      "(a path, or inline WKT)")
    run.add_argument("--demo", action="store_true",
                     help="run on the built-in synthetic demo scene instead of files")
    run.add_argument("--method", choices=METHODS, default="unet",
                     help="unet (the paper's algorithm), none (no filtering), or the ground "
                          "filters smrf, csf, atin with their paper defaults; default unet")
    run.add_argument("--ulim", type=number, default=0.20,
                     help="uncertainty limit in metres (default 0.20)")
    add_spacing(run)
    run.add_argument("--origin", type=number, nargs=2, metavar=("X", "Y"),
                     default=(0.0, 0.0), help="a point of the node lattice (default 0 0)")
    add_model_flags(run)
    run.add_argument("--batch-size", type=int, default=32, help="patches per forward pass")
    run.add_argument("--precision", choices=PRECISIONS, default="fp32",
                     help="network arithmetic; bf16 is faster on AMX CPUs and recent GPUs, "
                          "fp16 on GPUs")
    add_crs_flags(run)
    run.add_argument("--postfilter", choices=("iqr", "iqr-detrend"),
                     help="drop salt-and-pepper outliers with the moving-window IQR filter "
                          "(150 m windows, 10 m step; paper, Discussion); iqr-detrend judges "
                          "the residuals from a plane fitted in each window")
    scale = run.add_argument_group("large surveys (method unet)")
    scale.add_argument("--tile-size", type=number, metavar="METRES",
                       help="process the nodes in tiles of this side; 0 for one tile (default: "
                            "one tile while the raster fits in memory, else 150 m tiles)")
    scale.add_argument("--halo", type=number, default=10.0, metavar="METRES",
                       help="context beyond the margin of each tile (default 10; gaps narrower "
                            "than this are filled exactly as untiled)")
    scale.add_argument("--workers", type=int, metavar="N",
                       help="tiles processed in parallel (default: the machine's cores)")
    scale.add_argument("--scheduler", metavar="ADDRESS",
                       help="run the tiles on Dask: a scheduler address such as "
                            "tcp://host:8786, or 'local' for a LocalCluster")
    scale.add_argument("--dense", type=number, metavar="METRES",
                       help="dense mode: also run the U-Net over whole tiles and write "
                            "displacement_dense.tif, the displacement of blocks of this side "
                            "(1 m up to 10 m) over the whole region")
    scale.add_argument("--scratch", type=Path, metavar="DIR",
                       help="folder for the tiled run's scratch rasters (default: the system's "
                            "temporary folder)")
    add_output_flags(run)
    run.set_defaults(func=run_command)
    return run


def _demo_inputs(tmp: Path) -> tuple[Path, Path, Path]:
    from core.synthetic import SceneSpec, write_scene

    paths = write_scene(tmp, SceneSpec())
    return paths["epoch1"], paths["epoch2"], paths["region"]


def run_command(args: argparse.Namespace) -> int:
    """Run ``subsidence run``."""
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
