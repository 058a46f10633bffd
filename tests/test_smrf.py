"""Tests of core.smrf: the SMRF ground filter of the paper's comparison (2.2)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from scipy import ndimage

from core.errors import CancelledError, ParameterError
from core.outliers import disk
from core.progress import Progress
from core.smrf import SMRFParams, _knn_fill, opening, smrf_ground

from conftest import shared

#: Where the synthetic scenes sit: projected coordinates of realistic size.
X0, Y0, Z0 = 500_000.0, 5_600_000.0, 250.0


@dataclass(frozen=True)
class Scene:
    """Points and what each one is: ``kind`` is ``ground``, ``building``, ``tree`` or ``bush``."""

    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    kind: np.ndarray


def make_scene(gx: float, gy: float, seed: int = 0) -> Scene:
    """A 60 m x 60 m photogrammetric-like scene on terrain sloping ``gx``, ``gy`` (m/m).

    Ground: 10 points/m^2 on the plane plus a 0.2 m swell of 40 m wavelength,
    1 cm noise. Objects, whose footprints hold no ground points (a camera
    above sees only their tops): a 12 m x 12 m flat-roofed building 3 m tall;
    a conical tree 10 m tall of 3 m radius; five dome bushes 0.5 m tall of
    1 m radius. Object points, 10/m^2 of footprint, are heights above the
    local terrain.
    """
    rng = np.random.default_rng(seed)
    n = 36_000
    x, y = rng.uniform(0, 60, n), rng.uniform(0, 60, n)
    kind = np.full(n, "ground", dtype="<U8")
    height = np.zeros(n)
    building = (np.abs(x - 18) < 6) & (np.abs(y - 40) < 6)
    kind[building], height[building] = "building", 3.0
    rho = np.hypot(x - 42, y - 20)
    tree = rho < 3
    kind[tree], height[tree] = "tree", 10.0 * (1 - rho[tree] / 3)
    for bx, by in [(10, 10), (30, 12), (50, 45), (35, 52), (8, 25)]:
        rho = np.hypot(x - bx, y - by)
        bush = rho < 1
        kind[bush], height[bush] = "bush", 0.5 * np.sqrt(1 - (rho[bush] / 1) ** 2)
    terrain = Z0 + gx * x + gy * y + 0.2 * np.sin(2 * np.pi * x / 40) * np.cos(2 * np.pi * y / 40)
    z = terrain + height + np.where(kind == "ground", rng.normal(0, 0.01, n), 0.0)
    return Scene(x + X0, y + Y0, z, kind)


@pytest.mark.parametrize("gx, gy, slope", [(0.005, 0.003, 0.01), (0.02, 0.01, 0.03)],
                         ids=["farmland-st0.01", "steeper-st0.03"])
def test_sloped_scene_with_objects(gx, gy, slope):
    # The slope threshold must exceed the terrain's slope (Pingel), as in the
    # paper's sweep; a dome bush's rim within ~6 cm of the ground is ground
    # by the elevation threshold, which is why objects are not 100 %.
    scene = make_scene(gx, gy)
    ground = smrf_ground(scene.x, scene.y, scene.z, SMRFParams(slope=slope))
    assert ground[scene.kind == "ground"].mean() >= 0.95
    for kind in ("building", "tree", "bush"):
        assert (~ground[scene.kind == kind]).mean() >= 0.95, kind


@pytest.mark.parametrize("shape", [(57, 43), (3, 2), (1, 9), (40, 1)])
def test_opening_equals_scipy_disk_opening(shape):
    values = np.random.default_rng(1).normal(size=shape)
    for radius in range(1, 13):
        expected = ndimage.grey_opening(values, footprint=disk(radius), mode="nearest")
        assert np.array_equal(opening(values, radius), expected), radius


def test_knn_fill_is_the_mean_of_the_nearest_filled_cells():
    values = np.arange(25.0).reshape(5, 5)
    missing = np.zeros((5, 5), dtype=bool)
    missing[2, 2] = True
    filled = _knn_fill(values, missing, 8)
    # The 8 nearest cells of the centre are its 8 neighbours, whose mean is 12.
    assert filled[2, 2] == pytest.approx(12.0)
    assert np.array_equal(filled[~missing], values[~missing])


def test_empty_and_tiny_inputs():
    assert smrf_ground(np.zeros(0), np.zeros(0), np.zeros(0)).shape == (0,)
    assert smrf_ground(np.array([X0]), np.array([Y0]), np.array([Z0])).tolist() == [True]
    three = smrf_ground(np.array([X0, X0 + 1, X0 + 2]), np.full(3, Y0), np.full(3, Z0))
    assert three.tolist() == [True, True, True]


def test_bad_points_are_refused():
    with pytest.raises(ParameterError, match="equal length"):
        smrf_ground(np.zeros(3), np.zeros(2), np.zeros(3))
    with pytest.raises(ParameterError, match="non-finite z"):
        smrf_ground(np.zeros(2), np.zeros(2), np.array([0.0, np.nan]))


def test_absurd_bounds_are_refused_before_allocation():
    x = np.array([0.0, 50_000.0])
    with pytest.raises(ParameterError, match=r"x 0\.00\.\.50000\.00.*max_cells \(25000000\)"):
        smrf_ground(x, x, np.zeros(2))


@pytest.mark.parametrize("changes, word", [
    ({"slope": 0.0}, "slope"), ({"cell": float("nan")}, "cell"),
    ({"elevation_threshold": -0.01}, "elevation_threshold"), ({"knn": 0}, "knn"),
    ({"zimin_fill": "spline"}, "zimin_fill"), ({"max_cells": 1.5}, "max_cells")])
def test_params_are_validated(changes, word):
    with pytest.raises(ParameterError, match=word):
        SMRFParams(**changes)


def test_paper_window_is_36_cells():
    assert SMRFParams().max_radius == 36
    assert SMRFParams().low_outlier_radius == 2


def test_progress_reports_every_radius_and_cancels():
    scene = make_scene(0.005, 0.003)
    seen = []
    smrf_ground(scene.x, scene.y, scene.z, progress=Progress.of(lambda f, m: seen.append((f, m))))
    fractions = [f for f, _ in seen]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0
    assert sum("window radius" in m for _, m in seen) == 36
    calls = iter(range(1000))
    with pytest.raises(CancelledError):
        smrf_ground(scene.x, scene.y, scene.z,
                    progress=Progress.of(cancelled=lambda: next(calls) >= 5))


def test_real_als_sample_against_its_labels():
    """PDAL's sample_c: a roof ~70 m wide beside ground, so the window must exceed it."""
    import laspy

    labelled = laspy.read(shared("classified_als/pdal_sample_c.las"))
    cloud = laspy.read(shared("classified_als/pdal_sample_nc_unclassified.las"))
    truth = np.asarray(labelled.classification) == 2
    ground = smrf_ground(np.asarray(cloud.x), np.asarray(cloud.y), np.asarray(cloud.z),
                         SMRFParams(slope=0.15, max_window=80.0))
    agree = np.mean(ground == truth)
    chance = ground.mean() * truth.mean() + (1 - ground.mean()) * (1 - truth.mean())
    assert (agree - chance) / (1 - chance) > 0.95
