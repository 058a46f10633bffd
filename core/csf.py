"""CSF ground filter (Zhang et al. 2016), for the paper's comparison (2.2).

The filter is the ``cloth-simulation-filter`` package (import ``CSF``, the
authors' C++ code behind SWIG), not a rewrite; this module sets the paper's
parameters and guards the package's failure modes:

* **Cloth size.** The package lays a cloth node every ``cloth_resolution``
  over the points' bounding box (plus two nodes of margin each side), about
  370 bytes a node as measured with version 1.1.7. A few stray points
  kilometres apart would therefore allocate gigabytes, so the node count is
  computed first and refused beyond ``max_cloth_nodes``, or beyond
  ``max_nodes_per_point`` nodes per point (a cloud far too sparse for its
  bounds), with the bounds and the count in the message.
* **Files.** ``do_filtering`` writes ``cloth_nodes.txt`` into the current
  directory unless its ``exportCloth`` flag is false; it is always called
  with false, so nothing is written anywhere.
* **Console.** The C++ code prints its progress to the process's standard
  output. That output is caught at the file-descriptor level while the call
  runs and passed to this module's logger at DEBUG level, so a CLI whose
  standard output carries results stays clean.
* **Precision.** Version 1.1.7 keeps coordinates in doubles, so projected
  coordinates (e.g. 5.6e6 m northings) lose nothing; they are centred on the
  bounding box all the same, which costs nothing and keeps older builds,
  whose points were floats, exact to the millimetre.
* **Empty input.** The package is not called for zero points; a single
  point is a valid 4 x 4 node cloth.

The call cannot be interrupted and holds the GIL throughout (the SWIG
wrapper does not release it), so ``progress`` is told only before and after.
The package's OpenMP threads make results differ between runs by a few
points in ten thousand (PDAL's ``sample_c``: 11,221 to 11,228 ground points
of 14,408); ``OMP_NUM_THREADS=1`` in the environment makes them repeatable.
Nothing depends on return numbers.
"""

from __future__ import annotations

import logging
import math
import os
import sys
import tempfile
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np

from core.errors import ParameterError
from core.points import checked_points
from core.progress import Progress

log = logging.getLogger(__name__)

#: Cloth nodes the package adds beyond the bounding box on each side
#: (``clothbuffer_d`` in its ``CSF::do_cloth``).
_CLOTH_BUFFER = 2
#: Rigidness values the package accepts (1 steep slopes .. 3 flat terrain).
RIGIDNESS = (1, 2, 3)
#: Serialises the standard-output redirection, which is process-wide.
_STDOUT_LOCK = threading.Lock()


@dataclass(frozen=True)
class CSFParams:
    """Parameters of :func:`csf_ground`, the paper's settings as defaults (2.2).

    Attributes
    ----------
    cloth_resolution : float
        Spacing of the cloth nodes (paper: 0.5 m).
    class_threshold : float
        Points within this distance of the settled cloth are ground (paper: 5 cm).
    iterations : int
        Maximum simulation steps (paper: 600).
    time_step : float
        Simulation time step (paper: 0.65).
    slope_smooth : bool
        The package's ``bSloopSmooth`` post-processing of steep slopes
        (paper: ``isSmooth`` true).
    rigidness : int
        Cloth rigidness, 1, 2 or 3 (the paper tests all three). 1 is the
        default because it was the best CSF setting in four of the nine
        cases of Tables 2 and 3 (2 in three, 3 in two).
    max_cloth_nodes : int
        Largest cloth accepted. At ~370 bytes a node the default of 20 M
        (5 km^2 at 0.5 m) needs about 7.5 GB; larger bounds are refused
        before the package allocates anything.
    max_nodes_per_point : float
        Largest ratio of cloth nodes to points accepted. A real cloud has
        several points per node (UAV photogrammetry hundreds per m^2, sparse
        ALS still one per 2 m^2 against the cloth's 4 nodes per m^2); a ratio
        of 100 means scattered points over empty bounds.
    """

    cloth_resolution: float = 0.5
    class_threshold: float = 0.05
    iterations: int = 600
    time_step: float = 0.65
    slope_smooth: bool = True
    rigidness: int = 1
    max_cloth_nodes: int = 20_000_000
    max_nodes_per_point: float = 100.0

    def __post_init__(self) -> None:
        for name in ("cloth_resolution", "class_threshold", "time_step", "max_nodes_per_point"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and not isinstance(value, bool)
                    and math.isfinite(value) and value > 0):
                raise ParameterError(f"{name} must be a finite positive number, got {value!r}")
        for name in ("iterations", "max_cloth_nodes"):
            value = getattr(self, name)
            if not (isinstance(value, int) and not isinstance(value, bool) and value > 0):
                raise ParameterError(f"{name} must be a positive integer, got {value!r}")
        if not isinstance(self.slope_smooth, bool):
            raise ParameterError(f"slope_smooth must be true or false, got {self.slope_smooth!r}")
        if self.rigidness not in RIGIDNESS or isinstance(self.rigidness, bool):
            raise ParameterError(f"rigidness must be one of {', '.join(map(str, RIGIDNESS))}, "
                                 f"got {self.rigidness!r}")


def cloth_nodes(bounds: tuple[float, float, float, float], resolution: float) -> int:
    """Nodes of the cloth the package lays over ``bounds`` (``xmin, ymin, xmax, ymax``).

    Mirrors ``CSF::do_cloth``: ``floor(extent / resolution) + 2 * 2`` nodes
    along each axis.
    """
    xmin, ymin, xmax, ymax = bounds
    along = [math.floor((hi - lo) / resolution) + 2 * _CLOTH_BUFFER
             for lo, hi in ((xmin, xmax), (ymin, ymax))]
    return along[0] * along[1]


def csf_ground(x: np.ndarray, y: np.ndarray, z: np.ndarray, params: CSFParams | None = None,
               progress: Progress | None = None) -> np.ndarray:
    """Classify points as ground with the cloth simulation filter.

    Parameters
    ----------
    x, y, z : numpy.ndarray
        Point coordinates, metres, in a projected CRS; 1-D, equal length, finite.
    params : CSFParams, optional
        Defaults to the paper's settings.
    progress : Progress, optional
        Told before and after the simulation, which cannot be interrupted;
        a cancel request is honoured at those two points.

    Returns
    -------
    numpy.ndarray of bool
        True for ground points, in input order. Empty for empty input.

    Raises
    ------
    ParameterError
        If the arrays differ in length or hold non-finite values, or the
        bounds need more than ``max_cloth_nodes`` nodes or more than
        ``max_nodes_per_point`` per point.
    CancelledError
        If ``progress`` reports a cancel request.
    """
    params = params or CSFParams()
    progress = progress or Progress()
    points = checked_points(x, y, z)
    n = points.shape[0]
    if n == 0:
        return np.zeros(0, dtype=bool)
    low, high = points.min(axis=0), points.max(axis=0)
    bounds = (float(low[0]), float(low[1]), float(high[0]), float(high[1]))
    nodes = cloth_nodes(bounds, params.cloth_resolution)
    if nodes > params.max_cloth_nodes:
        raise ParameterError(
            f"points span {_describe(bounds)}, which needs a cloth of {nodes} "
            f"nodes at {params.cloth_resolution} m, more than max_cloth_nodes "
            f"({params.max_cloth_nodes}); crop the cloud or use a coarser cloth")
    if nodes > params.max_nodes_per_point * n:
        raise ParameterError(
            f"{n} point(s) span {_describe(bounds)}, which needs a cloth of "
            f"{nodes} nodes at {params.cloth_resolution} m, {nodes / n:.3g} per point, more "
            f"than max_nodes_per_point ({params.max_nodes_per_point}); the points are too "
            "scattered for their bounds (stray points far from the cloud?)")
    progress.step(0.0, "CSF: simulating the cloth")
    # Centred on the bounding box (see the module notes on precision).
    points -= (low + high) / 2
    ground = _run(points, params)
    progress.step(1.0, "CSF: points classified")
    return ground


def _describe(bounds: tuple[float, float, float, float]) -> str:
    """``x xmin..xmax, y ymin..ymax`` for error messages."""
    xmin, ymin, xmax, ymax = bounds
    return f"x {xmin:.2f}..{xmax:.2f}, y {ymin:.2f}..{ymax:.2f}"


def _run(points: np.ndarray, params: CSFParams) -> np.ndarray:
    """Run the package on centred points and return the ground mask."""
    import CSF  # imported here so that the engine imports without the package

    csf = CSF.CSF()
    csf.params.cloth_resolution = params.cloth_resolution
    csf.params.class_threshold = params.class_threshold
    csf.params.interations = params.iterations  # the package's spelling
    csf.params.time_step = params.time_step
    csf.params.bSloopSmooth = params.slope_smooth
    csf.params.rigidness = params.rigidness
    csf.setPointCloud(points)
    ground, off_ground = CSF.VecInt(), CSF.VecInt()
    with _stdout_to_log():
        # exportCloth=False: otherwise the cloth goes to ./cloth_nodes.txt.
        csf.do_filtering(ground, off_ground, False)
    mask = np.zeros(points.shape[0], dtype=bool)
    mask[np.fromiter(ground, dtype=np.int64, count=len(ground))] = True
    return mask


@contextmanager
def _stdout_to_log() -> Iterator[None]:
    """Catch what native code writes to file descriptor 1 and log it at DEBUG.

    Where the process has no usable descriptor 1 (a windowed application),
    the output has nowhere to go anyway and the body runs unchanged.
    """
    with _STDOUT_LOCK, tempfile.TemporaryFile(mode="w+b") as sink:
        sys.stdout.flush()
        try:
            saved = os.dup(1)
        except OSError:
            saved = None
        if saved is None:
            yield
            return
        os.dup2(sink.fileno(), 1)
        try:
            yield
        finally:
            os.dup2(saved, 1)
            os.close(saved)
            sink.seek(0)
            for line in sink.read().decode(errors="replace").splitlines():
                log.debug("CSF: %s", line.strip())
