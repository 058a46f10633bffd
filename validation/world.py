"""An independent validation world: two-epoch UAV-photogrammetry clouds of farmland.

``build(scenario, seed)`` draws a scene (terrain, fields, crops, features, a
subsidence basin, the conditions of both flights) and returns a :class:`World`
whose bare earth, land cover and vegetation height can be evaluated anywhere and
whose point clouds are generated on demand. ``write`` stores a scene as LAS/LAZ
clouds, a region GeoJSON, a per-node truth table and a JSON record of the draw.

Run ``python -m validation.world --list`` for the scenarios.
"""

import argparse
import csv
import json
import math
import os
import sys
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import special

from . import matching
from .crops import (CEREAL, COVERS, LODGED, ROW_KINDS, SOIL, SOIL_KEYS, STAND_KEYS,
                    TREE, soil_params, stand_params)
from .layout import Feature, Layout, draw_feature, put, tree_traits
from .scenarios import SCENARIOS, SEASONS
from .terrain import Raster, fractal_relief, hash01, smooth_noise, subsidence

CRS = "EPSG:2180"
#: South of the Upper Silesian Coal Basin in PL-1992 (easting, northing), on a 10 m multiple.
DEFAULT_ORIGIN = (480000.0, 260000.0)
NODE_SPACING = 10.0
CELL = 0.05
#: Candidate points generated per chunk: bounds the memory of the per-point model.
CHUNK = 1_500_000
#: Feature kinds in increasing priority: a later one wins where footprints overlap.
PRIORITY = ("verge", "trees", "hedge", "road", "ditch")
#: Per-point stand arrays (a subset of STAND_KEYS that features and patches can override).
POINT_KEYS = ("kind", "label", "height", "p_open", "w_gap", "pen", "k_tex", "tex", "drop", "sigf")


@dataclass
class _Loc:
    """Where points are: absolute, scene-local and strip coordinates, field and feature."""

    x: np.ndarray
    y: np.ndarray
    xl: np.ndarray
    yl: np.ndarray
    u: np.ndarray
    v: np.ndarray
    field: np.ndarray
    feat: np.ndarray
    dist: np.ndarray

    def along(self, feature: Feature) -> np.ndarray:
        """Coordinate of the points along a feature's line."""
        return self.v if feature.axis == 0 else self.u


def _log_uniform(rng, low, high):
    """A number between ``low`` and ``high``, uniform in its logarithm."""
    return float(math.exp(rng.uniform(math.log(low), math.log(high))))


class World:
    """A drawn two-epoch scene. Create it with :func:`build`.

    Attributes
    ----------
    scenario, seed : str, int
    size, margin : float
        Side of the square region and the width of data around it, metres.
    origin : tuple of float
        Lower-left corner of the region.
    crs : str
        "EPSG:2180".
    bounds : tuple of float
        (xmin, ymin, xmax, ymax) of the data: the region grown by ``margin``.
    region : tuple of float
        (xmin, ymin, xmax, ymax) of the region.
    region_wkt : str
        The region as a WKT polygon.
    density : tuple of float
        Nominal matched-point density of epoch 1 and epoch 2, points/m².
    params : dict
        Everything drawn, JSON-ready (also written to ``world.json``).
    """

    COVERS = COVERS

    def __init__(self, scenario: str, seed: int, size: float, margin: float, origin,
                 density: float | None):
        if scenario not in SCENARIOS:
            raise ValueError(f"unknown scenario {scenario!r}; known: {', '.join(SCENARIOS)}")
        if size <= 0 or margin < 0:
            raise ValueError("size must be positive and margin non-negative")
        self.scenario, self.seed = scenario, int(seed)
        self.size, self.margin = float(size), float(margin)
        self.origin = (float(origin[0]), float(origin[1]))
        self.crs = CRS
        x0, y0 = self.origin
        self.region = (x0, y0, x0 + self.size, y0 + self.size)
        self.bounds = (x0 - self.margin, y0 - self.margin,
                       x0 + self.size + self.margin, y0 + self.size + self.margin)
        self.region_wkt = (f"POLYGON (({x0:.3f} {y0:.3f}, {x0 + size:.3f} {y0:.3f}, "
                           f"{x0 + size:.3f} {y0 + size:.3f}, {x0:.3f} {y0 + size:.3f}, "
                           f"{x0:.3f} {y0:.3f}))")
        self._centre = (x0 + self.size / 2, y0 + self.size / 2)
        self._key = zlib.crc32(scenario.encode())
        spec = SCENARIOS[scenario]
        streams = [np.random.default_rng(s)
                   for s in np.random.SeedSequence([self._key, self.seed]).spawn(8)]
        self.params: dict = {"scenario": scenario, "seed": self.seed,
                             "description": spec.description}
        self._draw_density(streams[0], density)
        self._draw_terrain(streams[1])
        self._draw_layout(streams[2], spec)
        self._draw_fields(streams[3], spec)
        self._draw_basin(streams[4], spec)
        self._draw_epochs(streams[5], spec)
        self._draw_holes(streams[6], spec)
        self._draw_rasters(streams[7])
        self._prepare_surfaces()

    # ------------------------------------------------------------------ drawing

    def _pad_bounds(self, pad: float = 1.5):
        """The data bounds grown by ``pad`` metres (rasters reach past the data)."""
        b = self.bounds
        return (b[0] - pad, b[1] - pad, b[2] + pad, b[3] + pad)

    def _area_ha(self) -> float:
        """Area of the data bounds in hectares."""
        b = self.bounds
        return (b[2] - b[0]) * (b[3] - b[1]) / 1e4

    def _draw_density(self, rng, override):
        """Nominal point densities of both epochs."""
        nominal = _log_uniform(rng, 100.0, 3000.0)
        ratio = _log_uniform(rng, 0.75, 1.33)
        if override is not None:
            if override <= 0:
                raise ValueError("density must be positive")
            nominal = float(override)
        self.density = (nominal, nominal * ratio)
        self.params["density"] = {"nominal": nominal, "epoch1": nominal, "epoch2": nominal * ratio,
                                  "overridden": override is not None}

    def _draw_terrain(self, rng):
        """Base relief: elevation level, undulation and regional slope."""
        p = dict(level=rng.uniform(220.0, 320.0), relief=rng.uniform(0.3, 2.0),
                 beta=rng.uniform(2.8, 3.5), slope=rng.uniform(0.0, 0.06),
                 aspect=rng.uniform(0.0, 2 * math.pi))
        relief = fractal_relief(rng, self._pad_bounds(3.0), p["relief"], p["beta"], p["slope"],
                                p["aspect"])
        relief.values += p["level"]
        self._base = relief
        self.params["terrain"] = p

    def _draw_layout(self, rng, spec):
        """Strips, fields and the linear features on their boundaries."""
        angle = rng.uniform(0.0, math.pi)
        b = self.bounds
        extent = 0.5 * math.hypot(b[2] - b[0], b[3] - b[1]) + 2.0

        def renewal(low, high):
            pos, out = -extent + rng.uniform(0.0, high), []
            while pos < extent:
                out.append(float(pos))
                pos += rng.uniform(low, high)
            return out

        edges = renewal(*spec.strip_width)
        cuts = [renewal(*spec.cut_spacing) for _ in range(len(edges) + 1)]
        kinds = {}
        if spec.boundaries == "features":
            order = list(np.argsort(np.abs(edges)))
            for kind, i in zip(rng.permutation(["hedge", "trees", "road", "ditch"]), order):
                kinds[int(i)] = str(kind)
            for i in order[4:]:
                if rng.random() < 0.5:
                    kinds[int(i)] = "verge"
        elif spec.boundaries == "verges":
            for i in range(len(edges)):
                if rng.random() < 0.3:
                    kinds[i] = "verge"
        features = [draw_feature(rng, kind, 0, edges[i], i + 1, spec.seasons)
                    for i, kind in sorted(kinds.items())]
        if spec.boundaries == "features" and rng.random() < 0.5:
            # A cross ditch or verge cuts every strip, as field drains and headlands do.
            pos = float(rng.uniform(-self.size / 3, self.size / 3))
            features.append(draw_feature(rng, str(rng.choice(["ditch", "verge"])), 1, pos,
                                         len(edges) + 1, spec.seasons))
            cuts = [sorted(c + [pos]) for c in cuts]
        features.sort(key=lambda f: PRIORITY.index(f.kind))
        self._layout = Layout(self._centre, angle, edges, cuts)
        self._features = features
        self._trees = [f for f in features if f.kind == "trees"]
        self._feature_micro = np.array([f.micro() for f in features] + [0.0])
        self.params["layout"] = {"angle": angle, "strip_edges": edges, "cuts": cuts,
                                 "features": [{"kind": f.kind, "axis": f.axis, "pos": f.pos,
                                               **f.p} for f in features]}

    def _draw_fields(self, rng, spec):
        """Crop stand and soil state of every field in both epochs."""
        n = self._layout.n_fields
        strips = self._layout.strip_of_field()
        angle = self.params["layout"]["angle"]
        stands = [{key: np.zeros(n) for key in STAND_KEYS} for _ in range(2)]
        soils = [{key: np.zeros(n) for key in SOIL_KEYS} for _ in range(2)]
        geo = {key: np.zeros(n) for key in ("ca", "sa", "phase", "tphase")}
        record = []
        for i in range(n):
            history = spec.fields(rng)
            # Rows and work mostly run along the strip; some fields are worked across it.
            axis = angle + (math.pi / 2 if rng.random() < 0.25 else 0.0)
            normal = axis + math.pi / 2
            geo["ca"][i], geo["sa"][i] = math.cos(normal), math.sin(normal)
            geo["phase"][i], geo["tphase"][i] = rng.uniform(0, 1), rng.uniform(0, 1)
            st = [stand_params(rng, s) for s in history["stands"]]
            if st[0]["kind"] == st[1]["kind"]:
                # The same crop keeps its rows, plant spacing and tramlines.
                for key in ("row", "plant", "tram", "gauge", "track"):
                    st[1][key] = st[0][key]
            so = [soil_params(rng, history["soils"][0], axis)]
            if history["worked"]:
                second = soil_params(rng, history["soils"][1], axis)
                second["micro_id"] = 1
            else:
                second = dict(so[0])
                if spec.settling and second["till"] != 0:
                    # Loosened soil slumps under rain; its ridges weather down.
                    second["level"] *= 1.0 - rng.uniform(0.1, 0.4)
                    second["amp"] *= rng.uniform(0.7, 1.0)
            so.append(second)
            for k in range(2):
                for key in STAND_KEYS:
                    stands[k][key][i] = st[k][key]
                for key in SOIL_KEYS:
                    soils[k][key][i] = so[k][key]
            record.append({"strip": int(strips[i]), "history": history, "worked": history["worked"],
                           "stands": st, "soils": so})
        for k in range(2):
            for key in ("kind", "label"):
                stands[k][key] = stands[k][key].astype(np.int16)
            soils[k]["till"] = soils[k]["till"].astype(np.int8)
            soils[k]["micro_id"] = soils[k]["micro_id"].astype(np.int8)
            soils[k]["ca"] = np.cos(soils[k]["angle"])
            soils[k]["sa"] = np.sin(soils[k]["angle"])
        self._stands, self._soils, self._geo = stands, soils, geo
        self.params["fields"] = record

    def _draw_basin(self, rng, spec):
        """The subsidence trough, if the scenario forms one."""
        basin = None
        if rng.random() < spec.basin:
            radius = rng.uniform(50.0, 200.0)
            dist = rng.uniform(0.0, 0.5 * self.size + 0.5 * radius)
            phi = rng.uniform(0.0, 2 * math.pi)
            basin = dict(kind=str(rng.choice(["point", "panel"])),
                         depth=rng.uniform(*spec.basin_depth), radius=radius,
                         x=self._centre[0] + dist * math.cos(phi),
                         y=self._centre[1] + dist * math.sin(phi),
                         length=rng.uniform(1.0, 2.5) * radius, width=rng.uniform(0.8, 1.6) * radius,
                         angle=rng.uniform(0.0, math.pi))
        self._basin = basin
        self.params["subsidence"] = basin

    def _draw_epochs(self, rng, spec):
        """Flight and weather conditions of both epochs."""
        epochs = []
        for k, season in enumerate(spec.seasons):
            wind = rng.uniform(0.0, 1.0)
            lean, lean_dir = wind * rng.uniform(0.0, 0.1), rng.uniform(0.0, 2 * math.pi)
            uniform_frac = rng.uniform(0.0, 0.2)
            epochs.append(dict(
                season=season, leaf=SEASONS[season]["leaf"], density=self.density[k],
                # Epoch 1 is the reference; epoch 2 carries the georeferencing offset.
                offset=0.0 if k == 0 else rng.uniform(-0.02, 0.02),
                sun_elevation=rng.uniform(*SEASONS[season]["sun"]), sun_azimuth=rng.uniform(140, 220),
                wind=wind, lean=[lean * math.cos(lean_dir), lean * math.sin(lean_dir)],
                theta=[3.0, rng.uniform(18.0, 30.0)], sigma=rng.uniform(0.010, 0.022),
                corr_amp=rng.uniform(0.003, 0.010), blunder_rate=_log_uniform(rng, 1e-4, 1e-3),
                blobs_per_ha=rng.uniform(2.0, 20.0), smear_radius=rng.uniform(0.2, 0.7),
                smear_prob=rng.uniform(0.2, 0.6), shadow_drop=rng.uniform(0.3, 0.85),
                uniform_frac=uniform_frac,
                uniform_q=float(special.ndtri(1.0 - uniform_frac)),
                uniform_drop=rng.uniform(0.5, 0.95), dens_amp=rng.uniform(0.1, 0.3),
                gap_fail=rng.uniform(0.2, 0.5)))
        self._epochs = epochs
        self.params["epochs"] = epochs

    def _ellipses(self, rng, count, radius, drop=(0.7, 1.0)):
        """``count`` random ellipses within the bounds, semi-axis ``a`` in ``radius``."""
        b = self.bounds
        out = []
        for _ in range(count):
            a = rng.uniform(*radius)
            out.append(dict(x=rng.uniform(b[0], b[2]), y=rng.uniform(b[1], b[3]), a=a,
                            b=a * rng.uniform(0.4, 1.0), angle=rng.uniform(0, math.pi),
                            drop=rng.uniform(*drop)))
        return out

    def _draw_holes(self, rng, spec):
        """Holes, puddles and blobs of both epochs."""
        ha = self._area_ha()
        holes = [[], []]
        puddles = [[], []]
        if spec.holes == "many":
            shared = self._ellipses(rng, rng.poisson(rng.uniform(4, 10) * ha), (0.5, 3.0))
            xs, ys = self.nodes()
            # Holes over nodes: the pipeline must decline these (half the square empty).
            for i in rng.choice(xs.size, size=min(xs.size, int(rng.integers(1, 4))), replace=False):
                r = rng.uniform(0.7, 1.2)
                shared.append(dict(x=xs[i] + rng.uniform(-0.3, 0.3), y=ys[i] + rng.uniform(-0.3, 0.3),
                                   a=r, b=r, angle=0.0, drop=1.0))
            wet = self._ellipses(rng, rng.poisson(rng.uniform(2, 6) * ha), (0.5, 2.5), (1.0, 1.0))
            for k in range(2):
                holes[k] = shared + self._ellipses(rng, rng.poisson(rng.uniform(3, 8) * ha), (0.3, 2.0))
                puddles[k] = wet + self._ellipses(rng, rng.poisson(1.0 * ha), (0.3, 1.5), (1.0, 1.0))
        else:
            wet = self._ellipses(rng, rng.poisson(0.5 * ha), (0.3, 1.5), (1.0, 1.0))
            for k in range(2):
                holes[k] = self._ellipses(rng, rng.poisson(rng.uniform(0.5, 3.0) * ha), (0.3, 1.5))
                puddles[k] = list(wet)
        blobs = []
        b = self.bounds
        for k in range(2):
            rows = []
            for _ in range(rng.poisson(self._epochs[k]["blobs_per_ha"] * ha)):
                up = rng.random() < 0.7
                rows.append(dict(x=rng.uniform(b[0], b[2]), y=rng.uniform(b[1], b[3]),
                                 radius=rng.uniform(0.2, 1.5),
                                 offset=rng.uniform(0.3, 4.0) if up else -rng.uniform(0.3, 2.0),
                                 fraction=rng.uniform(0.3, 0.9)))
            blobs.append(rows)
        self._hole_list, self._puddle_list, self._blob_list = holes, puddles, blobs
        self.params.update(holes=holes, puddles=puddles, blobs=blobs)

    def _draw_rasters(self, rng):
        """Noise fields and the rasterised holes, puddles and blobs."""
        pad = self._pad_bounds()
        self._micro = [smooth_noise(rng, pad, CELL, 0.06) for _ in range(2)]
        self._tex = smooth_noise(rng, pad, CELL, 0.15)
        self._lodge = smooth_noise(rng, pad, 0.5, rng.uniform(2.0, 5.0))
        self._sparse = smooth_noise(rng, pad, 0.5, rng.uniform(1.5, 4.0))
        self._uniform = [smooth_noise(rng, pad, 0.5, rng.uniform(1.0, 4.0)) for _ in range(2)]
        self._dens = [smooth_noise(rng, pad, 0.5, 3.0) for _ in range(2)]
        self._corr = [smooth_noise(rng, pad, 0.5, rng.uniform(2.0, 6.0)) for _ in range(2)]
        self._holes, self._water, self._blob_ids, self._blob_table = [], [], [], []
        for k in range(2):
            holes = Raster.empty(pad, 0.1)
            for e in self._hole_list[k]:
                _paint(holes, e, e["drop"], maximum=True)
            water = Raster.empty(pad, 0.1, np.uint8)
            for e in self._puddle_list[k]:
                _paint(water, e, 1)
            ids = Raster.empty(pad, 0.1, np.int16, -1)
            table = np.zeros((len(self._blob_list[k]), 5))
            for i, bl in enumerate(self._blob_list[k]):
                _paint(ids, dict(x=bl["x"], y=bl["y"], a=bl["radius"], b=bl["radius"], angle=0.0), i)
                table[i] = bl["x"], bl["y"], bl["radius"], bl["offset"], bl["fraction"]
            self._holes.append(holes)
            self._water.append(water)
            self._blob_ids.append(ids)
            self._blob_table.append(table)

    def _prepare_surfaces(self):
        """Smooth top surface (ground + canopy envelope) and sun shadows of both epochs."""
        self._surface, self._shadow = [], []
        for k in range(2):
            surface = Raster.empty(self._pad_bounds(), 0.2, np.float64)
            xs, ys = surface.nodes()
            loc = self._locate(xs.ravel(), ys.ravel())
            height = self._stand(loc, k)["height"]
            surface.values = (self._ground(loc, k, fine=False) + height).reshape(xs.shape)
            self._surface.append(surface)
            ep = self._epochs[k]
            tan_sun = math.tan(math.radians(ep["sun_elevation"]))
            az = math.radians(ep["sun_azimuth"])
            sx, sy = math.sin(az), math.cos(az)  # horizontal direction towards the sun
            tallest = float(height.max())
            shadow = np.zeros(xs.shape, dtype=bool)
            for t in np.arange(0.2, min(40.0, (tallest + 0.3) / tan_sun), 0.2):
                shadow |= surface.nearest(xs + t * sx, ys + t * sy) > surface.values + t * tan_sun + 0.05
            self._shadow.append(Raster(shadow.astype(np.uint8), surface.x0, surface.y0, 0.2))

    # ------------------------------------------------------------ evaluation

    def _locate(self, x, y) -> _Loc:
        """Field and feature of each point."""
        x = np.asarray(x, dtype=np.float64).ravel()
        y = np.asarray(y, dtype=np.float64).ravel()
        u, v = self._layout.uv(x, y)
        feat = np.full(x.size, -1, dtype=np.int16)
        dist = np.zeros(x.size)
        for i, f in enumerate(self._features):
            d = (u if f.axis == 0 else v) - f.pos
            inside = np.abs(d) < f.reach
            feat[inside] = i
            dist[inside] = d[inside]
        return _Loc(x, y, x - self._centre[0], y - self._centre[1], u, v,
                    self._layout.field(u, v), feat, dist)

    def _ground(self, loc: _Loc, k: int, fine: bool = True) -> np.ndarray:
        """Bare earth of epoch index ``k``; without tillage ridges and microrelief unless ``fine``."""
        soil, f = self._soils[k], loc.field
        infield = loc.feat < 0
        z = self._base(loc.x, loc.y) + np.where(infield, soil["level"][f], 0.0)
        if fine:
            till = np.where(infield, soil["till"][f], 0)
            for code in (1, 2):
                idx = np.nonzero(till == code)[0]
                if not idx.size:
                    continue
                fi = f[idx]
                c = loc.xl[idx] * soil["ca"][fi] + loc.yl[idx] * soil["sa"][fi]
                t = c / soil["period"][fi] + soil["phase"][fi]
                if code == 1:
                    # Plough slices: asymmetric ridges, and a dead furrow every land width.
                    ridge = (np.sin(2 * np.pi * t) + 0.3 * np.sin(4 * np.pi * t + 0.8)) / 1.2
                    land = c / soil["dead"][fi] + soil["phase"][fi]
                    gap = np.abs(land - np.rint(land)) * soil["dead"][fi]
                    z[idx] += soil["amp"][fi] * ridge - soil["dead_depth"][fi] * np.exp(-(gap / 0.3) ** 2)
                else:
                    z[idx] += soil["amp"][fi] * np.cos(2 * np.pi * t)
            amp = np.where(infield, soil["micro_amp"][f], self._feature_micro[loc.feat])
            micro = self._micro[0](loc.x, loc.y)
            second = np.nonzero(infield & (soil["micro_id"][f] == 1))[0]
            if second.size:
                micro[second] = self._micro[1](loc.x[second], loc.y[second])
            z += amp * micro
        for i, feature in enumerate(self._features):
            idx = np.nonzero(loc.feat == i)[0]
            if idx.size:
                z[idx] += feature.relief(loc.dist[idx])
        if k == 1:
            z += subsidence(loc.x, loc.y, self._basin)
        return z

    def _stand(self, loc: _Loc, k: int) -> dict:
        """Per-point stand (:data:`POINT_KEYS` plus ``lodged``, ``sparse``) of epoch index ``k``."""
        st, f = self._stands[k], loc.field
        out = {key: st[key][f] for key in POINT_KEYS}
        out["lodged"] = np.zeros(f.size, dtype=bool)
        infield = loc.feat < 0
        idx = np.nonzero(infield & np.isfinite(st["lodge_q"][f]))[0]
        if idx.size:
            sel = idx[self._lodge(loc.x[idx], loc.y[idx]) > st["lodge_q"][f[idx]]]
            put(out, sel, CEREAL, "lodged_cereal", st["lodge_h"][f[sel]], **LODGED)
            out["lodged"][sel] = True
        out["sparse"] = np.zeros(f.size, dtype=bool)
        idx = np.nonzero(infield & np.isfinite(st["sparse_q"][f]) & ~out["lodged"])[0]
        if idx.size:
            # Thin patches (poor emergence, wet spots): shorter, open, ground shows through.
            sel = idx[self._sparse(loc.x[idx], loc.y[idx]) > st["sparse_q"][f[idx]]]
            out["height"][sel] *= st["sparse_f"][f[sel]]
            out["p_open"][sel] += 0.25
            out["w_gap"][sel] = 0.2
            out["sparse"][sel] = True
        leaf = self._epochs[k]["leaf"]
        for i, feature in enumerate(self._features):
            idx = np.nonzero(loc.feat == i)[0]
            if idx.size:
                feature.stand(out, idx, loc.dist[idx], loc.along(feature)[idx], k, leaf)
        for feature in self._trees:
            d = (loc.u if feature.axis == 0 else loc.v) - feature.pos
            near = np.nonzero(np.abs(d) < feature.crown_reach)[0]
            if near.size:
                crown = feature.crowns(d[near], loc.along(feature)[near])
                over = crown > out["height"][near]
                put(out, near[over], TREE, "tree", crown[over], **tree_traits(leaf))
        wet = np.nonzero(self._water[k].nearest(loc.x, loc.y) > 0)[0]
        if wet.size:
            put(out, wet, SOIL, "water", 0.0, drop=0.95, sigf=2.0)
            out["lodged"][wet] = False
        return out

    def _canopy(self, loc: _Loc, out: dict, k: int):
        """Canopy top height, height of the plants beside a structural gap, and distance into it.

        The gap distance is NaN where the point is not in a row gap or a tramline.
        """
        h = out["height"].copy()
        vary = np.nonzero((out["tex"] > 0) & (h > 0))[0]
        if vary.size:
            h[vary] *= np.clip(1.0 + out["tex"][vary] * self._tex(loc.x[vary], loc.y[vary]), 0.3, 2.0)
        h_edge = np.zeros_like(h)
        gap = np.full_like(h, np.nan)
        idx = np.nonzero(np.isin(out["kind"], ROW_KINDS) & ~out["lodged"])[0]
        if not idx.size:
            return h, h_edge, gap
        st, geo, f = self._stands[k], self._geo, loc.field[idx]
        lean = self._epochs[k]["lean"]
        # Wind bends the canopy downwind, by more for taller plants.
        bend = h[idx] / 3.0
        xs, ys = loc.xl[idx] - lean[0] * bend, loc.yl[idx] - lean[1] * bend
        c = xs * geo["ca"][f] + ys * geo["sa"][f]
        along = -xs * geo["sa"][f] + ys * geo["ca"][f]
        spacing, half = st["row"][f], st["half"][f]
        t = c / spacing + geo["phase"][f]
        row = np.rint(t)
        delta = np.abs(t - row) * spacing
        plant = np.floor(along / st["plant"][f] + hash01(row, f, 7))
        envelope = h[idx] * (1.0 + st["pvar"][f] * (2.0 * hash01(row, plant, f) - 1.0))
        inside = delta < half
        droop = st["droop"][f]
        top = envelope * (1.0 - droop * (delta / np.maximum(half, 1e-6)) ** 2)
        h_row = np.where(inside, top, 0.0)
        edge = np.where(inside, 0.0, envelope * (1.0 - droop))
        into = np.where(inside, np.nan, delta - half)
        tram = st["tram"][f]
        lanes = np.nonzero(tram > 0)[0]
        if lanes.size:
            fl = f[lanes]
            tt = c[lanes] / tram[lanes] + geo["tphase"][fl]
            offset = np.abs(tt - np.rint(tt)) * tram[lanes]
            wheel = np.abs(offset - st["gauge"][fl] / 2)
            track = wheel < st["track"][fl] / 2
            sel = lanes[track]
            h_row[sel] = 0.0
            edge[sel] = envelope[sel]
            into[sel] = st["track"][fl][track] / 2 - wheel[track]
        h[idx], h_edge[idx], gap[idx] = h_row, edge, into
        return h, h_edge, gap

    # ---------------------------------------------------------------- public

    @staticmethod
    def _epoch(epoch: int) -> int:
        """Epoch index (0, 1) of a public epoch number (1, 2)."""
        if epoch not in (1, 2):
            raise ValueError(f"epoch must be 1 or 2, not {epoch!r}")
        return epoch - 1

    def ground(self, x, y, epoch: int) -> np.ndarray:
        """True bare-earth elevation at ``x``, ``y`` in ``epoch`` (1 or 2), metres.

        This is the surface the points were generated over: terrain, microrelief,
        tillage, road beds and ditches, and in epoch 2 the subsidence. It excludes
        the georeferencing offset and every matching error.
        """
        shape = np.shape(x)
        return self._ground(self._locate(x, y), self._epoch(epoch)).reshape(shape)

    def cover(self, x, y, epoch: int) -> np.ndarray:
        """Land-cover label (one of :attr:`COVERS`) at ``x``, ``y`` in ``epoch``."""
        shape = np.shape(x)
        label = self._stand(self._locate(x, y), self._epoch(epoch))["label"]
        return np.asarray(COVERS, dtype=object)[label].astype(str).reshape(shape)

    def vegetation_height(self, x, y, epoch: int) -> np.ndarray:
        """True canopy height above the ground (0 on bare soil, roads, in row gaps), metres."""
        shape = np.shape(x)
        k = self._epoch(epoch)
        loc = self._locate(x, y)
        return self._canopy(loc, self._stand(loc, k), k)[0].reshape(shape)

    def subsidence(self, x, y) -> np.ndarray:
        """Vertical displacement from mining alone (negative down), metres."""
        return subsidence(x, y, self._basin)

    def nodes(self) -> tuple[np.ndarray, np.ndarray]:
        """Nodes of the 10 m lattice (multiples of 10 m) inside or on the region square."""
        x0, y0, x1, y1 = self.region
        xs = np.arange(math.ceil(x0 / NODE_SPACING - 1e-9), math.floor(x1 / NODE_SPACING + 1e-9) + 1)
        ys = np.arange(math.ceil(y0 / NODE_SPACING - 1e-9), math.floor(y1 / NODE_SPACING + 1e-9) + 1)
        gx, gy = np.meshgrid(xs * NODE_SPACING, ys * NODE_SPACING)
        return gx.ravel(), gy.ravel()

    @staticmethod
    def _square(x, y):
        """Centres of the 400 cells (5 cm) of the 1 m square around each node."""
        offsets = (np.arange(20) - 9.5) * CELL
        ox, oy = np.meshgrid(offsets, offsets)
        x = np.atleast_1d(np.asarray(x, dtype=np.float64))
        y = np.atleast_1d(np.asarray(y, dtype=np.float64))
        return x[:, None] + ox.ravel(), y[:, None] + oy.ravel()

    def node_truth(self, x, y) -> np.ndarray:
        """True displacement at nodes: median of ground(2) - ground(1) over the node's 1 m square."""
        sx, sy = self._square(x, y)
        dz = self.ground(sx, sy, 2) - self.ground(sx, sy, 1)
        out = np.median(dz, axis=1)
        return out if np.ndim(x) else out[0]

    def truth(self) -> dict[str, np.ndarray]:
        """The truth table of :func:`write`: one entry per lattice node in the region."""
        x, y = self.nodes()
        sx, sy = self._square(x, y)
        table = {"x": x, "y": y, "dz_m": self.node_truth(x, y)}
        labels, heights = [], []
        for epoch in (1, 2):
            k = epoch - 1
            loc = self._locate(sx, sy)
            stand = self._stand(loc, k)
            heights.append(self._canopy(loc, stand, k)[0].reshape(sx.shape).mean(axis=1))
            codes = stand["label"].reshape(sx.shape)
            counts = np.stack([(codes == c).sum(axis=1) for c in range(len(COVERS))], axis=1)
            labels.append(np.asarray(COVERS)[counts.argmax(axis=1)])
        table.update(cover1=labels[0], cover2=labels[1], veg1_m=heights[0], veg2_m=heights[1])
        table["land_cover"] = np.where(heights[0] > heights[1], labels[0], labels[1])
        return table

    def chunks(self, epoch: int):
        """Yield the points of ``epoch`` as ``(x, y, z)`` blocks (row bands of the bounds)."""
        k = self._epoch(epoch)
        density = self._epochs[k]["density"]
        xmin, ymin, xmax, ymax = self.bounds
        width = xmax - xmin
        bands = max(1, math.ceil(density * width * (ymax - ymin) / CHUNK))
        edges = np.linspace(ymin, ymax, bands + 1)
        for i in range(bands):
            rng = np.random.default_rng(np.random.SeedSequence([self._key, self.seed, 10 + epoch, i]))
            n = rng.poisson(density * width * (edges[i + 1] - edges[i]))
            x = rng.uniform(xmin, xmax, n)
            y = rng.uniform(edges[i], edges[i + 1], n)
            yield matching.match(self, k, x, y, rng)

    def points(self, epoch: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """All points of ``epoch`` (1 or 2) as float64 ``x``, ``y``, ``z``; deterministic."""
        parts = list(self.chunks(epoch))
        return tuple(np.concatenate([p[i] for p in parts]) for i in range(3))


def _paint(raster: Raster, ellipse: dict, value, maximum: bool = False) -> None:
    """Set the nodes of ``raster`` inside an ellipse to ``value`` (or raise them to it)."""
    r = max(ellipse["a"], ellipse["b"])
    step = raster.step
    ny, nx = raster.values.shape
    j0 = max(int((ellipse["x"] - r - raster.x0) / step), 0)
    j1 = min(int((ellipse["x"] + r - raster.x0) / step) + 2, nx)
    i0 = max(int((ellipse["y"] - r - raster.y0) / step), 0)
    i1 = min(int((ellipse["y"] + r - raster.y0) / step) + 2, ny)
    if j0 >= j1 or i0 >= i1:
        return
    gx, gy = np.meshgrid(raster.x0 + step * np.arange(j0, j1) - ellipse["x"],
                         raster.y0 + step * np.arange(i0, i1) - ellipse["y"])
    ca, sa = math.cos(ellipse["angle"]), math.sin(ellipse["angle"])
    inside = (((gx * ca + gy * sa) / ellipse["a"]) ** 2
              + ((-gx * sa + gy * ca) / ellipse["b"]) ** 2) <= 1.0
    block = raster.values[i0:i1, j0:j1]
    block[inside] = np.maximum(block[inside], value) if maximum else value


def build(scenario: str, seed: int, size: float = 60.0, margin: float = 12.0,
          density: float | None = None, origin=DEFAULT_ORIGIN) -> World:
    """Draw a scene.

    Parameters
    ----------
    scenario : str
        A key of :data:`SCENARIOS`.
    seed : int
        Everything drawn is a deterministic function of ``(scenario, seed)``; ``size``,
        ``margin`` and ``origin`` only place it, ``density`` only sets how many points.
    size, margin : float
        Side of the square region and the width of data around it, metres.
    density : float, optional
        Nominal matched-point density of epoch 1 in points/m² (epoch 2 keeps its drawn
        ratio to it); drawn log-uniformly in 100-3000 when not given.
    origin : tuple of float
        Lower-left corner of the region in EPSG:2180.
    """
    return World(scenario, seed, size, margin, origin, density)


# ------------------------------------------------------------------- writing

def _atomic(path: Path, produce) -> Path:
    """Have ``produce(tmp)`` write a temporary sibling, then rename it onto ``path``."""
    tmp = path.with_name(f".{path.name}.part")
    try:
        produce(tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def _write_las(world: World, epoch: int, path: Path, compress: bool) -> None:
    import laspy
    import pyproj

    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales = np.array([0.001, 0.001, 0.001])
    header.offsets = np.array([math.floor(world.bounds[0] / 1000) * 1000.0,
                               math.floor(world.bounds[1] / 1000) * 1000.0, 0.0])
    header.add_crs(pyproj.CRS(world.crs))
    with laspy.open(path, mode="w", header=header, do_compress=compress) as writer:
        for x, y, z in world.chunks(epoch):
            record = laspy.ScaleAwarePointRecord.zeros(x.size, header=header)
            record.x, record.y, record.z = x, y, z
            record.return_number = np.ones(x.size, dtype=np.uint8)
            record.number_of_returns = np.ones(x.size, dtype=np.uint8)
            writer.write_points(record)


def _json_ready(value):
    """Plain JSON types; infinities (no lodging, no sparse patches) become null."""
    if isinstance(value, dict):
        return {str(k): _json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_ready(v) for v in value]
    if isinstance(value, np.ndarray):
        return _json_ready(value.tolist())
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.bool_):
        return bool(value)
    return value


TRUTH_COLUMNS = ("x", "y", "dz_m", "land_cover", "cover1", "cover2", "veg1_m", "veg2_m")


def write(world: World, folder, compress: bool = True) -> dict[str, Path]:
    """Write a scene: both clouds, the region, the node truth and the draw record.

    Returns
    -------
    dict
        Paths under the keys ``epoch1``, ``epoch2``, ``region``, ``truth``, ``world``.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    ext = ".laz" if compress else ".las"
    out = {}
    for epoch in (1, 2):
        out[f"epoch{epoch}"] = _atomic(folder / f"epoch{epoch}{ext}",
                                       lambda tmp, e=epoch: _write_las(world, e, tmp, compress))
    x0, y0, x1, y1 = world.region
    region = {"type": "FeatureCollection",
              "crs": {"type": "name", "properties": {"name": "urn:ogc:def:crs:EPSG::2180"}},
              "features": [{"type": "Feature",
                            "properties": {"name": "region", "scenario": world.scenario,
                                           "seed": world.seed},
                            "geometry": {"type": "Polygon", "coordinates": [[
                                [x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]]]}}]}
    out["region"] = _atomic(folder / "region.geojson",
                            lambda tmp: tmp.write_text(json.dumps(region, indent=1)))

    table = world.truth()

    def write_truth(tmp):
        with open(tmp, "w", newline="") as handle:
            rows = csv.writer(handle)
            rows.writerow(TRUTH_COLUMNS)
            for i in range(table["x"].size):
                rows.writerow([f"{table['x'][i]:.3f}", f"{table['y'][i]:.3f}",
                               f"{table['dz_m'][i]:.4f}", table["land_cover"][i],
                               table["cover1"][i], table["cover2"][i],
                               f"{table['veg1_m'][i]:.3f}", f"{table['veg2_m'][i]:.3f}"])

    out["truth"] = _atomic(folder / "truth.csv", write_truth)
    record = {"scenario": world.scenario, "seed": world.seed, "size": world.size,
              "margin": world.margin, "origin": list(world.origin), "crs": world.crs,
              "bounds": list(world.bounds), "region_wkt": world.region_wkt,
              "truth": {
                  "dz_m": "median over the node's 1 m square (400 cell centres of 5 cm cells) of "
                          "ground(epoch 2) - ground(epoch 1): subsidence plus tillage changes",
                  "offset": "the epoch-2 georeferencing offset (params.epochs[1].offset) is a "
                            "measurement error and is not part of dz_m",
                  "land_cover": "dominant cover of the epoch whose vegetation is taller there"},
              "params": world.params}
    out["world"] = _atomic(folder / "world.json",
                           lambda tmp: tmp.write_text(json.dumps(_json_ready(record), indent=1)))
    return out


def main(argv=None) -> int:
    """Command line: ``python -m validation.world --scenario NAME --seed N --out DIR``."""
    parser = argparse.ArgumentParser(prog="python -m validation.world", description=__doc__.split("\n")[0])
    parser.add_argument("--scenario", choices=sorted(SCENARIOS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path)
    parser.add_argument("--size", type=float, default=60.0)
    parser.add_argument("--margin", type=float, default=12.0)
    parser.add_argument("--density", type=float, default=None, help="points/m² of epoch 1")
    parser.add_argument("--las", action="store_true", help="write uncompressed .las")
    parser.add_argument("--list", action="store_true", help="print the scenarios and exit")
    args = parser.parse_args(argv)
    if args.list:
        for name, spec in SCENARIOS.items():
            print(f"{name:22s} {spec.description}")
        return 0
    if args.scenario is None or args.out is None:
        parser.error("--scenario and --out are required (or --list)")
    world = build(args.scenario, args.seed, size=args.size, margin=args.margin, density=args.density)
    for name, path in write(world, args.out, compress=not args.las).items():
        print(f"{name}: {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
