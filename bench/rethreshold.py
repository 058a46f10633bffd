"""Time re-thresholding (the ulim slider) for many nodes from cached predictions.

Usage: python bench/rethreshold.py [--nodes 10000] [--repeat 50]

Prints the one-off cost of preparing the cache (sorting and the prefix
medians) and the cost of one re-threshold (goal: 5 ms for 10 000 nodes), and,
in the same run, the masked path it replaced (a pass over every cell per
call) and a masked ``np.nanmedian``, with the ratios.
"""

import argparse
import dataclasses
import time

import numpy as np

from core.config import PipelineConfig
from core.displacement import EpochCells, rethreshold, unet_displacement
from core.nodes import NodeGrid


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--nodes", type=int, default=10_000)
    parser.add_argument("--repeat", type=int, default=50)
    args = parser.parse_args()
    n, config = args.nodes, PipelineConfig()
    rng = np.random.default_rng(0)
    cells = config.output_cells ** 2

    def epoch():
        uni = 250 + rng.normal(scale=0.3, size=(n, cells))
        corr = rng.gamma(1.0, 0.2, size=(n, cells)).astype(np.float32)
        logvar = rng.normal(-3.5, 1.0, size=(n, cells)).astype(np.float32)
        return uni, corr, logvar

    raw = [epoch(), epoch()]
    t = time.perf_counter()
    pred = tuple(EpochCells.build(*r, config.max_correction) for r in raw)
    t_build = time.perf_counter() - t
    nodes = NodeGrid(np.arange(n), np.zeros(n, dtype=np.int64), 10.0, (0.0, 0.0), None)
    result = unet_displacement(nodes, np.full(n, cells), np.full(n, cells), pred, config)
    ulims = np.linspace(0.05, 0.5, args.repeat)
    t = time.perf_counter()
    for ulim in ulims:
        result = rethreshold(result, float(ulim))
    per = (time.perf_counter() - t) / args.repeat

    # The masked path over every cell, which the prefix medians replaced.
    masked = unet_displacement(nodes, np.full(n, cells), np.full(n, cells),
                               tuple(dataclasses.replace(p, prefix_median=None) for p in pred),
                               config)
    t = time.perf_counter()
    for ulim in ulims:
        masked = rethreshold(masked, float(ulim))
    per_masked = (time.perf_counter() - t) / args.repeat
    assert np.array_equal(masked.dz, result.dz, equal_nan=True)

    # The obvious alternative, for scale: a masked nanmedian over the raw cells.
    t = time.perf_counter()
    for (uni, corr, logvar) in raw:
        u = np.sqrt(np.exp(logvar))
        v = np.where((u < 0.2) & (np.abs(corr) <= 5), uni - corr, np.nan)
        np.nanmedian(v, axis=1)
    naive = time.perf_counter() - t

    print(f"nodes: {n}, cells per node: {cells}")
    print(f"cache build (once per run): {t_build * 1e3:.1f} ms")
    print(f"rethreshold: {per * 1e3:.2f} ms per call ({1 / per:.0f} updates/s)")
    print(f"masked path over every cell: {per_masked * 1e3:.2f} ms per call "
          f"(ratio {per_masked / per:.1f}x, same results)")
    print(f"masked np.nanmedian, same work: {naive * 1e3:.2f} ms (ratio {naive / per:.1f}x)")


if __name__ == "__main__":
    main()
