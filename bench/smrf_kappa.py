"""Cohen's kappa of SMRF (and CSF) ground masks against a labelled real ALS cloud.

Usage: python bench/smrf_kappa.py [--data DIR] [--timing-points N]

Filters PDAL's ``sample_nc.las`` (all points class 0) and scores the ground
mask against the labels of the same points in ``sample_c.las`` (ground =
class 2), for the paper's settings and a few variations. The files carry no
CRS, so they are read with laspy directly, not through ``core.reading``.
With ``--timing-points`` it also times both filters on a synthetic cloud of
that many points (0 skips).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import laspy
import numpy as np

from core.csf import CSFParams, csf_ground
from core.smrf import SMRFParams, smrf_ground

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "classified_als"

#: SMRF variations: the paper's settings (cell 0.5 m, window 18 m) with its
#: most frequent best slope (0.01) and its largest (0.15); windows wider than
#: the sample's ~70 m roof; the harmonic ZImin fill for comparison.
SMRF_RUNS = [
    SMRFParams(),
    SMRFParams(slope=0.15),
    SMRFParams(slope=0.15, max_window=40.0),
    SMRFParams(slope=0.01, max_window=80.0),
    SMRFParams(slope=0.15, max_window=80.0),
    SMRFParams(slope=0.15, max_window=80.0, cell=1.0),
    SMRFParams(slope=0.15, max_window=80.0, zimin_fill="harmonic"),
    SMRFParams(slope=0.15, max_window=80.0, elevation_threshold=0.5),
]
CSF_RUNS = [CSFParams(rigidness=r) for r in (1, 2, 3)]


def kappa(predicted: np.ndarray, truth: np.ndarray) -> float:
    """Cohen's kappa of two boolean labellings."""
    agree = float(np.mean(predicted == truth))
    p, t = float(predicted.mean()), float(truth.mean())
    chance = p * t + (1 - p) * (1 - t)
    return (agree - chance) / (1 - chance)


def describe(params) -> str:
    """The fields that differ from the class defaults, or ``defaults``."""
    default = type(params)()
    changed = [f"{k}={v}" for k, v in vars(params).items() if getattr(default, k) != v]
    return ", ".join(changed) or "defaults (paper)"


def synthetic(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``n`` points at 25 points/m^2 on gently sloping ground (1 cm noise) with
    2 m boxes 8 m wide every 40 m (4 % of the area), at projected coordinates
    of realistic size."""
    rng = np.random.default_rng(0)
    side = float(np.sqrt(n / 25.0))
    x, y = rng.uniform(0, side, n), rng.uniform(0, side, n)
    z = 250.0 + 0.005 * x + 0.003 * y + rng.normal(0, 0.01, n)
    z += np.where((x % 40 < 8) & (y % 40 < 8), 2.0, 0.0)
    return x + 500_000.0, y + 5_600_000.0, z


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=DATA)
    parser.add_argument("--timing-points", type=int, default=0)
    args = parser.parse_args()
    labelled = laspy.read(args.data / "pdal_sample_c.las")
    cloud = laspy.read(args.data / "pdal_sample_nc_unclassified.las")
    if not (np.array_equal(labelled.X, cloud.X) and np.array_equal(labelled.Y, cloud.Y)
            and np.array_equal(labelled.Z, cloud.Z)):
        raise SystemExit("the labelled and unlabelled files do not hold the same points")
    truth = np.asarray(labelled.classification) == 2
    x, y, z = (np.asarray(v, dtype=np.float64) for v in (cloud.x, cloud.y, cloud.z))
    print(f"{x.size} points, {truth.sum()} labelled ground (class 2), "
          f"bounds x {x.min():.2f}..{x.max():.2f}, y {y.min():.2f}..{y.max():.2f}")
    print("PDAL is not available here (no Debian package; PyPI's 'pdal' is only the Python "
          "bindings, which need the PDAL library), so PDAL's own filters.smrf kappa on this "
          "file could not be computed for comparison.")
    print(f"{'filter':6} {'kappa':>6} {'ground %':>8} {'time s':>7}  parameters")
    for method, runs in (("SMRF", SMRF_RUNS), ("CSF", CSF_RUNS)):
        for params in runs:
            start = time.perf_counter()
            ground = (smrf_ground if method == "SMRF" else csf_ground)(x, y, z, params)
            took = time.perf_counter() - start
            print(f"{method:6} {kappa(ground, truth):6.3f} {100 * ground.mean():8.1f} "
                  f"{took:7.2f}  {describe(params)}")
    if args.timing_points:
        x, y, z = synthetic(args.timing_points)
        for method, run in (("SMRF", smrf_ground), ("CSF", csf_ground)):
            start = time.perf_counter()
            ground = run(x, y, z)
            print(f"{method} on {x.size} synthetic points ({np.ptp(x):.0f} m square): "
                  f"{time.perf_counter() - start:.1f} s, {100 * ground.mean():.1f} % ground")


if __name__ == "__main__":
    main()
