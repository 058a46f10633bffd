"""Which epistemic uncertainty makes the U-Net's u honest: a per-cell measurement.

Usage: python bench/epistemic.py [--model resources/model/default.pt] [--seeds 5000000 5000001]
                                 [--size 30] [--passes 8] [--world synthetic|validation]

For each scene, both epochs become training-style images (``hdgauss`` and the
exact correction ``uni − ground``); every complete 204-cell crop on a 5 m grid
goes through the network in four ways:

- ``aleatoric``: one pass, ``u² = exp(y2)``;
- ``tta``: the 8 grid rotations and reflections, mean correction, ``u² = mean
  exp(y2) + variance of the corrections``;
- ``mc``: ``--passes`` passes with the network's dropout layers on;
- ``tta+mc``: both, one dropout draw per rotation.

Prints, per way and pooled over the scenes: the RMSE of the corrections, the
share of cells with ``|error| <= 1.96 u`` (95 % is honest), the share of cells
passing ``u < 15 cm`` and, of those, the share with ``|error| > 30 cm``
(confidently wrong), and the median u.
"""

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core.calibration import Z95, cell_errors  # noqa: E402
from core.config import PipelineConfig  # noqa: E402
from core.inference import frames  # noqa: E402
from core.network import load_checkpoint  # noqa: E402
from core.training import CropSampler, image_from_points, image_from_scene  # noqa: E402


def validation_images(seed: int, size: float, config: PipelineConfig) -> list:
    """Both epochs of a scene of the independent validation world, as images."""
    from validation.world import SCENARIOS, build

    name = sorted(SCENARIOS)[seed % len(SCENARIOS)]
    world = build(name, seed, size=size)
    return [image_from_points(world.points(epoch),
                              lambda x, y, e=epoch: world.ground(x, y, e), world.bounds,
                              config, f"{name} {epoch}") for epoch in (1, 2)]


def set_dropout(model, on: bool) -> None:
    """Switch the network's own dropout layers on (Monte-Carlo dropout) or off."""
    import torch

    for m in model.modules():
        if isinstance(m, torch.nn.Dropout):
            m.train(on)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", type=Path, default=Path("resources/model/default.pt"))
    p.add_argument("--seeds", type=int, nargs="+", default=[5_000_000, 5_000_001, 5_000_002])
    p.add_argument("--size", type=float, default=30.0)
    p.add_argument("--passes", type=int, default=8)
    p.add_argument("--world", choices=("synthetic", "validation"), default="synthetic")
    args = p.parse_args()
    import torch

    torch.manual_seed(0)
    config = PipelineConfig()
    model = load_checkpoint(args.model).model
    # Each way: the frames of its passes and whether dropout stays on.
    ways = {"aleatoric": (frames("none"), False), "tta": (frames("tta"), False),
            "mc": (frames("none") * args.passes, True), "tta+mc": (frames("tta"), True)}
    pooled = {w: [] for w in ways}
    for seed in args.seeds:
        if args.world == "synthetic":
            from core.synthetic import SceneSpec
            spec = SceneSpec.random(seed, size=args.size)
            images = [image_from_scene(spec, e, config) for e in (1, 2)]
        else:
            images = validation_images(seed, args.size, config)
        x, t = CropSampler(images, config, 1).grid_crops(100)
        for way, (ks, dropout) in ways.items():
            t0 = time.perf_counter()
            set_dropout(model, dropout)
            pooled[way].append(cell_errors(model, x, t, ks, config.max_correction))
            print(f"seed {seed} {way:9s} {len(x)} crops {time.perf_counter() - t0:5.1f} s",
                  flush=True)
    print("\n| way | RMSE m | within 1.96u % | pass u<15cm % | of those |err|>30cm % | median u m |")
    print("|---|---|---|---|---|---|")
    for way, parts in pooled.items():
        err = np.concatenate([a for a, _ in parts])
        u = np.concatenate([b for _, b in parts])
        passing = u < 0.15
        print(f"| {way} | {np.sqrt(np.mean(err ** 2)):.3f} | {100 * np.mean(np.abs(err) <= Z95 * u):.1f}"
              f" | {100 * passing.mean():.1f} | {100 * np.mean(np.abs(err[passing]) > 0.30):.2f}"
              f" | {np.median(u):.3f} |")


if __name__ == "__main__":
    main()
