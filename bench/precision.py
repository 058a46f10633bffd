"""bf16 against fp32 inference with the shipped model on a held-out synthetic scene.

Usage: python bench/precision.py [--seed 3000001] [--size 40]

Prints the largest node displacement difference, the nodes whose status
differs, and the inference time of each precision (same machine, same run).
"""

import argparse
import tempfile
from pathlib import Path

import numpy as np

from core.config import PipelineConfig
from core.pipeline import run
from core.synthetic import SceneSpec, write_scene


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=3_000_001)
    parser.add_argument("--size", type=float, default=40.0)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        paths = write_scene(Path(tmp), SceneSpec.random(args.seed, size=args.size, margin=12.0),
                            compress=False)
        res = {p: run(paths["epoch1"], paths["epoch2"], paths["region"],
                      PipelineConfig(precision=p)) for p in ("fp32", "bf16")}
    a, b = res["fp32"].displacement, res["bf16"].displacement
    both = a.determined & b.determined
    diff = np.abs(a.dz[both] - b.dz[both])
    t = {p: sum(v for k, v in r.record["timings_s"].items() if k.startswith("inference"))
         for p, r in res.items()}
    print(f"nodes {len(a.nodes)}, determined fp32 {a.determined.sum()}, bf16 {b.determined.sum()}, "
          f"status differs at {(a.status != b.status).sum()}")
    print(f"max |dz(bf16) - dz(fp32)| = {diff.max() * 1000:.2f} mm, "
          f"median {np.median(diff) * 1000:.2f} mm")
    print(f"inference fp32 {t['fp32']:.2f} s, bf16 {t['bf16']:.2f} s "
          f"(ratio {t['fp32'] / t['bf16']:.2f})")


if __name__ == "__main__":
    main()
