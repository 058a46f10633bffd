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
* **Worker process.** The package's call cannot be interrupted and holds
  the GIL throughout (the SWIG wrapper does not release it), so it runs in
  a fresh interpreter (``sys.executable -c``, ``_WORKER_CODE``). Not a
  ``multiprocessing`` child: ``spawn`` re-imports the caller's main script,
  which fails outright in a script without a ``__main__`` guard (it did in
  a trial), and a ``fork`` could inherit the parent's OpenMP or Qt threads
  in a locked state; a plain subprocess also runs inside a daemonic
  ``multiprocessing.Pool`` worker, which may have no ``multiprocessing``
  children. The points go to it as a ``.npy`` file in a private temporary
  folder, which is also its working directory, and the ground mask comes
  back the same way. The parent polls it every ``_POLL`` seconds: a cancel
  request terminates it (SIGTERM, then SIGKILL after ``_GRACE`` s), reaps
  it and raises :class:`~core.errors.CancelledError`; the folder is removed
  whatever happens. Starting the worker costs some 0.3 s (an interpreter
  and numpy), against seconds to minutes for real clouds. A parent killed
  outright (SIGKILL) cannot stop it; it then runs to its end and exits.
* **Console and progress.** The C++ code prints its stages ("Configuring
  terrain", "Rasterizing", "Simulating", "post handle") to standard
  output. The worker's standard output and error are files in its folder,
  so a CLI whose standard output carries results stays clean; the parent
  reads the console as it grows, logs each line at DEBUG and turns the
  stages into progress steps (fractions in ``_STAGES``; the package reports
  no iteration count, so within a stage the message counts seconds
  instead). A failing worker's last line of standard error (its exception)
  goes into the error message.
* **Precision.** Version 1.1.7 keeps coordinates in doubles, so projected
  coordinates (e.g. 5.6e6 m northings) lose nothing; they are centred on the
  bounding box all the same, which costs nothing and keeps older builds,
  whose points were floats, exact to the millimetre.
* **Empty input.** The package is not called for zero points; a single
  point is a valid 4 x 4 node cloth.

The package's OpenMP threads make results differ between runs by a few
points in ten thousand (PDAL's ``sample_c``: 11,221 to 11,228 ground points
of 14,408); ``OMP_NUM_THREADS=1`` in the environment, which the child
inherits, makes them repeatable. Nothing depends on return numbers.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.config import is_count, is_number
from core.errors import EngineError, ParameterError
from core.points import checked_points
from core.progress import Progress

log = logging.getLogger(__name__)

#: Cloth nodes the package adds beyond the bounding box on each side
#: (``clothbuffer_d`` in its ``CSF::do_cloth``).
_CLOTH_BUFFER = 2
#: Rigidness values the package accepts (1 steep slopes .. 3 flat terrain).
RIGIDNESS = (1, 2, 3)
#: Seconds between two looks at the worker process (cancel, console, exit).
_POLL = 0.05
#: Seconds a terminated worker gets to exit before it is killed.
_GRACE = 5.0
#: The package's console stages: progress fraction and message of each.
_STAGES = {
    "Configuring terrain": (0.02, "CSF: reading the points"),
    "Configuring cloth": (0.05, "CSF: laying the cloth"),
    "Rasterizing": (0.10, "CSF: rasterising the points under the cloth"),
    "Simulating": (0.15, "CSF: simulating the cloth"),
    "post handle": (0.90, "CSF: smoothing steep slopes, classifying"),
}
#: Files in the worker's folder.
_POINTS, _GROUND, _CONSOLE, _ERRORS = "points.npy", "ground.npy", "console.txt", "errors.txt"
#: What the worker interpreter runs. Ctrl-C reaches the whole process group:
#: the worker ignores it, and the parent, which decides, stops the worker.
_WORKER_CODE = ("import signal, sys; signal.signal(signal.SIGINT, signal.SIG_IGN); "
                "from core.csf import _worker; _worker(sys.argv[1])")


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
            if not (is_number(value) and math.isfinite(value) and value > 0):
                raise ParameterError(f"{name} must be a finite positive number, got {value!r}")
        for name in ("iterations", "max_cloth_nodes"):
            value = getattr(self, name)
            if not (is_count(value) and value > 0):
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
        Told before the start, at each of the package's stages, about once
        a second while it runs, and at the end; a cancel request stops the
        worker process (module notes) within ``_POLL`` seconds.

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
    EngineError
        If the worker process fails or is killed.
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
    progress.step(0.0, "CSF: starting")
    # Centred on the bounding box (see the module notes on precision).
    points -= (low + high) / 2
    ground = _run_in_worker(points, params, progress)
    progress.step(1.0, "CSF: points classified")
    return ground


def _describe(bounds: tuple[float, float, float, float]) -> str:
    """``x xmin..xmax, y ymin..ymax`` for error messages."""
    xmin, ymin, xmax, ymax = bounds
    return f"x {xmin:.2f}..{xmax:.2f}, y {ymin:.2f}..{ymax:.2f}"


def _classify(points: np.ndarray, params: CSFParams) -> np.ndarray:
    """Run the package on centred points in this process and return the ground mask."""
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
    # exportCloth=False: otherwise the cloth goes to ./cloth_nodes.txt.
    csf.do_filtering(ground, off_ground, False)
    mask = np.zeros(points.shape[0], dtype=bool)
    mask[np.fromiter(ground, dtype=np.int64, count=len(ground))] = True
    return mask


def _worker(settings: str) -> None:
    """Body of the worker interpreter: classify the points of the working directory.

    ``settings`` is the JSON of the :class:`CSFParams`. The mask is written
    under another name first, so the parent only ever reads a whole file.
    """
    ground = _classify(np.load(_POINTS), CSFParams(**json.loads(settings)))
    np.save("ground.partial.npy", ground)
    os.replace("ground.partial.npy", _GROUND)


def _run_in_worker(points: np.ndarray, params: CSFParams, progress: Progress) -> np.ndarray:
    """Run :func:`_classify` in a worker interpreter that ``progress`` can cancel.

    Raises
    ------
    CancelledError
        If ``progress`` reports a cancel request; the worker is gone by then.
    EngineError
        If the worker fails or dies (a signal such as SIGKILL from the
        kernel's out-of-memory killer).
    """
    # The folder holding the ``core`` package, so that the worker imports
    # this very engine whatever its working directory.
    root = str(Path(__file__).resolve().parent.parent)
    # One OpenMP thread: the package's parallel cloth update races, so its ground
    # points changed with the thread count and from run to run (0.5 % of a cloud's
    # points between 1 and 2 threads); single-threaded it is also no slower here.
    env = {**os.environ, "OMP_NUM_THREADS": "1",
           "PYTHONPATH": os.pathsep.join(filter(None, (root, os.environ.get("PYTHONPATH"))))}
    with tempfile.TemporaryDirectory(prefix="subsidence-csf-") as folder:
        work = Path(folder)
        np.save(work / _POINTS, points)
        with open(work / _CONSOLE, "wb") as out, open(work / _ERRORS, "wb") as err:
            worker = subprocess.Popen(
                [sys.executable, "-c", _WORKER_CODE, json.dumps(dataclasses.asdict(params))],
                cwd=folder, env=env, stdin=subprocess.DEVNULL, stdout=out, stderr=err)
        log.debug("CSF: worker process %d started", worker.pid)
        try:
            _watch(worker, work / _CONSOLE, progress)
        finally:
            _stop(worker)
        errors = (work / _ERRORS).read_text(encoding="utf-8", errors="replace").strip()
        for line in errors.splitlines():
            log.debug("CSF worker: %s", line)
        if worker.returncode != 0:
            raise EngineError(_failure(worker.returncode, errors))
        return np.load(work / _GROUND)


def _watch(worker: subprocess.Popen, console: Path, progress: Progress) -> None:
    """Poll ``worker`` until it exits: pass its console to the log and its stages to ``progress``.

    Raises :class:`~core.errors.CancelledError` (from ``progress``) while it runs.
    """
    offset, tail = 0, b""
    fraction, message = 0.0, "CSF: starting"
    started = time.monotonic()
    reported = 0
    while True:
        try:
            worker.wait(_POLL)
        except subprocess.TimeoutExpired:
            pass
        finished = worker.returncode is not None
        with console.open("rb") as f:
            f.seek(offset)
            chunk = f.read()
        offset += len(chunk)
        *lines, tail = (tail + chunk).split(b"\n")
        if finished:
            lines.append(tail)
        for line in (raw.decode(errors="replace").strip() for raw in lines):
            if line:
                log.debug("CSF: %s", line)
            stage = next((v for k, v in _STAGES.items() if k in line), None)
            if stage is not None:
                fraction, message = stage
                progress.step(fraction, message)
        if finished:
            return
        # About once a second the message counts the seconds, the only
        # progress the package gives within a stage; a cancel check always.
        seconds = int(time.monotonic() - started)
        if seconds > reported:
            reported = seconds
            progress.step(fraction, f"{message} ({seconds} s)")
        else:
            progress.check()


def _stop(worker: subprocess.Popen) -> None:
    """End ``worker`` if it still runs (SIGTERM, then SIGKILL after ``_GRACE`` s) and reap it."""
    if worker.poll() is not None:
        return
    worker.terminate()
    try:
        worker.wait(_GRACE)
    except subprocess.TimeoutExpired:
        worker.kill()
        worker.wait()
    log.debug("CSF: worker process %d stopped", worker.pid)


def _failure(returncode: int, errors: str) -> str:
    """The message for a worker that ended with ``returncode``, its standard error ``errors``."""
    if returncode < 0:
        name = signal.Signals(-returncode).name
        hint = "; out of memory?" if -returncode == signal.SIGKILL else ""
        return f"the CSF worker process was killed by signal {-returncode} ({name}{hint})"
    # The last line of a traceback names the exception.
    reason = errors.splitlines()[-1] if errors else "no message"
    return f"the CSF worker process failed with exit code {returncode}: {reason}"
