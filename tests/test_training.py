"""Training: crops, rotations, the loss going down, checkpoints and resuming."""

import csv

import numpy as np
import pytest

from core.config import PipelineConfig
from core.errors import EmptyDataError, ModelError, ParameterError
from core.network import load_checkpoint
from core.synthetic import SceneSpec
from core.training import (CropSampler, TrainingConfig, TrainingImage, image_from_scene,
                           load_images, loss_cells, save_images, train, _dihedral)

CONFIG = PipelineConfig()


def _ramp_image(h=260, w=240, name="ramp"):
    """Input = a ramp of row + col/1000; target = input / 10 (learnable, smooth)."""
    r, c = np.mgrid[0:h, 0:w]
    x = ((r % 40) / 40 - 0.5 + (c % 30) / 30 - 0.5).astype(np.float32)
    return TrainingImage(x, (x / 10).astype(np.float32), name)


def test_crops_are_complete_and_centred():
    im = _ramp_image()
    im.target[200, 200] = np.nan           # one cell without reference
    sampler = CropSampler([im], CONFIG, max_redraws=100)
    x, t = sampler.crop(im, 0, 0)
    assert x.shape == (204, 204) and t.shape == (20, 20)
    np.testing.assert_array_equal(t, im.target[92:112, 92:112])
    assert sampler.crop(im, 100, 100) is None            # its target holds the NaN cell
    xs, ts = sampler.draw(np.random.default_rng(0), np.zeros(16, dtype=int))
    assert xs.shape == (16, 1, 204, 204) and np.isfinite(ts).all()


def test_rotations_are_the_eight_exact_grid_symmetries():
    a = np.arange(9.0).reshape(3, 3)
    outs = {tuple(_dihedral(a, k).ravel()) for k in range(8)}
    assert len(outs) == 8
    assert all(sorted(o) == list(range(9)) for o in outs)


def test_images_smaller_than_a_patch_are_refused():
    with pytest.raises(EmptyDataError, match="204"):
        CropSampler([TrainingImage(np.zeros((100, 100), np.float32),
                                   np.zeros((100, 100), np.float32), "small")], CONFIG, 5)


def test_the_loss_leaves_out_cells_without_reference_or_beyond_5_m():
    import torch

    t = np.array([0.0, -5.0, 5.0, 5.01, -7.0, np.nan], np.float32)
    expect = [True, True, True, False, False, False]
    assert loss_cells(t, CONFIG.max_correction).tolist() == expect
    assert loss_cells(torch.from_numpy(t), CONFIG.max_correction).tolist() == expect


def test_bad_training_settings_name_the_value():
    with pytest.raises(ParameterError, match="batch_size"):
        TrainingConfig(batch_size=0)


def test_scene_image_target_is_uni_minus_ground(tmp_path):
    """On bare, noiseless ground the target is the lowest point's offset: near zero."""
    spec = SceneSpec(seed=3, size=10.5, margin=0.0, vegetation=0.0, hole_fraction=0.0,
                     trees_per_ha=0.0, hedges=False, noise=0.0, microrelief=0.0, density=900)
    im = image_from_scene(spec, 1, CONFIG)
    assert im.hdgauss.shape == (220, 220)
    assert np.nanmax(np.abs(im.target)) < 0.01
    path = tmp_path / "images.npz"
    save_images(path, [im])
    back = load_images(path)[0]
    np.testing.assert_array_equal(back.target, im.target)
    assert back.name == im.name


def test_a_small_run_lowers_the_loss_and_resumes(tmp_path):
    images = [_ramp_image(name=f"r{i}") for i in range(4)]
    tconfig = TrainingConfig(base_width=4, batch_size=8, crops_per_image=2, max_epochs=8,
                             validation_frequency=2, patience=50, learning_rate=1e-3,
                             precision="fp32", seed=1)
    res = train(images, images[:1], tmp_path / "run", tconfig)
    with open(res.log_csv) as f:
        rows = list(csv.DictReader(f))
    losses = [float(r["validation_loss"]) for r in rows]
    assert len(rows) == res.iterations // 2 and res.iterations == 8
    assert min(losses[-2:]) < losses[0]
    loaded = load_checkpoint(res.best_checkpoint)
    assert loaded.architecture["base_width"] == 4
    assert loaded.training["validation_loss"] == pytest.approx(res.best_validation_loss)
    more = train(images, images[:1], tmp_path / "run",
                 TrainingConfig(**{**tconfig.__dict__, "max_epochs": 10}), resume=True)
    assert more.epochs == 10 and more.iterations == 10
    with open(more.log_csv) as f:
        assert len(list(csv.DictReader(f))) == 5


def test_init_starts_from_a_checkpoints_weights(tmp_path):
    import torch

    images = [_ramp_image(name=f"r{i}") for i in range(2)]
    base = TrainingConfig(base_width=4, batch_size=4, crops_per_image=1, max_epochs=1,
                          validation_frequency=1, patience=50, learning_rate=1e-30,
                          precision="fp32", seed=1)
    first = train(images, images[:1], tmp_path / "a", base)
    # A learning rate far below float32 resolution leaves the weights where they started.
    tuned = train(images, images[:1], tmp_path / "b", TrainingConfig(**{**base.__dict__, "seed": 9}),
                  init=first.best_checkpoint)
    a, b = load_checkpoint(first.best_checkpoint), load_checkpoint(tuned.best_checkpoint)
    for (name, wa), wb in zip(a.model.state_dict().items(), b.model.state_dict().values()):
        assert torch.allclose(wa, wb, rtol=0, atol=1e-12), name
    assert b.training["initialised_from"]["sha256"] == a.identity["sha256"]
    # A resumed fine-tune still says what it started from, and where it resumed.
    more = train(images, images[:1], tmp_path / "b",
                 TrainingConfig(**{**base.__dict__, "seed": 9, "max_epochs": 3}), resume=True)
    assert more.iterations > tuned.iterations
    state = torch.load(tmp_path / "b" / "last.pt", weights_only=False)["state"]
    assert state["initialised_from"]["sha256"] == a.identity["sha256"]
    assert state["resumed_at"] == [tuned.iterations]
    with pytest.raises(ModelError, match="base width 4"):
        train(images, images[:1], tmp_path / "c", TrainingConfig(**{**base.__dict__,
                                                                   "base_width": 8}),
              init=first.best_checkpoint)


def test_cancel_keeps_resumable_state(tmp_path):
    from core.errors import CancelledError  # noqa: F401  (the run stops, it does not raise)

    images = [_ramp_image(name=f"r{i}") for i in range(2)]
    calls = []
    res = train(images, images, tmp_path / "c",
                TrainingConfig(base_width=4, batch_size=2, validation_frequency=1,
                               precision="fp32", max_epochs=50),
                cancelled=lambda: len(calls.append(1) or calls) > 3)
    assert res.stopped == "cancelled" and (tmp_path / "c" / "last.pt").exists()


def test_large_crops_train_many_cells_and_keep_the_204_convention(tmp_path, monkeypatch):
    from core import network

    images = [_ramp_image(h=420, w=420, name=f"r{i}") for i in range(2)]
    seen = []

    original = network.heteroscedastic_loss

    def spy(pred, target, mask=None):
        seen.append(tuple(target.shape[-2:]))
        return original(pred, target, mask)

    monkeypatch.setattr(network, "heteroscedastic_loss", spy)
    tconfig = TrainingConfig(base_width=4, batch_size=2, crops_per_image=1, max_epochs=1,
                             validation_frequency=1, patience=50, precision="fp32", seed=2,
                             crop_cells=396)
    res = train(images, images[:1], tmp_path / "big", tconfig)
    # Training batches are 396-cell crops with 212 × 212 targets; validation stays at 204 / 20.
    assert (212, 212) in seen and (20, 20) in seen
    loaded = load_checkpoint(res.best_checkpoint)
    assert loaded.input_convention["patch_cells"] == 204
    assert loaded.training["config"]["crop_cells"] == 396
    with pytest.raises(ParameterError):
        TrainingConfig(crop_cells=0)
    with pytest.raises(ParameterError, match="205"):
        train(images, images[:1], tmp_path / "bad", TrainingConfig(
            **{**tconfig.__dict__, "crop_cells": 205}))
