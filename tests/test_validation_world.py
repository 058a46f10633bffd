"""The independent validation world: determinism, files, truth and the matching model."""

import csv
import json

import laspy
import numpy as np
import pytest
import shapely.wkt

from validation import COVERS, SCENARIOS, build, write
from validation.world import TRUTH_COLUMNS, main

SMALL = dict(size=20.0, margin=6.0, density=150.0)


@pytest.fixture(scope="module")
def worlds():
    return {name: build(name, 4, **SMALL) for name in SCENARIOS}


def test_same_seed_same_world_other_seed_other_world():
    a, b = build("basin_mixed_crops", 9, **SMALL), build("basin_mixed_crops", 9, **SMALL)
    for epoch in (1, 2):
        for pa, pb in zip(a.points(epoch), b.points(epoch)):
            np.testing.assert_array_equal(pa, pb)
    assert json.dumps(a.params, default=str) == json.dumps(b.params, default=str)
    c = build("basin_mixed_crops", 10, **SMALL)
    assert c.points(1)[0].size != a.points(1)[0].size or not np.array_equal(c.points(1)[2], a.points(1)[2])


def test_density_override_sets_the_point_count(worlds):
    world = worlds["stable_spring_summer"]
    area = (world.bounds[2] - world.bounds[0]) * (world.bounds[3] - world.bounds[1])
    # Holes, shadows and poor texture only ever remove candidates.
    assert 0.5 * 150.0 * area < world.points(1)[0].size <= 1.02 * 150.0 * area


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_every_scenario_writes_readable_files(tmp_path, worlds, name):
    world = worlds[name]
    paths = write(world, tmp_path, compress=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        ["epoch1.laz", "epoch2.laz", "region.geojson", "truth.csv", "world.json"])
    xmin, ymin, xmax, ymax = world.bounds
    for epoch in (1, 2):
        las = laspy.read(paths[f"epoch{epoch}"])
        assert str(las.header.version) == "1.4" and las.header.point_format.id == 6
        assert las.header.parse_crs().to_epsg() == 2180
        np.testing.assert_allclose(las.header.scales, 0.001)
        x, y, z = world.points(epoch)
        assert len(las.points) == x.size > 0
        assert xmin <= las.x.min() and las.x.max() <= xmax
        assert ymin <= las.y.min() and las.y.max() <= ymax
        np.testing.assert_allclose(np.sort(np.asarray(las.z)), np.sort(z), atol=6e-4)
    region = json.loads(paths["region"].read_text())
    assert region["crs"]["properties"]["name"] == "urn:ogc:def:crs:EPSG::2180"
    (feature,) = region["features"]
    ring = np.array(feature["geometry"]["coordinates"][0])
    assert feature["geometry"]["type"] == "Polygon" and ring.shape == (5, 2)
    np.testing.assert_allclose(ring.min(axis=0), world.origin)
    np.testing.assert_allclose(ring.max(axis=0), np.add(world.origin, world.size))
    record = json.loads(paths["world"].read_text())
    assert (record["scenario"], record["seed"]) == (name, 4)
    assert not list(tmp_path.glob(".*"))  # no temporary left behind


def test_uncompressed_output(tmp_path, worlds):
    paths = write(worlds["tall_maize"], tmp_path, compress=False)
    assert paths["epoch1"].suffix == ".las"
    assert laspy.read(paths["epoch1"]).header.parse_crs().to_epsg() == 2180


def test_truth_table(tmp_path, worlds):
    world = worlds["hedges_roads_ditches"]
    with open(write(world, tmp_path)["truth"], newline="") as handle:
        rows = list(csv.reader(handle))
    assert tuple(rows[0]) == TRUTH_COLUMNS
    body = rows[1:]
    x0, y0, x1, y1 = world.region
    xs, ys = np.array([[float(r[0]), float(r[1])] for r in body]).T
    assert len(body) == 9  # 20 m region on multiples of 10 m: 3 x 3 nodes, edges included
    assert np.all(xs % 10 == 0) and np.all(ys % 10 == 0)
    assert xs.min() == x0 and xs.max() == x1 and ys.min() == y0 and ys.max() == y1
    for row in body:
        land, cover1, cover2 = row[3:6]
        assert {land, cover1, cover2} <= set(COVERS)
        veg1, veg2 = float(row[6]), float(row[7])
        assert land == (cover1 if veg1 > veg2 else cover2)
    np.testing.assert_allclose([float(r[2]) for r in body], world.node_truth(xs, ys), atol=1e-4)


def test_region_is_the_square(worlds):
    world = worlds["lodged_cereal"]
    polygon = shapely.wkt.loads(world.region_wkt)
    assert polygon.area == pytest.approx(400.0)
    assert polygon.bounds == pytest.approx(world.region)
    assert world.region[:2] == world.origin and world.crs == "EPSG:2180"
    assert world.bounds == pytest.approx((world.origin[0] - 6, world.origin[1] - 6,
                                          world.origin[0] + 26, world.origin[1] + 26))


def test_points_lie_on_bare_ground_within_noise():
    world = build("furrows_holes", 2, **SMALL)
    x, y, z = world.points(1)
    bare = np.isin(world.cover(x, y, 1), ["bare", "ploughed"])
    assert bare.mean() > 0.3
    above = z[bare] - world.ground(x[bare], y[bare], 1)
    assert abs(np.median(above)) < 0.01
    assert np.mean(np.abs(above) < 0.06) > 0.95


def test_points_over_tall_maize_lie_far_above_ground(worlds):
    world = worlds["tall_maize"]
    x, y, z = world.points(2)
    tall = world.vegetation_height(x, y, 2) > 2.0
    assert tall.sum() > 1000
    above = z[tall] - world.ground(x[tall], y[tall], 2)
    assert np.median(above) > 1.5
    assert np.mean(np.abs(above) < 0.1) < 0.01


def test_ground_vegetation_and_cover_are_vectorised(worlds):
    world = worlds["hedges_roads_ditches"]
    gx, gy = np.meshgrid(np.linspace(world.bounds[0], world.bounds[2], 7),
                         np.linspace(world.bounds[1], world.bounds[3], 5))
    for epoch in (1, 2):
        grid = world.ground(gx, gy, epoch)
        assert grid.shape == gx.shape
        assert grid[2, 3] == world.ground(gx[2:3, 3], gy[2:3, 3], epoch)[0]
        assert world.cover(gx, gy, epoch).shape == gx.shape
        assert np.all(world.vegetation_height(gx, gy, epoch) >= 0)
    assert set(np.unique(world.cover(gx, gy, 2))) <= set(COVERS)


def test_stable_scenario_has_zero_truth(worlds):
    world = worlds["stable_spring_summer"]
    np.testing.assert_allclose(world.node_truth(*world.nodes()), 0.0, atol=1e-12)


def test_basin_is_negative_near_its_centre(worlds):
    world = worlds["basin_mixed_crops"]
    basin = world.params["subsidence"]
    assert 0.3 <= basin["depth"] <= 1.5 and 50 <= basin["radius"] <= 200
    assert world.subsidence(basin["x"], basin["y"]) == pytest.approx(-basin["depth"])
    # Tillage between the epochs moves the surface by centimetres, never by the basin's depth.
    assert world.node_truth(basin["x"], basin["y"]) < -0.15
    x, y = world.nodes()
    assert np.all(np.abs(world.node_truth(x, y) - world.subsidence(x, y)) < 0.2)


def test_furrows_scenario_has_holes_over_nodes_in_both_epochs():
    world = build("furrows_holes", 4, **SMALL)
    x, y = world.nodes()
    empty = []
    for epoch in (1, 2):
        px, py, _ = world.points(epoch)
        cells = set(zip(np.floor(px / 0.05).astype(int), np.floor(py / 0.05).astype(int)))
        ci = np.floor(x / 0.05).astype(int)[:, None] + np.arange(-10, 10)
        cj = np.floor(y / 0.05).astype(int)[:, None] + np.arange(-10, 10)
        empty.append(np.array([np.mean([(a, b) not in cells for a in ci[n] for b in cj[n]])
                               for n in range(x.size)]))
    assert np.any((empty[0] > 0.5) & (empty[1] > 0.5))


def test_command_line(tmp_path, capsys):
    assert main(["--list"]) == 0
    listed = capsys.readouterr().out
    assert all(name in listed for name in SCENARIOS)
    assert main(["--scenario", "rapeseed_growth", "--seed", "1", "--out", str(tmp_path),
                 "--size", "20", "--margin", "6", "--density", "120", "--las"]) == 0
    assert (tmp_path / "epoch2.las").exists() and (tmp_path / "truth.csv").exists()
