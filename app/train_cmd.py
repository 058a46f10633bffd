"""``subsidence train``: train the U-Net on synthetic scenes with the paper's procedure.

Every :class:`core.training.TrainingConfig` field is a flag whose default is
the paper's value. Training scenes use seeds ``seed_base .. seed_base + N - 1``
and validation scenes ``VALIDATION_SEED_BASE + i``, so evaluation on other
seeds is on scenes the network never saw.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from dataclasses import fields
from pathlib import Path

log = logging.getLogger("subsidence.train")

#: First seed of the validation scenes; training seeds stay below it.
VALIDATION_SEED_BASE = 1_000_000


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``train`` on the CLI's subparsers."""
    from core.training import TrainingConfig

    p = subparsers.add_parser("train", help="train the U-Net on synthetic scenes",
                              description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, type=Path,
                   help="folder for best.pt, last.pt, log.csv and curves.png")
    p.add_argument("--synthetic", type=int, default=100,
                   help="synthetic training scenes (two images each; default 100)")
    p.add_argument("--validation-synthetic", type=int, default=20,
                   help="synthetic validation scenes (default 20)")
    p.add_argument("--scene-size", type=float, default=40.0,
                   help="side of each synthetic region in metres (default 40)")
    p.add_argument("--seed-base", type=int, default=0, help="first training scene seed")
    p.add_argument("--cache", type=Path,
                   help="folder to keep the built training images in and reuse them from")
    p.add_argument("--workers", type=int, default=1, help="processes that build images")
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    p.add_argument("-q", "--quiet", action="store_true", help="print only errors")
    p.add_argument("-v", "--verbose", action="store_true", help="print engine log messages")
    defaults = TrainingConfig()
    for f in fields(TrainingConfig):
        value = getattr(defaults, f.name)
        p.add_argument("--" + f.name.replace("_", "-"), type=type(value), default=value,
                       help=f"(default {value})")
    p.set_defaults(func=run)
    return p


def _images(args, config, progress):
    """Build (or reuse from the cache) the training and validation images."""
    from core.synthetic import SceneSpec
    from core.training import load_images, save_images, synthetic_images

    sets = {"train": [SceneSpec.random(args.seed_base + i, size=args.scene_size)
                      for i in range(args.synthetic)],
            "validation": [SceneSpec.random(VALIDATION_SEED_BASE + i, size=args.scene_size)
                           for i in range(args.validation_synthetic)]}
    out = {}
    for name, specs in sets.items():
        key = {"scenes": len(specs), "first_seed": specs[0].seed if specs else None,
               "size": args.scene_size, "pipeline": config.to_dict()}
        cached = args.cache / f"{name}.npz" if args.cache else None
        stamp = args.cache / f"{name}.json" if args.cache else None
        if cached and cached.exists() and stamp.exists() and json.loads(stamp.read_text()) == key:
            out[name] = load_images(cached)
            log.info("reusing %d %s images from %s", len(out[name]), name, cached)
            continue
        out[name] = synthetic_images(specs, config, args.workers, progress)
        if cached:
            args.cache.mkdir(parents=True, exist_ok=True)
            save_images(cached, out[name])
            stamp.write_text(json.dumps(key))
    return out["train"], out["validation"], {k: [s.seed for s in v] for k, v in sets.items()}


def run(args: argparse.Namespace) -> int:
    """Run ``subsidence train``."""
    from app.cli import ConsoleProgress
    from core.config import PipelineConfig
    from core.errors import ParameterError
    from core.progress import Progress
    from core.training import TrainingConfig, train

    if args.synthetic < 1 or args.validation_synthetic < 1:
        raise ParameterError(
            f"--synthetic and --validation-synthetic must be at least 1, got {args.synthetic} "
            f"and {args.validation_synthetic}")
    tconfig = TrainingConfig(**{f.name: getattr(args, f.name) for f in fields(TrainingConfig)})
    config = PipelineConfig()
    progress = ConsoleProgress(enabled=not args.quiet, every_s=30.0)
    train_images, val_images, seeds = _images(args, config, Progress.of(progress))
    result = train(train_images, val_images, args.out, tconfig, config, resume=args.resume,
                   metadata={"data": "synthetic scenes (core.synthetic.SceneSpec.random)",
                             "scene_size_m": args.scene_size,
                             "train_seeds": [seeds["train"][0], seeds["train"][-1]],
                             "validation_seeds": [seeds["validation"][0],
                                                  seeds["validation"][-1]],
                             "command": sys.argv},
                   progress=progress)
    from core.figures import training_curves

    training_curves(args.out / "curves.png", result.log_csv)
    if not args.quiet:
        print(f"stopped ({result.stopped}) after {result.epochs} epochs, {result.iterations} "
              f"iterations; best validation loss {result.best_validation_loss:.4f} in "
              f"{result.best_checkpoint}", file=sys.stderr)
    return 0
