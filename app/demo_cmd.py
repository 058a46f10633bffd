"""``subsidence demo``: the whole method on a synthetic scene, against its truth.

Generates a farmland scene over a mining basin, runs the "w/o filtering"
baseline and the U-Net once, re-thresholds the U-Net at 15, 20 and 25 cm
(no further network pass), evaluates every variant against the scene's true
displacement, prints the paper-style TOPSIS table and writes all outputs and
figures. Needs nothing but the repository.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace

#: Seed of the demo scene: outside the training (< 1e6) and validation seeds.
DEMO_SEED = 2_000_000
#: Files of the written scene.
SCENE_FILES = ("epoch1.laz", "epoch2.laz", "region.geojson", "truth.json")
#: The ``ulim`` values the paper reports (m).
DEMO_ULIMS = (0.15, 0.20, 0.25)


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``demo`` on the CLI's subparsers."""
    p = subparsers.add_parser("demo", help="run the method on a synthetic scene and evaluate it",
                              description=__doc__.splitlines()[0])
    from app.console import add_model_flags, add_output_flags, number

    add_model_flags(p, epistemic=False)
    p.add_argument("--seed", type=int, default=DEMO_SEED, help="scene seed")
    p.add_argument("--size", type=number, default=60.0, help="side of the region (m)")
    add_output_flags(p)
    p.set_defaults(func=run)
    return p


def demo_spec(seed: int, size: float):
    """The demo scene: mixed crops over a 1.2 m basin centred in the region."""
    from core.synthetic import SceneSpec

    spec = SceneSpec.random(seed, size=size, margin=12.0)
    return replace(spec, vegetation=0.7, basin_depth=1.2, basin_radius=max(2 * size, 60.0),
                   basin_centre=spec.centre, density=max(spec.density, 600.0))


def run(args: argparse.Namespace) -> int:
    """Run ``subsidence demo``."""
    from app.console import ConsoleProgress
    from core import evaluation, pipeline
    from core.config import PipelineConfig
    from core.displacement import rethreshold
    from core.export import check_outputs, write_outputs
    from core.synthetic import Scene, write_scene

    out = args.out
    variants = ["none"] + [f"unet_{round(u * 100)}" for u in DEMO_ULIMS]
    for name in variants:
        check_outputs(out / name, args.overwrite)
    check_outputs(out / "evaluation", args.overwrite, evaluation.output_names(len(variants)))
    check_outputs(out / "scene", args.overwrite, SCENE_FILES)
    progress = ConsoleProgress(enabled=not args.quiet)
    spec = demo_spec(args.seed, args.size)
    progress(0.0, f"Writing the synthetic scene (seed {spec.seed})")
    paths = write_scene(out / "scene", spec)
    scene = Scene(spec)

    base = PipelineConfig(device=args.device)
    results = {"none": pipeline.run(paths["epoch1"], paths["epoch2"], paths["region"],
                                    replace(base, method="none"), progress=progress)}
    unet = pipeline.run(paths["epoch1"], paths["epoch2"], paths["region"],
                        replace(base, method="unet", ulim=DEMO_ULIMS[0]), model=args.model,
                        progress=progress)
    evaluations = []
    for name, ulim in zip(variants, (None, *DEMO_ULIMS)):
        res = results["none"] if ulim is None else unet
        disp = res.displacement if ulim is None else rethreshold(unet.displacement, ulim)
        record = {**res.record, "parameters": {**res.record["parameters"],
                                               **({"ulim": ulim} if ulim else {})},
                  "summary": disp.summary(), "command": sys.argv, "demo_seed": spec.seed}
        write_outputs(out / name, disp, res.crs, record, overwrite=args.overwrite)
        truth = evaluation.Reference(scene.node_truth(disp.nodes.x, disp.nodes.y),
                                     "synthetic truth (basin at the node)", "exact")
        evaluations.append(evaluation.evaluate(
            disp, truth, label=evaluation.default_label(disp.method, disp.ulim)))
    evaluation.write_evaluation(out / "evaluation", evaluations, overwrite=args.overwrite)
    print((out / "evaluation" / evaluation.TABLE_MD).read_text(encoding="utf-8"), end="")
    if not args.quiet:
        print(f"outputs in {out}", file=sys.stderr)
    return 0
