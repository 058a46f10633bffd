"""``subsidence train``: train the U-Net with the paper's procedure.

Every :class:`core.training.TrainingConfig` field is a flag whose default is
the paper's value, and so is every :class:`core.targets.TargetConfig` field
(the reference ground of real data). Training scenes use seeds
``seed_base .. seed_base + N - 1`` and validation scenes
``VALIDATION_SEED_BASE + i``, so evaluation on other seeds is on scenes the
network never saw. ``--real MANIFEST`` adds images made from real UAV epochs
and ALS or raster references (the manifest's format is in :mod:`core.targets`);
its ``split`` column sends a set to training or validation, and
``--synthetic 0 --validation-synthetic 0`` trains on real data alone.
``--relief ALS...`` lays a share (``--relief-share``, half by default) of the
synthetic scenes on the real ground relief of those ALS files
(:mod:`core.relief`) instead of procedural waves.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from dataclasses import asdict, fields
from pathlib import Path

log = logging.getLogger("subsidence.train")

#: First seed of the validation scenes; training seeds stay below it.
VALIDATION_SEED_BASE = 1_000_000


def _classes(text: str) -> tuple[int, ...]:
    """``"2,6"`` as ``(2, 6)``; range checks are the engine's."""
    try:
        return tuple(int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated LAS classes such as 2,6, got {text!r}") from None


def _config_flags(p: argparse.ArgumentParser, cls) -> None:
    """One flag per field of a config dataclass, its default the field's."""
    defaults = cls()
    for f in fields(cls):
        value = getattr(defaults, f.name)
        kind = _classes if isinstance(value, tuple) else type(value)
        shown = ",".join(map(str, value)) if isinstance(value, tuple) else value
        p.add_argument("--" + f.name.replace("_", "-"), type=kind, default=value,
                       help=f"(default {shown})")


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``train`` on the CLI's subparsers."""
    from app.console import number, path_argument
    from core.targets import TargetConfig
    from core.training import TrainingConfig

    p = subparsers.add_parser("train", help="train the U-Net on synthetic scenes and real data",
                              description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, type=path_argument,
                   help="folder for best.pt, last.pt, log.csv and curves.png")
    p.add_argument("--synthetic", type=int, default=100,
                   help="synthetic training scenes (two images each; default 100)")
    p.add_argument("--validation-synthetic", type=int, default=20,
                   help="synthetic validation scenes (default 20)")
    p.add_argument("--scene-size", type=float, default=40.0,
                   help="side of each synthetic region in metres (default 40)")
    p.add_argument("--seed-base", type=int, default=0, help="first training scene seed")
    p.add_argument("--relief", type=Path, nargs="+", metavar="ALS",
                   help="ALS LAS/LAZ files with classified ground (class 2) and a CRS in "
                        "metres: synthetic scenes lie on their detrended relief, shifted, "
                        "rotated and scaled; unusable files are skipped with a warning")
    p.add_argument("--relief-share", type=number, default=0.5,
                   help="share of synthetic scenes on real relief when --relief is given "
                        "(default 0.5)")
    p.add_argument("--real", type=Path, metavar="MANIFEST",
                   help="CSV of real training sets: columns uav, reference (ALS LAS/LAZ or a "
                        "ground raster), and optionally rtk, dsm, region, bbox, split "
                        "(train/validation), crs; see core/targets.py")
    p.add_argument("--cache", type=Path,
                   help="folder to keep the built training images in and reuse them from")
    p.add_argument("--workers", type=int, default=1, help="processes that build images")
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    p.add_argument("--init", type=Path, metavar="CHECKPOINT",
                   help="start from this checkpoint's weights (fine-tuning, e.g. the shipped "
                        "model on your own data) instead of random ones")
    p.add_argument("-q", "--quiet", action="store_true", help="print only errors")
    p.add_argument("-v", "--verbose", action="store_true", help="print engine log messages")
    _config_flags(p, TrainingConfig)
    _config_flags(p, TargetConfig)
    p.set_defaults(func=run)
    return p


def _cached(cache: Path | None, names: tuple[str, ...], key: dict, build):
    """Images (and a JSON-able note) built by ``build()``, or reused from ``cache``.

    ``build`` returns ``({name: images}, note)``. The cache holds one
    ``NAME.npz`` per name, a stamp ``NAMES[0].json`` holding ``key``, and the
    note, when there is one, in ``NAMES[0].note.json``.
    """
    from core.training import load_images, save_images

    if cache:
        stamp = cache / f"{names[0]}.json"
        note_file = cache / f"{names[0]}.note.json"
        files = {n: cache / f"{n}.npz" for n in names}
        if stamp.exists() and all(f.exists() for f in files.values()) \
                and json.loads(stamp.read_text()) == key:
            log.info("reusing %s images from %s", "/".join(names), cache)
            note = json.loads(note_file.read_text()) if note_file.exists() else None
            return {n: load_images(f) for n, f in files.items()}, note
    images, note = build()
    if cache:
        cache.mkdir(parents=True, exist_ok=True)
        for n, f in files.items():
            save_images(f, images[n])
        if note is not None:
            note_file.write_text(json.dumps(note))
        stamp.write_text(json.dumps(key))
    return images, note


def _file_facts(sets) -> list:
    """Path, size and modification time of every file a manifest names (the cache key)."""
    paths = sorted({str(p) for s in sets for p in (s.uav, s.reference, s.rtk, s.dsm, s.region)
                    if isinstance(p, Path)})
    return [[p, Path(p).stat().st_size, Path(p).stat().st_mtime_ns] for p in paths]


def relief_files(paths, share: float = 0.5) -> list[str]:
    """The usable ``--relief`` files (absolute paths); warns about each skipped one.

    Raises
    ------
    ParameterError
        ``share`` is outside [0, 1], or files were given and none is usable.
    """
    from core.errors import ParameterError
    from core.relief import usable

    if not 0 <= share <= 1:
        raise ParameterError(f"--relief-share must be in [0, 1], got {share!r}")
    if not paths:
        return []
    kept, refused = usable(paths)
    for _, reason in refused:      # each reason names its file
        log.warning("relief file skipped: %s", reason)
    if not kept:
        raise ParameterError(f"none of the {len(refused)} --relief files can give a relief: "
                             f"{refused[0][1]}")
    return kept


def _relief_facts(files: list[str]) -> list:
    """Path, size and modification time of each relief file (part of the cache key)."""
    return [[f, Path(f).stat().st_size, Path(f).stat().st_mtime_ns] for f in files]


def _images(args, manifest, config, targets, progress):
    """Build (or reuse from the cache) the training and validation images."""
    from core.synthetic import GENERATOR_VERSION, SceneSpec
    from core.targets import images_of_sets
    from core.training import image_settings, synthetic_images

    relief = getattr(args, "relief_files", [])
    relief_share = getattr(args, "relief_share", 0.5)
    sets = {"train": [SceneSpec.random(args.seed_base + i, size=args.scene_size,
                                       relief_files=relief, relief_share=relief_share)
                      for i in range(args.synthetic)],
            "validation": [SceneSpec.random(VALIDATION_SEED_BASE + i, size=args.scene_size,
                                            relief_files=relief, relief_share=relief_share)
                           for i in range(args.validation_synthetic)]}
    out = {}
    share = progress.sub(0.0, 0.5 if manifest else 1.0)
    for name, specs in sets.items():
        if not specs:
            out[name] = []
            continue
        key = {"scenes": len(specs), "first_seed": specs[0].seed, "size": args.scene_size,
               "generator": GENERATOR_VERSION, "pipeline": image_settings(config)}
        if relief:
            # Only with --relief, so caches built without it stay valid.
            key["relief"] = {"files": _relief_facts(relief), "share": relief_share}

        def scenes(specs=specs, name=name):
            return {name: synthetic_images(specs, config, args.workers, share)}, None

        out[name] = _cached(args.cache, (name,), key, scenes)[0][name]
    reports = None
    if manifest:
        key = {"manifest": str(args.real.resolve()), "text": args.real.read_text("utf-8-sig"),
               "files": _file_facts(manifest), "targets": asdict(targets),
               "pipeline": image_settings(config)}

        def build():
            images, notes = images_of_sets(manifest, config, targets, progress.sub(0.5, 1.0))
            return {"real_train": images["train"], "real_validation": images["validation"]}, notes

        got, reports = _cached(args.cache, ("real_train", "real_validation"), key, build)
        out["train"] = out["train"] + got["real_train"]
        out["validation"] = out["validation"] + got["real_validation"]
    return out["train"], out["validation"], {k: [s.seed for s in v] for k, v in sets.items()}, \
        reports


def _metadata(args, targets, seeds, reports) -> dict:
    """What the checkpoint records about the training data."""
    data, meta = [], {"command": sys.argv}
    if seeds["train"] or seeds["validation"]:
        from core.synthetic import GENERATOR_VERSION

        data.append("synthetic scenes (core.synthetic.SceneSpec.random)")
        meta.update(scene_size_m=args.scene_size, generator_version=GENERATOR_VERSION,
                    train_seeds=[seeds["train"][0], seeds["train"][-1]] if seeds["train"] else [],
                    validation_seeds=([seeds["validation"][0], seeds["validation"][-1]]
                                      if seeds["validation"] else []))
        if getattr(args, "relief_files", None):
            meta.update(relief_files=args.relief_files, relief_share=args.relief_share)
    if reports is not None:
        data.append(f"real data of {args.real} (core.targets)")
        meta["real"] = {"manifest": str(args.real), "targets": asdict(targets), "sets": reports}
    meta["data"] = " + ".join(data)
    return meta


def run(args: argparse.Namespace) -> int:
    """Run ``subsidence train``."""
    from app.console import ConsoleProgress
    from core.config import PipelineConfig
    from core.errors import ParameterError
    from core.progress import Progress
    from core.targets import TargetConfig, read_manifest
    from core.training import TrainingConfig, train

    if args.synthetic < 0 or args.validation_synthetic < 0:
        raise ParameterError(
            f"--synthetic and --validation-synthetic must be at least 0, got {args.synthetic} "
            f"and {args.validation_synthetic}")
    tconfig = TrainingConfig(**{f.name: getattr(args, f.name) for f in fields(TrainingConfig)})
    targets = TargetConfig(**{f.name: getattr(args, f.name) for f in fields(TargetConfig)})
    manifest = read_manifest(args.real) if args.real else []
    for split, scenes, flag in (("train", args.synthetic, "--synthetic"),
                                ("validation", args.validation_synthetic,
                                 "--validation-synthetic")):
        if not scenes and not any(s.split == split for s in manifest):
            raise ParameterError(
                f"no {split} images: {flag} is 0 and no --real manifest row has split {split}")
    args.relief_files = relief_files(args.relief, args.relief_share)
    config = PipelineConfig()
    progress = ConsoleProgress(enabled=not args.quiet, every_s=30.0)
    train_images, val_images, seeds, reports = _images(args, manifest, config, targets,
                                                       Progress.of(progress))
    result = train(train_images, val_images, args.out, tconfig, config, resume=args.resume, init=args.init,
                   metadata=_metadata(args, targets, seeds, reports), progress=progress)
    from core.figures import training_curves

    training_curves(args.out / "curves.png", result.log_csv)
    if not args.quiet:
        print(f"stopped ({result.stopped}) after {result.epochs} epochs, {result.iterations} "
              f"iterations; best validation loss {result.best_validation_loss:.4f} in "
              f"{result.best_checkpoint}", file=sys.stderr)
    return 0
