"""How poor the "w/o filtering" baseline is on the synthetic scenes.

Usage: python bench/baseline_scenes.py [--scenes 8] [--first-seed 3000000] [--size 60]

Runs method ``none`` on ``SceneSpec.random`` scenes and prints, per scene and
overall, RMSE without outliers, % determined and % outliers against the true
basin: the paper's no-filtering rows have RMSE 11-20 cm and 5-38 % outliers.
"""

import argparse
import tempfile
from pathlib import Path

import numpy as np

from core import evaluation, pipeline
from core.config import PipelineConfig
from core.synthetic import Scene, SceneSpec, write_scene


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=8)
    parser.add_argument("--first-seed", type=int, default=3_000_000)
    parser.add_argument("--size", type=float, default=60.0)
    args = parser.parse_args()
    errors = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in range(args.first_seed, args.first_seed + args.scenes):
            spec = SceneSpec.random(seed, size=args.size, margin=12.0)
            paths = write_scene(Path(tmp) / str(seed), spec, compress=False)
            d = pipeline.run(paths["epoch1"], paths["epoch2"], paths["region"],
                             PipelineConfig(method="none")).displacement
            truth = Scene(spec).node_truth(d.nodes.x, d.nodes.y)
            ev = evaluation.evaluate(d, evaluation.Reference(truth, "truth", "exact"))
            m = ev.metrics
            errors.append(ev.error)
            print(f"seed {seed}: RMSE {m.rmse_cm:5.1f} cm, determined {m.determined_pct:5.1f} %, "
                  f"outliers {m.outliers_pct:5.1f} %")
    e = np.concatenate(errors)
    ok = np.isfinite(e)
    out = np.abs(e[ok]) > 0.45
    rmse = np.sqrt(np.mean(e[ok][~out] ** 2)) * 100
    print(f"all {args.scenes} scenes: RMSE {rmse:.1f} cm, outliers {out.mean() * 100:.1f} %")


if __name__ == "__main__":
    main()
