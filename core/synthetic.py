"""Synthetic two-epoch scenes: farmland over a mining basin, as UAV clouds.

A scene is gently sloped terrain with low-frequency relief and microrelief,
cut into long field strips as in Polish farmland. Each strip carries, per
epoch, a land cover: bare soil (with furrows that change between epochs),
stubble, meadow grass, cereals (with tramlines), rapeseed or maize; lodged
patches lower the canopy in places. As in the paper's datasets, one epoch is
a low-vegetation survey (young crops, short grass) and the other a vegetated
one, usually the second. Hedges run along some strip boundaries
and a few trees stand in the scene. Epoch 2 is lowered by a mining basin
with Knothe's influence profile, and both epochs carry a small georeferencing
offset.

The terrain's low-frequency relief is procedural (a few long waves) unless the
spec names an ALS file (``relief_file``): then the detrended relief of that
file's ground (:mod:`core.relief`) replaces the waves, shifted, rotated,
mirrored where the file is smaller than the scene and scaled in height, on the
scene's own tilt.

A photogrammetric cloud shows the top of what is there: on bare soil the
ground with 2–3 cm noise, in crops mostly the upper canopy, with noise that
grows with height, and the ground only where it can be seen. Image matching
fails in holes, more often in tall crops.

Everything is vectorised over points and deterministic for a seed. The true
ground of each epoch, the true displacement and the node truth are exact
functions, so targets for training and references for evaluation come
without interpolation.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import shapely
from pyproj import CRS

from core.errors import OutputError, ParameterError
from core.nodes import region_geojson

#: Land covers: canopy height range (m), share of points reaching the ground,
#: whether the field has tramlines, and how much more often matching fails.
COVERS = {
    "bare": dict(height=(0.0, 0.0), ground=1.0, tramlines=False, holes=1.0),
    "stubble": dict(height=(0.05, 0.20), ground=0.45, tramlines=False, holes=1.0),
    "grass": dict(height=(0.20, 0.60), ground=0.12, tramlines=False, holes=1.5),
    "cereal": dict(height=(0.60, 1.20), ground=0.05, tramlines=True, holes=2.0),
    "rapeseed": dict(height=(1.00, 1.60), ground=0.04, tramlines=True, holes=2.5),
    "maize": dict(height=(2.00, 3.00), ground=0.06, tramlines=False, holes=4.0),
}
COVER_NAMES = tuple(COVERS)

#: Covers of the low-vegetation survey (late autumn to early spring), as weights
#: in COVER_NAMES order: the paper pairs such a survey with a vegetated one.
_EARLY = (5, 2, 3, 2, 1, 0)
#: Cover of a strip in the vegetated survey given its early cover (weights in
#: COVER_NAMES order): crops grow or are harvested, bare soil is sown.
_LATER = {
    "bare": (3, 0, 0, 2, 1, 2),
    "stubble": (3, 2, 1, 1, 0, 1),
    "grass": (1, 1, 6, 0, 0, 0),
    "cereal": (1, 2, 0, 5, 0, 0),
    "rapeseed": (1, 2, 0, 0, 4, 0),
    "maize": (2, 1, 0, 0, 0, 1),
}
#: Share of a crop's full height reached in the early and in the vegetated survey.
_GROWTH = ((0.10, 0.35), (0.50, 1.00))
#: Probability that the vegetated survey is the first epoch, not the second.
_VEGETATED_FIRST = 0.3
#: Changes whenever the same seed would draw a different scene, so caches of
#: training images built from scenes are rebuilt.
GENERATOR_VERSION = 3
#: Tallest canopy of each crop when ``tall_crops`` raises it (m): ripe maize,
#: rapeseed in flower, cereal before harvest.
_TALL = {"cereal": 1.4, "rapeseed": 2.0, "maize": 3.6}
#: Maize row spacing (m).
_MAIZE_ROWS = 0.75

#: Cell of the rasters that hold holes and lodged patches (m).
_MASK_RES = 0.05
#: Share of :meth:`SceneSpec.random` scenes laid on real relief when files are given.
RELIEF_SHARE = 0.5
#: Range of the height factor drawn for real relief.
_RELIEF_SCALE = (0.5, 1.5)


@dataclass(frozen=True)
class SceneSpec:
    """Parameters of a synthetic scene; everything else is drawn from ``seed``.

    Attributes
    ----------
    seed : int
        Random seed; equal specs give identical scenes.
    size : float
        Side of the square region polygon (m).
    margin : float
        Data beyond the region on every side (m), for the processing windows.
    origin : (float, float)
        South-west corner of the region (EPSG:2180 coordinates by default).
    crs : str
        CRS written into the files.
    density : float
        Mean points per m² per epoch.
    base_elevation : float
        Terrain elevation at the origin (m).
    max_slope : float
        Largest regional terrain gradient drawn (m/m).
    relief : float
        Amplitude of the low-frequency undulation (m).
    microrelief : float
        Amplitude of furrows and clods on bare soil (m).
    basin_depth : float
        Maximum subsidence of epoch 2 (m, positive down); 0 for a stable area.
    basin_radius : float
        Radius of main influence ``R`` of the basin (m).
    basin_centre : (float, float) or None
        Basin centre; ``None`` draws one within ``R`` of the region centre.
    noise : float
        Standard deviation of point noise on bare soil (m).
    vegetation : float
        Probability that a strip is cropped rather than bare in each epoch's
        draw; 0 gives a bare scene, 1 leaves no bare strip.
    hole_fraction : float
        Share of bare area where matching fails; crops multiply it.
    trees_per_ha : float
        Trees in the scene per hectare.
    hedges : bool
        Whether hedges run along some strip boundaries.
    epoch_offset : float
        Standard deviation of each epoch's vertical georeferencing offset (m).
    covers : tuple of str, optional
        Force the covers of epoch 1 and 2 for every strip (for tests).
    canopy_closure : float
        Share of cropped strips (and meadows) whose canopy is closed, so that
        almost no ground is seen through it (0 to 1).
    tall_crops : float
        Share of cereal, rapeseed and maize strips grown up to their tallest
        (1.4, 2.0 and 3.6 m) instead of the usual ranges (0 to 1).
    both_grown : float
        Probability that a strip's crop is already well grown in the
        low-vegetation survey, so that it stands tall in both epochs (0 to 1).
    matching : float
        Strength of dense-image-matching artefacts (0 to 1): surfaces bridged
        over the gaps in a canopy, blobs and blunders, holes in the shadows of
        trees, heights smeared across field edges, wind-blown canopy.
    crop_gaps : float
        Sparse patches (failed germination, wet spots) per 100 m² of crop.
    maize_rows : bool
        Whether maize stands in 0.75 m rows, with the ground seen between young rows.
    roads, ditches : int
        Farm roads (3-6 m, cambered) and drainage ditches (0.4-1.5 m deep, real
        ground) laid along strip edges.
    relief_file : str or None
        An ALS file (LAS/LAZ with classified ground and a CRS in metres) whose
        detrended ground relief (:func:`core.relief.load_relief`) replaces the
        procedural waves (``relief`` is then unused); ``None``: procedural terrain.
    relief_rotation : float
        Angle by which the file's relief is turned, counter-clockwise (degrees).
    relief_offset : (float, float)
        Where the scene's centre lies in the file, as shares (0 to 1) of the
        range of centres that keep the whole scene inside the file in x and y
        (of the whole file where it is smaller than the scene; the relief is
        mirrored beyond its edges).
    relief_scale : float
        Factor on the relief's heights.
    relief_flip : bool
        Whether the relief is mirrored (east-west, before the rotation).
    """

    seed: int = 0
    size: float = 40.0
    margin: float = 12.0
    origin: tuple[float, float] = (566_000.0, 244_000.0)
    crs: str = "EPSG:2180"
    density: float = 800.0
    base_elevation: float = 250.0
    max_slope: float = 0.04
    relief: float = 0.5
    microrelief: float = 0.04
    basin_depth: float = 0.8
    basin_radius: float = 60.0
    basin_centre: tuple[float, float] | None = None
    noise: float = 0.02
    vegetation: float = 0.6
    hole_fraction: float = 0.02
    trees_per_ha: float = 4.0
    hedges: bool = True
    epoch_offset: float = 0.01
    covers: tuple[str, str] | None = field(default=None)
    canopy_closure: float = 0.0
    tall_crops: float = 0.0
    both_grown: float = 0.0
    matching: float = 0.0
    crop_gaps: float = 0.0
    maize_rows: bool = False
    roads: int = 0
    ditches: int = 0
    relief_file: str | None = None
    relief_rotation: float = 0.0
    relief_offset: tuple[float, float] = (0.5, 0.5)
    relief_scale: float = 1.0
    relief_flip: bool = False

    def __post_init__(self) -> None:
        for name in ("size", "density", "basin_radius"):
            if not getattr(self, name) > 0:
                raise ParameterError(f"{name} must be positive, got {getattr(self, name)!r}")
        for name in ("roads", "ditches"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
                raise ParameterError(f"{name} must be a whole number >= 0, got {value!r}")
        if not self.crop_gaps >= 0:
            raise ParameterError(f"crop_gaps must be >= 0, got {self.crop_gaps!r}")
        for name in ("vegetation", "hole_fraction", "canopy_closure", "tall_crops",
                     "both_grown", "matching"):
            if not 0 <= getattr(self, name) <= 1:
                raise ParameterError(f"{name} must be in [0, 1], got {getattr(self, name)!r}")
        if self.covers is not None and not set(self.covers) <= set(COVERS):
            raise ParameterError(
                f"covers must name two of {', '.join(COVER_NAMES)}, got {self.covers!r}")
        if self.relief_file is not None:
            if not isinstance(self.relief_file, (str, Path)) or not str(self.relief_file):
                raise ParameterError(f"relief_file must be a path, got {self.relief_file!r}")
            object.__setattr__(self, "relief_file", str(self.relief_file))
        offset = tuple(self.relief_offset) if isinstance(self.relief_offset, (tuple, list)) else ()
        if len(offset) != 2 or not all(isinstance(f, (int, float, np.floating))
                                       and not isinstance(f, bool) and 0 <= f <= 1
                                       for f in offset):
            raise ParameterError(
                f"relief_offset must be two shares in [0, 1], got {self.relief_offset!r}")
        object.__setattr__(self, "relief_offset", tuple(float(f) for f in offset))
        if not 0 < self.relief_scale < np.inf:
            raise ParameterError(f"relief_scale must be positive, got {self.relief_scale!r}")
        if not np.isfinite(self.relief_rotation):
            raise ParameterError(f"relief_rotation must be finite, got {self.relief_rotation!r}")

    @classmethod
    def random(cls, seed: int, size: float = 40.0, margin: float = 6.0,
               relief_files: tuple = (), relief_share: float = RELIEF_SHARE,
               **fixed) -> SceneSpec:
        """A scene with every free parameter drawn from realistic ranges.

        Densities span sparse to dense UAV blocks (100-3000 points/m²), slopes up
        to 12 %, point noise 1-5 cm, basins from none to 2 m deep, canopies from
        open to closed and up to 3.6 m tall, matching artefacts from none to
        strong, roads and ditches; ``fixed`` overrides any field. The ranges are
        part of :data:`GENERATOR_VERSION`.

        With ``relief_files`` (ALS files, see :func:`draw_relief`), a share
        ``relief_share`` of the scenes lies on the real relief of one of them.
        That draw has a stream of its own, so every other field, and every
        scene drawn without real relief, is the scene drawn without the files.
        """
        rng = np.random.default_rng([seed, 99])
        drawn = dict(
            density=float(np.exp(rng.uniform(np.log(100), np.log(3000)))),
            base_elevation=float(rng.uniform(150, 450)),
            max_slope=float(rng.uniform(0.0, 0.12)),
            relief=float(rng.uniform(0.0, 2.0)),
            microrelief=float(rng.uniform(0.01, 0.10)),
            basin_depth=float(rng.choice([0.0, rng.uniform(0.1, 2.0)], p=[0.3, 0.7])),
            basin_radius=float(rng.uniform(40, 200)),
            noise=float(rng.uniform(0.01, 0.05)),
            vegetation=float(rng.uniform(0.2, 0.95)),
            hole_fraction=float(rng.uniform(0.0, 0.08)),
            trees_per_ha=float(rng.uniform(0, 12)),
            hedges=bool(rng.random() < 0.5),
            epoch_offset=float(rng.uniform(0.0, 0.03)),
            canopy_closure=float(rng.uniform(0.0, 0.8)),
            tall_crops=float(rng.uniform(0.0, 0.7)),
            both_grown=float(rng.uniform(0.0, 0.6)),
            matching=float(rng.uniform(0.0, 1.0)),
            crop_gaps=float(rng.uniform(0.0, 1.0)),
            maize_rows=bool(rng.random() < 0.7),
            roads=int(rng.choice(3, p=[0.5, 0.35, 0.15])),
            ditches=int(rng.choice(3, p=[0.55, 0.3, 0.15])),
        )
        drawn.update(draw_relief(seed, relief_files, relief_share))
        return cls(seed=seed, size=size, margin=margin, **{**drawn, **fixed})

    @property
    def centre(self) -> tuple[float, float]:
        """Centre of the region."""
        return (self.origin[0] + self.size / 2, self.origin[1] + self.size / 2)

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """Extent of the data: the region plus the margin."""
        x0, y0 = self.origin
        return (x0 - self.margin, y0 - self.margin,
                x0 + self.size + self.margin, y0 + self.size + self.margin)

    @property
    def region_wkt(self) -> str:
        """The square region polygon as WKT."""
        x0, y0 = self.origin
        x1, y1 = x0 + self.size, y0 + self.size
        return f"POLYGON (({x0} {y0}, {x1} {y0}, {x1} {y1}, {x0} {y1}, {x0} {y0}))"


class Scene:
    """The drawn layout of a scene: terrain, strips, covers, trees, basin.

    Parameters
    ----------
    spec : SceneSpec
    """

    def __init__(self, spec: SceneSpec) -> None:
        self.spec = spec
        rng = np.random.default_rng([spec.seed, 0])
        # Terrain: a plane plus a few long waves (wavelengths 40-200 m).
        angle = rng.uniform(0, 2 * np.pi)
        slope = rng.uniform(0, spec.max_slope)
        self.gradient = (slope * np.cos(angle), slope * np.sin(angle))
        self.waves = [(rng.uniform(40, 200), rng.uniform(0, 2 * np.pi), rng.uniform(0, 2 * np.pi),
                       rng.uniform(0.3, 1.0) * spec.relief / 3) for _ in range(3)]
        # Strips: parallel fields across the scene, 8-45 m wide.
        self.strip_angle = rng.uniform(0, np.pi)
        extent = spec.size + 2 * spec.margin
        reach = extent * np.sqrt(2) / 2 + 1
        edges = [-reach]
        while edges[-1] < reach:
            edges.append(edges[-1] + rng.uniform(8, 45))
        self.edges = np.array(edges)
        n = len(edges) - 1
        self.cover = np.zeros((2, n), dtype=np.int64)
        for i in range(n):
            early = self._draw_cover(rng, _EARLY)
            self.cover[:, i] = (early, self._draw_cover(rng, _LATER[COVER_NAMES[early]]))
        growth = np.stack([rng.uniform(*_GROWTH[0], n), rng.uniform(*_GROWTH[1], n)])
        if rng.random() < _VEGETATED_FIRST:
            self.cover, growth = self.cover[::-1].copy(), growth[::-1].copy()
        # ``vegetation`` thins the crops: the strips that lose the draw stay bare.
        self.cover[rng.random((2, n)) >= spec.vegetation] = 0
        if spec.covers is not None:
            self.cover[:] = np.array([COVER_NAMES.index(c) for c in spec.covers])[:, None]
        lo = np.array([COVERS[c]["height"][0] for c in COVER_NAMES])
        hi = np.array([COVERS[c]["height"][1] for c in COVER_NAMES])
        # Stubble is cut to its height; everything else grows with the season.
        grows = self.cover != COVER_NAMES.index("stubble")
        full = lo[self.cover] + rng.random((2, n)) * (hi - lo)[self.cover]
        growth = np.where(grows, growth, 1.0)
        self.height = full * growth
        # Furrows per strip and epoch: spacing, direction relative to the strip, phase.
        self.furrow = np.stack([rng.uniform(0.25, 0.8, (2, n)), rng.uniform(-0.3, 0.3, (2, n)),
                                rng.uniform(0, 2 * np.pi, (2, n)), rng.uniform(0.2, 1.0, (2, n))])
        self.tram_phase = rng.uniform(0, 20, (2, n))
        # Lodged patches (discs where the canopy lies flattened), per epoch.
        x0, y0, x1, y1 = spec.bounds
        n_lodge = rng.poisson(extent * extent / 400)
        self.lodged = [np.column_stack([rng.uniform(x0, x1, n_lodge), rng.uniform(y0, y1, n_lodge),
                                        rng.uniform(1, 4, n_lodge)]) for _ in range(2)]
        # Trees: paraboloid crowns; hedges: bands along some strip edges.
        n_trees = rng.poisson(spec.trees_per_ha * extent * extent / 1e4)
        self.trees = np.column_stack([rng.uniform(x0, x1, n_trees), rng.uniform(y0, y1, n_trees),
                                      rng.uniform(2, 5, n_trees), rng.uniform(6, 15, n_trees)])
        self.hedge_edges = (self.edges[1:-1][rng.random(n - 1) < 0.25] if spec.hedges
                            else np.zeros(0))
        self.hedge_height = rng.uniform(2, 4, self.hedge_edges.size)
        # Basin centre: given, or drawn near the region.
        if spec.basin_centre is None:
            r, a = rng.uniform(0, spec.basin_radius), rng.uniform(0, 2 * np.pi)
            cx, cy = spec.centre
            self.basin_centre = (cx + r * np.cos(a), cy + r * np.sin(a))
        else:
            self.basin_centre = spec.basin_centre
        self.offset = rng.normal(0, spec.epoch_offset, 2)
        self._draw_version3(extent, full, growth)
        self._place_relief(extent)

    def _place_relief(self, extent: float) -> None:
        """Load the spec's real relief and place the scene on it (draws nothing)."""
        spec = self.spec
        self.relief = None
        if spec.relief_file is None:
            return
        from core.relief import load_relief

        self.relief = load_relief(spec.relief_file)
        # Every rotation of the scene's data square fits in a circle of this radius.
        radius = extent * np.sqrt(2) / 2
        centre = []
        for share, length in zip(spec.relief_offset, (self.relief.width, self.relief.height)):
            room = length - 2 * radius
            centre.append(radius + share * room if room >= 0 else share * length)
        self.relief_centre = (float(centre[0]), float(centre[1]))
        angle = np.deg2rad(spec.relief_rotation)
        self.relief_turn = (float(np.cos(angle)), float(np.sin(angle)))

    def relief_coordinates(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Where scene points ``(x, y)`` fall in the relief file (m from its first node).

        Offsets from the scene centre are mirrored (``relief_flip``), turned by
        ``relief_rotation`` and added to :attr:`relief_centre`; they are not
        folded into the file (:meth:`core.relief.Relief.__call__` does that).
        """
        cx, cy = self.spec.centre
        dx, dy = np.asarray(x, dtype=np.float64) - cx, np.asarray(y, dtype=np.float64) - cy
        if self.spec.relief_flip:
            dx = -dx
        cos, sin = self.relief_turn
        return (self.relief_centre[0] + cos * dx - sin * dy,
                self.relief_centre[1] + sin * dx + cos * dy)

    def real_relief(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """The scaled real relief at scene points (0 without a relief file)."""
        if self.relief is None:
            return np.zeros(np.broadcast(np.asarray(x), np.asarray(y)).shape)
        return self.spec.relief_scale * self.relief(*self.relief_coordinates(x, y))

    def _draw_version3(self, extent: float, full: np.ndarray, growth: np.ndarray) -> None:
        """Draw what generator version 3 added, from a stream of its own.

        ``full`` and ``growth`` are the strips' full-grown heights and the share
        of them reached per epoch, as version 2 drew them (changed in place).
        With its options at their defaults a spec gives the version-2 scene.
        """
        spec = self.spec
        rng = np.random.default_rng([spec.seed, 7])
        n = self.edges.size - 1
        # Tall crops: the vegetated survey of a strip (its epoch of more growth)
        # gets a cereal, rapeseed or maize near its tallest.
        tall = rng.random(n) < spec.tall_crops
        crops = [COVER_NAMES.index(c) for c in _TALL]
        crop = rng.choice(crops, n)
        reach = rng.uniform(0.75, 1.0, n)
        later = np.argmax(growth, axis=0)
        for i in np.flatnonzero(tall):
            e = later[i]
            if spec.covers is None:
                self.cover[e, i] = crop[i]
            name = COVER_NAMES[self.cover[e, i]]
            if name in _TALL:      # forced covers stay, and only crops grow tall
                full[e, i] = reach[i] * _TALL[name]
                growth[e, i] = max(growth[e, i], 0.85)
        # Crops already grown in the low-vegetation survey: the same crop, shorter.
        grown = rng.uniform(0.4, 0.9, n)
        both = rng.random(n) < spec.both_grown
        for i in np.flatnonzero(both):
            e = later[i]
            if COVER_NAMES[self.cover[e, i]] in ("grass", *_TALL) and (
                    spec.covers is None or self.cover[1 - e, i] == self.cover[e, i]):
                self.cover[1 - e, i] = self.cover[e, i]
                full[1 - e, i] = full[e, i]
                growth[1 - e, i] = grown[i] * growth[e, i]
        grows = (self.cover != COVER_NAMES.index("stubble")) & (self.cover != 0)
        self.height = np.where(grows, full * growth, self.height)
        # Closed canopies hide the ground almost entirely.
        closed = rng.random((2, n)) < spec.canopy_closure
        self.ground_factor = np.where(closed, rng.uniform(0.0, 0.15, (2, n)), 1.0)
        # Sparse patches in crops, the same in both epochs.
        x0, y0, x1, y1 = spec.bounds
        n_gaps = rng.poisson(spec.crop_gaps * extent * extent / 100)
        self.gaps = np.column_stack([rng.uniform(x0, x1, n_gaps), rng.uniform(y0, y1, n_gaps),
                                     rng.uniform(0.3, 2.0, n_gaps)])
        # Roads and ditches along strip edges that carry no hedge.
        free = np.setdiff1d(self.edges[1:-1], self.hedge_edges)
        picked = rng.permutation(free)
        self.road_edges = picked[:spec.roads]
        self.road_half = rng.uniform(1.5, 3.0, self.road_edges.size)
        self.road_camber = rng.uniform(0.05, 0.20, self.road_edges.size)
        self.ditch_edges = picked[spec.roads:spec.roads + spec.ditches]
        self.ditch_half = rng.uniform(0.75, 2.0, self.ditch_edges.size)
        self.ditch_depth = rng.uniform(0.4, 1.5, self.ditch_edges.size)
        self.ditch_grass = rng.uniform(0.1, 0.6, (2, self.ditch_edges.size))
        # Matching artefacts: the width over which heights smear across an edge,
        # and holes in the shadows of trees (the sun in the south, ±40°).
        self.smear = spec.matching * rng.uniform(0.3, 1.5)
        sun = np.pi / 2 + rng.uniform(-0.7, 0.7)
        length = self.trees[:, 3] * rng.uniform(0.4, 1.2, len(self.trees))
        keep = rng.random(len(self.trees)) < spec.matching
        shift = self.trees[:, 2] + 0.5 * length
        self.shadows = np.column_stack([self.trees[:, 0] + shift * np.cos(sun),
                                        self.trees[:, 1] + shift * np.sin(sun),
                                        np.maximum(0.5 * length, 0.5)])[keep]

    @staticmethod
    def _draw_cover(rng: np.random.Generator, weights) -> int:
        w = np.asarray(weights, dtype=float)
        return int(rng.choice(len(w), p=w / w.sum()))

    def _strip(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Strip index and across-strip coordinate of each point."""
        cx, cy = self.spec.centre
        across = (x - cx) * np.cos(self.strip_angle) + (y - cy) * np.sin(self.strip_angle)
        idx = np.clip(np.searchsorted(self.edges, across) - 1, 0, self.edges.size - 2)
        return idx, across

    def terrain(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Smooth terrain shared by both epochs (no furrows, no basin).

        The regional plane plus either the procedural waves or, with a relief
        file, the real relief in their place.
        """
        s = self.spec
        dx, dy = x - s.origin[0], y - s.origin[1]
        z = s.base_elevation + self.gradient[0] * dx + self.gradient[1] * dy
        if self.relief is not None:
            return z + self.real_relief(x, y)
        for wavelength, direction, phase, amp in self.waves:
            along = dx * np.cos(direction) + dy * np.sin(direction)
            z = z + amp * np.sin(2 * np.pi * along / wavelength + phase)
        return z

    def subsidence(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """True vertical displacement of epoch 2 (negative down): Knothe's profile.

        ``w(r) = -W exp(-π r² / R²)`` for an extraction centred at the basin centre.
        """
        cx, cy = self.basin_centre
        r2 = (np.asarray(x) - cx) ** 2 + (np.asarray(y) - cy) ** 2
        return -self.spec.basin_depth * np.exp(-np.pi * r2 / self.spec.basin_radius ** 2)

    def ground(self, x: np.ndarray, y: np.ndarray, epoch: int) -> np.ndarray:
        """True ground of ``epoch``: terrain, furrows on tilled strips, basin, offset."""
        _check_epoch(epoch)
        strip, across = self._strip(x, y)
        e = epoch - 1
        spacing, skew, phase, amp = (self.furrow[k][e][strip] for k in range(4))
        along = across + skew * ((x - self.spec.centre[0]) * -np.sin(self.strip_angle)
                                 + (y - self.spec.centre[1]) * np.cos(self.strip_angle))
        # Furrows are sharpest on tilled bare soil, softened under crops.
        tilled = np.where(self.cover[e][strip] == 0, 1.0, 0.4)
        road, road_d = _band(across, self.road_edges, self.road_half)
        ditch, ditch_d = _band(across, self.ditch_edges, self.ditch_half)
        if self.road_edges.size or self.ditch_edges.size:
            tilled = np.where((road >= 0) | (ditch >= 0), 0.0, tilled)
        z = self.terrain(x, y) + self.spec.microrelief * amp * tilled * np.sin(
            2 * np.pi * along / spacing + phase)
        if self.road_edges.size:
            # Roads are built up above the fields, with a crown.
            rise = self.road_camber[road] * (1 - 0.5 * (road_d / self.road_half[road]) ** 2)
            z = z + np.where(road >= 0, rise, 0.0)
        if self.ditch_edges.size:
            cut = self.ditch_depth[ditch] * (1 - (ditch_d / self.ditch_half[ditch]) ** 2)
            z = z - np.where(ditch >= 0, cut, 0.0)
        if epoch == 2:
            z = z + self.subsidence(x, y)
        return z + self.offset[e]

    def surface(self, x: np.ndarray, y: np.ndarray, epoch: int,
                rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Height above ground of what the camera sees at each point, and its noise σ."""
        e = epoch - 1
        strip, across = self._strip(x, y)
        cover = self.cover[e][strip]
        props = [COVERS[c] for c in COVER_NAMES]
        ground_share = np.array([p["ground"] for p in props])[cover] * self.ground_factor[e][strip]
        tram = np.array([p["tramlines"] for p in props])[cover]
        # Tramlines: two 0.5 m wheel tracks 1.8 m apart, every 20 m.
        pos = np.mod(across - self.tram_phase[e][strip], 20.0)
        in_track = tram & ((np.abs(pos - 0.6) < 0.25) | (np.abs(pos - 2.4) < 0.25))
        ground_share = np.where(in_track, 0.85, ground_share)
        height = self.height[e][strip]
        if self.smear > 0:
            height = self._smeared(height, strip, across, e)
        height = height * (1 + 0.15 * np.sin(x / 2.3 + y / 3.1) * np.cos(x / 1.3 - y / 1.9))
        if self.spec.maize_rows:
            # Young maize shows the ground between its rows; grown maize closes them.
            maize = cover == COVER_NAMES.index("maize")
            between = 0.5 * (1 - np.cos(2 * np.pi * across / _MAIZE_ROWS))
            open_rows = np.clip(1 - height / 2.5, 0.1, 0.7) * between
            height = np.where(maize, height * (1 - open_rows), height)
            ground_share = np.where(maize, np.minimum(ground_share * (1 + 4 * open_rows), 1.0),
                                    ground_share)
        lodge = self.lodged[e]
        flat = self._in_discs(x, y, lodge[:, 0], lodge[:, 1], lodge[:, 2])
        height = np.where(flat, 0.3 * height, height)
        if len(self.gaps):
            gap = self._in_discs(x, y, self.gaps[:, 0], self.gaps[:, 1], self.gaps[:, 2])
            gap &= height > 0.1
            height = np.where(gap, 0.15 * height, height)
            ground_share = np.where(gap, np.maximum(ground_share, 0.6), ground_share)
        if self.road_edges.size:
            road = _band(across, self.road_edges, self.road_half)[0] >= 0
            height, ground_share = np.where(road, 0.0, height), np.where(road, 1.0, ground_share)
        if self.ditch_edges.size:
            ditch = _band(across, self.ditch_edges, self.ditch_half)[0]
            weeds = self.ditch_grass[e][ditch]
            height = np.where(ditch >= 0, weeds, height)
            ground_share = np.where(ditch >= 0, 0.1, ground_share)
        on_canopy = rng.random(x.size) >= ground_share
        # The camera sees mostly the top of the canopy, sometimes deeper into it.
        depth = rng.beta(1.2, 4.0, x.size)
        above = np.where(on_canopy, height * (1 - depth), 0.0)
        m = self.spec.matching
        if m > 0:
            # Matching bridges the small gaps a camera sees the ground through.
            extra = np.random.default_rng([self.spec.seed, 8, epoch])
            bridged = ~on_canopy & (height > 0.1) & (extra.random(x.size) < 0.7 * m)
            above = np.where(bridged, height * extra.uniform(0.3, 0.9, x.size), above)
        above = np.maximum(above, self._woody(x, y, epoch, rng))
        # Wind moves the canopy between the images, which roughens it.
        sigma = self.spec.noise + 0.05 * (1 + 0.8 * m) * above
        return above, sigma

    def _smeared(self, height: np.ndarray, strip: np.ndarray, across: np.ndarray,
                 e: int) -> np.ndarray:
        """Strip heights blended with the neighbour's near an edge, as matching smears them."""
        to_lower = across - self.edges[strip]
        to_upper = self.edges[strip + 1] - across
        d = np.minimum(to_lower, to_upper)
        neighbour = np.clip(np.where(to_lower < to_upper, strip - 1, strip + 1), 0,
                            self.edges.size - 2)
        w = np.where(d < self.smear, 0.5 * (1 - d / self.smear), 0.0)
        return (1 - w) * height + w * self.height[e][neighbour]

    def _woody(self, x: np.ndarray, y: np.ndarray, epoch: int,
               rng: np.random.Generator) -> np.ndarray:
        """Height of tree crowns and hedges seen at each point (0 elsewhere)."""
        top = np.zeros(x.size)
        for cx, cy, r, h in self.trees:
            d2 = ((x - cx) ** 2 + (y - cy) ** 2) / (r * r)
            top = np.where(d2 < 1, np.maximum(top, h * (1 - 0.6 * d2)), top)
        if self.hedge_edges.size:
            _, across = self._strip(x, y)
            for edge, h in zip(self.hedge_edges, self.hedge_height):
                band = np.abs(across - edge) < 1.0
                top = np.where(band, np.maximum(top, h * (1 - 0.3 * np.abs(across - edge))), top)
        # Some points fall through the crown to the ground or branches.
        through = rng.random(x.size) < 0.15
        return np.where(through, top * rng.random(x.size), top)

    def holes(self, x: np.ndarray, y: np.ndarray, epoch: int) -> np.ndarray:
        """Mask of points lost to failed image matching in ``epoch``."""
        s = self.spec
        rng = np.random.default_rng([s.seed, 3, epoch])
        x0, y0, x1, y1 = s.bounds
        area = (x1 - x0) * (y1 - y0)
        mean_r = 1.2
        # Draw for the worst cover (maize, 4x) and keep each hole by its cover's rate.
        worst = max(c["holes"] for c in COVERS.values())
        # E[r²] of the gamma(2, mean_r / 2) radii is 1.5 mean_r².
        n = rng.poisson(s.hole_fraction * area / (np.pi * 1.5 * mean_r ** 2) * worst)
        hx, hy = rng.uniform(x0, x1, n), rng.uniform(y0, y1, n)
        hr = rng.gamma(2.0, mean_r / 2, n)
        strip, _ = self._strip(hx, hy)
        rate = np.array([COVERS[c]["holes"] for c in COVER_NAMES])[self.cover[epoch - 1][strip]]
        # Crops that fail matching more often keep more of the drawn holes.
        keep = rng.random(n) < rate / worst
        hx, hy, hr = hx[keep], hy[keep], hr[keep]
        if len(self.shadows):
            # Deep shadows give no texture to match.
            hx, hy, hr = (np.concatenate([a, self.shadows[:, k]]) for k, a in enumerate((hx, hy, hr)))
        return self._in_discs(x, y, hx, hy, hr)

    def _in_discs(self, x: np.ndarray, y: np.ndarray, cx: np.ndarray, cy: np.ndarray,
                  r: np.ndarray) -> np.ndarray:
        """Whether each point lies in any of the discs, via a 5 cm mask raster.

        Discs are burnt into the raster one small window at a time, so the cost
        grows with the discs' area and the point count, not with their product.
        """
        return self._disc_raster(x, y, cx, cy, r, None)

    def _disc_raster(self, x: np.ndarray, y: np.ndarray, cx: np.ndarray, cy: np.ndarray,
                     r: np.ndarray, amplitude: np.ndarray | None) -> np.ndarray:
        """Discs burnt into a 5 cm raster, sampled at the points.

        Without ``amplitude`` the raster is a mask; with it each disc adds a
        paraboloid dome ``amplitude · (1 − d²/r²)``. Discs are burnt one small
        window at a time, so the cost grows with the discs' area and the point
        count, not with their product.
        """
        res = _MASK_RES
        x0, y0, x1, y1 = self.spec.bounds
        ncols, nrows = int(np.ceil((x1 - x0) / res)), int(np.ceil((y1 - y0) / res))
        raster = np.zeros((nrows, ncols), dtype=bool if amplitude is None else np.float64)
        amps = np.zeros(len(cx)) if amplitude is None else amplitude
        for px, py, pr, pa in zip(cx, cy, r, amps):   # one small window per disc
            c0, c1 = max(int((px - pr - x0) / res), 0), min(int((px + pr - x0) / res) + 1, ncols)
            r0, r1 = max(int((py - pr - y0) / res), 0), min(int((py + pr - y0) / res) + 1, nrows)
            if c0 >= c1 or r0 >= r1:
                continue
            gx = x0 + (np.arange(c0, c1) + 0.5) * res - px
            gy = y0 + (np.arange(r0, r1) + 0.5) * res - py
            d2 = (gy[:, None] ** 2 + gx[None, :] ** 2) / (pr * pr)
            if amplitude is None:
                raster[r0:r1, c0:c1] |= d2 < 1
            else:
                raster[r0:r1, c0:c1] += pa * np.maximum(1 - d2, 0.0)
        col = np.clip(((x - x0) / res).astype(np.int64), 0, ncols - 1)
        row = np.clip(((y - y0) / res).astype(np.int64), 0, nrows - 1)
        return raster[row, col]

    def _blunders(self, x: np.ndarray, y: np.ndarray, epoch: int) -> np.ndarray:
        """Height errors of failed matches: blobs above or sunk below the surface, and spikes."""
        m = self.spec.matching
        rng = np.random.default_rng([self.spec.seed, 9, epoch])
        x0, y0, x1, y1 = self.spec.bounds
        n = rng.poisson(m * (x1 - x0) * (y1 - y0) / 150)
        up = rng.random(n) < 0.75
        amplitude = np.where(up, rng.uniform(0.15, 1.2, n), -rng.uniform(0.1, 0.5, n))
        dz = self._disc_raster(x, y, rng.uniform(x0, x1, n), rng.uniform(y0, y1, n),
                               rng.uniform(0.15, 1.0, n), amplitude)
        spike = rng.random(x.size) < 3e-4 * m
        return dz + np.where(spike, rng.normal(0.0, 1.5, x.size), 0.0)

    def points(self, epoch: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Points ``(x, y, z)`` of ``epoch``."""
        _check_epoch(epoch)
        s = self.spec
        rng = np.random.default_rng([s.seed, 1, epoch])
        x0, y0, x1, y1 = s.bounds
        n = rng.poisson(s.density * (x1 - x0) * (y1 - y0))
        x, y = rng.uniform(x0, x1, n), rng.uniform(y0, y1, n)
        keep = ~self.holes(x, y, epoch)
        x, y = x[keep], y[keep]
        above, sigma = self.surface(x, y, epoch, rng)
        z = self.ground(x, y, epoch) + above + rng.normal(0.0, 1.0, x.size) * sigma
        if s.matching > 0:
            z = z + self._blunders(x, y, epoch)
        return x, y, z

    def node_truth(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """True displacement at nodes: the basin's, without microrelief or offsets."""
        return self.subsidence(x, y)


def draw_relief(seed: int, relief_files=(), share: float = RELIEF_SHARE) -> dict:
    """The real-relief fields of :class:`SceneSpec` drawn for ``seed``.

    Parameters
    ----------
    seed : int
        The scene seed; the draw has its own stream (``[seed, 99, 1]``).
    relief_files : sequence of str or pathlib.Path
        ALS files to choose from (see :func:`core.relief.usable`); empty: none.
    share : float
        Probability that the scene uses one of them (0 to 1).

    Returns
    -------
    dict
        ``relief_file`` (one of the files, picked uniformly), a rotation of
        0-360°, an offset anywhere in the file, a height factor of 0.5-1.5 and
        a mirror flag; empty when the scene keeps procedural terrain. The same
        number of values is drawn either way, so the draw of a seed does not
        depend on ``share``'s outcome.
    """
    if not 0 <= share <= 1:
        raise ParameterError(f"relief share must be in [0, 1], got {share!r}")
    files = [str(f) for f in relief_files]
    if not files:
        return {}
    rng = np.random.default_rng([seed, 99, 1])
    uses = rng.random() < share
    pick = int(rng.integers(len(files)))
    drawn = dict(relief_file=files[pick], relief_rotation=float(rng.uniform(0, 360)),
                 relief_offset=(float(rng.random()), float(rng.random())),
                 relief_scale=float(rng.uniform(*_RELIEF_SCALE)),
                 relief_flip=bool(rng.random() < 0.5))
    return drawn if uses else {}


def _band(across: np.ndarray, edges: np.ndarray, half: np.ndarray
          ) -> tuple[np.ndarray, np.ndarray]:
    """Which band along a strip edge each point lies in (−1: none), and its distance from the edge."""
    which = np.full(across.shape, -1, dtype=np.int64)
    dist = np.zeros(across.shape)
    for k, (edge, h) in enumerate(zip(edges, half)):
        d = np.abs(across - edge)
        inside = d < h
        which = np.where(inside, k, which)
        dist = np.where(inside, d, dist)
    return which, dist


def _check_epoch(epoch: int) -> None:
    if epoch not in (1, 2):
        raise ParameterError(f"epoch must be 1 or 2, got {epoch!r}")


def epoch_points(spec: SceneSpec, epoch: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points ``(x, y, z)`` of epoch 1 or 2 of the scene ``spec``."""
    return Scene(spec).points(epoch)


def subsidence(spec: SceneSpec, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """True displacement of the scene ``spec`` at ``(x, y)``."""
    return Scene(spec).subsidence(x, y)


def write_las(path: Path, x: np.ndarray, y: np.ndarray, z: np.ndarray, crs: str | CRS | None,
              classification: np.ndarray | None = None) -> None:
    """Write points as LAS 1.4 (point format 6, mm scale); ``.laz`` compresses."""
    import laspy

    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales = np.array([0.001, 0.001, 0.001])
    header.offsets = np.floor([x.min(), y.min(), z.min()]) if x.size else np.zeros(3)
    if crs is not None:
        header.add_crs(CRS.from_user_input(crs))
    las = laspy.LasData(header)
    las.x, las.y, las.z = x, y, z
    if classification is not None:
        las.classification = classification
    las.write(str(path))


def write_scene(folder: Path, spec: SceneSpec, compress: bool = True) -> dict[str, Path]:
    """Write both epochs, the region and the truth of ``spec`` into ``folder``.

    Returns the paths under the keys ``epoch1``, ``epoch2``, ``region`` and
    ``truth`` (a JSON with the spec and the basin, for evaluation).
    """
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"{folder}: cannot create scene folder ({exc.strerror})") from None
    scene = Scene(spec)
    ext = "laz" if compress else "las"
    paths = {"epoch1": folder / f"epoch1.{ext}", "epoch2": folder / f"epoch2.{ext}",
             "region": folder / "region.geojson", "truth": folder / "truth.json"}
    for epoch in (1, 2):
        write_las(paths[f"epoch{epoch}"], *scene.points(epoch), spec.crs)
    region = region_geojson(shapely.from_wkt(spec.region_wkt), CRS.from_user_input(spec.crs),
                            {"name": "synthetic region"})
    paths["region"].write_text(json.dumps(region), encoding="utf-8")
    truth = {"spec": asdict(spec), "basin_centre": list(scene.basin_centre),
             "covers": [[COVER_NAMES[c] for c in row] for row in scene.cover]}
    if scene.relief is not None:
        # The scene centre's place in the relief raster, whose first node lies
        # at ``origin`` in the file's CRS.
        truth["relief"] = {"centre": list(scene.relief_centre), "origin": list(scene.relief.origin),
                           "res": scene.relief.res}
    paths["truth"].write_text(json.dumps(truth, indent=2), encoding="utf-8")
    return paths
