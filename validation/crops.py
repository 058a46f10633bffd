"""Land covers, crop stands and soil tillage states of the validation world.

A *stand* is what grows on a field in one epoch (crop, height, row geometry,
lodging); a *soil* state is how the field's surface was last worked. Both are
drawn here from a short description (a dict written by a scenario) into plain
numbers that the world evaluates per point.
"""

import numpy as np
from scipy import special

#: Every land-cover label the world can report, in a fixed order (labels are stored as indices).
COVERS = ("bare", "ploughed", "stubble", "grass", "cereal", "lodged_cereal", "maize",
          "rapeseed", "road", "gravel", "ditch", "hedge", "tree", "water")
COVER = {name: i for i, name in enumerate(COVERS)}

#: Canopy kinds: how points are matched over a cover (labels are finer than kinds).
SOIL, GRASS, STUBBLE, CEREAL, MAIZE, RAPESEED, HEDGE, TREE = range(8)
ROW_KINDS = (CEREAL, MAIZE, RAPESEED)

#: Matching traits per canopy kind: ``pen`` mean depth of matched points into the canopy
#: (fraction of its height), ``k_tex`` noise per metre of height, ``tex`` relative height
#: variation of the canopy top, ``p_open``/``w_gap`` chance and width of small random gaps.
TRAITS = {
    SOIL: dict(pen=0.0, k_tex=0.0, tex=0.0, p_open=0.0, w_gap=0.0),
    GRASS: dict(pen=0.30, k_tex=0.10, tex=0.30, p_open=None, w_gap=0.05),
    STUBBLE: dict(pen=0.35, k_tex=0.15, tex=0.20, p_open=None, w_gap=0.12),
    CEREAL: dict(pen=0.12, k_tex=0.05, tex=0.06, p_open=0.04, w_gap=0.04),
    MAIZE: dict(pen=0.20, k_tex=0.08, tex=0.05, p_open=0.05, w_gap=0.15),
    RAPESEED: dict(pen=0.12, k_tex=0.08, tex=0.08, p_open=0.03, w_gap=0.08),
    HEDGE: dict(pen=0.15, k_tex=0.12, tex=0.15, p_open=0.04, w_gap=0.30),
    TREE: dict(pen=0.10, k_tex=0.05, tex=0.0, p_open=0.06, w_gap=0.60),
}
#: Leaf-off woody plants (early spring, late autumn): see-through crowns, noisier matching.
LEAF_OFF = {HEDGE: dict(pen=0.30, k_tex=0.20, p_open=0.45, w_gap=0.60),
            TREE: dict(pen=0.30, k_tex=0.10, p_open=0.40, w_gap=1.00)}
#: Inside a lodged patch the stalks lie in a chaotic mat without rows.
LODGED = dict(pen=0.35, k_tex=0.15, tex=0.30, p_open=0.03, w_gap=0.06)

_KIND_OF = {"soil": SOIL, "grass": GRASS, "stubble": STUBBLE, "cereal": CEREAL,
            "maize": MAIZE, "rapeseed": RAPESEED}

#: Stand fields, in the order the world stores them as per-field arrays.
STAND_KEYS = ("kind", "label", "height", "row", "half", "plant", "pvar", "droop", "p_open",
              "w_gap", "pen", "k_tex", "tex", "tram", "gauge", "track", "lodge_q", "lodge_h",
              "sparse_q", "sparse_f", "drop", "sigf")
#: Soil fields, likewise; ``till`` is 0 flat, 1 plough ridges, 2 fine sinusoidal grooves.
SOIL_KEYS = ("till", "amp", "period", "angle", "phase", "dead", "dead_depth", "micro_id",
             "micro_amp", "level")


def grass_open(height):
    """Chance that a point over grass of ``height`` metres falls in a gap between blades."""
    return 0.03 + 0.6 * np.exp(-np.asarray(height, dtype=np.float64) / 0.10)


def stand_params(rng: np.random.Generator, spec: dict) -> dict:
    """Numbers of one stand from its description.

    Parameters
    ----------
    spec : dict
        ``crop`` ("soil", "grass", "stubble", "cereal", "maize", "rapeseed") and
        ``height``; "soil" takes ``label`` ("bare" or "ploughed"); cereals and
        rapeseed may take ``tramlines`` (bool), ``lodged`` and ``sparse`` (area fractions).
    """
    kind = _KIND_OF[spec["crop"]]
    height = float(spec.get("height", 0.0))
    traits = TRAITS[kind]
    out = dict(kind=kind, label=COVER[spec.get("label", spec["crop"])], height=height,
               row=0.0, half=0.0, plant=1.0, pvar=0.0, droop=0.0,
               p_open=traits["p_open"] if traits["p_open"] is not None else 0.0,
               w_gap=traits["w_gap"], pen=traits["pen"], k_tex=traits["k_tex"], tex=traits["tex"],
               tram=0.0, gauge=0.0, track=0.0, lodge_q=np.inf, lodge_h=0.0,
               sparse_q=np.inf, sparse_f=1.0, drop=0.0, sigf=1.0)
    if kind == SOIL:
        # Clods and furrow walls of ploughed land give strong texture but self-shadowing noise.
        out["sigf"] = 1.3 if spec.get("label") == "ploughed" else 1.0
    elif kind == GRASS:
        out["p_open"] = float(grass_open(height))
    elif kind == STUBBLE:
        out["p_open"] = rng.uniform(0.55, 0.75)
    else:
        if kind == CEREAL:
            row = rng.uniform(0.12, 0.15)
            # Cereal rows close at about 0.45 m of height.
            out.update(row=row, half=0.01 + 0.14 * height, plant=0.025, pvar=0.08, droop=0.2)
        elif kind == MAIZE:
            row = float(rng.choice([0.70, 0.75, 0.75, 0.75]))
            # Maize leaves bridge the 0.75 m inter-row from about 1.5 m of height.
            out.update(row=row, half=min(0.04 + 0.22 * height, 0.45),
                       plant=rng.uniform(0.13, 0.20), pvar=0.12, droop=0.35)
        else:
            row = rng.uniform(0.25, 0.45)
            # Flowering rapeseed is a uniform yellow mass: the matcher loses some of it.
            out.update(row=row, half=0.03 + 0.35 * height, plant=0.08, pvar=0.12, droop=0.2,
                       drop=rng.uniform(0.0, 0.2))
        if spec.get("tramlines"):
            out.update(tram=float(rng.choice([15.0, 18.0, 20.0, 21.0, 24.0, 27.0, 28.0])),
                       gauge=rng.uniform(1.5, 2.0), track=rng.uniform(0.35, 0.55))
        if spec.get("lodged", 0.0) > 0.0:
            out.update(lodge_q=float(special.ndtri(1.0 - spec["lodged"])),
                       lodge_h=rng.uniform(0.15, 0.35))
        if spec.get("sparse", 0.0) > 0.0:
            out.update(sparse_q=float(special.ndtri(1.0 - spec["sparse"])),
                       sparse_f=rng.uniform(0.4, 0.75))
    return out


def soil_params(rng: np.random.Generator, tillage: str, axis: float) -> dict:
    """Numbers of one soil state.

    Parameters
    ----------
    tillage : str
        "ploughed", "harrowed", "seedbed", "settled" (soil under a crop, months after
        drilling) or "grassland".
    axis : float
        Direction of the field's long side (radians); work runs along it, or across
        or diagonally for some harrowing.
    """
    angle = axis + np.pi / 2  # furrow normal: the profile varies across the work direction
    base = dict(till=0, amp=0.0, period=1.0, angle=angle, phase=rng.uniform(0, 1), dead=0.0,
                dead_depth=0.0, micro_id=0, micro_amp=rng.uniform(0.008, 0.015), level=0.0)
    if tillage == "ploughed":
        base.update(till=1, amp=rng.uniform(0.05, 0.11), period=rng.uniform(0.32, 0.45),
                    dead=rng.uniform(18.0, 40.0), dead_depth=rng.uniform(0.06, 0.15),
                    micro_amp=rng.uniform(0.02, 0.035), level=rng.uniform(0.05, 0.10))
    elif tillage == "harrowed":
        if rng.random() < 0.3:
            base["angle"] = angle + rng.choice([-1, 1]) * rng.uniform(0.5, 1.1)
        base.update(till=2, amp=rng.uniform(0.01, 0.025), period=rng.uniform(0.08, 0.20),
                    micro_amp=rng.uniform(0.010, 0.018), level=rng.uniform(0.02, 0.05))
    elif tillage == "seedbed":
        base.update(till=2, amp=rng.uniform(0.004, 0.010), period=rng.uniform(0.12, 0.15),
                    micro_amp=rng.uniform(0.005, 0.010), level=rng.uniform(0.01, 0.03))
    elif tillage == "settled":
        base.update(till=2, amp=rng.uniform(0.002, 0.006), period=rng.uniform(0.12, 0.15),
                    micro_amp=rng.uniform(0.006, 0.012))
    elif tillage != "grassland":
        raise ValueError(f"unknown tillage {tillage!r}")
    return base
