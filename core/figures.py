"""Figures of an assessment, in the style of the paper's Figures 5 and 6.

Drawn with matplotlib's object-oriented API on the Agg canvas (no pyplot
global state, no GUI toolkit), so they can be made from worker threads and
headless processes alike.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

#: Figure 5's class colours: ≤ 15, 15–30, 30–45 and > 45 cm.
CLASS_COLOURS = ("#00a000", "#ffd700", "#ff8c00", "#dc0000")
UNDETERMINED_COLOUR = "#808080"
#: Pixels per inch of written figures.
DPI = 110


def _figure(size: tuple[float, float]):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def class_labels(edges_m: Sequence[float]) -> list[str]:
    """Legend text of each error class, e.g. ``≤ 15 cm``, ``15–30 cm``, ``> 45 cm``."""
    cm = [round(e * 100) for e in edges_m]
    labels = [f"≤ {cm[0]} cm"] + [f"{a}–{b} cm" for a, b in zip(cm, cm[1:])]
    return labels + [f"> {cm[-1]} cm"]


def class_colours(n_classes: int) -> list[str]:
    """Colours of ``n_classes`` error classes: Figure 5's four, or a ramp through them."""
    if n_classes == len(CLASS_COLOURS):
        return list(CLASS_COLOURS)
    from matplotlib.colors import LinearSegmentedColormap, to_hex

    ramp = LinearSegmentedColormap.from_list("classes", CLASS_COLOURS)
    return [to_hex(ramp(v)) for v in np.linspace(0, 1, n_classes)]


def class_map(path: Path, x: np.ndarray, y: np.ndarray, classes: np.ndarray,
              edges_m: Sequence[float], title: str, undetermined: int) -> None:
    """Write a map of nodes coloured by error class (Figure 5) as PNG.

    Parameters
    ----------
    path : Path
    x, y : ndarray
        Node coordinates (CRS units).
    classes : ndarray of int
        Class index per node; ``undetermined`` marks nodes without a
        displacement (drawn hollow and grey); other negative codes are not drawn.
    edges_m : sequence of float
        Class edges in metres, for the legend.
    title : str
    undetermined : int
        The code of undetermined nodes.
    """
    span = max(np.ptp(x), np.ptp(y), 1.0)
    fig = _figure((6.4, 6.4))
    ax = fig.add_subplot()
    size = max(4.0, min(60.0, 2.2e5 / max(len(x), 1) / (span / max(np.ptp(x), 1.0))))
    colours = class_colours(len(edges_m) + 1)
    for k, (colour, label) in enumerate(zip(colours, class_labels(edges_m))):
        sel = classes == k
        ax.scatter(x[sel], y[sel], s=size, c=colour, marker="s", linewidths=0,
                   label=f"{label} ({int(sel.sum())})")
    sel = classes == undetermined
    ax.scatter(x[sel], y[sel], s=size, facecolors="none", edgecolors=UNDETERMINED_COLOUR,
               marker="s", linewidths=0.8, label=f"not determined ({int(sel.sum())})")
    ax.set_aspect("equal")
    ax.set_title(title)
    ax.set_xlabel("easting [m]")
    ax.set_ylabel("northing [m]")
    ax.ticklabel_format(useOffset=False, style="plain")
    # Projected coordinates have seven digits: few, tilted ticks keep them legible.
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(4))
    ax.tick_params(axis="x", labelrotation=30)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="small", frameon=False)
    fig.savefig(path, format="png")


def density_plot(path: Path, errors: Sequence[np.ndarray], labels: Sequence[str],
                 limit_m: float) -> None:
    """Write kernel density estimates of the errors of each variant (Figure 6) as PNG.

    Only errors within ``±limit_m`` enter, as in the paper's figures; a variant
    with fewer than two distinct such errors is listed without a curve.
    """
    from scipy.stats import gaussian_kde

    fig = _figure((6.4, 4.0))
    ax = fig.add_subplot()
    grid = np.linspace(-limit_m, limit_m, 400)
    for e, label in zip(errors, labels):
        e = np.asarray(e, dtype=np.float64)
        e = e[np.isfinite(e) & (np.abs(e) <= limit_m)]
        if e.size >= 2 and np.ptp(e) > 0:
            ax.plot(grid * 100, gaussian_kde(e)(grid) / 100, label=f"{label} (n = {e.size})")
        else:
            ax.plot([], [], label=f"{label} (n = {e.size}, no curve)")
    ax.axvline(0, color="0.6", linewidth=0.8)
    ax.set_xlim(-limit_m * 100, limit_m * 100)
    ax.set_ylim(bottom=0)
    ax.set_xlabel("error of vertical displacement [cm]")
    ax.set_ylabel("probability density [1/cm]")
    ax.legend(fontsize="small", frameon=False)
    fig.savefig(path, format="png")


def training_curves(path: Path, log_csv: Path) -> None:
    """Write the training and validation loss (Eq. 7) of a training log as PNG."""
    import csv

    with open(log_csv, newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    it = np.array([float(r["iteration"]) for r in rows])
    fig = _figure((6.4, 4.0))
    ax = fig.add_subplot()
    ax.plot(it, [float(r["train_loss"]) for r in rows], label="training (mean since last check)")
    ax.plot(it, [float(r["validation_loss"]) for r in rows], label="validation")
    ax.set_xlabel("iteration")
    ax.set_ylabel("loss, Equation 7")
    ax.grid(alpha=0.3)
    ax.legend(frameon=False)
    fig.savefig(path, format="png")
