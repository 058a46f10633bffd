"""Tests of core.network: the U-Net's sizes and size, Equation 7, checkpoints, devices.

Networks that run forward are 4 or 8 filters wide so the file stays fast; the
paper's 64-wide net is only built to count its learnables.
"""

from __future__ import annotations

import hashlib
import math

import pytest
import torch

from core.config import PipelineConfig
from core.errors import ModelError, OutputError, ParameterError
from core.network import (
    UNet,
    count_learnables,
    default_input_convention,
    expected_convention,
    heteroscedastic_loss,
    input_size,
    load_checkpoint,
    output_size,
    save_checkpoint,
    select_device,
)


def constant_model(base_width: int, correction: float, log_variance: float) -> UNet:
    """A U-Net whose every output cell is ``(correction, log_variance)`` exactly.

    The final 1×1 convolution gets zero weights, so its output is its bias
    whatever the (finite, post-ReLU) features are.
    """
    model = UNet(base_width=base_width)
    with torch.no_grad():
        model.final.weight.zero_()
        model.final.bias.copy_(torch.tensor([correction, log_variance]))
    return model.eval()


def random_model(base_width: int = 4, seed: int = 0) -> UNet:
    """A He-initialised U-Net from a fixed seed, in eval mode."""
    torch.manual_seed(seed)
    return UNet(base_width=base_width).eval()


# ----------------------------------------------------------------------------- sizes

def test_paper_patch_maps_204_to_20_and_396_to_212():
    assert output_size(204) == 20
    assert output_size(396) == 212
    assert input_size(20) == 204
    assert input_size(212) == 396
    model = random_model(4)
    with torch.no_grad():
        assert model(torch.zeros(2, 1, 204, 204)).shape == (2, 2, 20, 20)
        # Each axis is checked on its own, so rectangular tiles work.
        assert model(torch.zeros(1, 1, 204, 396)).shape == (1, 2, 20, 212)


@pytest.mark.parametrize("n", [205, 203, 187, 100, 0])
def test_invalid_input_size_names_nearest_valid(n):
    with pytest.raises(ParameterError, match=r"16·m \+ 12.*nearest valid: ") as info:
        output_size(n)
    message = str(info.value)
    assert f"input size {n} " in message
    assert ("188" in message) if n < 204 else ("204 or 220" in message)


def test_invalid_output_size_names_nearest_possible():
    with pytest.raises(ParameterError, match="nearest possible: 20 or 36"):
        input_size(21)


def test_forward_rejects_bad_shapes():
    model = random_model(4)
    with pytest.raises(ParameterError, match="input size 200"):
        model(torch.zeros(1, 1, 200, 204))
    with pytest.raises(ParameterError, match=r"\(N, 1, H, W\)"):
        model(torch.zeros(1, 2, 204, 204))


@pytest.mark.parametrize("depth", [1, 2, 3, 4])
def test_size_rule_matches_forward_at_every_depth(depth):
    model = UNet(base_width=2, depth=depth).eval()
    smallest = next(n for n in range(1, 400) if _is_valid(n, depth))
    with torch.no_grad():
        out = model(torch.zeros(1, 1, smallest, smallest))
    assert out.shape[-1] == model.output_size(smallest) == smallest - 4 * (3 * 2 ** depth - 2)


def _is_valid(n: int, depth: int) -> bool:
    try:
        output_size(n, depth)
    except ParameterError:
        return False
    return True


@pytest.mark.parametrize("kwargs", [{"base_width": 0}, {"depth": 0}, {"in_channels": 1.5},
                                    {"dropout": 1.0}, {"base_width": True}])
def test_constructor_rejects_bad_parameters(kwargs):
    with pytest.raises(ParameterError):
        UNet(**kwargs)


# ------------------------------------------------------------------------ structure

def test_learnable_counts_match_the_paper():
    # 2.1.3: "over 31 million parameters (learnables)" at 64 first-encoder filters.
    assert count_learnables(UNet(64)) == 31_030_658
    assert count_learnables(UNet(32)) == 7_759_554
    assert count_learnables(UNet(16)) == 1_940_834


def test_matlab_names_cover_every_learnable():
    model = UNet(4)
    names = model.matlab_layer_names()
    prefixes = {key.rsplit(".", 1)[0] for key in model.state_dict()}
    assert set(names) == prefixes
    assert names["encoder.stage4.conv2"] == "Encoder-Stage-4-Conv-2"
    assert names["decoder.stage1.upconv"] == "Decoder-Stage-1-UpConv"
    assert names["final"] == "Final-ConvolutionLayer"
    # MATLAB's decoder conv1 sees [up-sampled, cropped skip]: twice the stage's channels.
    assert model.decoder["stage1"].conv1.weight.shape == (32, 64, 3, 3)
    assert model.decoder["stage1"].upconv.weight.shape == (64, 32, 2, 2)


def test_zeroed_final_layer_gives_exact_constants():
    log_variance = math.log(0.1 ** 2)  # u = 0.1 m
    model = constant_model(4, correction=0.0, log_variance=log_variance)
    x = torch.randn(3, 1, 204, 204)
    with torch.no_grad():
        y = model(x)
    assert torch.equal(y[:, 0], torch.zeros(3, 20, 20))
    assert torch.equal(y[:, 1], torch.full((3, 20, 20), log_variance, dtype=torch.float32))
    u = torch.sqrt(torch.exp(y[:, 1]))  # Equation 8
    assert torch.allclose(u, torch.full_like(u, 0.1))


def test_dropout_acts_only_in_training_mode():
    torch.manual_seed(1)
    model = UNet(4, dropout=0.5)
    x = torch.randn(2, 1, 204, 204)
    with torch.no_grad():
        model.eval()
        assert torch.equal(model(x), model(x))
        model.train()
        assert not torch.equal(model(x), model(x))


def test_output_is_centred_on_the_input():
    """A corner impulse reaches only the matching corner of the output, by symmetry.

    The 396² input gives a 212² output. Impulses of several signs and sizes at
    the top-left input cell change outputs only in the top-left 16×16 block,
    and at the bottom-right input cell only in the bottom-right 16×16 block:
    the reach is the same at both ends, so output cell ``r`` sits under input
    cell ``r + 92``. Everything else stays exactly equal.
    """
    model = random_model(8)
    x = torch.randn(1, 1, 396, 396)
    with torch.no_grad():
        base = model(x)
        for (row, col), block in (((0, 0), slice(0, 16)), ((395, 395), slice(196, 212))):
            changed = torch.zeros(212, 212, dtype=torch.bool)
            for step in (-30.0, -3.0, 3.0, 30.0):
                probe = x.clone()
                probe[0, 0, row, col] += step
                changed |= (model(probe) != base).any(dim=1)[0]
            assert changed[block, block].any()
            changed[block, block] = False
            assert not changed.any()


def test_tile_reproduces_patches_at_offsets_of_16():
    """A 396² tile's output holds the 204² patch outputs at offsets divisible by 16.

    In float64, so that the comparison tests the geometry and not the rounding
    of different convolution algorithms.
    """
    model = random_model(4).double()
    x = torch.randn(1, 1, 396, 396, dtype=torch.float64)
    with torch.no_grad():
        tile = model(x)
        for r, c in ((0, 0), (16, 32), (192, 192)):
            patch = model(x[..., r:r + 204, c:c + 204])
            torch.testing.assert_close(patch, tile[..., r:r + 20, c:c + 20],
                                       rtol=1e-12, atol=1e-12)


# ----------------------------------------------------------------------------- loss

def _loss_example() -> tuple[torch.Tensor, torch.Tensor]:
    """Two examples of 1×2 cells with terms worked out by hand.

    ===== ==== ======= ==== ==========================================
    cell  y1   y2      T    0.5·y2 + 0.5·(y1 - T)² / exp(y2)
    ===== ==== ======= ==== ==========================================
    A     1.0  0       0.0  0 + 0.5·1 / 1              = 0.5
    B     0.5  ln 4    -0.5 0.5·ln 4 + 0.5·1 / 4       = ln 2 + 0.125
    C     0.0  -ln 4   0.5  -0.5·ln 4 + 0.5·0.25·4     = 0.5 - ln 2
    D     2.0  ln 2    2.0  0.5·ln 2 + 0               = 0.5·ln 2
    ===== ==== ======= ==== ==========================================

    Example 0 is cells A, B and example 1 is C, D. The sum is
    1.125 + 0.5·ln 2, so the mean (Equation 7) is 0.3678933975...
    """
    ln4, ln2 = math.log(4.0), math.log(2.0)
    pred = torch.tensor([[[[1.0, 0.5]], [[0.0, ln4]]],
                         [[[0.0, 2.0]], [[-ln4, ln2]]]], dtype=torch.float64)
    target = torch.tensor([[[0.0, -0.5]], [[0.5, 2.0]]], dtype=torch.float64)
    return pred, target


def test_loss_is_equation_7_by_hand():
    pred, target = _loss_example()
    expected = (1.125 + 0.5 * math.log(2.0)) / 4
    assert expected == pytest.approx(0.3678933975)
    assert heteroscedastic_loss(pred, target).item() == pytest.approx(expected, abs=1e-12)
    # A channel axis of 1 on the target is accepted too.
    assert heteroscedastic_loss(pred, target[:, None]).item() == pytest.approx(expected,
                                                                                abs=1e-12)


def test_masked_loss_is_mean_over_included_cells():
    pred, target = _loss_example()
    mask = torch.tensor([[[True, False]], [[True, False]]])  # keep A and C only
    expected = (0.5 + (0.5 - math.log(2.0))) / 2
    assert heteroscedastic_loss(pred, target, mask).item() == pytest.approx(expected, abs=1e-12)


def test_masked_nan_targets_leave_gradient_finite():
    pred, target = _loss_example()
    pred = pred.clone()
    pred[1, 1, 0, 1] = -1000.0  # exp(-y2) overflows in excluded cell D
    pred.requires_grad_(True)
    target = target.clone()
    target[0, 0, 1] = float("nan")  # cell B: incomplete target
    target[1, 0, 1] = float("nan")  # cell D
    mask = torch.isfinite(target)
    loss = heteroscedastic_loss(pred, target, mask)
    loss.backward()
    grad = pred.grad
    assert torch.isfinite(loss) and torch.isfinite(grad).all()
    assert (grad.permute(0, 2, 3, 1)[~mask] == 0).all()
    # dE/dy1 = (y1 - T)·exp(-y2) / 2 and dE/dy2 = (0.5 - 0.5·(y1 - T)²·exp(-y2)) / 2.
    assert grad[0, 0, 0, 0].item() == pytest.approx(0.5)     # cell A
    assert grad[1, 0, 0, 0].item() == pytest.approx(-1.0)    # cell C: -0.5·4 / 2
    assert grad[0, 1, 0, 0].item() == pytest.approx(0.0, abs=1e-12)
    assert grad[1, 1, 0, 0].item() == pytest.approx(0.0, abs=1e-12)


def test_loss_with_nothing_included_is_zero():
    pred, target = _loss_example()
    pred.requires_grad_(True)
    loss = heteroscedastic_loss(pred, target, torch.zeros_like(target, dtype=torch.bool))
    loss.backward()
    assert loss.item() == 0.0
    assert (pred.grad == 0).all()


def test_loss_rejects_mismatched_shapes():
    pred, target = _loss_example()
    with pytest.raises(ParameterError, match="target must have shape"):
        heteroscedastic_loss(pred, target[:, :, :1])
    with pytest.raises(ParameterError, match="bool"):
        heteroscedastic_loss(pred, target, torch.ones_like(target))
    with pytest.raises(ParameterError, match=r"\(N, 2, H, W\)"):
        heteroscedastic_loss(pred[:, :1], target)


# ---------------------------------------------------------------------- checkpoints

def test_checkpoint_round_trip_reproduces_outputs(tmp_path):
    model = random_model(4, seed=3)
    path = tmp_path / "unet4.pt"
    saved = save_checkpoint(path, model, training={"epochs": 2, "final_loss": -1.8})
    loaded = load_checkpoint(path)
    assert not loaded.model.training
    x = torch.randn(2, 1, 204, 204)
    with torch.no_grad():
        assert torch.equal(loaded.model(x), model(x))
    assert loaded.architecture == {"name": "unet-matlab-valid", "base_width": 4, "depth": 4,
                                   "in_channels": 1, "out_channels": 2, "dropout": 0.5,
                                   "input_size": 204, "output_size": 20}
    assert loaded.input_convention == default_input_convention()
    assert loaded.input_convention["cell_size"] == 0.05
    assert loaded.input_convention["channels"] == ["correction_m", "log_variance_m2"]
    assert loaded.training == {"epochs": 2, "final_loss": -1.8}
    assert loaded.identity == saved == {
        "file": "unet4.pt", "sha256": hashlib.sha256(path.read_bytes()).hexdigest()}


def test_identity_is_stable_and_tracks_the_weights(tmp_path):
    model = random_model(4, seed=3)
    first = save_checkpoint(tmp_path / "a.pt", model)
    again = save_checkpoint(tmp_path / "b.pt", model)
    assert load_checkpoint(tmp_path / "a.pt").identity == first
    assert load_checkpoint(tmp_path / "a.pt").identity == first
    assert again["sha256"] == first["sha256"]
    other = save_checkpoint(tmp_path / "c.pt", random_model(4, seed=4))
    assert other["sha256"] != first["sha256"]


def _rewrite(tmp_path, source, change) -> str:
    """Copy checkpoint ``source`` with ``change(payload)`` applied; return the new path."""
    payload = torch.load(source, weights_only=True)
    change(payload)
    path = tmp_path / "edited.pt"
    torch.save(payload, path)
    return path


@pytest.fixture
def saved(tmp_path):
    """A base-4 checkpoint with the default (paper) input convention."""
    path = tmp_path / "unet4.pt"
    save_checkpoint(path, random_model(4))
    return path


def _one_line(info) -> str:
    message = str(info.value)
    assert "\n" not in message
    return message


def test_wrong_width_label_names_first_mismatching_tensor(tmp_path, saved):
    path = _rewrite(tmp_path, saved, lambda p: p["architecture"].update(base_width=8))
    with pytest.raises(ModelError) as info:
        load_checkpoint(path)
    message = _one_line(info)
    assert "'encoder.stage1.conv1.weight'" in message
    assert "(4, 1, 3, 3)" in message and "(8, 1, 3, 3)" in message


def test_extra_tensor_is_reported(tmp_path, saved):
    path = _rewrite(tmp_path, saved,
                    lambda p: p["state_dict"].update(extra=torch.zeros(1)))
    with pytest.raises(ModelError, match="'extra'"):
        load_checkpoint(path)


@pytest.mark.parametrize(("change", "pattern"), [
    (lambda p: p.update(format_version=99), "format version 99"),
    (lambda p: p["architecture"].pop("depth"), "architecture lacks depth"),
    (lambda p: p["architecture"].update(name="resnet"), "'resnet'"),
    (lambda p: p["architecture"].update(output_size=21), "output_size 21"),
    (lambda p: p["architecture"].update(base_width=0), "invalid architecture"),
])
def test_bad_header_raises_model_error(tmp_path, saved, change, pattern):
    with pytest.raises(ModelError, match=pattern) as info:
        load_checkpoint(_rewrite(tmp_path, saved, change))
    _one_line(info)


def test_unreadable_files_raise_model_error(tmp_path, saved):
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"this is not a torch file")
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(saved.read_bytes()[:2000])
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(2)}, foreign)
    for path, pattern in ((garbage, "not a readable torch checkpoint"),
                          (truncated, "not a readable torch checkpoint"),
                          (foreign, "not a subsidence U-Net checkpoint"),
                          (tmp_path / "absent.pt", "not found")):
        with pytest.raises(ModelError, match=pattern) as info:
            load_checkpoint(path)
        assert path.name in _one_line(info)


def test_convention_conflict_names_key_and_both_values(tmp_path):
    path = tmp_path / "coarse.pt"
    save_checkpoint(path, random_model(4), input_convention={"cell_size": 0.10})
    paper = expected_convention(PipelineConfig())
    with pytest.raises(ModelError) as info:
        load_checkpoint(path, expect=paper)
    message = _one_line(info)
    assert "cell_size=0.1 " in message and "cell_size=0.05" in message
    assert load_checkpoint(path, expect={**paper, "cell_size": 0.1}).input_convention[
        "cell_size"] == 0.1
    with pytest.raises(ModelError, match="does not record 'tile_cells'"):
        load_checkpoint(path, expect={"tile_cells": 1036})


def test_default_convention_satisfies_default_config(saved):
    assert load_checkpoint(saved, expect=expected_convention(PipelineConfig()))


def test_save_refuses_overwrite_and_bad_metadata(tmp_path, saved):
    model = random_model(4)
    with pytest.raises(OutputError, match="already exists"):
        save_checkpoint(saved, model)
    save_checkpoint(saved, model, overwrite=True)
    with pytest.raises(ParameterError, match=r"training\['data'\] holds a PosixPath"):
        save_checkpoint(tmp_path / "x.pt", model, training={"data": tmp_path})
    with pytest.raises(ParameterError, match="output_cells=24"):
        save_checkpoint(tmp_path / "x.pt", model, input_convention={"output_cells": 24})
    with pytest.raises(ParameterError, match="input size 200"):
        save_checkpoint(tmp_path / "x.pt", model, input_convention={"patch_cells": 200})
    with pytest.raises(OutputError, match="cannot write"):
        save_checkpoint(tmp_path / "no" / "such" / "dir.pt", model)
    assert not (tmp_path / "x.pt").exists()


# -------------------------------------------------------------------------- devices

def test_select_device():
    assert select_device("cpu") == torch.device("cpu")
    assert select_device("auto").type in ("cuda", "mps", "cpu")
    with pytest.raises(ParameterError, match="'nonsense'"):
        select_device("nonsense")
    if not torch.cuda.is_available():
        with pytest.raises(ParameterError, match="device 'cuda:0' is not available"):
            select_device("cuda:0")
