"""Node medians, the empty-cell rule and live re-thresholding."""

import numpy as np
import pytest

from core.config import PipelineConfig
from core.displacement import (EpochCells, baseline_displacement, grouped_median,
                               rethreshold, uncertainty, unet_displacement)
from core.errors import ParameterError
from core.nodes import NodeGrid

CONFIG = PipelineConfig()
FULL = np.array([400])


def _nodes(n):
    """``n`` nodes in a row along x, 10 m apart."""
    return NodeGrid(np.arange(n, dtype=np.int64), np.zeros(n, dtype=np.int64), 10.0, (0.0, 0.0), None)


def _cells(uni, corr, u):
    return EpochCells.build(uni, corr, np.log(np.square(u)), CONFIG.max_correction)


def test_uncertainty_is_equation_8():
    y2 = np.array([-4.0, 0.0, 1.5], dtype=np.float32)
    np.testing.assert_allclose(uncertainty(y2), np.sqrt(np.exp(y2)), rtol=1e-6)


def test_fast_median_equals_numpy_median_of_the_passing_cells():
    """Random cells, random uncertainties: the sorted-rank median is np.median exactly."""
    rng = np.random.default_rng(7)
    n = 300
    uni = 250 + rng.normal(size=(n, 400))
    corr = rng.normal(scale=2.0, size=(n, 400)).astype(np.float32)     # some beyond 5 m
    u = rng.uniform(0.01, 0.6, size=(n, 400)).astype(np.float32)
    uni[rng.random((n, 400)) < 0.05] = np.nan
    cells = _cells(uni, corr, u)
    for ulim in (0.05, 0.15, 0.2, 0.25, 1.0):
        res = unet_displacement(_nodes(n), np.full(n, 400), np.full(n, 400), (cells, cells),
                                CONFIG, ulim)
        u_exact = uncertainty(np.log(np.square(u)))
        value = uni - corr.astype(np.float64)
        for i in range(0, n, 37):
            keep = (u_exact[i] < ulim) & (np.abs(corr[i]) <= 5) & np.isfinite(value[i])
            if keep.any():
                assert res.z1[i] == np.median(value[i][keep])
                assert res.used1[i] == keep.sum()
                assert res.u1[i] == pytest.approx(np.median(u_exact[i][keep]), rel=1e-6)
            else:
                assert np.isnan(res.z1[i]) and res.status[i] == "uncertain"


def test_identical_epochs_give_zero():
    rng = np.random.default_rng(3)
    uni = 100 + rng.normal(size=(20, 400))
    cells = _cells(uni, np.zeros((20, 400), np.float32), np.full((20, 400), 0.1, np.float32))
    res = unet_displacement(_nodes(20), np.full(20, 400), np.full(20, 400), (cells, cells), CONFIG)
    assert (res.status == "ok").all()
    assert (res.dz == 0).all()


def test_known_shift_and_correction_come_back():
    """Epoch 2 is 0.30 m lower; the network says epoch 1's cells are 0.5 m too high."""
    uni1 = np.full((1, 400), 250.5)
    uni2 = np.full((1, 400), 249.7)
    c1 = _cells(uni1, np.full((1, 400), 0.5, np.float32), np.full((1, 400), 0.1, np.float32))
    c2 = _cells(uni2, np.zeros((1, 400), np.float32), np.full((1, 400), 0.1, np.float32))
    res = unet_displacement(_nodes(1), FULL, FULL, (c1, c2), CONFIG)
    assert res.z1[0] == 250.0 and res.dz[0] == pytest.approx(-0.30, abs=1e-12)


def test_ulim_and_max_correction_select_cells():
    """Half the cells are sure (u 0.05) and at 10 m, half unsure (u 0.5) and at 20 m."""
    uni = np.where(np.arange(400) < 200, 10.0, 20.0)[None, :]
    u = np.where(np.arange(400) < 200, 0.05, 0.5).astype(np.float32)[None, :]
    cells = _cells(uni, np.zeros((1, 400), np.float32), u)
    res = unet_displacement(_nodes(1), FULL, FULL, (cells, cells), CONFIG, ulim=0.2)
    assert res.z1[0] == 10.0 and res.used1[0] == 200
    res = rethreshold(res, 1.0)
    assert res.z1[0] == 15.0 and res.used1[0] == 400
    # a correction beyond 5 m is never used, whatever ulim
    far = _cells(uni, np.full((1, 400), 5.01, np.float32), u)
    res = unet_displacement(_nodes(1), FULL, FULL, (far, far), CONFIG, ulim=10.0)
    assert res.status[0] == "uncertain" and np.isnan(res.dz[0])


def test_sixty_percent_empty_is_not_determined_and_fifty_is_the_limit():
    cells = _cells(np.zeros((3, 400)), np.zeros((3, 400), np.float32),
                   np.full((3, 400), 0.1, np.float32))
    observed = np.array([160, 200, 201])          # 60 %, 50 %, 49.75 % empty
    res = unet_displacement(_nodes(3), observed, np.full(3, 400), (cells, cells), CONFIG)
    assert list(res.status) == ["sparse", "sparse", "ok"]
    res = unet_displacement(_nodes(3), np.full(3, 400), observed, (cells, cells), CONFIG)
    assert list(res.status) == ["sparse", "sparse", "ok"]
    res = unet_displacement(_nodes(3), np.array([0, 400, 400]), np.full(3, 400), (cells, cells),
                            CONFIG)
    assert res.status[0] == "outside_data"


def test_rethreshold_does_not_copy_predictions_and_checks_ulim():
    cells = _cells(np.zeros((2, 400)), np.zeros((2, 400), np.float32),
                   np.full((2, 400), 0.1, np.float32))
    res = unet_displacement(_nodes(2), np.full(2, 400), np.full(2, 400), (cells, cells), CONFIG)
    again = rethreshold(res, 0.15)
    assert again.predictions is res.predictions and again.ulim == 0.15
    for bad in (0.0, -0.1, float("nan")):
        with pytest.raises(ParameterError, match="ulim"):
            rethreshold(res, bad)


def test_grouped_median_matches_numpy():
    rng = np.random.default_rng(0)
    group = rng.integers(0, 50, 2000)
    values = rng.normal(size=2000)
    med, size = grouped_median(group, values, 55)
    for g in range(55):
        sel = values[group == g]
        assert size[g] == sel.size
        if sel.size:
            assert med[g] == np.median(sel)
        else:
            assert np.isnan(med[g])


def test_baseline_is_the_median_of_all_points():
    pts1 = (np.array([0, 0, 0, 1]), np.array([1.0, 2.0, 9.0, 5.0]))
    pts2 = (np.array([0, 0, 1, 1]), np.array([0.5, 1.5, 4.0, 4.5]))
    res = baseline_displacement(_nodes(2), FULL.repeat(2), FULL.repeat(2), pts1, pts2, CONFIG)
    np.testing.assert_allclose(res.z1, [2.0, 5.0])
    np.testing.assert_allclose(res.dz, [-1.0, -0.75])
    assert res.method == "none" and rethreshold(res, 0.1) is res


def _random_cells(rng, n, m, ties=False):
    uni = 250 + rng.normal(scale=0.3, size=(n, m))
    corr = rng.gamma(1.0, 0.2, size=(n, m)).astype(np.float32)
    logvar = rng.normal(-3.5, 1.0, size=(n, m)).astype(np.float32)
    if ties:    # repeated values and uncertainties, as quantised data give
        uni = np.round(uni, 1)
        corr = np.round(corr, 1).astype(np.float32)
        logvar = np.round(logvar).astype(np.float32)
    uni[rng.random((n, m)) < 0.1] = np.nan          # empty cells
    corr[rng.random((n, m)) < 0.02] = 7.0           # beyond the 5 m limit
    return uni, corr, logvar


@pytest.mark.parametrize("m, ties", [(400, False), (400, True), (1, False), (7, True),
                                     (37, False)])
def test_prefix_medians_equal_the_masked_medians_exactly(m, ties):
    from core.displacement import _masked_sorted_median, median_of_passing

    rng = np.random.default_rng(m)
    cells = EpochCells.build(*_random_cells(rng, 300, m, ties), CONFIG.max_correction)
    assert cells.prefix_median is not None
    u = np.sort(cells.u_sorted[np.isfinite(cells.u_sorted)])
    # Limits between, on and just around the cells' own u, and beyond all of them.
    ulims = [0.001, 0.03, 0.1, 0.15, 0.2, 1.0, 100.0, *u[:: max(1, u.size // 25)].tolist(),
             *(np.nextafter(u[::50], np.float32(np.inf))).tolist()]
    for ulim in ulims:
        z, nu, used = median_of_passing(cells, float(ulim))
        want_z, want_used = _masked_sorted_median(cells.value_sorted, cells.u_of_value < ulim)
        np.testing.assert_array_equal(used, want_used)
        np.testing.assert_array_equal(z, want_z)
    # And against np.median itself, at a few limits.
    for ulim in (0.03, 0.15, 100.0):
        z, _, _ = median_of_passing(cells, ulim)
        ref = [np.median(row[cu < ulim]) if (cu < ulim).any() else np.nan
               for row, cu in zip(cells.value_sorted, cells.u_of_value)]
        np.testing.assert_allclose(z, ref, rtol=0, atol=1e-9)
