"""Quality of a U-Net checkpoint on synthetic scenes of seeds it never saw.

Usage: python bench/model_quality.py [--model resources/model/default.pt] [--scenes 6]
                                     [--first-seed 3000000] [--size 60]

For each scene (``SceneSpec.random``; training seeds are < 1e6 and validation
seeds 1e6 + i), runs the "w/o filtering" baseline and the U-Net once,
re-thresholds the U-Net at several ``ulim`` values, and evaluates every
variant against the true basin. Prints the pooled metrics per variant ranked
by TOPSIS (paper, 2.3), in the layout of the paper's tables.
"""

import argparse
import tempfile
from pathlib import Path

import numpy as np

from core import evaluation, pipeline
from core.config import PipelineConfig
from core.displacement import rethreshold
from core.synthetic import Scene, SceneSpec, write_scene

ULIMS = (0.10, 0.15, 0.20, 0.25, 0.30)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=None)
    parser.add_argument("--scenes", type=int, default=6)
    parser.add_argument("--first-seed", type=int, default=3_000_000)
    parser.add_argument("--size", type=float, default=60.0)
    args = parser.parse_args()
    errors: dict[str, list[np.ndarray]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for seed in range(args.first_seed, args.first_seed + args.scenes):
            spec = SceneSpec.random(seed, size=args.size, margin=12.0)
            paths = write_scene(Path(tmp) / str(seed), spec, compress=False)
            scene = Scene(spec)
            none = pipeline.run(paths["epoch1"], paths["epoch2"], paths["region"],
                                PipelineConfig(method="none")).displacement
            unet = pipeline.run(paths["epoch1"], paths["epoch2"], paths["region"],
                                PipelineConfig(method="unet"), model=args.model).displacement
            truth = evaluation.Reference(scene.node_truth(none.nodes.x, none.nodes.y),
                                         "truth", "exact")
            variants = {"w/o filtering": none}
            variants.update({f"U-Net, ulim = {round(u * 100)} cm": rethreshold(unet, u)
                             for u in ULIMS})
            line = []
            for label, d in variants.items():
                ev = evaluation.evaluate(d, truth, label=label)
                errors.setdefault(label, []).append(ev.error)
                line.append(f"{label.split(',')[0][:5]}{'' if d.ulim is None else round(d.ulim * 100)}"
                            f" {ev.metrics.rmse_cm:4.1f}/{ev.metrics.determined_pct:3.0f}/"
                            f"{ev.metrics.outliers_pct:3.0f}")
            print(f"seed {seed}: " + "  ".join(line), flush=True)
    rows = []
    for label, errs in errors.items():
        e = np.concatenate(errs)
        metrics = evaluation.compute_metrics(e, np.ones(e.size, dtype=bool))
        rows.append(evaluation.Variant(label, metrics))
    print(f"\npooled over {args.scenes} scenes (seeds {args.first_seed}..."
          f"{args.first_seed + args.scenes - 1}), RMSE / determined / outliers:")
    print("| Method and Parameters | RMSE [cm] | Determined [%] | Outliers [%] | TIndex |")
    print("|---|---|---|---|---|")
    for row in evaluation.table_rows(evaluation.rank_variants(rows)):
        print("| " + " | ".join(row) + " |")


if __name__ == "__main__":
    main()
