"""``subsidence synth``: write a synthetic two-epoch farmland scene with its truth.

The scene is that of :mod:`core.synthetic`: both epochs as LAZ (or LAS) with a
CRS, the region polygon, ``truth.json`` (the scene's parameters) and
``truth.csv``, the true ground of each epoch and the true displacement at
every node of the region, usable as ``--reference`` by ``evaluate`` and
``compare``. The same seed and settings always give the same scene.
``--relief ALS...`` lays the scene on the real ground relief of one of those
ALS files (picked, placed, turned and scaled by the seed), as ``train
--relief`` does for a share of its scenes.
"""

from __future__ import annotations

import argparse
import csv
import shutil
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

#: Files ``synth`` writes.
TRUTH_CSV = "truth.csv"


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``synth`` on the CLI's subparsers."""
    from app.console import add_output_flags, add_spacing, number

    p = subparsers.add_parser("synth", help="write a synthetic two-epoch scene and its truth",
                              description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=0, help="scene seed (default 0)")
    p.add_argument("--size", type=number, default=40.0, help="side of the square region (m)")
    p.add_argument("--margin", type=number, default=12.0, help="data beyond the region (m)")
    p.add_argument("--random", action="store_true",
                   help="draw density, slope, crops, holes, trees and basin from the seed "
                        "(otherwise the generator's defaults)")
    p.add_argument("--density", type=number, help="points per m² per epoch")
    p.add_argument("--basin-depth", type=number, help="largest subsidence (m, positive down)")
    p.add_argument("--vegetation", type=number, help="share of cropped strips, 0..1")
    p.add_argument("--relief", type=Path, nargs="+", metavar="ALS",
                   help="ALS LAS/LAZ files with classified ground and a CRS in metres: the "
                        "terrain takes the detrended relief of one of them instead of "
                        "procedural waves; unusable files are skipped with a warning")
    add_spacing(p, what="truth.csv's node")
    p.add_argument("--las", action="store_true", help="write uncompressed LAS instead of LAZ")
    add_output_flags(p)
    p.set_defaults(func=run)
    return p


def scene_spec(args: argparse.Namespace):
    """The scene the arguments describe."""
    from app.train_cmd import relief_files
    from core.synthetic import SceneSpec, draw_relief

    spec = (SceneSpec.random(args.seed, size=args.size, margin=args.margin) if args.random
            else SceneSpec(seed=args.seed, size=args.size, margin=args.margin))
    fixed = {k: getattr(args, k) for k in ("density", "basin_depth", "vegetation")
             if getattr(args, k) is not None}
    if getattr(args, "relief", None):
        fixed.update(draw_relief(args.seed, relief_files(args.relief), share=1.0))
    return replace(spec, **fixed)


def write_truth_csv(path: Path, spec, region_path: Path, spacing: float) -> int:
    """Write the true ground and displacement at every node; return the node count."""
    from pyproj import CRS

    from core.config import PipelineConfig
    from core.nodes import make_nodes, read_region
    from core.synthetic import Scene

    scene = Scene(spec)
    nodes = make_nodes(read_region(region_path, CRS.from_user_input(spec.crs)),
                       PipelineConfig(node_spacing=spacing))
    x, y = nodes.x, nodes.y
    columns = (nodes.ids, x, y, scene.ground(x, y, 1), scene.ground(x, y, 2),
               scene.node_truth(x, y))
    with open(path, "w", newline="", encoding="utf-8") as f:
        writer = csv.writer(f)
        writer.writerow(["node_id", "x", "y", "ground1_m", "ground2_m", "dz_m"])
        for row in zip(*columns):
            writer.writerow([row[0], f"{row[1]:.3f}", f"{row[2]:.3f}",
                             *(f"{v:.4f}" for v in row[3:])])
    return len(nodes)


def run(args: argparse.Namespace) -> int:
    """Run ``subsidence synth``."""
    from core.export import check_outputs, write_atomically
    from core.synthetic import write_scene

    spec = scene_spec(args)
    ext = "las" if args.las else "laz"
    names = (f"epoch1.{ext}", f"epoch2.{ext}", "region.geojson", "truth.json", TRUTH_CSV)
    check_outputs(args.out, args.overwrite, names)
    with tempfile.TemporaryDirectory(prefix="subsidence-synth-") as tmp:
        paths = write_scene(Path(tmp), spec, compress=not args.las)
        n = write_truth_csv(Path(tmp) / TRUTH_CSV, spec, paths["region"], args.spacing)
        written = write_atomically(
            args.out, {name: (lambda p, src=Path(tmp) / name: shutil.copyfile(src, p))
                       for name in names}, args.overwrite)
    if not args.quiet:
        on = f" on the relief of {spec.relief_file}" if spec.relief_file else ""
        print(f"scene seed {spec.seed}, {spec.size:g} m region{on}, {n} nodes in {TRUTH_CSV}; "
              f"wrote {', '.join(str(p) for p in written)}", file=sys.stderr)
    return 0
