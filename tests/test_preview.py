"""Coarse terrain previews: resolution choice, hillshade geometry, gridding an epoch."""

import numpy as np
import pytest

from conftest import BARE
from core.errors import CancelledError, ParameterError
from core.preview import MIN_RESOLUTION, hillshade, preview_resolution, terrain_preview
from core.progress import Progress
from core.reading import inspect_cloud


@pytest.mark.parametrize("extent, side, res", [
    (42.0, 1024, MIN_RESOLUTION),     # small sites stop at the finest preview cell
    (1000.0, 1024, 1.0),
    (1100.0, 1024, 2.0),
    (2400.0, 1024, 2.5),
    (4000.0, 1024, 5.0),
    (9000.0, 1024, 10.0),
])
def test_resolution_is_nice_and_fits(extent, side, res):
    got = preview_resolution((0.0, 0.0, extent, extent / 2), side)
    assert got == pytest.approx(res)
    assert extent / got <= side - 1


def test_resolution_refuses_a_tiny_raster():
    with pytest.raises(ParameterError):
        preview_resolution((0, 0, 1, 1), 4)


def test_hillshade_of_a_flat_plane_is_the_sine_of_the_sun_altitude():
    shade = hillshade(np.full((5, 5), 100.0), 1.0, altitude=30.0)
    np.testing.assert_allclose(shade, 0.5, atol=1e-6)


def test_hillshade_lights_slopes_facing_the_north_west():
    rows = np.arange(20.0)[:, None] * np.ones((1, 20))
    facing_north = -rows * 0.5          # row 0 is north, so z rises to the north: faces south
    faces_south = hillshade(facing_north, 1.0)
    faces_north = hillshade(-facing_north, 1.0)
    assert faces_north.mean() > faces_south.mean()


def test_hillshade_leaves_holes_open():
    z = np.ones((6, 6))
    z[2, 2] = np.nan
    shade = hillshade(z, 1.0)
    assert np.isnan(shade[2, 2]) and np.isfinite(shade[0, 0])


def test_terrain_preview_of_an_epoch(bare_pair):
    info = inspect_cloud(bare_pair["epoch1"])
    seen = []
    p = terrain_preview(info, progress=Progress.of(lambda f, m: seen.append(f)))
    assert p.points == info.point_count
    assert p.grid.res == MIN_RESOLUTION and p.hillshade.shape == p.grid.shape
    xmin, ymin, _, xmax, ymax, _ = info.bounds
    g = p.grid.bounds
    assert g[0] <= xmin and g[1] <= ymin and g[2] >= xmax and g[3] >= ymax
    z = p.elevation.values
    assert np.nanmin(z) >= info.bounds[2] - 1e-9 and np.isfinite(z).mean() > 0.95
    assert seen[-1] == 1.0
    assert p.grid.crs.to_epsg() == 2180


def test_terrain_preview_can_be_cancelled(bare_pair):
    info = inspect_cloud(bare_pair["epoch1"])
    with pytest.raises(CancelledError):
        terrain_preview(info, chunk_points=100_000, progress=Progress.of(None, lambda: True))


def test_terrain_preview_in_another_crs(bare_pair):
    from pyproj import CRS

    info = inspect_cloud(bare_pair["epoch1"])
    utm = CRS.from_epsg(32634)
    p = terrain_preview(info, utm)
    assert p.grid.crs == utm and np.isfinite(p.elevation.values).any()
    assert BARE.origin[0] not in p.grid.bounds
