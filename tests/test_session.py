"""Saved results round-trip, including the cached predictions that make ulim cheap."""

import numpy as np
import pytest

import dataclasses

from core.comparison import compare, default_variants
from core.config import PipelineConfig
from core.displacement import rethreshold
from core.errors import InputContentError, MissingFileError, OutputError, ParameterError
from core.pipeline import run
from core.postfilter import IQRParams
from core.session import (SavedComparison, load_comparison, load_result, save_comparison,
                          save_result)


@pytest.fixture(scope="module")
def unet_result(bare_pair, zero_model):
    return run(bare_pair["epoch1"], bare_pair["epoch2"], bare_pair["region"],
               PipelineConfig(method="unet"), model=zero_model)


def _same(a, b):
    for name in ("z1", "z2", "dz", "u1", "u2", "cells1", "cells2", "used1", "used2", "status"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    np.testing.assert_array_equal(a.nodes.ix, b.nodes.ix)
    np.testing.assert_array_equal(a.nodes.iy, b.nodes.iy)


def test_unet_result_round_trips_and_still_rethresholds(tmp_path, unet_result):
    path = save_result(tmp_path / "r.npz", unet_result)
    back = load_result(path)
    d, b = unet_result.displacement, back.displacement
    _same(d, b)
    assert b.method == "unet" and b.ulim == d.ulim and b.config == d.config
    assert back.crs.equals(unet_result.crs) and back.region.geometry.equals(
        unet_result.region.geometry)
    assert back.record["summary"] == unet_result.record["summary"]
    for ulim in (0.05, 0.15, 0.5):
        _same(rethreshold(d, ulim), rethreshold(b, ulim))
    for e1, e2 in zip(d.predictions, b.predictions):
        np.testing.assert_array_equal(e1.value_sorted, e2.value_sorted)
        np.testing.assert_array_equal(e1.u_sorted, e2.u_sorted)


def test_baseline_result_round_trips(tmp_path, bare_pair):
    res = run(bare_pair["epoch1"], bare_pair["epoch2"], bare_pair["region"],
              PipelineConfig(method="none"))
    back = load_result(save_result(tmp_path / "n.npz", res))
    _same(res.displacement, back.displacement)
    assert back.displacement.predictions is None and back.displacement.ulim is None


def test_saving_never_overwrites_unless_asked(tmp_path, unet_result):
    path = save_result(tmp_path / "r.npz", unet_result)
    with pytest.raises(OutputError):
        save_result(path, unet_result)
    save_result(path, unet_result, overwrite=True)
    assert [p.name for p in tmp_path.iterdir()] == ["r.npz"]     # no staging files left


def test_unreadable_files_are_refused(tmp_path):
    with pytest.raises(MissingFileError):
        load_result(tmp_path / "none.npz")
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(InputContentError):
        load_result(junk)
    other = tmp_path / "other.npz"
    np.savez(other, meta=np.array('{"format": "something else", "version": 1}'))
    with pytest.raises(InputContentError, match="expected a subsidence-result"):
        load_result(other)


@pytest.fixture(scope="module")
def compared(bare_pair, zero_model):
    """Every kind of variant on the bare pair's 100 nodes: none, three ulims, SMRF, + IQR."""
    smrf = next(v for v in default_variants(("smrf",)) if v.label == "SMRF, st = 0.01")
    plain = [*default_variants(("none", "unet")), smrf]
    specs = plain + [dataclasses.replace(v, label=v.label + " + IQR", postfilter=True)
                     for v in plain]
    params = IQRParams(window=10.0, step=2.0)
    comp = compare(bare_pair["epoch1"], bare_pair["epoch2"], bare_pair["region"], "zero", specs,
                   PipelineConfig(node_spacing=2.0), model=zero_model, postfilter_params=params)
    return SavedComparison(comp, tuple(specs), params)


def _same_metrics(a, b):
    """Equal metrics, ``NaN`` (e.g. no RMSE when nothing is determined) equal to ``NaN``."""
    assert a.class_counts == b.class_counts
    np.testing.assert_array_equal(a.criteria() + (a.mean_error_m, a.nmad_m),
                                  b.criteria() + (b.mean_error_m, b.nmad_m))
    assert (a.n_nodes, a.n_reference, a.n_determined, a.n_outliers) == (
        b.n_nodes, b.n_reference, b.n_determined, b.n_outliers)


def test_a_comparison_round_trips_with_its_cache_stored_once(tmp_path, compared):
    path = save_comparison(tmp_path / "c.npz", compared)
    back = load_comparison(path)
    comp, b = compared.comparison, back.comparison
    assert back.specs == compared.specs and back.postfilter_params == compared.postfilter_params
    assert list(b.results) == list(comp.results)
    for label, d in comp.results.items():
        r = b.results[label]
        _same(d, r)
        assert (r.method, r.ulim, r.config) == (d.method, d.ulim, d.config)
        restored, saved = b.evaluations[label], comp.evaluations[label]
        np.testing.assert_array_equal(restored.classes, saved.classes)
        _same_metrics(restored.metrics, saved.metrics)
    for restored, saved in ((b.ranked, comp.ranked), (b.best, comp.best)):
        assert [v.label for v in restored] == [v.label for v in saved]
        np.testing.assert_array_equal([v.tindex for v in restored], [v.tindex for v in saved])
        for r, v in zip(restored, saved):
            _same_metrics(r.metrics, v.metrics)
    assert b.crs.equals(comp.crs) and b.record == comp.record
    # the U-Net variants share one restored cache, which still re-thresholds
    unet = [r for r in b.results.values() if r.predictions is not None]
    assert len(unet) == 6 and all(r.predictions is unet[0].predictions for r in unet)
    original = comp.results["U-Net, ulim = 20 cm"]
    again = rethreshold(b.results["U-Net, ulim = 20 cm"], 0.12)
    assert again.determined.any()
    _same(again, rethreshold(original, 0.12))
    with np.load(path) as data:
        cached = {name.split("_")[0] for name in data.files if name.endswith("_uni")}
    assert cached == {"p0"}                  # one network pass: its cells once


def test_saving_a_comparison_never_overwrites_unless_asked(tmp_path, compared):
    path = save_comparison(tmp_path / "c.npz", compared)
    with pytest.raises(OutputError):
        save_comparison(path, compared)
    save_comparison(path, compared, overwrite=True)
    assert [p.name for p in tmp_path.iterdir()] == ["c.npz"]


def test_a_comparison_needs_every_variant_specified(tmp_path, compared):
    short = dataclasses.replace(compared, specs=compared.specs[1:])
    with pytest.raises(ParameterError, match="w/o filtering"):
        save_comparison(tmp_path / "c.npz", short)
    assert not (tmp_path / "c.npz").exists()


def test_unreadable_comparisons_are_refused(tmp_path, unet_result):
    with pytest.raises(MissingFileError):
        load_comparison(tmp_path / "none.npz")
    result = save_result(tmp_path / "r.npz", unet_result)
    with pytest.raises(InputContentError, match="expected a subsidence-comparison"):
        load_comparison(result)
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(InputContentError):
        load_comparison(junk)


def test_epistemic_cells_and_calibration_round_trip(tmp_path, unet_result):
    d = unet_result.displacement
    assert unet_result.record["model"]["uncertainty"]["epistemic"] == "tta"
    rng = np.random.default_rng(2)
    cells = tuple(dataclasses.replace(
        type(e).build(e.uni, e.correction, e.log_variance, d.config.max_correction,
                      rng.uniform(0, 0.04, e.uni.shape).astype(np.float32), 1.3))
        for e in d.predictions)
    moved = unet_result.__class__(dataclasses.replace(d, predictions=cells), unet_result.crs,
                                  unet_result.region, unet_result.record)
    back = load_result(save_result(tmp_path / "e.npz", moved)).displacement
    for e1, e2 in zip(cells, back.predictions):
        np.testing.assert_array_equal(e1.epistemic, e2.epistemic)
        assert e2.u_scale == 1.3
        np.testing.assert_array_equal(e1.u_sorted, e2.u_sorted)
