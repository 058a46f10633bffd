"""Field layout and linear features (verges, roads, ditches, hedges, tree rows).

Fields are blocks on parallel strips in a rotated frame ``(u, v)``: strips are
bounded by lines of constant ``u``, fields within a strip by cuts of constant ``v``.
Linear features run along such lines and override the fields within their
footprint. All lookups are closed-form, so any point can be located exactly.
"""

import math
from dataclasses import dataclass, field

import numpy as np

from .crops import COVER, GRASS, HEDGE, SOIL, TRAITS, TREE, LEAF_OFF, grass_open
from .terrain import hash01


class Layout:
    """Strips and fields of the scene.

    Parameters
    ----------
    centre : tuple of float
        Origin of the rotated frame (the scene centre).
    angle : float
        Direction of the strips' long side, radians from the x axis.
    edges : sequence of float
        Interior strip boundaries, ascending ``u``.
    cuts : sequence of sequence of float
        For each strip, its interior field boundaries, ascending ``v``.
    """

    def __init__(self, centre, angle: float, edges, cuts):
        self.xc, self.yc = float(centre[0]), float(centre[1])
        # u runs across the strips, v along them.
        self.cos, self.sin = math.cos(angle + math.pi / 2), math.sin(angle + math.pi / 2)
        self.edges = np.asarray(edges, dtype=np.float64)
        width = max(1, max(len(c) for c in cuts))
        self.cut_table = np.full((len(cuts), width), np.inf)
        for i, c in enumerate(cuts):
            self.cut_table[i, :len(c)] = c
        self.offset = np.concatenate([[0], np.cumsum([len(c) + 1 for c in cuts])[:-1]])
        self.n_fields = int(sum(len(c) + 1 for c in cuts))

    def uv(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """Rotated coordinates of points."""
        dx, dy = np.asarray(x) - self.xc, np.asarray(y) - self.yc
        return dx * self.cos + dy * self.sin, -dx * self.sin + dy * self.cos

    def field(self, u, v) -> np.ndarray:
        """Index of the field containing each point."""
        strip = np.searchsorted(self.edges, u)
        return self.offset[strip] + (self.cut_table[strip] < np.asarray(v)[:, None]).sum(axis=1)

    def strip_of_field(self) -> np.ndarray:
        """Strip index of every field."""
        return np.searchsorted(self.offset, np.arange(self.n_fields), side="right") - 1


def put(out: dict, sel: np.ndarray, kind: int, label: str, height, **overrides) -> None:
    """Set the stand of points ``sel`` to a canopy ``kind`` with its usual matching traits.

    ``overrides`` replaces traits (``p_open``, ``w_gap``, ``pen``, ``k_tex``, ``tex``)
    or sets ``drop`` (extra chance the matcher loses a point) and ``sigf`` (noise factor).
    """
    traits = {**TRAITS[kind], "drop": 0.0, "sigf": 1.0, **overrides}
    if traits["p_open"] is None:
        traits["p_open"] = grass_open(height)
    out["kind"][sel] = kind
    out["label"][sel] = COVER[label]
    out["height"][sel] = height
    for key in ("p_open", "w_gap", "pen", "k_tex", "tex", "drop", "sigf"):
        out[key][sel] = traits[key]


def smoothstep(t):
    """0 below 0, 1 above 1, a smooth ramp between."""
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


@dataclass
class Feature:
    """A linear feature along the line ``u = pos`` (``axis`` 0) or ``v = pos`` (``axis`` 1).

    ``p`` holds its drawn parameters (see :func:`draw_feature`); per-epoch values
    are two-element lists.
    """

    kind: str
    axis: int
    pos: float
    p: dict = field(default_factory=dict)
    ident: int = 0

    @property
    def reach(self) -> float:
        """Half-width of the footprint in which the feature replaces the field."""
        p = self.p
        if self.kind == "road":
            return p["width"] / 2 + 0.5 + p["verge"]
        if self.kind == "ditch":
            return p["bottom"] / 2 + p["depth"] * p["side"] + p["verge"]
        if self.kind == "hedge":
            return p["width"] / 2 + p["margin"]
        return p["width"] / 2

    @property
    def crown_reach(self) -> float:
        """Half-width of the band that tree crowns can overhang (0 for other kinds)."""
        return self.p["offset"] + self.p["radius"][1] if self.kind == "trees" else 0.0

    def relief(self, d: np.ndarray) -> np.ndarray:
        """Change of the bare earth across the feature (road bed, ditch, field balk)."""
        p, a = self.p, np.abs(d)
        if self.kind == "road":
            half = p["width"] / 2
            crown = p["raise"] - 0.02 * np.minimum(a, half)  # 2 % camber towards the edges
            return crown * smoothstep((half + 0.5 - a) / 0.5)
        if self.kind == "ditch":
            top = p["bottom"] / 2 + p["depth"] * p["side"]
            return -p["depth"] * np.clip((top - a) / (p["depth"] * p["side"]), 0.0, 1.0)
        return p.get("balk", 0.0) * 0.5 * (1.0 + np.cos(np.pi * np.minimum(a / self.reach, 1.0)))

    def micro(self) -> float:
        """Amplitude of the microrelief within the footprint."""
        return 0.002 if self.kind == "road" else 0.01

    def stand(self, out: dict, sel: np.ndarray, d: np.ndarray, along: np.ndarray,
              epoch: int, leaf: bool) -> None:
        """Write the stand of the footprint points ``sel`` (``d``, ``along`` are theirs)."""
        p, a = self.p, np.abs(d)
        grass = p["grass"][epoch]
        put(out, sel, GRASS, "grass", grass)
        if self.kind == "road":
            on = a <= p["width"] / 2
            # Asphalt is a low-texture surface: the matcher drops part of it.
            put(out, sel[on], SOIL, p["surface"], 0.0,
                sigf=0.7 if p["surface"] == "road" else 0.9,
                drop=0.15 if p["surface"] == "road" else 0.0)
        elif self.kind == "ditch":
            top = p["bottom"] / 2 + p["depth"] * p["side"]
            inside = a <= top
            put(out, sel[inside], GRASS, "ditch", 0.7 * grass,
                p_open=float(0.3 + 0.6 * math.exp(-0.7 * grass / 0.1)))
            if p["wet"][epoch]:
                wet = a <= p["bottom"] / 2
                put(out, sel[wet], SOIL, "water", 0.0, drop=0.95, sigf=2.0)
        elif self.kind == "hedge":
            half = p["width"] / 2
            on = a < half
            segment = np.floor(along[on] / 2.5)
            gap = hash01(segment, self.ident, 1) < p["gaps"]
            vary = 0.85 + 0.3 * hash01(segment, self.ident, 2)
            profile = np.sqrt(np.clip(1.0 - (a[on] / half) ** 2, 0.0, 1.0)) ** 0.6
            height = p["height"][epoch] * profile * np.where(gap, 0.25, vary)
            put(out, sel[on], HEDGE, "hedge", height, **(LEAF_OFF[HEDGE] if not leaf else {}))

    def crowns(self, d: np.ndarray, along: np.ndarray) -> np.ndarray:
        """Height of the tree crowns' top surface over points (0 outside every crown)."""
        p = self.p
        spacing = p["spacing"]
        k0 = np.rint(along / spacing)
        best = np.zeros_like(d, dtype=np.float64)
        for shift in (-1, 0, 1):
            k = k0 + shift
            centre_along = k * spacing + (hash01(k, self.ident, 1) - 0.5) * 0.3 * spacing
            centre_across = p["offset"] * (2 * hash01(k, self.ident, 2) - 1)
            radius = p["radius"][0] + (p["radius"][1] - p["radius"][0]) * hash01(k, self.ident, 3)
            top = p["height"][0] + (p["height"][1] - p["height"][0]) * hash01(k, self.ident, 4)
            present = hash01(k, self.ident, 5) >= p["missing"]
            r2 = ((along - centre_along) ** 2 + (d - centre_across) ** 2) / radius ** 2
            # Dome from the top down to the crown base (about 55 % of the height) at its rim.
            crown = np.where(present & (r2 < 1.0), top * (0.55 + 0.45 * np.sqrt(np.clip(1 - r2, 0, 1))), 0.0)
            best = np.maximum(best, crown)
        return best


def draw_feature(rng: np.random.Generator, kind: str, axis: int, pos: float, ident: int,
                 seasons: tuple[str, str]) -> Feature:
    """Draw a feature's dimensions; verges grow taller in summer than in spring."""
    def grass_height():
        return [float(rng.uniform(0.05, 0.25) if s in ("early_spring", "autumn")
                      else rng.uniform(0.15, 0.60)) for s in seasons]

    p: dict = {"grass": grass_height()}
    if kind == "verge":
        p.update(width=rng.uniform(0.8, 3.0), balk=rng.uniform(0.0, 0.15))
    elif kind == "road":
        p.update(surface=str(rng.choice(["road", "gravel"])), width=rng.uniform(3.0, 4.5),
                 verge=rng.uniform(1.0, 2.5))
        p["raise"] = rng.uniform(0.05, 0.25)
    elif kind == "ditch":
        p.update(depth=rng.uniform(0.5, 1.5), bottom=rng.uniform(0.3, 0.8),
                 side=rng.uniform(1.0, 1.5), verge=rng.uniform(1.0, 2.0),
                 wet=[bool(rng.random() < 0.5) for _ in seasons])
    elif kind == "hedge":
        base = rng.uniform(1.5, 3.2)
        p.update(width=rng.uniform(1.5, 3.5), margin=rng.uniform(0.5, 1.5),
                 height=[base, base + rng.uniform(0.0, 0.3)], gaps=rng.uniform(0.05, 0.2),
                 balk=rng.uniform(0.0, 0.3))
    elif kind == "trees":
        low = rng.uniform(1.8, 3.0)
        tall = rng.uniform(6.0, 11.0)
        p.update(width=rng.uniform(2.0, 4.0), spacing=rng.uniform(5.0, 12.0),
                 radius=[low, low + rng.uniform(0.5, 1.5)], height=[tall, tall + rng.uniform(1, 4)],
                 offset=0.5, missing=rng.uniform(0.0, 0.15))
    else:
        raise ValueError(f"unknown feature {kind!r}")
    return Feature(kind, axis, float(pos), p, ident)


def tree_traits(leaf: bool) -> dict:
    """Matching traits of tree crowns in or out of leaf."""
    traits = dict(TRAITS[TREE])
    if not leaf:
        traits.update(LEAF_OFF[TREE])
    return traits
