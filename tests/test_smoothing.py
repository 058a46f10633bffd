"""Tests of core.smoothing: the paper's 41 x 41 Gaussian, hgauss and hdgauss."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.signal import convolve2d

from core.config import PipelineConfig
from core.errors import ParameterError
from core.smoothing import gaussian_kernel, hdgauss, hgauss

CONFIG = PipelineConfig()


@pytest.fixture
def noise() -> np.ndarray:
    """A 50 x 60 raster of uniform random elevations in [300, 301) (seed 2)."""
    return np.random.default_rng(2).uniform(300, 301, (50, 60))


def paper_blur(a: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    """The paper's formulation: replicate-pad by the kernel radius, then convolve."""
    r = kernel.shape[0] // 2
    return convolve2d(np.pad(a, r, mode="edge"), kernel, mode="valid")


def test_kernel_is_paper_gaussian():
    k = gaussian_kernel(CONFIG)
    assert k.shape == (41, 41)
    assert k.sum() == pytest.approx(1.0, abs=1e-15)
    np.testing.assert_array_equal(k, k.T)
    c = 20
    assert k[c, c] == k.max()
    sigma = 10.0
    # One cell off centre along an axis, and along a diagonal.
    assert k[c, c + 1] / k[c, c] == pytest.approx(np.exp(-1 / (2 * sigma**2)), rel=1e-14)
    assert k[c + 1, c + 1] / k[c, c] == pytest.approx(np.exp(-2 / (2 * sigma**2)), rel=1e-14)
    assert k[0, c] / k[c, c] == pytest.approx(np.exp(-400 / (2 * sigma**2)), rel=1e-12)


def test_hgauss_matches_explicit_convolution(noise):
    expected = paper_blur(noise, gaussian_kernel(CONFIG))
    np.testing.assert_allclose(hgauss(noise, CONFIG), expected, rtol=0, atol=1e-10)


def test_hgauss_on_raster_smaller_than_kernel():
    """A 7 x 9 ramp: the replicated border reaches well past the raster."""
    a = np.add.outer(np.arange(7.0), 2 * np.arange(9.0))
    np.testing.assert_allclose(hgauss(a, CONFIG), paper_blur(a, gaussian_kernel(CONFIG)),
                               rtol=0, atol=1e-10)


def test_other_kernel_sizes_are_honoured(noise):
    config = CONFIG.replace(gauss_size_cells=7, gauss_sigma_cells=1.5)
    k = gaussian_kernel(config)
    assert k.shape == (7, 7)
    np.testing.assert_allclose(hgauss(noise, config), paper_blur(noise, k), rtol=0, atol=1e-10)


def test_constant_field_gives_zero_hdgauss():
    out = hdgauss(np.full((30, 40), 287.25), CONFIG)
    assert out.dtype == np.float32 and out.shape == (30, 40)
    assert np.abs(out).max() < 1e-9


def test_hdgauss_is_uni_minus_hgauss(noise):
    out = hdgauss(noise, CONFIG)
    assert out.dtype == np.float32
    np.testing.assert_array_equal(out, (noise - hgauss(noise, CONFIG)).astype(np.float32))


def test_input_is_not_modified(noise):
    before = noise.copy()
    hdgauss(noise, CONFIG)
    np.testing.assert_array_equal(noise, before)


@pytest.mark.parametrize("func", [hgauss, hdgauss])
def test_nan_input_raises_with_count(noise, func):
    noise[3, 4] = np.nan
    noise[10, 11:13] = np.nan
    with pytest.raises(ParameterError, match="got 3 such cell"):
        func(noise, CONFIG)


def test_non_2d_input_raises():
    with pytest.raises(ParameterError, match="2-D"):
        hgauss(np.zeros(10), CONFIG)
