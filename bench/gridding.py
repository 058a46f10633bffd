"""Gridding throughput against laspy's bare decode of the same file.

Usage: python bench/gridding.py [--size 60] [--density 1000] [--keep DIR]

Writes one synthetic epoch as LAS and as LAZ, then times, on each file:
- laspy/lazrs bare decode: every chunk read and its scaled x, y, z taken;
- the engine: ``reading.read_points`` (header checks, clipping) folded into
  ``uni`` by ``gridding.UniAccumulator``.
Prints points/s for both and their ratio (1.0 = gridding is free).
"""

import argparse
import tempfile
import time
from pathlib import Path

import laspy

from core import reading
from core.config import PipelineConfig
from core.grid import GridSpec
from core.gridding import UniAccumulator
from core.synthetic import SceneSpec, epoch_points, write_las


def bare_decode(path: Path, chunk: int) -> int:
    n = 0
    with laspy.open(path) as f:
        for pts in f.chunk_iterator(chunk):
            # laspy scales lazily: taking x, y and z is the work any reader must do.
            pts.x, pts.y, pts.z
            n += len(pts)
    return n


def engine_grid(path: Path, grid: GridSpec, chunk: int) -> int:
    info = reading.inspect_cloud(path)
    acc = UniAccumulator(grid)
    for x, y, z in reading.read_points(info, bbox=grid.bounds, target_crs=info.horizontal_crs,
                                       chunk_points=chunk):
        acc.add(z, acc.cell_index(x, y))
    return acc.result().points


def best_of(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=float, default=60.0, help="region side (m)")
    parser.add_argument("--density", type=float, default=1000.0, help="points per m²")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--keep", type=Path, help="write the files here instead of a temp dir")
    args = parser.parse_args()
    config = PipelineConfig()
    spec = SceneSpec(size=args.size, margin=10.0, density=args.density)
    with tempfile.TemporaryDirectory() as tmp:
        folder = args.keep or Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        x, y, z = epoch_points(spec, 1)
        files = {"LAS": folder / "bench.las", "LAZ": folder / "bench.laz"}
        for path in files.values():
            write_las(path, x, y, z, spec.crs)
        grid = GridSpec.covering(x.min(), y.min(), x.max(), y.max(), config.cell_size,
                                 align=config.sparse_cell)
        print(f"{x.size:,} points, uni grid {grid.nrows} x {grid.ncols} cells, "
              f"chunks of {config.chunk_points:,}")
        for label, path in files.items():
            n = bare_decode(path, config.chunk_points)
            t_bare = best_of(lambda: bare_decode(path, config.chunk_points), args.repeat)
            t_eng = best_of(lambda: engine_grid(path, grid, config.chunk_points), args.repeat)
            print(f"{label}: laspy bare decode {n / t_bare / 1e6:6.2f} M points/s | "
                  f"read + grid {n / t_eng / 1e6:6.2f} M points/s | ratio {t_bare / t_eng:.2f}")


if __name__ == "__main__":
    main()
