"""How ATIN ground filtering time grows with the number of points.

Usage: python bench/atin_scaling.py [--points 100000 300000 1000000 3000000]
       [--density 25] [--noise 0.01] [--angle 10] [--distance 0.05]
       [--scene bumps|farmland] [--rebuild] [--qhull]

For each size, makes a synthetic cloud and runs ``core.atin.atin_ground``
once, printing points, iterations, seconds, points/s, the share of points
classified ground and how many of the true ground and of the off-ground
points (more than 5 cm up) were accepted.

Scenes (the area grows with the point count at a fixed density):

- ``bumps``: ground sloped 2 % and 1 % with long waves and Gaussian noise,
  a fifth of it under bushes (discs of 1-3 m radius, 0.3-1.5 m tall) and a
  few 8 m buildings 6 m tall;
- ``farmland``: ``core.synthetic`` (field strips, crops, hedges, trees; the
  vegetated epoch), at its own 800 points/m^2 unless ``--density`` is given.

``--rebuild`` also times each size with the whole TIN rebuilt by Qhull in
every iteration instead of the local re-triangulation (by making the local
update report failure, so that its fallback runs). ``--qhull`` times Qhull
alone: rebuilding a TIN of the ground points against adding one
iteration's points with ``Delaunay(..., incremental=True).add_points``.
"""

import argparse
import math
import time

import numpy as np
from scipy.spatial import Delaunay, cKDTree

from core import atin
from core.progress import Progress
from core.synthetic import Scene, SceneSpec

#: Height above the true ground (m) that makes a point off-ground.
OFF_GROUND = 0.05


def bumps(n: int, density: float, noise: float, seed: int = 0):
    """``x, y, z`` and true ground height of a sloped, bushy square of ``n`` points."""
    rng = np.random.default_rng(seed)
    side = math.sqrt(n / density)
    x, y = rng.random(n) * side, rng.random(n) * side
    ground = (180.0 + 0.02 * x + 0.01 * y + 0.4 * np.sin(x / 40.0) * np.cos(y / 55.0)
              + 0.1 * np.sin(x / 9.0 + y / 13.0))
    z = ground + rng.normal(0.0, noise, n)
    # Bushes over a fifth of the area: the cloud shows their tops.
    count = max(1, int(0.2 * side * side / (math.pi * 4.0)))
    centre = rng.random((count, 2)) * side
    radius, height = rng.uniform(1.0, 3.0, count), rng.uniform(0.3, 1.5, count)
    gap, nearest = cKDTree(centre).query(np.column_stack([x, y]))
    under = gap < radius[nearest]
    z[under] += height[nearest[under]] * rng.uniform(0.7, 1.0, under.sum())
    # A few flat-roofed buildings, 8 m square and 6 m tall.
    for bx, by in rng.random((max(1, int(side * side / 20_000)), 2)) * (side - 8.0):
        roof = (x >= bx) & (x < bx + 8.0) & (y >= by) & (y < by + 8.0)
        z[roof] = ground[roof] + 6.0 + rng.normal(0.0, noise, roof.sum())
    return x + 566_000.0, y + 244_000.0, z, ground


def farmland(n: int, density: float):
    """``x, y, z`` and true ground of a ``core.synthetic`` scene of about ``n`` points."""
    extent = math.sqrt(n / density)
    spec = SceneSpec(seed=3, size=max(extent - 16.0, 4.0), margin=8.0, density=density)
    scene = Scene(spec)
    x, y, z = scene.points(2)
    return x, y, z, scene.ground(x, y, 2)


def run(x, y, z, params, rebuild=False):
    """Filter once; return (iterations, seconds, ground mask).

    With ``rebuild`` the local re-triangulation reports failure, so that its
    fallback, a full Qhull rebuild, runs in every iteration.
    """
    local = atin._Tin._insert_locally
    if rebuild:
        atin._Tin._insert_locally = lambda *args: None
    steps = []
    start = time.perf_counter()
    try:
        mask = atin.atin_ground(x, y, z, params, Progress.of(lambda f, m: steps.append(f)))
    finally:
        atin._Tin._insert_locally = local
    return len(steps), time.perf_counter() - start, mask


def qhull_comparison(vertices: int, added: int) -> None:
    """Print Qhull rebuild vs incremental ``add_points`` for one iteration's points."""
    rng = np.random.default_rng(1)
    side = math.sqrt(vertices)
    xy = rng.random((vertices + added, 2)) * side
    start = time.perf_counter()
    Delaunay(xy)
    rebuild = time.perf_counter() - start
    tin = Delaunay(xy[:vertices], incremental=True)
    start = time.perf_counter()
    tin.add_points(xy[vertices:])
    incremental = time.perf_counter() - start
    tin.close()
    print(f"Qhull, {vertices:,} vertices + {added:,}: rebuild {rebuild:.2f} s, "
          f"incremental add_points {incremental:.2f} s")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, nargs="+",
                        default=[100_000, 300_000, 1_000_000, 3_000_000])
    parser.add_argument("--scene", choices=("bumps", "farmland"), default="bumps")
    parser.add_argument("--density", type=float, help="points per m^2 (bumps: 25, farmland: 800)")
    parser.add_argument("--noise", type=float, default=0.01, help="bumps: ground noise (m)")
    parser.add_argument("--angle", type=float, default=10.0, help="max angle (degrees)")
    parser.add_argument("--distance", type=float, default=0.05, help="max distance (m)")
    parser.add_argument("--rebuild", action="store_true",
                        help="also time a full Qhull rebuild in every iteration")
    parser.add_argument("--qhull", action="store_true",
                        help="time Qhull rebuild vs incremental add_points")
    args = parser.parse_args()
    params = atin.ATINParams(max_angle_deg=args.angle, max_distance=args.distance)
    density = args.density or (25.0 if args.scene == "bumps" else 800.0)
    if args.qhull:
        qhull_comparison(150_000, 3_000)
        qhull_comparison(150_000, 30_000)
    print(f"scene {args.scene}, {density:g} points/m^2, max angle {args.angle:g} deg, "
          f"max distance {args.distance:g} m")
    print(f"{'points':>10} {'iterations':>10} {'seconds':>8} {'points/s':>10} {'ground':>7} "
          f"{'true ground accepted':>20} {'off-ground accepted':>19}")
    for n in args.points:
        x, y, z, ground_z = (bumps(n, density, args.noise) if args.scene == "bumps"
                             else farmland(n, density))
        off = z - ground_z > OFF_GROUND
        for rebuild in (False, True) if args.rebuild else (False,):
            iterations, seconds, mask = run(x, y, z, params, rebuild)
            print(f"{x.size:>10,} {iterations:>10} {seconds:>8.1f} {x.size / seconds:>10,.0f} "
                  f"{mask.mean():>7.1%} {mask[~off].mean():>20.1%} {mask[off].mean():>19.2%}"
                  f"{' (full rebuild)' if rebuild else ''}")

if __name__ == "__main__":
    main()
