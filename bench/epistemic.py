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

from core.config import PipelineConfig  # noqa: E402
from core.network import load_checkpoint  # noqa: E402
from core.training import CropSampler, TrainingImage, image_from_rasters, image_from_scene  # noqa: E402


def validation_images(seed: int, size: float, config: PipelineConfig) -> list[TrainingImage]:
    """Both epochs of a scene of the independent validation world, as images."""
    from core.grid import GridSpec
    from core.gridding import grid_lowest
    from core.outliers import remove_outliers
    from validation.world import SCENARIOS, build

    names = sorted(SCENARIOS)
    world = build(names[seed % len(names)], seed, size=size)
    out = []
    for epoch in (1, 2):
        x, y, z = world.points(epoch)
        grid = GridSpec.covering(*world.bounds, config.cell_size, align=config.sparse_cell)
        uni = grid_lowest([(x, y, z)], grid)
        clean = remove_outliers(uni.z, config).uni.values
        cols = (grid.col0 + np.arange(grid.ncols) + 0.5) * grid.res
        rows = (grid.row0 - np.arange(grid.nrows) + 0.5) * grid.res
        cx, cy = np.meshgrid(cols, rows)
        ref = world.ground(cx.ravel(), cy.ravel(), epoch).reshape(grid.shape)
        out.append(image_from_rasters(clean, ref, config, f"{names[seed % len(names)]} {epoch}"))
    return out


def forward(model, x, k: int, dropout: bool):
    """One pass over the crops ``x`` in dihedral frame ``k``, mapped back."""
    import torch

    def dihedral(t, k, inverse=False):
        if not inverse:
            t = torch.flip(t, dims=(-1,)) if k >= 4 else t
            return torch.rot90(t, k % 4, dims=(-2, -1))
        t = torch.rot90(t, -(k % 4), dims=(-2, -1))
        return torch.flip(t, dims=(-1,)) if k >= 4 else t

    for m in model.modules():
        if isinstance(m, torch.nn.Dropout):
            m.train(dropout)
    with torch.inference_mode():
        y = model(dihedral(torch.from_numpy(x), k)).float()
    return dihedral(y, k, inverse=True).numpy()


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
    ways = {"aleatoric": [(0, False)], "tta": [(k, False) for k in range(8)],
            "mc": [(0, True)] * args.passes, "tta+mc": [(k, True) for k in range(8)]}
    pooled = {w: [] for w in ways}
    for seed in args.seeds:
        if args.world == "synthetic":
            from core.synthetic import SceneSpec
            spec = SceneSpec.random(seed, size=args.size)
            images = [image_from_scene(spec, e, config) for e in (1, 2)]
        else:
            images = validation_images(seed, args.size, config)
        x, t = CropSampler(images, config, 1).grid_crops(100)
        for way, frames in ways.items():
            t0 = time.perf_counter()
            ys = np.stack([np.concatenate([forward(model, x[s:s + 16], k, d)
                                           for s in range(0, len(x), 16)]) for k, d in frames])
            corr = ys[:, :, 0].mean(0)
            var = np.exp(ys[:, :, 1]).mean(0) + ys[:, :, 0].var(0)
            keep = np.abs(t) <= config.max_correction
            pooled[way].append((corr[keep] - t[keep], np.sqrt(var[keep])))
            print(f"seed {seed} {way:9s} {len(x)} crops {time.perf_counter() - t0:5.1f} s",
                  flush=True)
    print("\n| way | RMSE m | within 1.96u % | pass u<15cm % | of those |err|>30cm % | median u m |")
    print("|---|---|---|---|---|---|")
    for way, parts in pooled.items():
        err = np.concatenate([a for a, _ in parts])
        u = np.concatenate([b for _, b in parts])
        passing = u < 0.15
        print(f"| {way} | {np.sqrt(np.mean(err ** 2)):.3f} | {100 * np.mean(np.abs(err) <= 1.96 * u):.1f}"
              f" | {100 * passing.mean():.1f} | {100 * np.mean(np.abs(err[passing]) > 0.30):.2f}"
              f" | {np.median(u):.3f} |")


if __name__ == "__main__":
    main()
