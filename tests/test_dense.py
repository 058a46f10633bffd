"""Dense mode: block layout on the global pooling phase, equality with the per-node
patches, R-block displacement rasters, node results from dense rasters, GeoTIFF.

Networks are random and 4 filters wide. Where values must be equal, PyTorch's
reference convolutions are used (``mkldnn`` off): oneDNN's kernels sum in an
order that depends on the input shape, so they agree only to about 1e-6.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from pyproj import CRS

from core.config import PipelineConfig
from core.dense import (DenseEpoch, dense_displacement, dense_plan, node_cells,
                        node_displacement, pooling_phase, predict_dense)
from core.displacement import rethreshold
from core.errors import CancelledError, ParameterError
from core.export import DENSE_TIFF_NAME, TIFF_NODATA, write_atomically, write_raster_geotiff
from core.grid import GridSpec, Raster
from core.inference import predict_squares
from core.network import UNet
from core.nodes import NodeGrid, NodeSquares
from core.progress import Progress

# Dense mode is one pass per cell; its parity with patches is about that pass.
CONFIG = PipelineConfig(device="cpu", epistemic="none")
CRS_2180 = CRS.from_epsg(2180)
#: A random field on global lattice cells: column ``COL0 + j``, southward row ``T0 + i``.
COL0, T0 = 11_320_003, -4_880_009
FIELD = np.random.default_rng(5).normal(scale=0.05, size=(520, 520)).astype(np.float32)


def _grid(dx: int, dy: int, nrows: int, ncols: int) -> GridSpec:
    """Grid whose first cell is ``FIELD[dy, dx]`` (southward row index ``T0 + dy``)."""
    return GridSpec(0.05, COL0 + dx, -(T0 + dy) - 1, ncols, nrows, CRS_2180)


def _raster(dx: int, dy: int, nrows: int, ncols: int) -> Raster:
    return Raster(FIELD[dy:dy + nrows, dx:dx + ncols].copy(), _grid(dx, dy, nrows, ncols))


@pytest.fixture(scope="module")
def model():
    """A random 4-wide U-Net, channels_last as :func:`core.inference.load_model` makes it.

    (With a contiguous model, PyTorch's reference kernels for channels_last
    inputs vary with the batch size, so the patches would not be bitwise.)
    """
    torch.manual_seed(0)
    return UNet(base_width=4).eval().to(memory_format=torch.channels_last)


@pytest.fixture
def reference_convolutions():
    """PyTorch's own convolutions, whose sums do not depend on the input shape."""
    with torch.backends.mkldnn.flags(enabled=False):
        yield


# ------------------------------------------------------------------------- layout

@pytest.mark.parametrize("dx, dy", [(0, 0), (5, 11), (13, 2)])
def test_blocks_write_every_interior_cell_once_on_the_global_phase(dx, dy):
    """Whatever the budget and the raster's start, each interior cell has one block.

    The interior starts 92 to 107 cells in, on the lattice phase P + 92, and is
    the same for every budget; block inputs lie on the raster at phase P.
    """
    grid = _grid(dx, dy, 431, 467)
    phase = pooling_phase(CONFIG)
    interiors = set()
    for max_cells in (204 ** 2, 300 ** 2, 2 ** 20):
        plan = dense_plan(grid, CONFIG, max_cells=max_cells)
        count = np.zeros(grid.shape, dtype=int)
        for b in plan.blocks():
            assert 0 <= b.rows.start and b.rows.stop <= grid.nrows
            assert 0 <= b.cols.start and b.cols.stop <= grid.ncols
            assert (grid.col0 + b.cols.start) % 16 == phase
            assert (-(grid.row0 + 1) + b.rows.start) % 16 == phase
            count[b.own_rows, b.own_cols] += 1
        rows, cols = plan.interior
        assert (count[rows, cols] == 1).all()
        count[rows, cols] = 0
        assert not count.any()
        assert 92 <= rows.start <= 107 and 92 <= cols.start <= 107
        assert (grid.col0 + cols.start) % 16 == (phase + 92) % 16
        assert (-(grid.row0 + 1) + rows.start) % 16 == (phase + 92) % 16
        interiors.add((rows.start, rows.stop, cols.start, cols.stop))
    assert len(interiors) == 1


def test_smallest_raster_is_one_188_cell_block_with_a_4_cell_interior():
    dx, dy = (pooling_phase(CONFIG) - COL0) % 16, (pooling_phase(CONFIG) - T0) % 16
    plan = dense_plan(_grid(dx, dy, 190, 203), CONFIG)
    assert len(plan) == 1 and plan.rows.side == plan.cols.side == 188
    assert plan.interior == (slice(92, 96), slice(92, 96))


def test_plan_refuses_small_budgets_and_rasters():
    with pytest.raises(ParameterError, match="at least 204"):
        dense_plan(_grid(0, 0, 400, 400), CONFIG, max_cells=203 * 204)
    with pytest.raises(ParameterError, match="along y leave no valid dense block"):
        dense_plan(_grid(0, 0, 190, 400), CONFIG)


# ---------------------------------------------------------------------- inference

def test_dense_values_do_not_depend_on_block_size_or_raster_start(model,
                                                                  reference_convolutions):
    big = _raster(0, 0, 330, 310)
    small_blocks = predict_dense(big, model, CONFIG, max_cells=204 ** 2)
    one_block = predict_dense(big, model, CONFIG, max_cells=2 ** 20)
    for a, b in zip(small_blocks, one_block):
        np.testing.assert_array_equal(a.values, b.values)
    # The same field, read from a raster starting 21 columns east and 7 rows south.
    shifted = predict_dense(_raster(21, 7, 323, 289), model, CONFIG, max_cells=250 ** 2)
    for a, b in zip(one_block, shifted):
        common = a.values[7:, 21:]
        both = np.isfinite(common) & np.isfinite(b.values)
        assert both.sum() > 100 ** 2
        np.testing.assert_array_equal(common[both], b.values[both])


def _node_lattice(grid: GridSpec) -> tuple[NodeGrid, NodeSquares]:
    """6 × 6 nodes 8 cells (0.4 m) apart well inside ``grid``: a quarter phase-matched."""
    ix = (grid.col0 + 120) // 8 + np.arange(6)
    iy = (grid.row0 - 120) // 8 - np.arange(6)
    gx, gy = (a.ravel() for a in np.meshgrid(ix, iy))
    nodes = NodeGrid(gx, gy, 8 * grid.res, (0.0, 0.0), grid.crs)
    return nodes, NodeSquares.of(nodes, grid, CONFIG)


def _dense_vs_patches(model, raster: Raster):
    nodes, squares = _node_lattice(raster.grid)
    assert squares.fits.all()
    # Batches of 8: from 16 patches on, PyTorch's reference kernel of the first
    # convolution sums in another order, which would hide the geometry under rounding.
    patch_corr, patch_logvar, _ = predict_squares(raster.values, squares, squares.fits, model,
                                                  CONFIG.replace(batch_size=8))
    corr, logvar = predict_dense(raster, model, CONFIG)
    matched = (nodes.ix % 2 == 0) & (nodes.iy % 2 == 0)
    assert 0 < matched.sum() < len(nodes)
    return (matched, (patch_corr, squares.take(corr.values, np.nan)),
            (patch_logvar, squares.take(logvar.values, np.nan)))


def test_phase_matched_nodes_equal_their_patches_bitwise(model, reference_convolutions):
    """Nodes at multiples of 16 cells: dense cells are the patch outputs exactly;
    at a shift of 8 cells the pooling grid differs and so do the values."""
    matched, *pairs = _dense_vs_patches(model, _raster(3, 9, 330, 340))
    for patch, dense in pairs:
        np.testing.assert_array_equal(dense[matched], patch[matched])
        shifted = np.abs(dense[~matched] - patch[~matched]).max(axis=1)
        assert (shifted > 1e-3).all()


def test_phase_matched_nodes_agree_to_rounding_with_onednn(model):
    matched, *pairs = _dense_vs_patches(model, _raster(3, 9, 330, 340))
    for patch, dense in pairs:
        scale = np.abs(patch[matched]).max()
        np.testing.assert_allclose(dense[matched], patch[matched], rtol=0, atol=1e-5 * scale)


def test_bf16_autocast_stays_close_to_fp32(model):
    raster = _raster(0, 0, 300, 300)
    fp32, _ = predict_dense(raster, model, CONFIG)
    bf16, _ = predict_dense(raster, model, CONFIG.replace(precision="bf16"))
    inside = np.isfinite(fp32.values)
    assert np.array_equal(inside, np.isfinite(bf16.values))
    diff = np.abs(bf16.values - fp32.values)[inside]
    assert 0 < diff.max() < 0.05 * np.abs(fp32.values[inside]).max()


def test_progress_reports_blocks_and_cancel_stops(model):
    raster = _raster(0, 0, 300, 300)
    seen = []
    predict_dense(raster, model, CONFIG, progress=Progress.of(lambda f, m: seen.append(f)),
                  max_cells=204 ** 2)
    blocks = len(dense_plan(raster.grid, CONFIG, max_cells=204 ** 2))
    assert len(seen) == blocks > 1 and seen[-1] == 1.0
    calls = []
    progress = Progress.of(lambda f, m: calls.append(f), lambda: bool(calls))
    with pytest.raises(CancelledError):
        predict_dense(raster, model, CONFIG, progress=progress, max_cells=204 ** 2)
    assert len(calls) == 1


def test_non_finite_input_is_refused(model):
    raster = _raster(0, 0, 300, 300)
    raster.values[150, 150] = np.nan
    with pytest.raises(ParameterError, match="1 non-finite cell"):
        predict_dense(raster, model, CONFIG)


# ------------------------------------------------------------------- displacement

def _epoch(grid: GridSpec, seed: int, interior: int = 92) -> DenseEpoch:
    """Random cells: uni near 250 m, corrections with some beyond 5 m, u around 0.2 m,
    a few empty cells, predictions ``NaN`` within ``interior`` cells of the edges."""
    rng = np.random.default_rng(seed)
    shape = grid.shape
    uni = 250 + rng.normal(scale=0.1, size=shape)
    corr = rng.normal(scale=2.0, size=shape).astype(np.float32)
    logvar = np.log(np.square(rng.uniform(0.05, 0.4, size=shape))).astype(np.float32)
    inside = np.zeros(shape, dtype=bool)
    inside[interior:-interior, interior:-interior] = True
    corr[~inside] = np.nan
    logvar[~inside] = np.nan
    observed = rng.random(shape) > 0.1
    return DenseEpoch(Raster(uni, grid), observed, Raster(corr, grid), Raster(logvar, grid))


def _shifted(epoch: DenseEpoch, dz: float) -> DenseEpoch:
    uni = Raster(epoch.uni.values + dz, epoch.uni.grid)
    return DenseEpoch(uni, epoch.observed, epoch.correction, epoch.log_variance)


def test_identical_epochs_give_zero_and_a_vertical_shift_gives_it_back():
    grid = GridSpec(0.05, 20 * 5000 + 7, 20 * 3000 - 4, 330, 310, CRS_2180)
    e1 = _epoch(grid, 1)
    e1.observed[100:140, 100:140] = False           # whole 1 m blocks too empty
    same = dense_displacement(e1, e1, 1.0, CONFIG)
    ok = np.isfinite(same.dz.values)
    assert 0 < ok.sum() < ok.size
    assert (same.dz.values[ok] == 0).all()
    moved = dense_displacement(e1, _shifted(e1, 0.30), 1.0, CONFIG)
    assert np.array_equal(np.isfinite(moved.dz.values), ok)
    np.testing.assert_allclose(moved.dz.values[ok], 0.30, rtol=0, atol=1e-9)


def test_block_medians_follow_the_node_rules_by_hand():
    """Each R block, found by its global indices, is the median of its passing cells."""
    grid = GridSpec(0.05, 40 * 100 + 13, 40 * 200 + 25, 150, 130, CRS_2180)
    e1, e2 = _epoch(grid, 2, interior=9), _epoch(grid, 3, interior=9)
    e2.observed[40:120, 40:60] = False              # 50 % or more empty in some blocks
    e1.log_variance.values[60:110, 60:110] = 5.0    # u = 12 m: no cell passes
    e2.correction.values[30, 70] = np.nan           # one unpredicted cell
    ulim = 0.2
    res = dense_displacement(e1, e2, 2.0, CONFIG, ulim=ulim)
    blocks = res.dz.grid
    assert blocks.res == 2.0 and blocks.crs == CRS_2180
    # Whole 40-cell blocks inside the predicted box (cells 9 .. n-9 of each axis).
    assert blocks.col0 == -(-(grid.col0 + 9) // 40)
    assert blocks.col0 + blocks.ncols == (grid.col0 + grid.ncols - 9) // 40
    assert blocks.row0 == (grid.row0 - 9 + 1) // 40 - 1
    assert blocks.row0 - blocks.nrows + 1 == -(-(grid.row0 - grid.nrows + 1 + 9) // 40)
    statuses = set()
    for i in range(blocks.nrows):
        for j in range(blocks.ncols):
            gc, gr = blocks.col0 + j, blocks.row0 - i
            rows = slice(grid.row0 - (gr * 40 + 39), grid.row0 - gr * 40 + 1)
            cols = slice(gc * 40 - grid.col0, gc * 40 + 40 - grid.col0)
            z = []
            for e in (e1, e2):
                corr = e.correction.values[rows, cols].astype(np.float64)
                u = np.sqrt(np.exp(e.log_variance.values[rows, cols]))
                keep = (u < ulim) & (np.abs(corr) <= 5)
                sparse = (~e.observed[rows, cols]).sum() >= 800
                whole = np.isfinite(e1.correction.values[rows, cols]).all() & \
                    np.isfinite(e2.correction.values[rows, cols]).all()
                good = keep.any() and not sparse and whole
                z.append(np.median((e.uni.values[rows, cols] - corr)[keep]) if good else None)
            if None in z:
                statuses.add("undetermined")
                assert np.isnan(res.dz.values[i, j]) and np.isnan(res.z1.values[i, j])
            else:
                statuses.add("ok")
                assert res.z1.values[i, j] == z[0] and res.z2.values[i, j] == z[1]
                assert res.dz.values[i, j] == z[1] - z[0]
    assert statuses == {"ok", "undetermined"}


@pytest.mark.parametrize("resolution", [0.5, 1.03, 0.0, True])
def test_bad_resolution_is_refused(resolution):
    e = _epoch(GridSpec(0.05, 0, 399, 400, 400, CRS_2180), 1)
    with pytest.raises(ParameterError, match="whole multiple of the 0.05 m cell"):
        dense_displacement(e, e, resolution, CONFIG)


def test_node_results_from_dense_rasters_match_the_blocks_and_rethreshold():
    """Nodes at the centres of the 1 m blocks own exactly their cells: same medians.

    Re-thresholding those node results equals computing them at the new ``ulim``.
    """
    grid = GridSpec(0.05, 20 * 7000 + 3, 20 * 9000 - 8, 320, 300, CRS_2180)
    e1 = _epoch(grid, 4)
    e2 = _shifted(_epoch(grid, 8), -0.12)
    e2.observed[130:170, 130:160] = False
    dense = dense_displacement(e1, e2, 1.0, CONFIG)
    g = dense.dz.grid
    ix, iy = np.meshgrid(np.arange(g.col0 - 2, g.col0 + g.ncols + 2),
                         np.arange(g.row0 + 2, g.row0 - g.nrows - 2, -1))
    nodes = NodeGrid(ix.ravel(), iy.ravel(), 1.0, (0.5, 0.5), grid.crs)
    squares = NodeSquares.of(nodes, grid, CONFIG)
    result = node_displacement(nodes, squares, e1, e2, CONFIG)
    inside = (nodes.ix >= g.col0) & (nodes.ix < g.col0 + g.ncols) & \
        (nodes.iy <= g.row0) & (nodes.iy > g.row0 - g.nrows)
    at = (g.row0 - nodes.iy[inside], nodes.ix[inside] - g.col0)
    np.testing.assert_array_equal(result.dz[inside], dense.dz.values[at])
    np.testing.assert_array_equal(result.z1[inside], dense.z1.values[at])
    assert {"ok", "sparse"} <= set(result.status[inside])
    # Squares reaching past the predicted cells are not determined.
    assert np.isnan(result.dz[~inside]).all()
    again = rethreshold(result, 0.3)
    direct = node_displacement(nodes, squares, e1, e2, CONFIG, ulim=0.3)
    np.testing.assert_array_equal(again.dz, direct.dz)
    assert (again.status == direct.status).all()
    assert np.nansum(np.abs(again.dz - result.dz)) > 0


def test_partly_predicted_squares_get_no_cells():
    grid = GridSpec(0.05, 0, 499, 500, 500, CRS_2180)
    e = _epoch(grid, 5, interior=150)
    nodes = NodeGrid(np.array([15, 25]), np.array([25, 25]), 0.5, (0.0, 0.0), grid.crs)
    squares = NodeSquares.of(nodes, grid, CONFIG)
    assert squares.fits.all()
    cells = node_cells(e, squares, CONFIG)
    assert np.isnan(cells.correction[0]).all()          # square columns 140..159: partly out
    assert np.isfinite(cells.correction[1]).all()       # square columns 240..259: all in


# ---------------------------------------------------------------------- GeoTIFF

def test_dense_geotiff_round_trip(tmp_path):
    import rasterio

    grid = GridSpec(0.05, 20 * 28300 + 3, 20 * 12200 - 8, 320, 300, CRS_2180)
    e1, e2 = _epoch(grid, 6), _epoch(grid, 7)
    e2.observed[120:160, 120:160] = False
    dz = dense_displacement(e1, e2, 1.0, CONFIG).dz
    assert np.isnan(dz.values).any() and np.isfinite(dz.values).any()
    written = write_atomically(tmp_path, {DENSE_TIFF_NAME: lambda p: write_raster_geotiff(p, dz)},
                               overwrite=False)
    assert written == [tmp_path / DENSE_TIFF_NAME]
    assert [p.name for p in tmp_path.iterdir()] == [DENSE_TIFF_NAME]
    with rasterio.open(written[0]) as src:
        assert src.transform == dz.grid.transform
        assert src.crs.to_epsg() == 2180
        assert src.nodata == TIFF_NODATA
        band = src.read(1, masked=True)
    assert np.array_equal(band.mask, np.isnan(dz.values))
    np.testing.assert_array_equal(band.data[~band.mask],
                                  dz.values[~band.mask].astype(np.float32))
