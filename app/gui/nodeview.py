"""What the map draws for the nodes: positions plus one colouring, as plain arrays.

The view model builds a :class:`NodeView` from its state and the canvas turns
it into dots; neither the arrays nor the choice of colouring need Qt, so they
are tested headless.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.displacement import Displacement
from core.evaluation import CLASS_NO_REFERENCE, CLASS_UNDETERMINED, Evaluation

#: Error classes as the legend and the CSV export name them (the paper's 15/30/45 cm edges).
CLASS_NAMES = ("≤ 15 cm", "15–30 cm", "30–45 cm", "> 45 cm")
UNDETERMINED_NAME, NO_REFERENCE_NAME = "undetermined", "no reference"
#: Colourings a user can pick; ``auto`` is error classes with a reference, else displacement.
COLOUR_MODES = ("auto", "displacement", "uncertainty", "error")
#: Lower bound of the colour range (m), so a flat result does not blow noise up.
MIN_LEVEL = 0.01
#: Percentile of |values| that sets the colour range; a few wild nodes do not wash it out.
LEVEL_PERCENTILE = 98.0


@dataclass(frozen=True)
class NodeView:
    """Node dots and their colouring.

    Attributes
    ----------
    x, y : ndarray
        Node positions in the working CRS.
    mode : str
        ``"planned"`` (a grid before a run), ``"error"``, ``"displacement"`` or
        ``"uncertainty"``.
    determined : ndarray of bool
        Nodes drawn filled; the others are drawn as rings.
    values : ndarray or None
        ``dz`` or the uncertainty (m) for the continuous modes.
    levels : (float, float) or None
        Colour range of ``values`` (m).
    classes : ndarray of int or None
        Error class per node for ``"error"`` (negative: undetermined or no reference).
    class_counts : tuple of int or None
        Determined nodes per error class.
    title : str
        Legend or colour bar title.
    """

    x: np.ndarray
    y: np.ndarray
    mode: str
    determined: np.ndarray
    values: np.ndarray | None = None
    levels: tuple[float, float] | None = None
    classes: np.ndarray | None = None
    class_counts: tuple[int, ...] | None = None
    title: str = ""

    @property
    def n_undetermined(self) -> int:
        """Nodes drawn as rings."""
        return int(self.determined.size - np.count_nonzero(self.determined))


def class_names(classes: np.ndarray) -> list[str]:
    """Each node's error class in words (:data:`CLASS_NAMES`, undetermined, no reference)."""
    words = {CLASS_UNDETERMINED: UNDETERMINED_NAME, CLASS_NO_REFERENCE: NO_REFERENCE_NAME}
    return [CLASS_NAMES[c] if c >= 0 else words[c] for c in np.asarray(classes).tolist()]


def planned(x: np.ndarray, y: np.ndarray, has_data: np.ndarray | None = None) -> NodeView:
    """The node grid before (or without) a matching result.

    Nodes where ``has_data`` is false (no points of an epoch near them) are
    drawn as rings, as undetermined ones are; all are crosses when it is omitted.
    """
    determined = np.ones(x.shape, dtype=bool) if has_data is None else np.asarray(has_data)
    return NodeView(x, y, "planned", determined, title="Nodes")


def node_uncertainty(d: Displacement) -> np.ndarray:
    """The worse of the two epochs' node uncertainties (m); ``NaN`` where not defined."""
    with np.errstate(invalid="ignore"):
        return np.fmax(d.u1, d.u2)


def _level(values: np.ndarray) -> float:
    v = np.abs(values[np.isfinite(values)])
    return max(float(np.percentile(v, LEVEL_PERCENTILE)) if v.size else 0.0, MIN_LEVEL)


def effective_mode(requested: str, d: Displacement, evaluation: Evaluation | None) -> str:
    """The colouring actually drawn: ``auto`` resolved, impossible choices replaced."""
    if requested not in COLOUR_MODES:
        raise ValueError(f"colour mode must be one of {COLOUR_MODES}, got {requested!r}")
    if requested in ("auto", "error"):
        return "error" if evaluation is not None else "displacement"
    if requested == "uncertainty" and d.predictions is None:
        return "displacement"
    return requested


def result_view(d: Displacement, evaluation: Evaluation | None, requested: str) -> NodeView:
    """Colour a result's nodes as ``requested`` (see :func:`effective_mode`)."""
    mode = effective_mode(requested, d, evaluation)
    x, y = d.nodes.x, d.nodes.y
    if mode == "error":
        classes = evaluation.classes
        determined = classes >= 0
        return NodeView(x, y, mode, determined, classes=classes,
                        class_counts=evaluation.metrics.class_counts, title="Error")
    determined = d.determined & np.isfinite(d.dz)
    if mode == "uncertainty":
        u = node_uncertainty(d)
        return NodeView(x, y, mode, determined & np.isfinite(u), values=u,
                        levels=(0.0, _level(u[determined])), title="Uncertainty [cm]")
    level = _level(d.dz[determined])
    return NodeView(x, y, mode, determined, values=d.dz, levels=(-level, level),
                    title="dz [cm]")

