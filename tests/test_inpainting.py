"""Tests of core.inpainting: harmonic filling of missing raster cells."""

from __future__ import annotations

import numpy as np
import pytest

from core.errors import ParameterError
from core.inpainting import inpaint


def laplace_residual(a: np.ndarray) -> np.ndarray:
    """Per cell: (count of in-raster 4-neighbours) * value - their sum."""
    padded = np.pad(a, 1, constant_values=np.nan)
    nbrs = np.stack([padded[:-2, 1:-1], padded[2:, 1:-1], padded[1:-1, :-2], padded[1:-1, 2:]])
    return np.sum(np.isfinite(nbrs), axis=0) * a - np.nansum(nbrs, axis=0)


@pytest.fixture
def ramp() -> np.ndarray:
    """A 30 x 40 linear ramp 250 + 0.3 row - 0.7 col (harmonic everywhere)."""
    r, c = np.mgrid[0:30, 0:40]
    return 250.0 + 0.3 * r - 0.7 * c


@pytest.fixture
def rough() -> np.ndarray:
    """A 40 x 50 field of uniform random values in [0, 10) (seed 3): far from harmonic."""
    return np.random.default_rng(3).uniform(0, 10, (40, 50))


@pytest.fixture
def hole_mask() -> np.ndarray:
    """A 40 x 50 mask: a 10 x 12 interior hole, a 6 x 6 hole in the top-left corner
    and a single missing cell."""
    m = np.zeros((40, 50), dtype=bool)
    m[12:22, 20:32] = True
    m[:6, :6] = True
    m[30, 40] = True
    return m


def test_ramp_with_interior_holes_is_restored(ramp):
    holes = ramp.copy()
    holes[5:15, 10:25] = np.nan
    holes[20, 30] = np.nan
    holes[22:24, 3:5] = np.nan
    np.testing.assert_allclose(inpaint(holes), ramp, rtol=0, atol=1e-9)


def test_filled_cells_satisfy_discrete_laplace(rough, hole_mask):
    out = inpaint(rough, hole_mask)
    residual = laplace_residual(out)[hole_mask]
    assert np.abs(residual).max() < 1e-9


def test_known_cells_are_unchanged_and_input_not_mutated(rough, hole_mask):
    given = np.where(hole_mask, np.nan, rough)
    before = given.copy()
    out = inpaint(given)
    assert out.dtype == np.float64
    np.testing.assert_array_equal(out[~hole_mask], rough[~hole_mask])
    np.testing.assert_array_equal(given, before)
    assert np.isfinite(out).all()


def test_explicit_mask_replaces_finite_values(rough, hole_mask):
    assert np.array_equal(inpaint(rough, hole_mask), inpaint(np.where(hole_mask, np.nan, rough)))


def test_float32_input_gives_float64(ramp):
    holes = ramp.astype(np.float32)
    holes[3:6, 3:6] = np.nan
    assert inpaint(holes).dtype == np.float64


@pytest.fixture
def row_ramp() -> np.ndarray:
    """A 20 x 15 raster rising 2 per row: value 2 * row."""
    return 2.0 * np.mgrid[0:20, 0:15][0]


def test_band_touching_border_is_flat_not_extrapolated(row_ramp):
    # The top five rows are missing: a band touching the top, left and right
    # borders. With only the neighbours that exist (zero normal slope at the
    # border) the fill is the first known row's value, not the ramp's 0..8.
    holes = row_ramp.copy()
    holes[:5] = np.nan
    np.testing.assert_allclose(inpaint(holes)[:5], 10.0, rtol=0, atol=1e-9)


def test_all_missing_raster_stays_nan():
    # No component touches a known cell: nothing to interpolate from.
    out = inpaint(np.full((8, 9), np.nan))
    assert out.shape == (8, 9) and np.isnan(out).all()


def test_single_known_cell_fills_everything_with_it():
    a = np.arange(12.0).reshape(3, 4)
    missing = np.ones_like(a, dtype=bool)
    missing[1, 2] = False
    np.testing.assert_allclose(inpaint(a, missing), 6.0, rtol=0, atol=1e-12)


def test_no_missing_cells_returns_copy(ramp):
    out = inpaint(ramp)
    assert out is not ramp
    np.testing.assert_array_equal(out, ramp)


def test_large_random_mask_is_harmonic():
    """A 300 x 300 random field, 55 % of cells missing at random plus a 150 x 150
    hole: both the batched dense and the multigrid paths run."""
    rng = np.random.default_rng(7)
    a = rng.uniform(100, 110, (300, 300))
    missing = rng.random(a.shape) < 0.55
    missing[60:210, 90:240] = True
    out = inpaint(a, missing)
    assert np.isfinite(out).all()
    np.testing.assert_array_equal(out[~missing], a[~missing])
    assert np.abs(laplace_residual(out)[missing]).max() < 1e-8


def test_the_multigrid_solver_leaves_nothing_for_the_garbage_collector():
    """A large gap's hierarchy is freed when the fill returns, not at the next
    full collection: tile after tile, such leftovers piled up in memory."""
    import gc

    rng = np.random.default_rng(3)
    a = rng.uniform(100, 110, (200, 200))
    missing = np.zeros(a.shape, dtype=bool)
    missing[40:160, 40:160] = True
    gc.collect()
    gc.disable()
    try:
        inpaint(a, missing)
        assert gc.collect() == 0
    finally:
        gc.enable()


@pytest.mark.parametrize("values, missing, match", [
    (np.zeros(5), None, "2-D"),
    (np.zeros((3, 3)), np.zeros((3, 4), dtype=bool), "shape"),
    (np.zeros((3, 3)), np.zeros((3, 3)), "boolean"),
    (np.array([[1.0, np.nan], [2.0, 3.0]]), np.zeros((2, 2), dtype=bool), "1 non-finite"),
])
def test_bad_arguments_raise(values, missing, match):
    with pytest.raises(ParameterError, match=match):
        inpaint(values, missing)


@pytest.fixture
def speckled() -> tuple[np.ndarray, np.ndarray]:
    """A 60 x 70 random field (seed 11) and a mask of 45 % of its cells missing at
    random: hundreds of small components of 1 to a few dozen cells."""
    rng = np.random.default_rng(11)
    return rng.uniform(0, 5, (60, 70)), rng.random((60, 70)) < 0.45


def test_dense_batches_and_multigrid_agree(speckled, monkeypatch):
    import core.inpainting as module

    a, missing = speckled
    reference = inpaint(a, missing)
    # Tiny batches: each dense solve holds one component.
    monkeypatch.setattr(module, "_DENSE_BATCH", 1)
    np.testing.assert_array_equal(inpaint(a, missing), reference)
    # Every component through the multigrid-preconditioned CG path.
    monkeypatch.setattr(module, "_DENSE_MAX", 0)
    monkeypatch.setattr(module, "_COARSEST", 10)
    np.testing.assert_allclose(inpaint(a, missing), reference, rtol=0, atol=1e-8)
