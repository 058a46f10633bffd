"""Real terrain relief from ALS ground under synthetic scenes (core.relief)."""

from dataclasses import replace

import numpy as np
import pytest

from core.errors import CRSError, EmptyDataError
from core.relief import load_relief, plane_fit, usable
from core.synthetic import Scene, SceneSpec
from tests.conftest import shared

TOPOGRAPHY = "classified_als/lidR_Topography.laz"


def test_hilly_als_ground_gives_a_detrended_relief():
    relief = load_relief(shared(TOPOGRAPHY))
    assert relief.std > 0.3 and min(relief.width, relief.height) > 250
    a, b, c = plane_fit(relief.values, relief.res)
    assert abs(a) < 1e-9 and abs(b) < 1e-9 and abs(c) < 1e-9
    assert load_relief(shared(TOPOGRAPHY)) is relief           # built once per file
    # Bilinear: exact at the nodes; mirrored beyond the edges, continuous across them.
    j, i = np.array([0, 3, 100, relief.values.shape[0] - 1]), np.array([0, 7, 50, 1])
    u, v = i * relief.res, j * relief.res
    np.testing.assert_array_equal(relief(u, v), relief.values[j, i])
    np.testing.assert_allclose(relief(-u - 0.3, v), relief(u + 0.3, v), rtol=0, atol=1e-12)
    w = relief.width
    np.testing.assert_allclose(relief(2 * w - u - 0.3, v), relief(u + 0.3, v), rtol=0, atol=1e-9)


def test_relief_reads_the_ground_as_the_targets_reader_does():
    from core import reading
    from core.relief import ground_points
    from core.targets import read_ground

    path = shared(TOPOGRAPHY)
    ours = np.column_stack(ground_points(path))
    theirs = read_ground(reading.inspect_cloud(path), classes=(2,))
    np.testing.assert_array_equal(ours, np.column_stack([theirs.x, theirs.y, theirs.z]))


def test_a_scene_on_relief_is_the_procedural_scene_plus_the_mapped_relief():
    path = shared(TOPOGRAPHY)
    base = SceneSpec(seed=5, size=10.0, margin=2.0, density=100.0, relief=0.0)
    spec = replace(base, relief_file=str(path), relief_rotation=30.0, relief_offset=(0.2, 0.7),
                   relief_scale=1.3, relief_flip=True)
    plain, real = Scene(base), Scene(spec)
    relief = load_relief(path)
    x, y = np.meshgrid(np.linspace(565_998.0, 566_012.0, 29), np.linspace(243_998.0, 244_012.0, 29))
    x, y = x.ravel(), y.ravel()
    # The mapping, written out: mirror, turn by 30°, centre where the offset puts it.
    cx, cy = spec.centre
    dx, dy = -(x - cx), y - cy
    cos, sin = np.cos(np.pi / 6), np.sin(np.pi / 6)
    radius = 14.0 * np.sqrt(2) / 2
    u = radius + 0.2 * (relief.width - 2 * radius) + cos * dx - sin * dy
    v = radius + 0.7 * (relief.height - 2 * radius) + sin * dx + cos * dy
    expected = 1.3 * relief(u, v)
    assert np.ptp(expected) > 0.2                           # the relief shows in the scene
    for epoch in (1, 2):
        np.testing.assert_allclose(real.ground(x, y, epoch) - plain.ground(x, y, epoch),
                                   expected, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(real.node_truth(x, y), plain.node_truth(x, y))


def test_two_seeds_lay_scenes_differently_on_the_relief():
    path = str(shared(TOPOGRAPHY))
    specs = [SceneSpec.random(s, size=10.0, margin=2.0, relief_files=[path], relief_share=1.0)
             for s in (1, 2)]
    assert all(s.relief_file == path for s in specs)
    assert specs[0].relief_offset != specs[1].relief_offset
    scenes = [Scene(s) for s in specs]
    x, y = specs[0].centre
    u0, u1 = (sc.relief_coordinates(np.array([x]), np.array([y])) for sc in scenes)
    assert np.hypot(u0[0] - u1[0], u0[1] - u1[1])[0] > 5.0
    # About half the scenes take the relief at the default share; the rest are unchanged.
    drawn = [SceneSpec.random(s, size=10.0, margin=2.0, relief_files=[path]) for s in range(30)]
    used = [d for d in drawn if d.relief_file is not None]
    assert 5 < len(used) < 25
    for s, d in enumerate(drawn):
        if d.relief_file is None:
            assert d == SceneSpec.random(s, size=10.0, margin=2.0)


@pytest.mark.parametrize("name, error, words", [
    ("classified_als/lidR_MixedConifer.laz", EmptyDataError, "height-normalised"),
    ("classified_als/lidR_Megaplot.laz", EmptyDataError, "height-normalised"),
    ("classified_als/pdal_sample_c.las", CRSError, "no CRS"),
    ("classified_als/pdal_4_6_crop.las", CRSError, "US survey foot"),
])
def test_unusable_files_are_refused_in_one_line(name, error, words):
    path = shared(name)
    with pytest.raises(error, match=words) as caught:
        load_relief(path)
    assert "\n" not in str(caught.value) and str(path.name) in str(caught.value)
    kept, refused = usable([path, shared(TOPOGRAPHY)])
    assert kept == [str(shared(TOPOGRAPHY).resolve())] and refused[0][0] == str(path)


def test_synth_writes_a_scene_on_relief_and_refuses_only_unusable_files(tmp_path, capsys,
                                                                         caplog):
    import json

    from app.cli import main

    good, bad = shared(TOPOGRAPHY), shared("classified_als/lidR_Megaplot.laz")
    out = tmp_path / "scene"
    rc = main(["synth", "--out", str(out), "--seed", "2", "--size", "10", "--margin", "2",
               "--density", "30", "--relief", str(bad), str(good), "-q"])
    assert rc == 0, capsys.readouterr().err
    assert "relief file skipped" in caplog.text and "Megaplot" in caplog.text
    truth = json.loads((out / "truth.json").read_text())
    assert truth["spec"]["relief_file"] == str(good.resolve()) and "relief" in truth
    rc = main(["synth", "--out", str(tmp_path / "no"), "--relief", str(bad), "-q"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and "none of the 1 --relief files" in err[-1]
