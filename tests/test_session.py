"""Saved results round-trip, including the cached predictions that make ulim cheap."""

import numpy as np
import pytest

from core.config import PipelineConfig
from core.displacement import rethreshold
from core.errors import InputFileError, MissingFileError, OutputError
from core.pipeline import run
from core.session import load_result, save_result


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
    with pytest.raises(InputFileError):
        load_result(junk)
    other = tmp_path / "other.npz"
    np.savez(other, meta=np.array('{"format": "something else", "version": 1}'))
    with pytest.raises(InputFileError, match="expected a subsidence-result"):
        load_result(other)
