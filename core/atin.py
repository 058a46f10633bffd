"""ATIN ground filter: Axelsson's adaptive TIN densification (Axelsson 2000).

The paper compares its U-Net with Agisoft Metashape's implementation of
this filter (2.2: cell size 50 m, erosion radius 0, max angle 10/15/25/35°,
max distance 5/15/20 cm). Metashape's code is closed, so this module follows
Axelsson's description:

1. **Seeds.** The lowest point of every ``cell`` × ``cell`` square of a grid
   anchored at the data's south-west corner; the cell is meant to exceed the
   largest non-ground object, so that each seed is ground. The hull of those
   seeds alone would leave a band up to a cell wide along the data's edges
   outside the TIN, so the lowest point of every piece of a strip along each
   side of the bounding box is a seed too, pieces ``cell / 10`` long and
   ``cell / 50`` deep (5 m by 1 m at 50 m; the corner pieces are the corner
   seeds). The TIN then reaches to within about a metre of the edges. The
   small pieces trade robustness for that reach: an object covering a whole
   piece gives a non-ground seed there, which the TIN keeps. Give the filter
   a margin of a few metres around the area of interest.
2. **Densification.** Each candidate (a point not yet ground) is located in
   the TIN of the ground points. It passes when its distance ``d`` to the
   facet is below ``max_distance`` and the angles between the facet's plane
   and the lines from the point to the facet's three vertices,
   ``asin(p / |point - vertex|)`` with ``p`` the distance to the plane, are
   all at most ``max_angle``. The facet is the triangle, not its infinite
   plane: ``d`` is the 3-D distance to the nearest point of the triangle,
   which is ``p`` where the foot of the perpendicular falls inside it (on
   gentle facets, all but the last centimetres along its edges) and the
   distance to its nearest edge elsewhere. The distance is unsigned, as in
   Axelsson's description: a point below the TIN (in a hollow between
   vertices) passes on the same criteria as one above it. In every facet
   only the passing candidate closest to it becomes ground in an
   iteration, which keeps the TIN well-shaped (points added to one facet
   together would each be judged against a plane that the others change).
   The iterations stop when no point passes or after ``max_iterations``.

Axelsson's mirroring of points near break lines and his data-driven
thresholds are not implemented: the paper sets the thresholds by hand, and
farmland has few break lines.

Why the triangle and not its plane: a facet whose vertices are nearly
collinear in x, y (a sliver, common along the hull and wherever a raised
vertex sits close to its ground neighbours) has a nearly vertical plane even
when its vertices are centimetres apart in height, and a point metres above
such a facet is within centimetres of that plane and at a small angle to it.
Judged against planes, every such facet let the TIN onto a tree crown, whose
smooth surface it then covered: on ``bench/atin_scaling.py --scene farmland``
(988,481 points, 35°/20 cm) it accepted 56,840 of the 57,927 points more than
3 m up and 2,284 of 2,420 at 1-3 m; judged against triangles none of either,
for 1.2 % fewer of the points within 5 cm of the true ground (134,751 against
136,375) in the same 52 s.

Consequences of the criteria on synthetic clouds (``bench/atin_scaling.py``):

* On dense photogrammetric clouds the angle criterion limits the ground
  density: once vertices are a few centimetres apart, centimetre noise makes
  the angles exceed 10°, so most true ground points stay unclassified and
  the accepted ones lean to the lower side of the noise.
* The angles are measured against the facet, not the horizontal, so the TIN
  still creeps up a surface that rises gradually out of the ground, a facet
  further each iteration: at 35°/20 cm the same farmland run accepts 39 % of
  the crop canopy 20-50 cm up, and the points that fall through a tree's
  foliage at all heights are accepted up to about 0.8 m. Such creeping makes
  the long tails of iterations (211 in that run) that ``max_iterations``
  bounds. It is inherent in the criteria with loose thresholds; at 10°/5 cm
  the canopy stays out.
* A tree crown whose points are 5-10 m up over sparsely visible ground is
  rejected at every setting of the paper's sweep (``tests/test_atin.py``).
  What no criterion catches is a non-ground seed: a crown overhanging the
  data's edge fills whole pieces of the edge strips (1), and from such a
  seed on its rim the TIN covers the crown at 35°/20 cm (4,952 of 5,026
  points in a trial; 2 at 10°/5 cm). ATIN trusts its seeds; a margin around
  the area of interest keeps such seeds out of it.

Edge cases
----------
* Points outside the convex hull of the seeds can never join the TIN (a
  point is only judged against a facet that contains it, so the hull never
  grows); they stay non-ground and are counted in the log.
* A point whose x, y equals a vertex's and whose z differs stands on a
  vertical line through that vertex, an angle of 90°, and fails; an exact
  duplicate of a vertex lies on the facet and passes, but does not become
  a second vertex (a TIN has one height per x, y).
* Fewer than three points, or seeds that are all collinear, give no TIN:
  :class:`~core.errors.EmptyDataError`.
* Coordinates are centred on the bounding box first, so projected
  coordinates (5.6e6 m northings) keep their sub-millimetre digits in the
  triangulation and the plane equations.

Speed
-----
Everything is vectorised over points (``bench/atin_scaling.py`` measures
it), and after the first iterations an iteration costs in proportion to
what it changes rather than to the size of the TIN:

* **Local re-triangulation.** The facets whose circumcircles hold a new
  point (Bowyer-Watson cavities) are found by a breadth-first search from
  the new points' facets, and only their union is triangulated again by
  Qhull (``scipy.spatial.Delaunay``); the new triangles take the replaced
  facets' slots, so every other facet keeps its index. The result is
  checked to tile the region exactly; where it does not (degenerate,
  co-circular geometry) the whole TIN is rebuilt instead. Rebuilding the
  whole TIN every iteration gave the same result 4.5 times slower at 100 k
  points and 8 times slower at 1 M; Qhull's incremental mode
  (``add_points``) took 5 s to add 3 k points to 150 k, against 1 s to
  triangulate all 153 k afresh.
* **Only candidates of changed facets are judged again.** A candidate's
  verdict depends on its facet alone, so the candidates of a facet that had
  no passing candidate and is still there fail again and are skipped.
* **Point location by vectorised walks.** Candidates of replaced facets are
  located by visibility walks, all at once in numpy, from a facet at the
  nearest vertex of their old facet: about four steps each.
  ``Delaunay.find_simplex`` is not used: it needs Qhull's barycentric
  transforms, one LAPACK call per facet, which took seconds for 50 k
  facets when OpenBLAS threads competed with other work for the cores.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import Delaunay, QhullError

from core.config import is_count, is_number
from core.errors import EmptyDataError, ParameterError
from core.points import checked_points
from core.progress import Progress

log = logging.getLogger(__name__)

#: Depth and length of the pieces of the edge strips as fractions of
#: ``cell`` (module notes, 1): 1 m by 5 m at the paper's 50 m.
EDGE_DEPTH, EDGE_LENGTH = 0.02, 0.1
#: How far (m) a point may lie beyond a facet's edge and still be in it;
#: far above rounding at centred coordinates, far below any point spacing.
_EDGE_TOLERANCE = 1e-9
#: Mean width (m) under which a TIN's hull counts as a line.
_MIN_WIDTH = 1e-6
#: Walk steps allowed beyond twice the square root of the facet count.
_WALK_SLACK = 64
#: Columns of a TIN's facet table: unit normal, plane offset, then for the
#: edge opposite each vertex its outward unit normal in x, y and offset.
_NORMAL, _OFFSET, _EDGES = slice(0, 3), 3, slice(4, 13)


@dataclass(frozen=True)
class ATINParams:
    """Parameters of :func:`atin_ground`, the paper's settings as defaults (2.2).

    Attributes
    ----------
    cell : float
        Side of the seed cells (paper: 50 m).
    max_angle_deg : float
        Largest angle between a facet and the lines from a candidate to the
        facet's vertices, degrees, in (0, 90). 10° is the default because
        ATIN's best setting had ma = 10° in eight of the nine cases of
        Tables 2 and 3.
    max_distance : float
        Largest distance from a candidate to the facet's plane, metres. 5 cm
        is the default: the best ATIN setting had md = 5 cm in six of the
        nine cases (15 cm in two, 20 cm in one).
    max_iterations : int
        Densification iterations at most (a warning is logged when they run
        out). Each adds at most one point per facet, so the ground at most
        triples per iteration; 30 to 60 iterations converged on the bench's
        bushy terrain, 211 on its ``core.synthetic`` farmland at 35°/20 cm,
        where the TIN creeps into the crop canopy (module notes), so the
        default leaves room.
    """

    cell: float = 50.0
    max_angle_deg: float = 10.0
    max_distance: float = 0.05
    max_iterations: int = 500

    def __post_init__(self) -> None:
        for name in ("cell", "max_distance"):
            value = getattr(self, name)
            if not (is_number(value) and math.isfinite(value) and value > 0):
                raise ParameterError(f"{name} must be a finite positive number of metres, "
                                     f"got {value!r}")
        if not (is_number(self.max_angle_deg) and 0 < self.max_angle_deg < 90):
            raise ParameterError(
                f"max_angle_deg must be a number of degrees in (0, 90), got {self.max_angle_deg!r}")
        if not (is_count(self.max_iterations) and self.max_iterations > 0):
            raise ParameterError(
                f"max_iterations must be a positive integer, got {self.max_iterations!r}")


def atin_ground(x: np.ndarray, y: np.ndarray, z: np.ndarray, params: ATINParams | None = None,
                progress: Progress | None = None) -> np.ndarray:
    """Classify points as ground by adaptive TIN densification.

    Parameters
    ----------
    x, y, z : numpy.ndarray
        Point coordinates, metres, in a projected CRS; 1-D, equal length, finite.
    params : ATINParams, optional
        Defaults to the paper's settings.
    progress : Progress, optional
        Stepped once per iteration (fraction: the share of candidates
        settled so far); a cancel request is honoured there.

    Returns
    -------
    numpy.ndarray of bool
        True for ground points, in input order.

    Raises
    ------
    ParameterError
        If the arrays differ in length or hold non-finite values.
    EmptyDataError
        If there are fewer than three points, or the seeds are fewer than
        three or collinear, so that no TIN exists.
    CancelledError
        If ``progress`` reports a cancel request.
    """
    params = params or ATINParams()
    progress = progress or Progress()
    points = checked_points(x, y, z)
    n = points.shape[0]
    if n < 3:
        raise EmptyDataError(f"ATIN needs at least 3 points to build a TIN, got {n}")
    # Centred on the bounding box (module notes): Qhull and the plane
    # equations then work on metres, not on millions of metres.
    points -= (points.min(axis=0) + points.max(axis=0)) / 2
    seeds, own = _seeds(points, params.cell)
    return _densify(points, seeds, own, params, progress)


def _lowest_per_key(key: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The lowest point of each group of equal ``key``.

    Returns
    -------
    lowest : numpy.ndarray
        Position of the lowest point of each group; of equally low points
        the first wins, so the choice is deterministic.
    own : numpy.ndarray
        For each point, the position of the lowest point of its group.
    """
    order = np.lexsort((z, key))
    first = np.ones(order.size, dtype=bool)
    first[1:] = key[order[1:]] != key[order[:-1]]
    own = np.empty(order.size, dtype=np.intp)
    own[order] = order[first][np.cumsum(first) - 1]
    return order[first], own


def _seeds(points: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """The seed points: lowest per cell plus the edge strips (module notes, 1).

    Returns the sorted seed indices and, for each point, the seed of its
    cell, where its first walk starts.
    """
    xy, z = points[:, :2], points[:, 2]
    low, high = xy.min(axis=0), xy.max(axis=0)
    cells = np.floor((xy - low) / cell).astype(np.int64)
    lowest, own = _lowest_per_key(cells[:, 1] * (int(cells[:, 0].max()) + 1) + cells[:, 0], z)
    depth, length = cell * EDGE_DEPTH, cell * EDGE_LENGTH
    strips = []
    for axis in (0, 1):
        along = np.floor((xy[:, 1 - axis] - low[1 - axis]) / length)
        for near in (xy[:, axis] - low[axis] < depth, high[axis] - xy[:, axis] < depth):
            index = np.flatnonzero(near)
            strips.append(index[_lowest_per_key(along[index], z[index])[0]])
    seeds = np.union1d(lowest, np.concatenate(strips))
    if seeds.size < 3:
        raise EmptyDataError(
            f"ATIN found {seeds.size} seed point(s) with cell {cell} m; a TIN needs at least 3 "
            "(do all points share one x, y?)")
    return seeds, own


class _Tin:
    """Delaunay TIN of ground points, updated in place as points join.

    Facets are counter-clockwise. Arrays have spare rows at the end (their
    used parts are ``[:vertex_count]`` and ``[:facets]``), so inserting
    points costs in proportion to the facets it changes: new triangles
    take the slots of the facets they replace, and the few extra ones are
    appended. A facet that survives an insertion keeps its index.

    Parameters
    ----------
    points : numpy.ndarray
        ``(n, 3)`` centred coordinates of all points.
    vertices : numpy.ndarray
        Indices into ``points`` of the first vertices ("local" vertex
        indices are positions in this list; points only join at its end).

    Attributes
    ----------
    vertices, xy : numpy.ndarray
        Index into ``points`` and x, y of each local vertex.
    vertex_count, facets : int
        Rows in use of the vertex and of the facet arrays.
    simplices : numpy.ndarray
        Local vertex indices of each facet.
    neighbors : numpy.ndarray
        Facet across the edge opposite each vertex, ``-1`` at the hull.
    table : numpy.ndarray
        Plane and edge lines of each facet (see :func:`_facet_table`).
    settled : numpy.ndarray of bool
        Facets judged without a passing candidate since they last changed
        (kept for :func:`_densify`; reset whenever a facet changes).
    vertex_facet : numpy.ndarray
        A facet at each local vertex, where walks start.
    """

    def __init__(self, points: np.ndarray, vertices: np.ndarray) -> None:
        self.points = points
        self._triangulate(vertices)

    def _triangulate(self, vertices: np.ndarray) -> None:
        """(Re)build everything from Qhull's triangulation of ``vertices``."""
        xy = self.points[vertices, :2]
        message = (f"ATIN cannot triangulate its {vertices.size} seed points: they are "
                   "collinear or coincide in x, y")
        try:
            delaunay = Delaunay(xy)
        except QhullError as exc:
            raise EmptyDataError(message) from exc
        simplices, neighbors = _counter_clockwise(xy, delaunay.simplices, delaunay.neighbors)
        # Qhull triangulates points that are collinear but for rounding into
        # slivers; a hull under a micrometre wide on average is a line.
        if _twice_area(xy, simplices).sum() / 2 < _MIN_WIDTH * np.hypot(*np.ptp(xy, axis=0)):
            raise EmptyDataError(message)
        self.vertices, self.xy, self.vertex_count = vertices, xy, vertices.size
        self.simplices, self.neighbors, self.facets = simplices, neighbors, simplices.shape[0]
        self.table = _facet_table(self.points, vertices[simplices])
        self.settled = np.zeros(self.facets, dtype=bool)
        self.vertex_facet = np.zeros(vertices.size, dtype=np.intp)
        self.vertex_facet[simplices.ravel()] = np.repeat(np.arange(self.facets), 3)

    # -- point location ---------------------------------------------------

    def locate(self, xy: np.ndarray, start: np.ndarray) -> np.ndarray:
        """Facet containing each point of ``xy``, ``-1`` outside the TIN.

        Parameters
        ----------
        xy : numpy.ndarray
            ``(m, 2)`` centred coordinates.
        start : numpy.ndarray
            A facet near each point, where its walk starts.
        """
        facet, lost = self._walk(xy, start, 2 * math.isqrt(self.facets) + _WALK_SLACK)
        if lost.size:
            # Rounding can make a walk circle near a sliver; those few
            # points are tested against every facet instead.
            log.debug("ATIN: %d of %d walks did not end; searched exhaustively",
                      lost.size, len(xy))
            facet[lost] = [self._search(p) for p in xy[lost]]
        return facet

    def _beyond(self, facet: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """How far (m) each point lies beyond its facet's furthest edge, and that edge.

        Zero or less means inside; the edge is numbered by its opposite vertex.
        """
        edges = self.table[facet, _EDGES].reshape(-1, 3, 3)
        out = edges[:, :, 0] * xy[:, :1] + edges[:, :, 1] * xy[:, 1:] - edges[:, :, 2]
        edge = out.argmax(axis=1)
        return out[np.arange(len(xy)), edge], edge

    def _walk(self, xy: np.ndarray, start: np.ndarray, steps: int
              ) -> tuple[np.ndarray, np.ndarray]:
        """Visibility walks from ``start`` to the facets containing ``xy``, all at once.

        Each step moves every unfinished walk across the edge that its point
        lies furthest beyond; in a Delaunay TIN such walks cannot circle
        (Edelsbrunner), bar rounding.

        Returns
        -------
        facet : numpy.ndarray
            The containing facet; ``-1`` outside the TIN and for unfinished walks.
        lost : numpy.ndarray
            Indices of the walks not finished after ``steps`` steps.
        """
        facet = np.full(len(xy), -1, dtype=np.intp)
        active = np.arange(len(xy))
        current = np.asarray(start, dtype=np.intp)
        for _ in range(steps):
            if active.size == 0:
                break
            beyond, edge = self._beyond(current, xy[active])
            inside = beyond <= _EDGE_TOLERANCE
            facet[active[inside]] = current[inside]
            following = self.neighbors[current, edge]
            moving = ~inside & (following >= 0)
            active, current = active[moving], following[moving]
        return facet, active

    def _search(self, xy: np.ndarray) -> int:
        """The first facet containing point ``xy``, by testing all; ``-1`` if none."""
        beyond, _ = self._beyond(np.arange(self.facets), np.broadcast_to(xy, (self.facets, 2)))
        hits = np.flatnonzero(beyond <= _EDGE_TOLERANCE)
        return int(hits[0]) if hits.size else -1

    def nearest_vertex(self, simplices: np.ndarray, xy: np.ndarray) -> np.ndarray:
        """Of each row of local vertex indices, the one nearest in x, y to each point."""
        gap = np.stack([((self.xy[simplices[:, k]] - xy) ** 2).sum(axis=1) for k in range(3)],
                       axis=1)
        return simplices[np.arange(len(xy)), gap.argmin(axis=1)]

    # -- Axelsson's test --------------------------------------------------

    def judge(self, index: np.ndarray, facet: np.ndarray, params: ATINParams
              ) -> tuple[np.ndarray, np.ndarray]:
        """Distance of ``points[index]`` to their facets and Axelsson's verdict.

        Returns
        -------
        distance : numpy.ndarray
            Distance to the plane of ``facet``; for the candidates that pass,
            to the facet itself (module notes, 2).
        passed : numpy.ndarray of bool
            Distance below ``max_distance`` and all three angles at most ``max_angle``.
        """
        p = self.points[index]
        row = self.table[facet]
        signed = np.einsum("ij,ij->i", row[:, _NORMAL], p) - row[:, _OFFSET]
        distance = np.abs(signed)
        corners = self.vertices[self.simplices[facet]]
        nearest2 = np.full(index.size, np.inf)
        for k in range(3):
            np.minimum(nearest2, ((p - self.points[corners[:, k]]) ** 2).sum(axis=1),
                       out=nearest2)
        # asin(d / r) <= max_angle for all three vertices reduces to the
        # nearest one; squared, it needs no square root. "<=" lets a point on
        # the plane pass even at r = 0 (a duplicate of a vertex).
        sin2 = math.sin(math.radians(params.max_angle_deg)) ** 2
        passed = (distance < params.max_distance) & (distance ** 2 <= sin2 * nearest2)
        # The facet is no nearer than its plane, so only these can change.
        near = np.flatnonzero(passed)
        distance[near] = self._facet_distance(p[near], facet[near], signed[near],
                                              corners[near])
        passed[near] = distance[near] < params.max_distance
        return distance, passed

    def _facet_distance(self, p: np.ndarray, facet: np.ndarray, signed: np.ndarray,
                        corners: np.ndarray) -> np.ndarray:
        """Distance from each point of ``p`` to the triangle of its facet, in 3-D.

        ``signed`` is the distance to the facet's plane. Where the foot of the
        perpendicular lies in the triangle that is the answer; elsewhere the
        nearest point is on an edge.
        """
        foot = p - signed[:, None] * self.table[facet, _NORMAL]
        beyond, _ = self._beyond(facet, foot[:, :2])
        distance = np.abs(signed)
        out = np.flatnonzero(beyond > _EDGE_TOLERANCE)
        if out.size:
            q = p[out]
            a, b, c = (self.points[corners[out, k]] for k in range(3))
            edge = np.full(out.size, np.inf)
            for u, v in ((a, b), (b, c), (c, a)):
                along = v - u
                t = np.clip(np.einsum("ij,ij->i", q - u, along)
                            / np.einsum("ij,ij->i", along, along), 0.0, 1.0)
                np.minimum(edge, np.linalg.norm(q - u - t[:, None] * along, axis=1), out=edge)
            distance[out] = edge
        return distance

    # -- insertion --------------------------------------------------------

    def insert(self, added: np.ndarray, where: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Insert the points ``added`` (indices into ``points``), in facets ``where``.

        Returns
        -------
        region : numpy.ndarray
            Sorted indices of the facets replaced (all of them when the
            whole TIN had to be rebuilt); the others kept their index.
        old_rows : numpy.ndarray
            Their former vertices (rows of :attr:`simplices`).
        """
        first, facets = self.vertex_count, self.facets
        self._append_vertices(added)
        replaced = self._insert_locally(first, where)
        if replaced is not None:
            return replaced
        log.debug("ATIN: local re-triangulation for %d points does not tile its region "
                  "(degenerate geometry); triangulating all %d", added.size, self.vertex_count)
        old_rows = self.simplices[:facets].copy()
        self._triangulate(self.vertices[:self.vertex_count].copy())
        return np.arange(facets), old_rows

    def _append_vertices(self, added: np.ndarray) -> None:
        """Add vertices to the lists, growing them when full."""
        count = self.vertex_count + added.size
        self.vertices, self.xy, self.vertex_facet = (
            _room(a, count) for a in (self.vertices, self.xy, self.vertex_facet))
        self.vertices[self.vertex_count:count] = added
        self.xy[self.vertex_count:count] = self.points[added, :2]
        # Overwritten for every new vertex that joins a triangle; a point
        # that joins none (a duplicate in x, y) starts no walk anyway.
        self.vertex_facet[self.vertex_count:count] = 0
        self.vertex_count = count

    def _insert_locally(self, first: int, where: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray] | None:
        """:meth:`insert` for vertices ``first`` and up by re-triangulating a region.

        The facets whose circumcircles hold a new point form a region ``R``
        (their union); the new TIN inside ``R`` is the Delaunay
        triangulation of ``R``'s vertices and the new points, restricted to
        ``R``. Returns ``None``, changing nothing, when that does not tile
        ``R`` exactly (co-circular points, rounding).
        """
        base = self.vertex_count
        cavity, inserted = self._cavity(self.xy[first:base], where)
        region = np.flatnonzero(cavity)
        if region.size == 0:
            # Only points that stay off the TIN (see _cavity): nothing changes.
            return region, self.simplices[region]
        in_region = np.zeros(first, dtype=bool)
        in_region[self.simplices[region]] = True
        members = np.concatenate([np.flatnonzero(in_region), first + np.flatnonzero(inserted)])
        try:
            delaunay = Delaunay(self.xy[members])
        except QhullError:
            return None
        simplices, neighbors = _counter_clockwise(self.xy, members[delaunay.simplices],
                                                  delaunay.neighbors)
        rim_facet, rim_outside, rim_key = self._rim(cavity, region, base)
        keep = _flood(simplices, neighbors, first, rim_key, base)
        # Renumber the kept triangles; an edge to one outside R becomes open.
        renumber = np.where(keep, np.cumsum(keep) - 1, -1)
        neighbors = np.where(neighbors >= 0, renumber[np.maximum(neighbors, 0)], -1)
        simplices, neighbors = simplices[keep], neighbors[keep]
        extra = simplices.shape[0] - region.size
        if extra < 0 or (_twice_area(self.xy, simplices) <= 0).any():
            return None
        # Directed edge k of a facet runs from its vertex k+1 to k+2, the
        # facet on its left. The new triangles' open edges (no new triangle
        # across) must equal R's rim edges one to one: with all triangles
        # counter-clockwise that proves they tile R exactly.
        key = _edge_keys(simplices, base)
        open_edges = np.flatnonzero(neighbors.ravel() < 0)
        if open_edges.size != rim_key.size:
            return None
        rim_order = np.argsort(rim_key)
        pos = np.minimum(np.searchsorted(rim_key[rim_order], key[open_edges]),
                         rim_key.size - 1)
        match = rim_order[pos]
        if (rim_key[match] != key[open_edges]).any() or np.unique(match).size != match.size:
            return None

        # The new triangles take the replaced facets' slots, then new ones.
        slots = np.concatenate([region, self.facets + np.arange(extra)])
        new_neighbors = np.where(neighbors >= 0, slots[np.maximum(neighbors, 0)], -1).ravel()
        across = rim_outside[match]
        new_neighbors[open_edges] = across
        # The survivors along R's rim now face the new triangles.
        outer = across >= 0
        facing = self.neighbors[across[outer]] == rim_facet[match][outer][:, None]
        old_rows = self.simplices[region].copy()
        count = self.facets + extra
        self.simplices, self.neighbors, self.table, self.settled = (
            _room(a, count) for a in (self.simplices, self.neighbors, self.table, self.settled))
        self.neighbors[across[outer], facing.argmax(axis=1)] = slots[open_edges[outer] // 3]
        self.simplices[slots] = simplices
        self.neighbors[slots] = new_neighbors.reshape(-1, 3)
        self.table[slots] = _facet_table(self.points, self.vertices[simplices])
        self.settled[slots] = False
        self.vertex_facet[simplices.ravel()] = np.repeat(slots, 3)
        self.facets = count
        return region, old_rows

    def _cavity(self, xy: np.ndarray, where: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Facets whose circumcircle holds one of the points ``xy`` (in facets ``where``).

        Grows each point's Bowyer-Watson cavity breadth-first from its
        facet, all points at once. A circle through the point counts as
        holding it: of four co-circular points (gridded data) either
        diagonal is Delaunay, and with both facets in the region Qhull may
        choose either without breaking the tiling. Returns a facet mask and
        a mask of the points with a non-empty cavity (all but points that
        the walk's tolerance placed just outside their facet's circle).
        """
        facets = self.facets
        point, facet = np.arange(len(xy)), np.asarray(where, dtype=np.intp)
        tested = np.sort(point * facets + facet)
        hit = self._in_circle(facet, xy[point])
        point, facet = point[hit], facet[hit]
        cavity = np.zeros(facets, dtype=bool)
        inserted = np.zeros(len(xy), dtype=bool)
        while point.size:
            cavity[facet] = True
            inserted[point] = True
            nearby = self.neighbors[facet].ravel()
            point = np.repeat(point, 3)[nearby >= 0]
            facet = nearby[nearby >= 0]
            key, first = np.unique(point * facets + facet, return_index=True)
            pos = np.minimum(np.searchsorted(tested, key), tested.size - 1)
            fresh = tested[pos] != key
            point, facet = point[first[fresh]], facet[first[fresh]]
            tested = np.sort(np.concatenate([tested, key[fresh]]))
            hit = self._in_circle(facet, xy[point])
            point, facet = point[hit], facet[hit]
        return cavity, inserted

    def _in_circle(self, facet: np.ndarray, xy: np.ndarray) -> np.ndarray:
        """Whether each point lies inside or on its facet's circumcircle."""
        tri = self.simplices[facet]
        a, b, c = (self.xy[tri[:, k]] - xy for k in range(3))
        lift = [(v ** 2).sum(axis=1) for v in (a, b, c)]
        det = (lift[0] * (b[:, 0] * c[:, 1] - c[:, 0] * b[:, 1])
               - lift[1] * (a[:, 0] * c[:, 1] - c[:, 0] * a[:, 1])
               + lift[2] * (a[:, 0] * b[:, 1] - b[:, 0] * a[:, 1]))
        return det >= 0

    def _rim(self, cavity: np.ndarray, region: np.ndarray, base: int
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The directed edges of R's boundary, as seen from inside R.

        Returns the region facet of each, the facet outside it (``-1`` at
        the hull) and its key (see :func:`_edge_keys`).
        """
        facet = np.repeat(region, 3)
        slot = np.tile(np.arange(3), region.size)
        outside = self.neighbors[facet, slot]
        rim = (outside < 0) | ~cavity[np.maximum(outside, 0)]
        facet, slot, outside = facet[rim], slot[rim], outside[rim]
        key = _edge_keys(self.simplices[facet], base)[np.arange(facet.size) * 3 + slot]
        return facet, outside, key


def _room(array: np.ndarray, rows: int) -> np.ndarray:
    """``array``, or a copy with spare rows, so that it holds at least ``rows`` rows.

    Capacity doubles, so growing one row at a time copies each row O(1) times.
    """
    if array.shape[0] >= rows:
        return array
    bigger = np.empty((max(rows, 2 * array.shape[0]),) + array.shape[1:], dtype=array.dtype)
    bigger[:array.shape[0]] = array
    return bigger


def _flood(simplices: np.ndarray, neighbors: np.ndarray, old: int, rim_key: np.ndarray,
           base: int) -> np.ndarray:
    """Mask of the triangles of a local triangulation that lie in the region R.

    Floods from the triangles at new points (local index ``old`` and up),
    which lie in R, across every edge that is not one of R's rim edges.
    """
    closed = np.sort(np.concatenate([rim_key, _reverse_keys(rim_key, base)]))
    key = _edge_keys(simplices, base)
    pos = np.minimum(np.searchsorted(closed, key), closed.size - 1)
    passable = ((closed[pos] != key) & (neighbors.ravel() >= 0)).reshape(-1, 3)
    inside = (simplices >= old).any(axis=1)
    front = np.flatnonzero(inside)
    while front.size:
        step = neighbors[front][passable[front]]
        step = np.unique(step[~inside[step]])
        inside[step] = True
        front = step
    return inside


def _edge_keys(simplices: np.ndarray, base: int) -> np.ndarray:
    """Key ``tail * base + head`` of each facet's directed edges, flattened row by row.

    Edge k runs from vertex k+1 to vertex k+2 (mod 3), opposite vertex k.
    """
    return (simplices[:, [1, 2, 0]] * base + simplices[:, [2, 0, 1]]).ravel()


def _reverse_keys(key: np.ndarray, base: int) -> np.ndarray:
    """The keys of the same edges run the other way."""
    return (key % base) * base + key // base


def _twice_area(xy: np.ndarray, simplices: np.ndarray) -> np.ndarray:
    """Twice the signed area of each triangle (positive counter-clockwise)."""
    a, b, c = (xy[simplices[:, k]] for k in range(3))
    return (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])


def _counter_clockwise(xy: np.ndarray, simplices: np.ndarray, neighbors: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Facets and neighbours as ``intp``, clockwise facets turned counter-clockwise."""
    simplices = simplices.astype(np.intp)
    neighbors = neighbors.astype(np.intp)
    clockwise = _twice_area(xy, simplices) < 0
    # Swapping vertices 1 and 2 reverses a facet; neighbours follow their
    # opposite vertices.
    simplices[clockwise] = simplices[clockwise][:, [0, 2, 1]]
    neighbors[clockwise] = neighbors[clockwise][:, [0, 2, 1]]
    return simplices, neighbors


def _facet_table(points: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """Plane and edge lines of facets with vertices ``points[corners]`` (counter-clockwise).

    Row layout: unit normal (3), plane offset, then for the edge opposite
    each vertex the outward unit normal in x, y and the line's offset, so
    that ``n . p - c`` is a point's signed distance beyond that edge.
    """
    a, b, c = (points[corners[:, k]] for k in range(3))
    table = np.empty((corners.shape[0], 13))
    normal = np.cross(b - a, c - a)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    table[:, _NORMAL] = normal
    table[:, _OFFSET] = np.einsum("ij,ij->i", normal, a)
    for k, (u, v) in enumerate(((b, c), (c, a), (a, b))):
        e = v[:, :2] - u[:, :2]
        outward = np.column_stack([e[:, 1], -e[:, 0]]) / np.hypot(e[:, 0], e[:, 1])[:, None]
        table[:, 4 + 3 * k:6 + 3 * k] = outward
        table[:, 6 + 3 * k] = np.einsum("ij,ij->i", outward, u[:, :2])
    return table


def _densify(points: np.ndarray, seeds: np.ndarray, own: np.ndarray, params: ATINParams,
             progress: Progress) -> np.ndarray:
    """Ground mask of the centred points, grown from ``seeds``.

    ``own`` holds each point's seed of its cell, where its first walk starts.
    """
    n = points.shape[0]
    ground = np.zeros(n, dtype=bool)
    ground[seeds] = True
    tin = _Tin(points, seeds)
    candidates = np.flatnonzero(~ground)
    start = tin.vertex_facet[np.searchsorted(seeds, own[candidates])]
    facet = tin.locate(points[candidates, :2], start)
    inside = facet >= 0
    outside = int(candidates.size - np.count_nonzero(inside))
    candidates, facet = candidates[inside], facet[inside]
    log.debug("ATIN: %d points, %d seeds, %d outside the seeds' hull", n, seeds.size, outside)
    iterations, done, total = 0, 0.0, max(candidates.size, 1)
    for iteration in range(1, params.max_iterations + 1):
        # Candidates of settled facets would fail again (module notes, Speed).
        judged = np.flatnonzero(~tin.settled[facet])
        distance, passed = tin.judge(candidates[judged], facet[judged], params)
        tin.settled[facet[judged]] = True
        winners = judged[passed]
        if winners.size == 0:
            break
        # The passing candidate closest to its facet, one per facet.
        order = np.lexsort((distance[passed], facet[winners]))
        winners = winners[order]
        first = np.ones(winners.size, dtype=bool)
        first[1:] = facet[winners[1:]] != facet[winners[:-1]]
        winners = winners[first]
        added, where = candidates[winners], facet[winners]
        ground[added] = True
        keep = np.ones(candidates.size, dtype=bool)
        keep[winners] = False
        candidates, facet = candidates[keep], facet[keep]

        facets = tin.facets
        region, old_rows = tin.insert(added, where)
        was_replaced = np.zeros(facets, dtype=bool)
        was_replaced[region] = True
        moved = np.flatnonzero(was_replaced[facet])
        # The old facet's vertices are still vertices, with the same local
        # indices; a walk from the nearest of them takes a few steps.
        xy = points[candidates[moved], :2]
        rows = old_rows[np.searchsorted(region, facet[moved])]
        facet[moved] = tin.locate(xy, tin.vertex_facet[tin.nearest_vertex(rows, xy)])
        # The hull cannot grow, so every candidate is found again; this only
        # guards against the walk's tolerance at the hull's edge.
        found = facet >= 0
        candidates, facet = candidates[found], facet[found]
        iterations = iteration
        log.debug("ATIN iteration %d: %d judged, %d added, %d ground", iteration, judged.size,
                  added.size, tin.vertex_count)
        # The iteration count is not known in advance; the share of
        # candidates left unjudged rises as the densification converges
        # (max keeps the bar monotonic).
        done = max(done, 1 - judged.size / total)
        progress.step(done, f"ATIN iteration {iteration}: {tin.vertex_count} ground points")
    else:
        log.warning("ATIN stopped at max_iterations (%d) while points were still being added; "
                    "raise max_iterations for a complete densification", params.max_iterations)
    log.info("ATIN: %d of %d points ground after %d iteration(s) (%d outside the seeds' hull)",
             int(ground.sum()), n, iterations, outside)
    return ground
