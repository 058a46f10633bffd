"""Named two-epoch farmland situations of the validation world.

A scenario fixes what may happen (which crops, which seasons, whether a basin
forms, how fields are bounded); the world draws the actual values from a seed.
Each ``fields`` function returns one field's history: its stand and soil in both
epochs and whether it was worked (tilled) in between.
"""

from dataclasses import dataclass
from typing import Callable

import numpy as np


@dataclass(frozen=True)
class Scenario:
    """What a scenario allows; the ranges are drawn per seed by :func:`validation.world.build`.

    Attributes
    ----------
    description : str
        One line for ``--list``.
    seasons : tuple of str
        Season of epoch 1 and epoch 2 ("autumn", "early_spring", "spring", "summer",
        "late_summer"): sets the sun elevation and whether woody plants are in leaf.
    fields : callable
        ``fields(rng) -> dict`` drawing one field history.
    strip_width, cut_spacing : tuple of float
        Ranges of field widths across and lengths along the field strips, metres.
    boundaries : str
        "plain" (fields touch), "verges" (some grass strips) or "features" (hedge,
        tree row, farm road and ditch between fields).
    basin : float
        Probability that a subsidence basin forms between the epochs.
    basin_depth : tuple of float
        Range of its maximum depth, metres.
    holes : str
        "normal" or "many" (puddles, shared and per-epoch holes, holes over nodes).
    settling : bool
        Whether loosened soil that was not worked again settles between the epochs.
    """

    description: str
    seasons: tuple[str, str]
    fields: Callable[[np.random.Generator], dict]
    strip_width: tuple[float, float] = (15.0, 45.0)
    cut_spacing: tuple[float, float] = (25.0, 90.0)
    boundaries: str = "verges"
    basin: float = 0.0
    basin_depth: tuple[float, float] = (0.3, 1.5)
    holes: str = "normal"
    settling: bool = True


#: Sun elevation range (degrees) and foliage of hedges and trees per season (Poland, ~50° N).
SEASONS = {
    "autumn": dict(sun=(20.0, 35.0), leaf=True),
    "early_spring": dict(sun=(28.0, 42.0), leaf=False),
    "spring": dict(sun=(40.0, 56.0), leaf=True),
    "summer": dict(sun=(50.0, 62.0), leaf=True),
    "late_summer": dict(sun=(38.0, 50.0), leaf=True),
}


def _history(stand1: dict, soil1: str, stand2: dict, soil2: str, worked: bool) -> dict:
    """A field history in the form :func:`validation.world.build` reads."""
    return {"stands": [stand1, stand2], "soils": [soil1, soil2], "worked": worked}


def _soil(label: str) -> dict:
    """A stand of no vegetation ("bare" or "ploughed")."""
    return {"crop": "soil", "label": label}


def _stable(rng):
    """Spring (young crops, seedbeds) then summer; nothing is tilled in between."""
    crop = rng.choice(["cereal", "maize", "rapeseed", "grass"], p=[0.35, 0.25, 0.15, 0.25])
    if crop == "cereal":
        sparse = rng.uniform(0.0, 0.08)
        return _history({"crop": "cereal", "height": rng.uniform(0.12, 0.35), "tramlines": True,
                         "sparse": sparse}, "settled",
                        {"crop": "cereal", "height": rng.uniform(0.70, 1.00), "tramlines": True,
                         "sparse": sparse, "lodged": rng.uniform(0.0, 0.05)}, "settled", False)
    if crop == "maize":
        young = ({"crop": "maize", "height": rng.uniform(0.05, 0.20)} if rng.random() < 0.5
                 else _soil("bare"))
        return _history(young, "seedbed", {"crop": "maize", "height": rng.uniform(1.0, 2.6)},
                        "seedbed", False)
    if crop == "rapeseed":
        return _history({"crop": "rapeseed", "height": rng.uniform(0.25, 0.60)}, "settled",
                        {"crop": "rapeseed", "height": rng.uniform(1.1, 1.6), "tramlines": True},
                        "settled", False)
    summer = rng.uniform(0.05, 0.12) if rng.random() < 0.3 else rng.uniform(0.25, 0.70)
    return _history({"crop": "grass", "height": rng.uniform(0.06, 0.20)}, "grassland",
                    {"crop": "grass", "height": summer}, "grassland", False)


def _mixed(rng):
    """Early spring (winter crops, autumn ploughing, stubble) then summer."""
    crop = rng.choice(["cereal", "maize", "rapeseed", "grass", "stubble"],
                      p=[0.30, 0.25, 0.15, 0.15, 0.15])
    if crop == "cereal":
        sparse = rng.uniform(0.0, 0.10)
        return _history({"crop": "cereal", "height": rng.uniform(0.05, 0.30), "tramlines": True,
                         "sparse": sparse}, "settled",
                        {"crop": "cereal", "height": rng.uniform(0.60, 1.00), "tramlines": True,
                         "sparse": sparse, "lodged": rng.uniform(0.0, 0.10)}, "settled", False)
    if crop == "maize":
        return _history(_soil("ploughed"), "ploughed",
                        {"crop": "maize", "height": rng.uniform(0.8, 2.8)}, "seedbed", True)
    if crop == "rapeseed":
        return _history({"crop": "rapeseed", "height": rng.uniform(0.15, 0.50)}, "settled",
                        {"crop": "rapeseed", "height": rng.uniform(1.1, 1.7), "tramlines": True},
                        "settled", False)
    if crop == "grass":
        return _history({"crop": "grass", "height": rng.uniform(0.05, 0.20)}, "grassland",
                        {"crop": "grass", "height": rng.uniform(0.20, 0.60)}, "grassland", False)
    later = rng.choice(["ploughed", "harrowed"])
    return _history({"crop": "stubble", "height": rng.uniform(0.08, 0.20)}, "settled",
                    _soil("ploughed" if later == "ploughed" else "bare"), str(later), True)


def _furrows(rng):
    """Autumn tillage then early-spring seedbed preparation: the furrows change."""
    kind = rng.choice(["plough_harrow", "plough_sow", "stubble_plough", "harrow_again",
                       "plough_left"], p=[0.3, 0.2, 0.2, 0.15, 0.15])
    if kind == "plough_harrow":
        return _history(_soil("ploughed"), "ploughed", _soil("bare"), "harrowed", True)
    if kind == "plough_sow":
        sown = ({"crop": "cereal", "height": rng.uniform(0.05, 0.12)} if rng.random() < 0.5
                else _soil("bare"))
        return _history(_soil("ploughed"), "ploughed", sown, "seedbed", True)
    if kind == "stubble_plough":
        return _history({"crop": "stubble", "height": rng.uniform(0.08, 0.20)}, "settled",
                        _soil("ploughed"), "ploughed", True)
    if kind == "harrow_again":
        return _history(_soil("bare"), "harrowed", _soil("bare"), "harrowed", True)
    return _history(_soil("ploughed"), "ploughed", _soil("ploughed"), "ploughed", False)


def _maize(rng):
    """Mid-summer maize growing to full height; now and then a grass field beside it."""
    if rng.random() < 0.2:
        return _history({"crop": "grass", "height": rng.uniform(0.10, 0.50)}, "grassland",
                        {"crop": "grass", "height": rng.uniform(0.20, 0.60)}, "grassland", False)
    first = rng.uniform(1.3, 2.2)
    return _history({"crop": "maize", "height": first}, "settled",
                    {"crop": "maize", "height": max(first + 0.6, rng.uniform(2.4, 3.5))},
                    "settled", False)


def _rapeseed(rng):
    """Dense rapeseed bolting and flowering; now and then a cereal field beside it."""
    if rng.random() < 0.2:
        return _history({"crop": "cereal", "height": rng.uniform(0.30, 0.60), "tramlines": True},
                        "settled",
                        {"crop": "cereal", "height": rng.uniform(0.70, 1.00), "tramlines": True},
                        "settled", False)
    first = rng.uniform(0.6, 1.0)
    return _history({"crop": "rapeseed", "height": first, "tramlines": True}, "settled",
                    {"crop": "rapeseed", "height": min(first + rng.uniform(0.5, 0.9), 1.8),
                     "tramlines": True}, "settled", False)


def _lodged(rng):
    """Green cereal, then ripe cereal that storms have partly flattened."""
    if rng.random() < 0.15:
        return _history({"crop": "grass", "height": rng.uniform(0.15, 0.40)}, "grassland",
                        {"crop": "grass", "height": rng.uniform(0.05, 0.50)}, "grassland", False)
    sparse = rng.uniform(0.05, 0.20)
    return _history({"crop": "cereal", "height": rng.uniform(0.40, 0.80), "tramlines": True,
                     "sparse": sparse, "lodged": rng.uniform(0.0, 0.03)}, "settled",
                    {"crop": "cereal", "height": rng.uniform(0.70, 1.10), "tramlines": True,
                     "sparse": sparse, "lodged": rng.uniform(0.10, 0.35)}, "settled", False)


SCENARIOS = {
    "stable_spring_summer": Scenario(
        "No subsidence; spring (young cereals, seedbeds, short grass) then summer "
        "(grown cereal, maize, rapeseed, grass).",
        ("spring", "summer"), _stable, settling=False),
    "basin_mixed_crops": Scenario(
        "Subsidence basin (0.3-1.5 m, R 50-200 m) under a patchwork of mixed crops, "
        "early spring then summer.",
        ("early_spring", "summer"), _mixed, strip_width=(12.0, 35.0), cut_spacing=(20.0, 60.0),
        basin=1.0),
    "furrows_holes": Scenario(
        "Ploughed and harrowed fields whose furrows change between autumn and spring, "
        "with puddles and holes in both epochs.",
        ("autumn", "early_spring"), _furrows, boundaries="plain", basin=0.5,
        basin_depth=(0.3, 0.8), holes="many"),
    "tall_maize": Scenario(
        "Maize in 0.75 m rows growing from 1.3-2.2 m to 2.4-3.5 m over a subsidence basin.",
        ("summer", "late_summer"), _maize, strip_width=(30.0, 80.0), boundaries="plain",
        basin=1.0),
    "rapeseed_growth": Scenario(
        "Dense rapeseed growing from 0.6-1.0 m to 1.1-1.8 m; ground almost never visible.",
        ("spring", "spring"), _rapeseed, strip_width=(25.0, 70.0), boundaries="plain",
        basin=0.5, basin_depth=(0.3, 1.0)),
    "lodged_cereal": Scenario(
        "Green then ripe cereal (0.7-1.1 m) with lodged patches, tramlines and sparse areas.",
        ("spring", "summer"), _lodged, strip_width=(25.0, 70.0), basin=0.5),
    "hedges_roads_ditches": Scenario(
        "Fields separated by a hedge, a tree row, a farm road and a drainage ditch "
        "(0.5-1.5 m deep) with grass verges.",
        ("early_spring", "summer"), _stable, strip_width=(12.0, 30.0), boundaries="features",
        basin=0.5),
}
