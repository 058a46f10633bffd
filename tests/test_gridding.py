"""``uni``: lowest point per 5 cm cell, with counts marking empty cells."""

import numpy as np

from core.grid import GridSpec
from core.gridding import grid_lowest


def _grid():
    """A 4 x 4 grid of 5 cm cells whose south-west corner is (100.00, 200.00)."""
    return GridSpec.covering(100.0, 200.0, 100.199, 200.199, 0.05)


def test_lowest_point_and_counts():
    grid = _grid()
    assert grid.shape == (4, 4)
    # three points in the south-west cell, one in the north-east cell, one off the grid
    x = np.array([100.01, 100.02, 100.04, 100.19, 99.0])
    y = np.array([200.01, 200.03, 200.04, 200.19, 200.0])
    z = np.array([5.0, 3.0, 4.0, 7.0, -100.0])
    uni = grid_lowest([(x, y, z)], grid)
    assert uni.z.values[3, 0] == 3.0          # south-west = last row, first column
    assert uni.count[3, 0] == 3
    assert uni.z.values[0, 3] == 7.0 and uni.count[0, 3] == 1
    assert uni.points == 4
    assert uni.empty.sum() == 14
    assert np.isnan(uni.z.values[uni.empty]).all()


def test_chunks_accumulate_like_one_batch():
    grid = _grid()
    rng = np.random.default_rng(1)
    x = 100 + rng.random(500) * 0.2
    y = 200 + rng.random(500) * 0.2
    z = rng.normal(size=500)
    whole = grid_lowest([(x, y, z)], grid)
    parts = grid_lowest([(x[i:i + 37], y[i:i + 37], z[i:i + 37]) for i in range(0, 500, 37)], grid)
    np.testing.assert_array_equal(whole.z.values, parts.z.values)
    np.testing.assert_array_equal(whole.count, parts.count)


def test_points_on_cell_edges_go_to_the_cell_they_start():
    """x = 100.15 is the west edge of the fourth column even after binary rounding."""
    grid = _grid()
    uni = grid_lowest([(np.array([100.15, 100.05]), np.array([200.10, 200.15]),
                        np.array([1.0, 2.0]))], grid)
    assert uni.count[1, 3] == 1   # y 200.10 -> third row from the south = array row 1
    assert uni.count[0, 1] == 1


def test_grids_of_two_epochs_share_cells():
    a = GridSpec.covering(566000.013, 244000.0, 566010.0, 244010.0, 0.05, align=1.0)
    b = GridSpec.covering(566000.9, 244000.2, 566010.0, 244010.0, 0.05, align=1.0)
    assert (a.col0, a.row0) == (b.col0, b.row0)
    assert a.col0 * 0.05 == 566000.0 and a.ncols % 20 == 0 and a.nrows % 20 == 0
