"""What the test-time frames cost: U-Net runs with ``--epistemic tta4`` and ``tta`` against one pass.

Usage: python bench/epistemic_cost.py [--size 150] [--density 400] [--seed 6000000]

Writes one synthetic scene (a ``size`` m square region, LAS), runs the
engine on it with ``epistemic="none"``, ``"tta4"`` and ``"tta"`` in the same
process, and prints the time of each stage and the ratios of the totals to
the one pass (the goal is at most 3×: issue 16).
"""

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core import pipeline  # noqa: E402
from core.config import PipelineConfig  # noqa: E402
from core.synthetic import SceneSpec, write_scene  # noqa: E402

STAGES = ("grid", "outliers", "smoothing", "inference")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size", type=float, default=150.0)
    p.add_argument("--density", type=float, default=400.0)
    p.add_argument("--seed", type=int, default=6_000_000)
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        spec = SceneSpec.random(args.seed, size=args.size, margin=12.0, density=args.density)
        paths = write_scene(Path(tmp), spec, compress=False)
        totals = {}
        for mode in ("none", "tta4", "tta"):
            t0 = time.perf_counter()
            result = pipeline.run(paths["epoch1"], paths["epoch2"], paths["region"],
                                  PipelineConfig(epistemic=mode))
            totals[mode] = time.perf_counter() - t0
            t = result.record["timings_s"]
            stages = {s: sum(v for k, v in t.items() if k.startswith(s)) for s in STAGES}
            print(f"{mode}: total {totals[mode]:.1f} s; " + ", ".join(
                f"{s} {v:.1f} s" for s, v in stages.items()) +
                f"; {len(result.displacement.nodes)} nodes", flush=True)
    for mode in ("tta4", "tta"):
        print(f"{mode} / none: {totals[mode] / totals['none']:.2f}x "
              f"({args.size:g} m region, {args.density:g} points/m², seed {args.seed})")


if __name__ == "__main__":
    main()
