"""CSV, GeoTIFF and run record outputs, written atomically."""

import csv
import json

import numpy as np
import pytest
import rasterio
from pyproj import CRS

from core.config import PipelineConfig
from core.displacement import baseline_displacement
from core.errors import OutputError
from core.export import CSV_COLUMNS, TIFF_NODATA, write_atomically, write_outputs
from core.nodes import NodeGrid


def _result():
    """Three nodes at (100, 200), (110, 200) and (100, 190); the last one is sparse."""
    nodes = NodeGrid(np.array([10, 11, 10]), np.array([20, 20, 19]), 10.0, (0.0, 0.0),
                     CRS.from_epsg(2180))
    pts1 = (np.array([0, 1, 2]), np.array([250.0, 251.0, 252.0]))
    pts2 = (np.array([0, 1, 2]), np.array([249.5, 251.25, 252.0]))
    return baseline_displacement(nodes, np.array([400, 300, 100]), np.array([400, 400, 400]),
                                 pts1, pts2, PipelineConfig())


def test_csv_rows_and_empty_fields(tmp_path):
    write_outputs(tmp_path / "out", _result(), CRS.from_epsg(2180), {"k": float("nan")})
    with open(tmp_path / "out" / "displacement.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0]) == CSV_COLUMNS
    assert rows[0]["node_id"] == "10_20" and rows[0]["x"] == "100.000" and rows[0]["y"] == "200.000"
    assert rows[0]["dz_m"] == "-0.5000" and rows[1]["dz_m"] == "0.2500"
    assert rows[2]["status"] == "sparse" and rows[2]["dz_m"] == "" and rows[2]["z1_m"] == ""
    assert rows[0]["u1_m"] == ""                      # no uncertainty without the U-Net
    record = json.loads((tmp_path / "out" / "run.json").read_text())
    assert record == {"k": None}


def test_geotiff_has_crs_nodata_and_node_centred_pixels(tmp_path):
    write_outputs(tmp_path, _result(), CRS.from_epsg(2180), {})
    with rasterio.open(tmp_path / "displacement.tif") as src:
        assert src.crs.to_epsg() == 2180
        assert src.nodata == TIFF_NODATA
        assert (src.width, src.height) == (2, 2)
        band = src.read(1)
        row, col = src.index(100.0, 200.0)
        assert band[row, col] == pytest.approx(-0.5)
        row, col = src.index(110.0, 200.0)
        assert band[row, col] == pytest.approx(0.25)
        assert band[src.index(100.0, 190.0)] == TIFF_NODATA      # the sparse node
        assert band[src.index(110.0, 190.0)] == TIFF_NODATA      # no node there
        assert src.bounds.left == 95.0 and src.bounds.top == 205.0


def test_existing_outputs_are_not_overwritten(tmp_path):
    (tmp_path / "displacement.csv").write_text("precious")
    with pytest.raises(OutputError, match="--overwrite"):
        write_outputs(tmp_path, _result(), None, {})
    assert (tmp_path / "displacement.csv").read_text() == "precious"
    write_outputs(tmp_path, _result(), None, {}, overwrite=True)
    assert (tmp_path / "displacement.csv").read_text().startswith("node_id")


def test_a_failing_writer_leaves_nothing(tmp_path):
    out = tmp_path / "new"

    def boom(path):
        path.write_text("half")
        raise RuntimeError("disk on fire")

    with pytest.raises(RuntimeError):
        write_atomically(out, {"a.txt": lambda p: p.write_text("ok"), "b.txt": boom}, False)
    assert not out.exists()
    out.mkdir()
    with pytest.raises(RuntimeError):
        write_atomically(out, {"a.txt": lambda p: p.write_text("ok"), "b.txt": boom}, False)
    assert list(out.iterdir()) == []


def test_output_path_that_is_a_file_is_refused(tmp_path):
    (tmp_path / "f").write_text("x")
    with pytest.raises(OutputError, match="not a folder"):
        write_outputs(tmp_path / "f", _result(), None, {})


def test_outputs_get_the_usual_file_rights_not_private_ones(tmp_path):
    import os
    import stat

    from core.export import write_atomically

    previous = os.umask(0o022)
    try:
        (path,) = write_atomically(tmp_path / "o", {"a.txt": lambda p: p.write_text("x")}, False)
    finally:
        os.umask(previous)
    assert stat.S_IMODE(path.stat().st_mode) == 0o644


def test_a_failed_write_removes_the_folders_it_created_and_only_those(tmp_path):
    (tmp_path / "kept").mkdir()
    out = tmp_path / "kept" / "new" / "deeper" / "out"

    def fails(path):
        raise OSError(28, "No space left on device")

    with pytest.raises(OutputError, match="cannot write outputs"):
        write_atomically(out, {"displacement.csv": fails}, overwrite=False)
    assert [p.name for p in tmp_path.iterdir()] == ["kept"]
    assert list((tmp_path / "kept").iterdir()) == []
