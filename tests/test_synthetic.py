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


def test_version_3_options_at_their_defaults_draw_nothing_new():
    scene = Scene(SceneSpec(seed=3, size=10.0, margin=2.0, density=300.0, trees_per_ha=20))
    assert scene.road_edges.size == scene.ditch_edges.size == 0
    assert len(scene.gaps) == len(scene.shadows) == 0 and scene.smear == 0
    assert (scene.ground_factor == 1).all()


def test_a_ditch_is_ground_and_a_road_is_bare_and_raised():
    spec = SceneSpec(seed=6, size=30.0, margin=4.0, density=300.0, covers=("grass", "grass"),
                     trees_per_ha=0.0, hedges=False, hole_fraction=0.0, basin_depth=0.0,
                     epoch_offset=0.0, microrelief=0.0, roads=1, ditches=1)
    scene = Scene(spec)
    # Points along the across-strip axis through the ditch's and the road's centres.
    a = scene.strip_angle
    cx, cy = spec.centre
    for edge, sign in ((scene.ditch_edges[0], -1), (scene.road_edges[0], +1)):
        x, y = np.array([cx + edge * np.cos(a)]), np.array([cy + edge * np.sin(a)])
        depth = scene.ground(x, y, 1) - scene.terrain(x, y)
        assert np.sign(depth[0]) == sign and abs(depth[0]) >= 0.05
    x, y, z = scene.points(1)
    strip, across = scene._strip(x, y)
    on_road = np.abs(across - scene.road_edges[0]) < 0.5 * scene.road_half[0]
    # No vegetation on the road: its points lie on the ground within the noise.
    assert np.abs(z - scene.ground(x, y, 1))[on_road].max() < 6 * spec.noise


def test_closed_tall_maize_hides_the_ground():
    base = dict(seed=8, size=12.0, margin=2.0, density=400.0, covers=("maize", "maize"),
                trees_per_ha=0.0, hedges=False, hole_fraction=0.0, basin_depth=0.0)
    open_maize = Scene(SceneSpec(**base))
    closed = Scene(SceneSpec(**base, canopy_closure=1.0, tall_crops=1.0))
    ground_seen = []
    for scene in (open_maize, closed):
        x, y, z = scene.points(2)
        ground_seen.append(np.mean(z - scene.ground(x, y, 2) < 0.1))
    assert ground_seen[1] < 0.5 * ground_seen[0]
    assert 2.0 < closed.height.max() <= 3.6


def test_matching_artefacts_add_blunders_and_bridges():
    base = dict(seed=9, size=12.0, margin=2.0, density=400.0, covers=("cereal", "cereal"),
                trees_per_ha=0.0, hedges=False, hole_fraction=0.0)
    clean, messy = Scene(SceneSpec(**base)), Scene(SceneSpec(**base, matching=1.0))
    residual = []
    for scene in (clean, messy):
        x, y, z = scene.points(2)
        residual.append(z - scene.ground(x, y, 2))
    # Bridging lifts the points that saw the ground; blunders reach far below it.
    assert np.mean(residual[1] < 0.05) < np.mean(residual[0] < 0.05)
    assert residual[1].min() < residual[0].min() - 0.5


def test_random_specs_of_version_3_span_tall_closed_canopies():
    specs = [SceneSpec.random(s) for s in range(40)]
    assert min(s.density for s in specs) < 200 and max(s.density for s in specs) > 2000
    assert max(s.canopy_closure for s in specs) > 0.6 and max(s.tall_crops for s in specs) > 0.5
    assert any(s.roads for s in specs) and any(s.ditches for s in specs)
    with pytest.raises(ParameterError, match="roads"):
        SceneSpec(roads=-1)
    with pytest.raises(ParameterError, match="matching"):
        SceneSpec(matching=2.0)


def test_random_specs_without_relief_files_are_those_of_version_3():
    from dataclasses import asdict

    spec = SceneSpec.random(3, size=10.0, margin=2.0)
    assert spec == SceneSpec.random(3, size=10.0, margin=2.0, relief_files=())
    # Values drawn by generator version 3 before real relief existed.
    assert (spec.density, spec.relief, spec.max_slope) == (
        447.0945128558176, 0.7319655884072596, 0.07813016747566746)
    scene = Scene(spec)
    x, y, z = scene.points(1)
    assert x.size == 86461 and scene.relief is None
    assert float(z.sum()) == pytest.approx(21019463.286808968, rel=1e-13, abs=0)
    assert float(scene.ground(x, y, 2).sum()) == pytest.approx(21003493.279477164, rel=1e-13,
                                                               abs=0)
    fields = asdict(spec)
    assert fields["relief_file"] is None and fields["relief_scale"] == 1.0


def test_relief_fields_are_checked():
    with pytest.raises(ParameterError, match="relief_offset"):
        SceneSpec(relief_offset=(0.5, 1.5))
    with pytest.raises(ParameterError, match="relief_scale"):
        SceneSpec(relief_scale=0.0)
    with pytest.raises(ParameterError, match="relief share"):
        SceneSpec.random(1, relief_files=("a.laz",), relief_share=2.0)
    # JSON gives lists back; the spec keeps tuples (and stays hashable).
    assert hash(SceneSpec(relief_file="a.laz", relief_offset=[0.1, 0.2]))
