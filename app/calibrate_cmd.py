"""``subsidence calibrate``: fit a checkpoint's uncertainty factor on held-out synthetic scenes.

Runs the network over every complete patch of held-out scenes of the
training generator (seeds that training, its validation, the demo and the
benches do not use), as inference does for each epistemic mode, and finds the
factor that makes 95 % of the cells' errors fall within 1.96 u
(:mod:`core.calibration`). Writes a copy of the checkpoint whose training
record carries the factors under ``calibration``; runs then apply them.
The independent validation world (``validation/``) is never used here.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

#: First scene seed of calibration: apart from training (< 1e6), validation
#: (1e6), the demo (2e6), bench/model_quality (3e6) and bench/epistemic (5e6).
CALIBRATION_SEED_BASE = 4_000_000


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``calibrate`` on the CLI's subparsers."""
    from app.console import add_quiet_flags, number, path_argument

    p = subparsers.add_parser("calibrate", help="fit a model's uncertainty factor (u_scale)",
                              description=__doc__.splitlines()[0])
    p.add_argument("model", type=Path, help="U-Net checkpoint to calibrate")
    p.add_argument("--out", required=True, type=path_argument,
                   help="calibrated checkpoint to write")
    p.add_argument("--scenes", type=int, default=12, help="held-out scenes (default 12)")
    p.add_argument("--scene-size", type=number, default=40.0, help="scene side (m)")
    p.add_argument("--spacing", type=number, default=5.0,
                   help="grid of the patches in each scene (m, default 5)")
    p.add_argument("--workers", type=int, default=1, help="processes that build the scenes")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    add_quiet_flags(p)
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    """Run ``subsidence calibrate``."""
    from app.console import ConsoleProgress
    from core.calibration import calibrate
    from core.config import PipelineConfig
    from core.errors import OutputError, ParameterError
    from core.network import expected_convention, load_checkpoint, save_checkpoint
    from core.progress import Progress
    from core.synthetic import GENERATOR_VERSION, SceneSpec
    from core.training import CropSampler, synthetic_images

    if args.scenes < 1:
        raise ParameterError(f"--scenes must be at least 1, got {args.scenes}")
    if args.out.exists() and not args.overwrite:
        raise OutputError(f"{args.out} already exists; pass --overwrite to replace it")
    config = PipelineConfig(device="cpu")
    loaded = load_checkpoint(args.model, expect=expected_convention(config))
    progress = Progress.of(ConsoleProgress(enabled=not args.quiet))
    specs = [SceneSpec.random(CALIBRATION_SEED_BASE + i, size=args.scene_size)
             for i in range(args.scenes)]
    images = synthetic_images(specs, config, args.workers, progress.sub(0.0, 0.4))
    spacing = max(1, round(args.spacing / config.cell_size))
    crops, targets = CropSampler(images, config, 1).grid_crops(spacing)
    record = calibrate(loaded.model, crops, targets, config.max_correction,
                       progress=progress.sub(0.4, 1.0))
    training = {**loaded.training, "calibration": {
        **record, "fitted_on": {"generator_version": GENERATOR_VERSION,
                                "seeds": [specs[0].seed, specs[-1].seed],
                                "scene_size_m": args.scene_size, "patches": int(len(crops)),
                                "target_coverage": 0.95},
        "calibrated_from": loaded.identity}}
    save_checkpoint(args.out, loaded.model, training=training,
                    input_convention=loaded.input_convention, overwrite=args.overwrite)
    if not args.quiet:
        for mode, r in record.items():
            print(f"{mode}: u_scale {r['u_scale']:.3f}; coverage of 1.96 u "
                  f"{100 * r['coverage_before']:.1f} % -> {100 * r['coverage_after']:.1f} % "
                  f"over {r['cells']} cells", file=sys.stderr)
        print(f"wrote {args.out}", file=sys.stderr)
    return 0
