"""Region reading and the node lattice."""

import json

import numpy as np
import pytest
import shapely
from pyproj import CRS, Transformer

from core.config import PipelineConfig
from core.errors import MissingFileError, ParameterError, RegionError
from core.grid import GridSpec
from core.nodes import NodeSquares, make_nodes, read_region

PUWG = CRS.from_epsg(2180)
SQUARE = "POLYGON ((566003 244002, 566047 244002, 566047 244031, 566003 244031, 566003 244002))"


def test_nodes_anchor_on_multiples_of_the_spacing():
    """A 44 m x 29 m rectangle holds nodes at x 566010..566040, y 244010..244030."""
    region = read_region(SQUARE, PUWG)
    nodes = make_nodes(region, PipelineConfig())
    assert sorted(set(nodes.x)) == [566010.0, 566020.0, 566030.0, 566040.0]
    assert sorted(set(nodes.y)) == [244010.0, 244020.0, 244030.0]
    assert len(nodes) == 12
    assert nodes.ids[0] == "56601_24403"      # north-west first
    assert nodes.y[0] == nodes.y.max() and nodes.x[0] == nodes.x.min()


def test_origin_shifts_the_lattice():
    region = read_region("POLYGON ((0 0, 20 0, 20 20, 0 20, 0 0))", None)
    nodes = make_nodes(region, PipelineConfig(node_origin=(2.5, 0.0)))
    assert sorted(set(nodes.x)) == [2.5, 12.5]
    assert sorted(set(nodes.y)) == [0.0, 10.0, 20.0]   # edge nodes are kept


def test_polygon_clips_nodes_and_ids_are_stable():
    """A triangle keeps the nodes of the square that lie in it, with the same ids."""
    square = make_nodes(read_region("POLYGON ((0 0, 40 0, 40 40, 0 40, 0 0))", None),
                        PipelineConfig())
    tri = make_nodes(read_region("POLYGON ((0 0, 40 0, 0 40, 0 0))", None), PipelineConfig())
    assert len(tri) == 15                       # x + y <= 40 on a 5 x 5 lattice
    assert np.all(tri.x + tri.y <= 40)
    assert set(tri.ids) <= set(square.ids)
    lookup = dict(zip(square.ids, zip(square.x, square.y)))
    assert all(lookup[i] == (x, y) for i, x, y in zip(tri.ids, tri.x, tri.y))


def test_no_node_inside_is_refused():
    with pytest.raises(RegionError, match="no node"):
        make_nodes(read_region("POLYGON ((1 1, 9 1, 9 9, 1 9, 1 1))", None), PipelineConfig())


def test_spacing_below_the_square_is_refused():
    with pytest.raises(ParameterError, match="smaller than"):
        make_nodes(read_region("POLYGON ((0 0, 9 0, 9 9, 0 9, 0 0))", None),
                   PipelineConfig(node_spacing=0.5))


def test_geojson_with_legacy_crs_member_is_reprojected(tmp_path):
    """A polygon stored in EPSG:4326 lands on the same place in EPSG:2180."""
    to_ll = Transformer.from_crs(PUWG, 4326, always_xy=True)
    ring = [to_ll.transform(x, y) for x, y in
            [(566000, 244000), (566050, 244000), (566050, 244050), (566000, 244050), (566000, 244000)]]
    path = tmp_path / "r.geojson"
    path.write_text(json.dumps({
        "type": "Feature", "crs": {"type": "name", "properties": {"name": "EPSG:4326"}},
        "geometry": {"type": "Polygon", "coordinates": [ring]}, "properties": {}}))
    region = read_region(path, PUWG)
    np.testing.assert_allclose(region.geometry.bounds, (566000, 244000, 566050, 244050), atol=1e-3)


def test_geojson_without_crs_in_degrees_is_read_as_lon_lat(tmp_path):
    path = tmp_path / "r.geojson"
    path.write_text(json.dumps({"type": "Polygon", "coordinates": [
        [[19.0, 50.0], [19.001, 50.0], [19.001, 50.001], [19.0, 50.001], [19.0, 50.0]]]}))
    region = read_region(path, PUWG)
    assert region.geometry.bounds[0] > 100_000        # metres now, not degrees
    assert any("lon/lat" in w for w in region.warnings)


def test_bow_tie_is_repaired_with_a_warning():
    region = read_region("POLYGON ((0 0, 30 30, 30 0, 0 30, 0 0))", None)
    assert region.geometry.is_valid
    assert region.area == pytest.approx(450.0)
    assert any("make_valid" in w for w in region.warnings)


@pytest.mark.parametrize("wkt", ["POLYGON EMPTY", "POLYGON ((0 0, 10 0, 20 0, 0 0))"])
def test_empty_or_arealess_polygon_is_refused(wkt):
    with pytest.raises(RegionError):
        read_region(wkt, None)


def test_missing_and_unreadable_region_files(tmp_path):
    with pytest.raises(MissingFileError):
        read_region(tmp_path / "nope.geojson", None)
    bad = tmp_path / "bad.geojson"
    bad.write_text("{not json")
    with pytest.raises(RegionError, match="invalid GeoJSON"):
        read_region(bad, None)
    other = tmp_path / "notes.txt"
    other.write_text("hello")
    with pytest.raises(RegionError, match="expected GeoJSON"):
        read_region(other, None)


def test_wkt_file_and_shapefile(tmp_path):
    import pyogrio.raw

    (tmp_path / "r.wkt").write_text(SQUARE)
    assert read_region(tmp_path / "r.wkt", PUWG).area == pytest.approx(44 * 29)
    shp = tmp_path / "r.shp"
    pyogrio.raw.write(shp, np.array([shapely.to_wkb(shapely.from_wkt(SQUARE))], dtype=object),
                      field_data=[], fields=[], geometry_type="Polygon", crs="EPSG:2180",
                      driver="ESRI Shapefile")
    region = read_region(shp, PUWG)
    assert region.area == pytest.approx(44 * 29)


def test_node_squares_index_the_cells_around_each_node():
    """On a 5 cm grid, the square of node (10, 10) spans x 9.5..10.5 and y 9.5..10.5."""
    config = PipelineConfig()
    nodes = make_nodes(read_region("POLYGON ((9 9, 11 9, 11 11, 9 11, 9 9))", None), config)
    small = GridSpec.covering(6.0, 6.0, 13.99, 13.99, 0.05)
    assert not NodeSquares.of(nodes, small, config).fits.any()   # 8 m < the 10.2 m patch
    squares = NodeSquares.of(nodes, GridSpec.covering(0.0, 0.0, 19.99, 19.99, 0.05), config)
    assert squares.fits.all()
    grid = squares.grid
    cols, rows = np.meshgrid(np.arange(grid.ncols), np.arange(grid.nrows))
    cx = (grid.col0 + cols + 0.5) * grid.res            # cell centres
    cy = (grid.row0 - rows + 0.5) * grid.res
    xs, ys = squares.take(cx, np.nan)[0], squares.take(cy, np.nan)[0]
    assert xs.size == 400
    assert xs.min() == pytest.approx(9.525) and xs.max() == pytest.approx(10.475)
    assert ys.min() == pytest.approx(9.525) and ys.max() == pytest.approx(10.475)
    owner = squares.owner()
    assert (owner == 0).sum() == 400 and (owner == -1).sum() == grid.nrows * grid.ncols - 400
