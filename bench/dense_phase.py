"""Dense against per-node inference with the shipped model on a held-out synthetic scene.

Usage: python bench/dense_phase.py [--seed 3000001] [--size 60] [--precision fp32]

At a 10 m node spacing (200 cells ≡ 8 mod 16) a node's 204-cell patch lies
on the dense pooling phase when its lattice indices are even, and is shifted
by 8 cells along x, y or both otherwise. For each of these four classes the
script prints the largest and median per-cell correction difference between
:func:`core.dense.predict_dense` and :func:`core.inference.predict_squares`,
and the node ``dz`` difference, with both methods' error against the scene's
true displacement.
"""

import argparse

import numpy as np
from pyproj import CRS

from core.config import PipelineConfig
from core.dense import DenseEpoch, node_displacement, predict_dense
from core.displacement import EpochCells, unet_displacement
from core.grid import Raster
from core.gridding import grid_lowest
from core.inference import load_model, predict_squares
from core.nodes import NodeSquares, make_nodes, read_region
from core.pipeline import raster_grid
from core.smoothing import network_input
from core.synthetic import Scene, SceneSpec


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=3_000_001)
    parser.add_argument("--size", type=float, default=60.0)
    parser.add_argument("--precision", default="fp32", choices=("fp32", "bf16"))
    args = parser.parse_args()
    config = PipelineConfig(device="cpu", precision=args.precision, epistemic="none")
    spec = SceneSpec.random(args.seed, size=args.size, margin=12.0, density=800.0)
    scene = Scene(spec)
    crs = CRS.from_user_input(spec.crs)
    nodes = make_nodes(read_region(spec.region_wkt, crs), config)
    grid = raster_grid(nodes, spec.bounds, config, crs)
    squares = NodeSquares.of(nodes, grid, config)
    loaded, device = load_model(None, config)

    patch_cells, dense_epochs, counts = [], [], []
    max_diff = []
    for epoch in (1, 2):
        uni = grid_lowest([scene.points(epoch)], grid)
        prepared = network_input(uni.z, config)
        clean, net_input = prepared.clean, prepared.hdgauss
        corr, logvar, _ = predict_squares(net_input, squares, squares.fits, loaded.model,
                                          config, device)
        patch_cells.append(EpochCells.build(squares.take(clean.values, np.nan), corr,
                                            logvar, config.max_correction))
        d_corr, d_logvar = predict_dense(Raster(net_input, grid), loaded.model, config, device)
        dense = DenseEpoch(clean, uni.count > 0, d_corr, d_logvar)
        dense_epochs.append(dense)
        counts.append((squares.take(uni.count, 0) > 0).sum(axis=1))
        max_diff.append(np.abs(squares.take(d_corr.values, np.nan) - corr))

    per_node = unet_displacement(nodes, *counts, tuple(patch_cells), config)
    from_dense = node_displacement(nodes, squares, *dense_epochs, config)
    truth = scene.node_truth(nodes.x, nodes.y)
    cells = np.concatenate(max_diff, axis=1)
    both = per_node.determined & from_dense.determined
    shift_x, shift_y = nodes.ix % 2 == 1, nodes.iy % 2 == 1
    print(f"seed {args.seed}, {args.size:g} m region, {len(nodes)} nodes at 10 m, "
          f"{args.precision}; determined per-node {per_node.determined.sum()}, "
          f"dense {from_dense.determined.sum()}, status differs at "
          f"{(per_node.status != from_dense.status).sum()}")
    print(f"{'pooling phase':<16} {'nodes':>5} {'|Δcorr| max':>12} {'median':>8} "
          f"{'|Δdz| max':>10} {'median':>8} {'RMSE node':>10} {'RMSE dense':>11}   (mm)")
    for label, mask in (("matched", ~shift_x & ~shift_y), ("x shifted 8", shift_x & ~shift_y),
                        ("y shifted 8", ~shift_x & shift_y), ("both shifted 8", shift_x & shift_y)):
        c = cells[mask]
        sel = mask & both
        ddz = np.abs(from_dense.dz[sel] - per_node.dz[sel]) * 1000
        err_node = np.sqrt(np.mean((per_node.dz[sel] - truth[sel]) ** 2)) * 1000
        err_dense = np.sqrt(np.mean((from_dense.dz[sel] - truth[sel]) ** 2)) * 1000
        print(f"{label:<16} {mask.sum():>5} {np.nanmax(c) * 1000:>12.3g} "
              f"{np.nanmedian(c) * 1000:>8.4f} {ddz.max():>10.3f} {np.median(ddz):>8.3f} "
              f"{err_node:>10.2f} {err_dense:>11.2f}")


if __name__ == "__main__":
    main()
