"""Tests of core.outliers: the outlier removal of the paper's Figure 3."""

from __future__ import annotations

import numpy as np
import pytest

from core.config import PipelineConfig
from core.errors import CancelledError, EmptyDataError, ParameterError
from core.grid import GridSpec, Raster
from core.outliers import disk, remove_outliers
from core.progress import Progress

CONFIG = PipelineConfig()


@pytest.fixture
def grid() -> GridSpec:
    """40 m x 40 m of 5 cm cells (800 x 800), west edge x = 500 m, north edge y = 1040 m."""
    return GridSpec(0.05, col0=10_000, row0=20_799, ncols=800, nrows=800)


@pytest.fixture
def terrain(grid) -> np.ndarray:
    """Smooth sloped terrain on ``grid``: 200 m + 3 % and 2 % slopes plus a 0.3 m
    sine of 30 m wavelength; no gaps."""
    y, x = np.mgrid[0:grid.nrows, 0:grid.ncols] * grid.res
    return 200.0 + 0.03 * x + 0.02 * y + 0.3 * np.sin(2 * np.pi * x / 30) * np.cos(2 * np.pi * y / 30)


@pytest.fixture
def gaps(grid) -> np.ndarray:
    """Empty cells on ``grid``: 25 % at random (seed 5) plus a 3 m x 3 m hole, which
    leaves nine whole 1 m blocks empty."""
    m = np.random.default_rng(5).random(grid.shape) < 0.25
    m[300:360, 420:480] = True
    return m


def test_smooth_terrain_is_left_unchanged(grid, terrain, gaps):
    uni = np.where(gaps, np.nan, terrain)
    given = uni.copy()
    result = remove_outliers(Raster(uni, grid), CONFIG)
    np.testing.assert_array_equal(uni, given)
    assert result.sparse_outliers == 0
    assert not result.cleared.any()
    out = result.uni.values
    assert out.dtype == np.float64 and np.isfinite(out).all()
    np.testing.assert_array_equal(out[~gaps], terrain[~gaps])
    # The filled gaps follow the terrain: a harmonic fill cannot follow the
    # sine's curvature, which over the 3 m hole accounts for under 2 cm.
    assert np.abs(out - terrain).max() < 0.02


def test_spike_and_pit_are_removed_and_refilled(grid, terrain, gaps):
    uni = terrain.copy()
    planted = np.zeros(grid.shape, dtype=bool)
    # A spike on four cells, too small to change its block's minimum.
    planted[100:102, 100:102] = True
    # A 2 m x 2 m tower: four whole blocks, caught in hsparse by the opening.
    planted[500:540, 200:240] = True
    uni[planted] += 30
    # A pit on three cells: it becomes its block's minimum.
    pit = np.zeros(grid.shape, dtype=bool)
    pit[650, 610:613] = True
    uni[pit] -= 30
    planted |= pit
    # The spike and the pit hold data; the tower keeps the random gaps.
    gaps = gaps & ~pit
    gaps[100:102, 100:102] = False
    uni[gaps] = np.nan
    result = remove_outliers(Raster(uni, grid), CONFIG)
    np.testing.assert_array_equal(result.cleared, planted & ~gaps)
    assert result.sparse_outliers == 4 + 1
    np.testing.assert_allclose(result.uni.values, terrain, rtol=0, atol=0.02)


def test_hsparse_is_block_minimum(grid, terrain, gaps):
    uni = np.where(gaps, np.nan, terrain)
    result = remove_outliers(Raster(uni, grid), CONFIG)
    hs = result.hsparse
    assert hs.grid.res == CONFIG.sparse_cell
    assert hs.grid.shape == (40, 40)
    assert hs.grid.bounds == grid.bounds
    blocks = uni.reshape(40, 20, 40, 20)
    has_data = np.isfinite(blocks).any(axis=(1, 3))
    expected = np.where(np.isfinite(blocks), blocks, np.inf).min(axis=(1, 3))
    assert has_data.sum() == 40 * 40 - 9
    np.testing.assert_array_equal(hs.values[has_data], expected[has_data])
    # The empty blocks are inpainted.
    assert np.isfinite(hs.values).all()


@pytest.mark.parametrize("changes, match", [
    ({"col0": 10_001}, "multiples of sparse_cell"),
    ({"row0": 20_790}, "multiples of sparse_cell"),
    ({"ncols": 790}, "multiples of sparse_cell"),
    ({"res": 0.1}, "cell_size"),
])
def test_grid_not_aligned_to_sparse_cells_raises(grid, changes, match):
    bad = GridSpec(**{**vars(grid), **changes})
    with pytest.raises(ParameterError, match=match):
        remove_outliers(Raster(np.zeros(bad.shape), bad), CONFIG)


def test_empty_raster_raises(grid):
    with pytest.raises(EmptyDataError, match="no elevation"):
        remove_outliers(Raster(np.full(grid.shape, np.nan), grid), CONFIG)


def test_progress_is_reported_and_cancel_honoured(grid, terrain):
    seen = []
    remove_outliers(Raster(terrain, grid), CONFIG, Progress.of(lambda f, m: seen.append(f)))
    assert seen == sorted(seen) and seen[-1] == 1.0 and len(seen) >= 5
    with pytest.raises(CancelledError):
        remove_outliers(Raster(terrain, grid), CONFIG, Progress.of(cancelled=lambda: True))


def test_disk_footprint():
    # Radius 2 cells (the paper's 2 m on 1 m cells): 13 cells within distance 2.
    d = disk(2.0)
    assert d.shape == (5, 5) and d.sum() == 13
    assert d[0, 2] and not d[0, 1]
