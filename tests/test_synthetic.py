"""The synthetic scene generator: deterministic, and what it draws is what it says."""

import numpy as np
import pytest

from core.errors import ParameterError
from core.synthetic import COVER_NAMES, Scene, SceneSpec

SMALL = SceneSpec(seed=4, size=10.0, margin=2.0, density=300.0)


def test_same_spec_gives_identical_points_and_other_seeds_differ():
    a = Scene(SMALL).points(1)
    b = Scene(SMALL).points(1)
    for u, v in zip(a, b):
        np.testing.assert_array_equal(u, v)
    c = Scene(SceneSpec(seed=5, size=10.0, margin=2.0, density=300.0)).points(1)
    assert a[0].size != c[0].size or not np.array_equal(a[0], c[0])
    assert SceneSpec.random(17) == SceneSpec.random(17) != SceneSpec.random(18)


def test_bare_scene_points_lie_on_the_ground_within_the_noise():
    spec = SceneSpec(seed=2, size=10.0, margin=2.0, density=400.0, vegetation=0.0,
                     trees_per_ha=0.0, hedges=False, noise=0.02)
    scene = Scene(spec)
    x, y, z = scene.points(1)
    residual = z - scene.ground(x, y, 1)
    assert abs(residual.mean()) < 0.002 and residual.std() == pytest.approx(0.02, rel=0.05)
    assert x.size == pytest.approx(400 * 14 * 14, rel=0.05)
    assert all(COVER_NAMES[c] == "bare" for c in scene.cover.ravel())


def test_maize_lifts_the_cloud_and_epoch_2_subsides():
    spec = SceneSpec(seed=1, size=10.0, margin=2.0, density=300.0, covers=("bare", "maize"),
                     trees_per_ha=0.0, hedges=False, hole_fraction=0.0, basin_depth=1.0,
                     basin_centre=(566_005.0, 244_005.0), epoch_offset=0.0)
    scene = Scene(spec)
    x1, y1, z1 = scene.points(1)
    x2, y2, z2 = scene.points(2)
    assert np.median(z1 - scene.ground(x1, y1, 1)) == pytest.approx(0.0, abs=0.01)
    assert np.median(z2 - scene.ground(x2, y2, 2)) > 0.5          # the canopy, not the ground
    assert scene.subsidence(566_005.0, 244_005.0) == pytest.approx(-1.0)
    ground_drop = scene.ground(np.array([566_005.0]), np.array([244_005.0]), 2) \
        - scene.ground(np.array([566_005.0]), np.array([244_005.0]), 1)
    assert ground_drop[0] == pytest.approx(-1.0, abs=0.1)         # furrows change a little


def test_bad_specs_name_the_value():
    with pytest.raises(ParameterError, match="vegetation"):
        SceneSpec(vegetation=1.5)
    with pytest.raises(ParameterError, match="covers"):
        SceneSpec(covers=("bare", "jungle"))
