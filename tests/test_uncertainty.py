"""Epistemic uncertainty from test-time rotations, their mixture with the network's σ, calibration."""

import math

import numpy as np
import pytest
import torch

from core.calibration import Z95, coverage, fit_scale, scale_of
from core.config import PipelineConfig
from core.displacement import EpochCells, combined_uncertainty, rethreshold, uncertainty, \
    unet_displacement
from core.errors import ParameterError
from core.grid import GridSpec
from core.inference import frames, mixture, predict_squares, run_frames
from core.network import UNet
from core.nodes import NodeGrid, NodeSquares


CONFIG = PipelineConfig(device="cpu")


def _constant_model(correction: float, u: float) -> UNet:
    model = UNet(base_width=4)
    with torch.no_grad():
        model.final.weight.zero_()
        model.final.bias.copy_(torch.tensor([correction, math.log(u * u)]))
    return model.eval()


def _squares(n: int = 3) -> tuple[np.ndarray, NodeSquares]:
    """``n`` nodes 1 m apart on a raster just large enough for their patches."""
    grid = GridSpec(CONFIG.cell_size, -2, 201, 20 * n + 184, 204)
    nodes = NodeGrid(np.arange(n) + 5, np.full(n, 5), 1.0, (0.0, 0.0), None)
    squares = NodeSquares.of(nodes, grid, CONFIG)
    assert squares.fits.all()
    rng = np.random.default_rng(0)
    return rng.normal(scale=0.05, size=grid.shape).astype(np.float32), squares


def test_tta_runs_the_eight_grid_frames_and_none_one():
    assert frames("tta") == tuple(range(8)) and frames("none") == (0,)
    assert frames("tta4") == (0, 1, 2, 3)
    with pytest.raises(ParameterError, match="epistemic"):
        PipelineConfig(epistemic="ensemble")


def test_frames_map_outputs_back_onto_the_input_grid():
    # An "identity" network (a centre crop of its input) gives the same cells in every frame.
    class Crop(torch.nn.Module):
        def forward(self, x):
            o = (x.shape[-1] - 20) // 2
            c = x[..., o:o + 20, o:o + 20]
            return torch.cat([c, torch.zeros_like(c)], dim=1)

    x = torch.from_numpy(np.random.default_rng(1).normal(size=(2, 1, 204, 204)).astype(np.float32))
    y = run_frames(Crop(), x, frames("tta"))
    assert y.shape == (8, 2, 2, 20, 20)
    for k in range(8):
        np.testing.assert_array_equal(y[k], y[0])


def test_mixture_by_hand_and_exact_for_equal_passes():
    c = np.array([[0.0], [0.2]], dtype=np.float32)
    lv = np.log(np.array([[0.01], [0.03]], dtype=np.float32))
    mean, mean_lv, var = mixture(c, lv)
    assert mean[0] == pytest.approx(0.1) and var[0] == pytest.approx(0.01)
    assert np.exp(mean_lv[0]) == pytest.approx(0.02, rel=1e-6)
    same_c = np.full((8, 3), 0.123, dtype=np.float32)
    same_lv = np.full((8, 3), -4.2, dtype=np.float32)
    m, l, v = mixture(same_c, same_lv)
    assert (m == np.float32(0.123)).all() and (l == np.float32(-4.2)).all() and (v == 0).all()


def test_tta_of_a_constant_network_is_its_single_pass_exactly():
    hd, squares = _squares()
    model = _constant_model(0.25, 0.1)
    one = predict_squares(hd, squares, squares.fits, model, CONFIG.replace(epistemic="none"))
    eight = predict_squares(hd, squares, squares.fits, model, CONFIG)
    assert one[2] is None and (eight[2] == 0).all()
    np.testing.assert_array_equal(one[0], eight[0])
    np.testing.assert_array_equal(one[1], eight[1])


def test_tta_of_a_random_network_is_the_mean_of_its_frames():
    hd, squares = _squares(2)
    torch.manual_seed(3)
    model = UNet(base_width=4).eval()
    c, lv, ep = predict_squares(hd, squares, squares.fits, model, CONFIG)
    rows, cols = squares.window_index(CONFIG.patch_cells, np.arange(2))
    x = torch.from_numpy(hd[rows, cols][:, None].copy())
    with torch.inference_mode():
        y = run_frames(model, x, frames("tta"))
    want = y[:, :, 0].reshape(8, 2, 400).astype(np.float64)
    np.testing.assert_allclose(c, want.mean(0), atol=1e-6)
    np.testing.assert_allclose(ep, want.var(0), rtol=1e-4, atol=1e-12)
    assert (ep > 0).any()        # a random network is not rotation-invariant


def test_combined_uncertainty_adds_variances_and_is_equation_8_without_them():
    lv = np.log(np.array([0.09, 0.16], dtype=np.float32))
    np.testing.assert_array_equal(combined_uncertainty(lv, np.zeros(2, np.float32)),
                                  uncertainty(lv))
    u = combined_uncertainty(lv, np.array([0.16, 0.09], dtype=np.float32), 2.0)
    np.testing.assert_allclose(u, [1.0, 1.0], rtol=1e-6)


def test_epistemic_variance_can_keep_a_cell_out_at_a_ulim_it_passes_alone():
    n = 1
    uni = np.full((n, 400), 250.0)
    corr = np.full((n, 400), 0.5, dtype=np.float32)
    lv = np.full((n, 400), math.log(0.05 ** 2), dtype=np.float32)
    nodes = NodeGrid(np.array([0]), np.array([0]), 10.0, (0.0, 0.0), None)
    full = np.full(n, 400)
    alone = tuple(EpochCells.build(uni, corr, lv, 5.0) for _ in range(2))
    epi = np.full((n, 400), 0.2 ** 2, dtype=np.float32)        # u = sqrt(0.05² + 0.2²) = 0.206
    unsure = tuple(EpochCells.build(uni, corr, lv, 5.0, epi) for _ in range(2))
    assert unet_displacement(nodes, full, full, alone, CONFIG, ulim=0.1).status[0] == "ok"
    d = unet_displacement(nodes, full, full, unsure, CONFIG, ulim=0.1)
    assert d.status[0] == "uncertain"
    assert rethreshold(d, 0.21).status[0] == "ok"
    # A calibration factor scales every cell's u: 0.05 × 3 = 0.15 fails a 0.1 m limit.
    scaled = tuple(EpochCells.build(uni, corr, lv, 5.0, None, 3.0) for _ in range(2))
    assert unet_displacement(nodes, full, full, scaled, CONFIG, ulim=0.1).status[0] == "uncertain"
    with pytest.raises(ParameterError, match="u_scale"):
        EpochCells.build(uni, corr, lv, 5.0, None, 0.0)


def test_calibration_scale_gives_the_target_coverage():
    rng = np.random.default_rng(4)
    u = rng.uniform(0.02, 0.3, 200_000)
    err = rng.normal(size=u.size) * u
    assert coverage(err, u) == pytest.approx(0.95, abs=0.005)
    assert fit_scale(err, u) == pytest.approx(1.0, abs=0.02)
    assert fit_scale(2.5 * err, u) == pytest.approx(2.5, abs=0.05)
    assert coverage(2.5 * err, fit_scale(2.5 * err, u) * u) == pytest.approx(0.95, abs=0.001)
    assert Z95 == pytest.approx(1.96, abs=1e-3)


def test_scale_of_reads_the_checkpoint_record():
    record = {"calibration": {"tta": {"u_scale": 1.4}, "none": {"u_scale": 1.9}}}
    assert scale_of(record, "tta") == 1.4 and scale_of(record, "none") == 1.9
    assert scale_of({}, "tta") == 1.0
    with pytest.raises(ParameterError, match="u_scale"):
        scale_of({"calibration": {"tta": {"u_scale": -1}}}, "tta")


def test_calibrate_finds_the_factor_of_an_overconfident_network():
    from core.calibration import calibrate

    model = _constant_model(0.0, 0.1)             # claims u = 0.1 m everywhere
    rng = np.random.default_rng(5)
    crops = rng.normal(size=(6, 1, 204, 204)).astype(np.float32)
    targets = (0.2 * rng.normal(size=(6, 20, 20))).astype(np.float32)   # errors of σ 0.2 m
    targets[0, 0, 0] = 9.0                        # beyond the 5 m limit: left out
    record = calibrate(model, crops, targets, 5.0)
    assert set(record) == {"none", "tta4", "tta"}
    for r in record.values():
        assert r["cells"] == 6 * 400 - 1
        assert r["u_scale"] == pytest.approx(2.0, rel=0.1)
        assert r["coverage_before"] < 0.75 and r["coverage_after"] == pytest.approx(0.95, abs=0.01)


def test_calibrate_command_writes_a_checkpoint_that_runs_apply(tmp_path, capsys):
    from app.cli import main
    from core.network import load_checkpoint
    from conftest import constant_checkpoint

    source = constant_checkpoint(tmp_path / "m.pt", correction=0.0, u=0.01)
    out = tmp_path / "calibrated.pt"
    assert main(["calibrate", str(source), "--out", str(out), "--scenes", "1",
                 "--scene-size", "12", "--spacing", "10"]) == 0
    training = load_checkpoint(out).training
    cal = training["calibration"]
    assert cal["fitted_on"]["seeds"] == [4_000_000, 4_000_000]
    # A network that claims 1 cm on vegetated scenes is far too sure of itself.
    assert cal["tta"]["u_scale"] > 2 and scale_of(training, "tta") == cal["tta"]["u_scale"]
    assert "u_scale" in capsys.readouterr().err
    assert main(["calibrate", str(source), "--out", str(out), "--scenes", "1"]) == 2
