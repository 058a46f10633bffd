"""Quality of a U-Net checkpoint on the independent validation world, per scene and land cover.

Usage: python bench/validation_quality.py [--model resources/model/default.pt]
           [--scenarios all] [--seeds 0] [--size 50] [--spacing 5] [--density 400]
           [--epistemic tta none] [--figure reliability.png]

The scenes come from ``validation/`` (written apart from ``core/synthetic.py``
and never used for training or tuning). For each scene it runs "w/o
filtering" and the U-Net once per epistemic mode, re-thresholds the U-Net at
every ``ulim`` of :data:`ULIMS`, evaluates against the world's true ground
displacement at the nodes, and prints:

- per scene, the TOPSIS-best U-Net ``ulim`` (ranked with no filtering, as in
  the paper) with RMSE / determined / outliers, and no filtering's figures;
- the median error of determined nodes per land cover at that ``ulim``;
- pooled over all scenes, the paper's table at every ``ulim``;
- the calibration of the cells' ``u``: the share of cells with
  ``|error| <= 1.96 u`` (95 % is honest), overall and per land cover, and the
  share of cells that pass ``ulim`` 15 cm while wrong by more than 30 cm.

``--figure`` writes a reliability diagram (observed RMS error against
predicted ``u``, and observed coverage against nominal).
"""

import argparse
import sys
import tempfile
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core import evaluation, pipeline  # noqa: E402
from core.calibration import Z95  # noqa: E402
from core.config import PipelineConfig  # noqa: E402
from core.displacement import combined_uncertainty, rethreshold  # noqa: E402
from validation.world import SCENARIOS, build, write  # noqa: E402

ULIMS = (0.05, 0.075, 0.10, 0.125, 0.15, 0.20, 0.25, 0.30)
CELLS = 20
CELL = 0.05


def square_cells(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centres of the 400 cells of each node's square, in the order of ``NodeSquares.take``.

    Rows run north to south, columns west to east; the node is the square's centre.
    """
    k = np.arange(CELLS) - CELLS // 2
    ky, kx = (a.ravel() for a in np.meshgrid(k, k, indexing="ij"))
    return (x[:, None] + CELL / 2 + kx[None, :] * CELL,
            y[:, None] - CELL / 2 - ky[None, :] * CELL)


def node_covers(world, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Each node's reporting class: the dominant cover of the epoch with taller vegetation."""
    cx, cy = square_cells(x, y)
    shape = cx.shape
    covers, heights = [], []
    for epoch in (1, 2):
        covers.append(np.asarray(world.cover(cx.ravel(), cy.ravel(), epoch)).reshape(shape))
        heights.append(np.asarray(world.vegetation_height(cx.ravel(), cy.ravel(), epoch))
                       .reshape(shape).mean(axis=1))
    out = []
    for i in range(len(x)):
        row = covers[int(heights[1][i] > heights[0][i])][i]
        names, counts = np.unique(row, return_counts=True)
        out.append(str(names[np.argmax(counts)]))
    return np.array(out, dtype=object)


def cell_errors(world, result) -> dict:
    """Per-cell correction errors and ``u`` of both epochs, with each cell's land cover."""
    d = result.displacement
    cx, cy = square_cells(d.nodes.x, d.nodes.y)
    parts = defaultdict(list)
    for epoch, cells in enumerate(d.predictions, start=1):
        truth = cells.uni - world.ground(cx.ravel(), cy.ravel(), epoch).reshape(cx.shape)
        u = combined_uncertainty(cells.log_variance, cells.epistemic, cells.u_scale)
        ok = np.isfinite(cells.correction) & np.isfinite(truth) & (np.abs(cells.correction) <= 5)
        parts["error"].append((cells.correction - truth)[ok])
        parts["u"].append(u[ok])
        parts["cover"].append(np.asarray(world.cover(cx[ok], cy[ok], epoch), dtype=object))
    return {k: np.concatenate(v) for k, v in parts.items()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", type=Path, default=None)
    p.add_argument("--scenarios", nargs="+", default=["all"])
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--size", type=float, default=50.0)
    p.add_argument("--spacing", type=float, default=5.0)
    p.add_argument("--density", type=float, default=400.0,
                   help="points/m² of epoch 1 (the issue's held-out scenes had 400); 0 draws "
                        "it from the world's 100-3000 (below about 300 the paper's 50 %% rule "
                        "leaves most nodes undetermined)")
    p.add_argument("--epistemic", nargs="+", default=["tta", "none"])
    p.add_argument("--figure", type=Path, default=None)
    args = p.parse_args()
    names = sorted(SCENARIOS) if args.scenarios == ["all"] else args.scenarios
    pooled = defaultdict(list)              # label -> node errors
    covers_of = defaultdict(list)           # label -> node land covers
    cells = {mode: defaultdict(list) for mode in args.epistemic}
    best_rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in names:
            for seed in args.seeds:
                world = build(name, seed, size=args.size, density=args.density or None)
                paths = write(world, Path(tmp) / f"{name}_{seed}", compress=False)
                base = PipelineConfig(node_spacing=args.spacing)
                none = pipeline.run(paths["epoch1"], paths["epoch2"], paths["region"],
                                    base.replace(method="none")).displacement
                truth = world.node_truth(none.nodes.x, none.nodes.y)
                ref = evaluation.Reference(truth, "validation world", "exact", 0,
                                           node_covers(world, none.nodes.x, none.nodes.y))
                variants = {"w/o filtering": none}
                for mode in args.epistemic:
                    res = pipeline.run(paths["epoch1"], paths["epoch2"], paths["region"],
                                       base.replace(method="unet", epistemic=mode),
                                       model=args.model)
                    for k, v in cell_errors(world, res).items():
                        cells[mode][k].append(v)
                    for u in ULIMS:
                        variants[f"U-Net {mode}, ulim = {100 * u:g} cm"] = rethreshold(
                            res.displacement, u)
                evs = {label: evaluation.evaluate(d, ref, label=label)
                       for label, d in variants.items()}
                for label, ev in evs.items():
                    pooled[label].append(ev.error)
                    covers_of[label].append(ref.land_cover)
                ranked = evaluation.rank_variants(
                    [evaluation.Variant(label, ev.metrics) for label, ev in evs.items()])
                for mode in args.epistemic:
                    best = next(v for v in ranked if v.label.startswith(f"U-Net {mode},"))
                    by_cover = evaluation.metrics_by_land_cover(evs[best.label])
                    worst = evaluation.worst_land_cover(by_cover)
                    best_rows.append((name, seed, world, best, evs["w/o filtering"].metrics,
                                      by_cover, worst))
                    m = best.metrics
                    print(f"{name} seed {seed}: best {best.label}: {m.rmse_cm:.1f} cm / {m.determined_pct:.0f} % / "
                          f"{m.outliers_pct:.1f} %; w/o filtering "
                          f"{evs['w/o filtering'].metrics.rmse_cm:.1f} / "
                          f"{evs['w/o filtering'].metrics.determined_pct:.0f} / "
                          f"{evs['w/o filtering'].metrics.outliers_pct:.1f}; worst cover "
                          f"{worst.land_cover if worst else '-'} "
                          f"{100 * worst.median_error_m if worst else float('nan'):+.1f} cm",
                          flush=True)
                    print("    per cover (median error cm / determined %): " + ", ".join(
                        f"{r.land_cover} {100 * r.median_error_m:+.1f}/{r.metrics.determined_pct:.0f}"
                        for r in by_cover), flush=True)

    print("\n## Pooled over all scenes, every ulim\n")
    print("| Method and Parameters | RMSE [cm] | Determined [%] | Outliers [%] | TIndex |")
    print("|---|---|---|---|---|")
    rows = []
    for label, errs in pooled.items():
        e = np.concatenate(errs)
        rows.append(evaluation.Variant(label, evaluation.compute_metrics(
            e, np.ones(e.size, dtype=bool))))
    for row in evaluation.table_rows(evaluation.rank_variants(rows)):
        print("| " + " | ".join(row) + " |")

    print("\n## Pooled per land cover at each mode's pooled TOPSIS-best ulim\n")
    ranked = evaluation.rank_variants(rows)
    for mode in args.epistemic:
        best = next(v for v in ranked if v.label.startswith(f"U-Net {mode},"))
        e = np.concatenate(pooled[best.label])
        lc = np.concatenate(covers_of[best.label])
        print(f"{best.label}:")
        print("| land cover | nodes | determined % | RMSE cm | outliers % | median error cm |")
        print("|---|---|---|---|---|---|")
        for cover in sorted(set(lc.tolist())):
            of = lc == cover
            m = evaluation.compute_metrics(e[of], np.ones(of.sum(), dtype=bool))
            det = np.isfinite(e[of])
            med = 100 * np.median(e[of][det]) if det.any() else float("nan")
            print(f"| {cover} | {m.n_reference} | {m.determined_pct:.1f} | {m.rmse_cm:.1f} | "
                  f"{m.outliers_pct:.1f} | {med:+.1f} |")

    print("\n## Cell calibration (share of cells with |error| <= 1.96 u; aim 95 %)\n")
    print("| mode | cells | coverage % | pass u<15 cm % | of those |err|>30 cm % | median u cm |")
    print("|---|---|---|---|---|---|")
    for mode, parts in cells.items():
        err, u = np.concatenate(parts["error"]), np.concatenate(parts["u"])
        passing = u < 0.15
        print(f"| {mode} | {err.size} | {100 * np.mean(np.abs(err) <= Z95 * u):.1f} | "
              f"{100 * passing.mean():.1f} | {100 * np.mean(np.abs(err[passing]) > 0.30):.2f} | "
              f"{100 * np.median(u):.1f} |")
    for mode, parts in cells.items():
        err, u = np.concatenate(parts["error"]), np.concatenate(parts["u"])
        cover = np.concatenate(parts["cover"])
        print(f"\n{mode}, per land cover: " + ", ".join(
            f"{c} {100 * np.mean(np.abs(err[cover == c]) <= Z95 * u[cover == c]):.0f} %"
            for c in sorted(set(cover.tolist()))))
    if args.figure:
        reliability_figure(args.figure, cells)
        print(f"\nwrote {args.figure}")


def reliability_figure(path: Path, cells: dict) -> None:
    """Observed RMS error per bin of predicted u, and observed against nominal coverage."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from scipy.stats import norm

    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4.2))
    edges = np.geomspace(0.01, 3.0, 16)
    for mode, parts in cells.items():
        err, u = np.concatenate(parts["error"]), np.concatenate(parts["u"])
        mid, rms = [], []
        for lo, hi in zip(edges[:-1], edges[1:]):
            sel = (u >= lo) & (u < hi)
            if sel.sum() >= 50:
                mid.append(np.sqrt(lo * hi))
                rms.append(np.sqrt(np.mean(err[sel] ** 2)))
        a.loglog(mid, rms, "o-", label=mode)
        levels = np.linspace(0.05, 0.99, 30)
        observed = [np.mean(np.abs(err) <= norm.ppf(0.5 + q / 2) * u) for q in levels]
        b.plot(levels, observed, "-", label=mode)
    a.loglog(edges, edges, "k--", lw=0.8, label="ideal")
    a.set_xlabel("predicted u [m]")
    a.set_ylabel("observed RMS error [m]")
    a.set_title("Reliability of u (validation world, cells)")
    b.plot([0, 1], [0, 1], "k--", lw=0.8)
    b.set_xlabel("nominal coverage")
    b.set_ylabel("observed coverage")
    b.set_title("Coverage of |error| <= z(q) u")
    for ax in (a, b):
        ax.legend()
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
