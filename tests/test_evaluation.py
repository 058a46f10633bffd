"""Accuracy assessment (paper 2.3): references, error classes, metrics, TOPSIS, outputs, CLI."""

from __future__ import annotations

import argparse
import csv
import json
import math

import numpy as np
import pytest
import rasterio
from affine import Affine
from pyproj import CRS
from rasterio.crs import CRS as RioCRS

from app.evaluate_cmd import add_parser, run
from core.config import PipelineConfig
from core.displacement import baseline_displacement
from core.errors import (CRSError, EmptyDataError, InputContentError, InputFileError,
                         MissingFileError, OutputError, ParameterError)
from core import figures
from core.evaluation import (CLASS_NO_REFERENCE, CLASS_UNDETERMINED, EvaluationConfig, Metrics,
                             Reference, Variant, classify, compute_metrics,
                             evaluate, rank_variants, read_result, reference_from_csv,
                             reference_from_raster, reference_zero, topsis, write_evaluation)
from core.export import write_outputs
from core.nodes import NodeGrid

EPSG2180 = CRS.from_epsg(2180)


# --------------------------------------------------------------------------- fixtures

@pytest.fixture
def three_nodes():
    """Nodes 10_20, 11_20 and 10_19 at (100, 200), (110, 200), (100, 190); 10 m lattice."""
    return NodeGrid(np.array([10, 11, 10]), np.array([20, 20, 19]), 10.0, (0.0, 0.0), EPSG2180)


def _displacement(dz2, config=PipelineConfig(method="none")):
    """A baseline result on :func:`three_nodes`' lattice: epoch 1 at 0 m, epoch 2 at ``dz2``.

    The third node's square is three-quarters empty, so it is ``sparse``.
    """
    nodes = NodeGrid(np.array([10, 11, 10]), np.array([20, 20, 19]), 10.0, (0.0, 0.0),
                     EPSG2180)
    pts1 = (np.arange(3), np.zeros(3))
    pts2 = (np.arange(3), np.asarray(dz2, dtype=float))
    return baseline_displacement(nodes, np.array([400, 400, 100]), np.full(3, 400), pts1, pts2,
                                 config)


@pytest.fixture
def result():
    """A result of three nodes: dz = −0.50 m, +0.25 m, and a sparse (undetermined) node."""
    return _displacement([-0.50, 0.25, 0.0])


def _write_run(folder, dz2, method="none", ulim=0.20):
    """Write a `subsidence run`-style folder for :func:`_displacement` (CSV, GeoTIFF, run.json)."""
    config = PipelineConfig(method=method, ulim=ulim)
    record = {"crs": {"working": EPSG2180.to_wkt()}, "parameters": config.to_dict()}
    write_outputs(folder, _displacement(dz2, config), EPSG2180, record)
    return folder


def _write_csv(path, header, rows):
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(header)
        writer.writerows(rows)
    return path


@pytest.fixture
def raster_nodes():
    """Seven nodes on a 10 m lattice for :func:`reference_raster`.

    (90, 200) on the raster's west edge, (100, 200) on a pixel centre,
    (110, 200) halfway between two centres, (120, 200) on a centre,
    (100, 190) halfway between two rows, (110, 190) next to the nodata pixel,
    (200, 200) outside the raster.
    """
    return NodeGrid(np.array([9, 10, 11, 12, 10, 11, 20]), np.array([20, 20, 20, 20, 19, 19, 20]),
                    10.0, (0.0, 0.0), EPSG2180)


def _write_raster(path, crs_epsg=2180):
    """2 × 2 pixels of 20 m from (90, 210): centres x = 100, 120, y = 200, 180.

    Values ``[[1, 2], [3, nodata]]`` (nodata −9999), float32, optional EPSG CRS.
    """
    band = np.array([[1.0, 2.0], [3.0, -9999.0]], dtype=np.float32)
    with rasterio.open(path, "w", driver="GTiff", width=2, height=2, count=1, dtype="float32",
                       nodata=-9999.0, transform=Affine(20.0, 0.0, 90.0, 0.0, -20.0, 210.0),
                       crs=RioCRS.from_epsg(crs_epsg) if crs_epsg else None) as dst:
        dst.write(band, 1)
    return path


@pytest.fixture
def reference_raster(tmp_path):
    """The raster of :func:`_write_raster` in EPSG:2180."""
    return _write_raster(tmp_path / "ref.tif")


def _cli(argv):
    """Parse ``argv`` with a parser holding only the evaluate subcommand, and run it."""
    parser = argparse.ArgumentParser(prog="subsidence")
    sub = parser.add_subparsers(dest="command", required=True)
    add_parser(sub)
    return run(parser.parse_args(["evaluate", *map(str, argv)]))


# --------------------------------------------------------------------------- classes and metrics

def test_class_edges_belong_to_the_lower_class():
    e = np.array([0.0, 0.15, -0.15, 0.150001, 0.30, -0.30, 0.300001, 0.45, -0.45, 0.450001,
                  0.65 - 0.50, np.nan])
    # 0.65 − 0.50 is 0.15000000000000002 in binary; it prints as 0.15 and is class 0.
    assert classify(e).tolist() == [0, 0, 0, 1, 1, 1, 2, 2, 2, 3, 0, CLASS_UNDETERMINED]


def test_outlier_limit_is_strict():
    # 0.45 is kept (class 2) and enters the RMSE; 0.450001 is an outlier.
    m = compute_metrics(np.array([0.45, -0.45, 0.450001]), np.ones(3, bool))
    assert m.n_outliers == 1
    assert m.rmse_m == pytest.approx(0.45)
    assert m.class_counts == (0, 0, 2, 1)


def test_metrics_by_hand():
    """Five nodes: errors 0.10, −0.20, 0.50 (outlier), one undetermined, one without reference."""
    error = np.array([0.10, -0.20, 0.50, np.nan, np.nan])
    has_ref = np.array([True, True, True, True, False])
    m = compute_metrics(error, has_ref)
    assert (m.n_nodes, m.n_without_reference, m.n_reference) == (5, 1, 4)
    assert (m.n_determined, m.n_undetermined, m.n_outliers) == (3, 1, 1)
    # RMSE over the non-outliers 0.10 and −0.20: sqrt((0.01 + 0.04) / 2) = sqrt(0.025)
    assert m.rmse_m == pytest.approx(math.sqrt(0.025))
    assert m.rmse_cm == pytest.approx(15.8113883)
    assert m.determined_pct == pytest.approx(75.0)          # 3 of the 4 with a reference
    assert m.outliers_pct == pytest.approx(100 / 3)         # 1 of the 3 determined
    # mean of 0.10 and −0.20; their median is −0.05, both deviate by 0.15
    assert m.mean_error_m == pytest.approx(-0.05)
    assert m.nmad_m == pytest.approx(1.4826 * 0.15)
    assert m.class_counts == (1, 1, 0, 1)


def test_metrics_when_nothing_usable():
    only_outliers = compute_metrics(np.array([0.6, -0.9]), np.ones(2, bool))
    assert only_outliers.outliers_pct == 100.0 and math.isnan(only_outliers.rmse_m)
    nothing = compute_metrics(np.array([np.nan, np.nan]), np.ones(2, bool))
    assert nothing.determined_pct == 0.0 and math.isnan(nothing.outliers_pct)
    with pytest.raises(EmptyDataError, match="reference"):
        compute_metrics(np.array([0.1]), np.zeros(1, bool))


def test_custom_classes_and_limit():
    config = EvaluationConfig(class_edges=(0.1, 0.2), outlier_limit=0.2)
    assert classify(np.array([0.1, 0.2, 0.25]), config).tolist() == [0, 1, 2]
    m = compute_metrics(np.array([0.1, 0.2, 0.25]), np.ones(3, bool), config)
    assert m.n_outliers == 1 and m.class_counts == (1, 1, 1)


@pytest.mark.parametrize("kwargs, word", [
    ({"class_edges": (0.3, 0.15)}, "increase"),
    ({"class_edges": ()}, "class_edges"),
    ({"class_edges": (0.15, -0.3)}, "class_edges"),
    ({"outlier_limit": 0.0}, "outlier_limit"),
    ({"outlier_limit": float("nan")}, "outlier_limit"),
])
def test_bad_evaluation_config(kwargs, word):
    with pytest.raises(ParameterError, match=word):
        EvaluationConfig(**kwargs)


def test_evaluate_a_displacement_against_zero(result):
    ev = evaluate(result, reference_zero(result.nodes), label="w/o filtering")
    assert ev.error[:2].tolist() == [-0.5, 0.25] and math.isnan(ev.error[2])
    assert ev.classes.tolist() == [3, 1, CLASS_UNDETERMINED]
    m = ev.metrics
    # −0.50 is an outlier; the RMSE is that of 0.25 alone
    assert m.rmse_m == pytest.approx(0.25)
    assert m.determined_pct == pytest.approx(200 / 3) and m.outliers_pct == pytest.approx(50.0)


def test_nodes_without_reference_are_left_out(result):
    ref = Reference(np.array([np.nan, 0.05, 0.0]), "hand", "node_id")
    ev = evaluate(result, ref)
    assert ev.classes.tolist() == [CLASS_NO_REFERENCE, 1, CLASS_UNDETERMINED]
    assert ev.metrics.n_without_reference == 1 and ev.metrics.n_reference == 2
    assert ev.metrics.determined_pct == pytest.approx(50.0)
    assert ev.metrics.rmse_m == pytest.approx(0.20)


def test_a_reference_of_the_wrong_size_or_covering_nothing(result):
    with pytest.raises(ParameterError, match="2 values for a result of 3 nodes"):
        evaluate(result, Reference(np.zeros(2), "hand", "node_id"))
    with pytest.raises(EmptyDataError, match="hand"):
        evaluate(result, Reference(np.full(3, np.nan), "hand", "node_id"))


# --------------------------------------------------------------------------- TOPSIS

def test_topsis_by_hand():
    # Columns chosen with whole-number L2 norms:
    #   RMSE       2, 3, 6  (norm 7) -> 2/7, 3/7, 6/7   lower is better
    #   determined 4, 8, 1  (norm 9) -> 4/9, 8/9, 1/9   higher is better
    #   outliers   1, 2, 2  (norm 3) -> 1/3, 2/3, 2/3   lower is better
    # ideal best (2/7, 8/9, 1/3), ideal worst (6/7, 1/9, 2/3)
    # A: dBest = 4/9;                      dWorst = sqrt((4/7)² + (1/3)² + (1/3)²)
    # B: dBest = sqrt((1/7)² + (1/3)²);    dWorst = sqrt((3/7)² + (7/9)²)
    # C: dBest = sqrt((4/7)² + (7/9)² + (1/3)²); dWorst = 0 -> TIndex 0
    table = np.array([[2, 4, 1], [3, 8, 2], [6, 1, 2]], dtype=float)
    a_best, a_worst = 4 / 9, math.sqrt(16 / 49 + 1 / 9 + 1 / 9)
    b_best, b_worst = math.sqrt(1 / 49 + 1 / 9), math.sqrt(9 / 49 + 49 / 81)
    expected = [a_worst / (a_worst + a_best), b_worst / (b_worst + b_best), 0.0]
    # = 0.6250, 0.7100, 0
    assert topsis(table) == pytest.approx(expected)
    assert expected[0] == pytest.approx(0.62501, abs=1e-5)
    assert expected[1] == pytest.approx(0.71004, abs=1e-5)


def test_topsis_degenerate_cases():
    # the only variant is its own ideal best: TIndex 1
    assert topsis(np.array([[5.0, 50.0, 1.0]])).tolist() == [1.0]
    # all variants equal: each is at the ideal best
    assert topsis(np.array([[5.0, 50.0, 1.0]] * 3)).tolist() == [1.0, 1.0, 1.0]
    # a criterion that is equal for all (here % outliers = 0, a zero-norm column) changes
    # nothing: the result equals TOPSIS on the other two criteria
    two = np.array([[4.0, 50.0], [6.0, 80.0], [5.0, 60.0]])
    three = np.column_stack([two, np.zeros(3)])
    assert topsis(three) == pytest.approx(topsis(two, (False, True)))
    assert np.isfinite(topsis(three)).all()


def test_topsis_refuses_bad_tables():
    with pytest.raises(ParameterError, match="finite"):
        topsis(np.array([[1.0, np.nan, 0.0]]))
    with pytest.raises(ParameterError, match="shape"):
        topsis(np.zeros((2, 2)))


def _metrics(rmse_cm, determined_pct, outliers_pct):
    """Metrics carrying only the three TOPSIS criteria."""
    return Metrics(n_nodes=0, n_without_reference=0, n_reference=0, n_determined=1, n_outliers=0,
                   rmse_m=rmse_cm / 100, determined_pct=determined_pct, outliers_pct=outliers_pct,
                   mean_error_m=0.0, nmad_m=0.0, class_counts=())


#: Paper, Table 2: rows per interval (label, RMSE [cm], determined [%], outliers [%]) in the
#: paper's TIndex order.
TABLE_2 = {
    "Jerzmanowice 2022.03.-2022.06.": [
        ("ATIN, ma = 10 deg, md = 5 cm", 5.0, 57.0, 0.1),
        ("U-Net, ulim = 15 cm", 4.4, 54.0, 0.0),
        ("SMRF, st = 0.005", 7.6, 55.3, 0.5),
        ("CSF, rig = 1", 16.3, 99.7, 36.0),
        ("w/o filtering", 15.9, 100.0, 37.9)],
    "Jerzmanowice 2022.03.-2022.09.": [
        ("U-Net, ulim = 20 cm", 6.7, 70.6, 0.0),
        ("ATIN, ma = 10 deg, md = 5 cm", 9.1, 66.7, 0.0),
        ("SMRF, st = 0.01", 9.2, 67.2, 0.5),
        ("CSF, rig = 1", 12.8, 99.6, 30.5),
        ("w/o filtering", 12.9, 100.0, 31.6)],
    "Karniowice 2022.03.-2022.06.": [
        ("U-Net, ulim = 15 cm", 12.4, 24.4, 7.6),
        ("ATIN, ma = 10 deg, md = 5 cm", 8.3, 22.3, 16.6),
        ("w/o filtering", 19.5, 93.3, 71.7),
        ("CSF, rig = 2", 18.7, 88.4, 70.3),
        ("SMRF, st = 0.01", 15.4, 50.5, 53.9)],
    "Karniowice 2022.03.-2022.09.": [
        ("U-Net, ulim = 15 cm", 8.8, 87.2, 0.2),
        ("ATIN, ma = 10 deg, md = 5 cm", 12.0, 87.8, 0.1),
        ("SMRF, st = 0.01", 12.8, 71.1, 0.4),
        ("CSF, rig = 3", 14.3, 95.5, 8.7),
        ("w/o filtering", 15.3, 100.0, 11.4)],
}


@pytest.mark.parametrize("interval", sorted(TABLE_2))
def test_topsis_reproduces_the_order_of_table_2(interval):
    # The paper normalised over every parameter set it tried, so only the order is compared.
    rows = TABLE_2[interval]
    variants = [Variant(label, _metrics(*values)) for label, *values in reversed(rows)]
    ranked = rank_variants(variants)
    assert [v.label for v in ranked] == [r[0] for r in rows]
    assert all(0 <= v.tindex <= 1 for v in ranked)


def test_variants_without_criteria_rank_last():
    nothing = Metrics(n_nodes=2, n_without_reference=0, n_reference=2, n_determined=0,
                      n_outliers=0, rmse_m=float("nan"), determined_pct=0.0,
                      outliers_pct=float("nan"), mean_error_m=float("nan"),
                      nmad_m=float("nan"), class_counts=(0, 0, 0, 0))
    ranked = rank_variants([Variant("empty", nothing), Variant("b", _metrics(9.0, 60.0, 1.0)),
                            Variant("a", _metrics(5.0, 70.0, 0.5))])
    assert [v.label for v in ranked] == ["a", "b", "empty"]
    assert ranked[0].tindex == 1.0 and ranked[1].tindex == 0.0 and math.isnan(ranked[2].tindex)


# --------------------------------------------------------------------------- references

def test_reference_zero(three_nodes):
    ref = reference_zero(three_nodes)
    assert ref.dz.tolist() == [0.0, 0.0, 0.0] and ref.matching == "zero"


def test_reference_csv_by_node_id(tmp_path, three_nodes):
    path = _write_csv(tmp_path / "ref.csv", ["Node_ID", "dz_m", "note"],
                      [["11_20", "-0.1200", "levelled"], ["10_19", "", "no value"],
                       ["99_99", "0.5", "not a node"]])
    ref = reference_from_csv(path, three_nodes)
    assert math.isnan(ref.dz[0]) and ref.dz[1] == -0.12 and math.isnan(ref.dz[2])
    assert ref.matching == "node_id" and ref.unmatched == 1


def test_reference_csv_by_position(tmp_path, three_nodes):
    path = _write_csv(tmp_path / "ref.csv", ["x", "y", "dz_m"],
                      [["100.0004", "199.9996", "0.03"],    # node 10_20, within 1 mm
                       ["110.002", "200", "0.04"],           # 2 mm off node 11_20
                       ["500", "500", "0.05"]])              # no node there
    ref = reference_from_csv(path, three_nodes)
    assert ref.dz[0] == 0.03 and np.isnan(ref.dz[1:]).all()
    assert ref.matching == "position" and ref.unmatched == 2


@pytest.mark.parametrize("header, rows, error, words", [
    (["node", "value"], [["10_20", "0.1"]], InputContentError, "found: node, value"),
    (["x", "dz_m"], [["100", "0.1"]], InputContentError, "found: x, dz_m"),
    (["node_id", "dz_m"], [["10_20", "ten cm"]], InputContentError, "'ten cm'"),
    (["node_id", "dz_m"], [["10_20", "0.1"], ["10_20", "0.2"]], InputContentError,
     "one reference"),
    (["node_id", "dz_m"], [["10_20", "0.1", "extra"]], InputContentError, "3 fields"),
])
def test_bad_reference_csv(tmp_path, three_nodes, header, rows, error, words):
    path = _write_csv(tmp_path / "ref.csv", header, rows)
    with pytest.raises(error, match=words):
        reference_from_csv(path, three_nodes)


def test_missing_and_empty_reference_csv(tmp_path, three_nodes):
    with pytest.raises(MissingFileError, match="does not exist"):
        reference_from_csv(tmp_path / "nope.csv", three_nodes)
    (tmp_path / "empty.csv").write_text("")
    with pytest.raises(InputContentError, match="empty"):
        reference_from_csv(tmp_path / "empty.csv", three_nodes)
    (tmp_path / "latin1.csv").write_bytes(b"node_id,dz_m\n10_20,\xe9\n")
    with pytest.raises(InputContentError, match="not UTF-8"):
        reference_from_csv(tmp_path / "latin1.csv", three_nodes)


def test_reference_raster_bilinear(raster_nodes, reference_raster):
    ref = reference_from_raster(reference_raster, raster_nodes, EPSG2180)
    # west edge (value extended), centre, between centres, centre, between rows,
    # next to nodata, outside
    expected = [1.0, 1.0, 1.5, 2.0, 2.0, np.nan, np.nan]
    np.testing.assert_allclose(ref.dz, expected)
    assert ref.matching == "bilinear"


def test_reference_raster_crs(tmp_path, raster_nodes, caplog):
    other = _write_raster(tmp_path / "utm.tif", crs_epsg=32634)
    with pytest.raises(CRSError, match="32634.*2180"):
        reference_from_raster(other, raster_nodes, EPSG2180)
    bare = _write_raster(tmp_path / "bare.tif", crs_epsg=None)
    with caplog.at_level("WARNING", logger="core.evaluation"):
        ref = reference_from_raster(bare, raster_nodes, EPSG2180)
    assert "carries no CRS" in caplog.text and ref.dz[1] == 1.0


def test_bad_reference_raster(tmp_path, raster_nodes):
    with pytest.raises(MissingFileError, match="does not exist"):
        reference_from_raster(tmp_path / "nope.tif", raster_nodes, EPSG2180)
    (tmp_path / "text.tif").write_text("not a raster")
    with pytest.raises(InputFileError, match="cannot read reference raster"):
        reference_from_raster(tmp_path / "text.tif", raster_nodes, EPSG2180)


# --------------------------------------------------------------------------- stored results

def test_read_result_round_trip(tmp_path):
    folder = _write_run(tmp_path / "run", [-0.5, 0.25, 0.0], method="unet", ulim=0.15)
    res = read_result(folder)
    assert res.nodes.ids.tolist() == ["10_20", "11_20", "10_19"]
    assert res.nodes.spacing == 10.0 and res.crs.to_epsg() == 2180
    assert res.dz[:2].tolist() == [-0.5, 0.25] and res.determined.tolist() == [True, True, False]
    assert res.method == "unet" and res.ulim == 0.15


def test_read_result_refuses_broken_folders(tmp_path):
    with pytest.raises(MissingFileError, match="result folder"):
        read_result(tmp_path / "nope")
    folder = _write_run(tmp_path / "run", [0.0, 0.0, 0.0])
    record = json.loads((folder / "run.json").read_text())
    record["parameters"]["node_spacing"] = 5.0
    (folder / "run.json").write_text(json.dumps(record))
    with pytest.raises(InputContentError, match="lattice"):
        read_result(folder)
    (folder / "run.json").unlink()
    with pytest.raises(MissingFileError, match="run.json"):
        read_result(folder)


# --------------------------------------------------------------------------- outputs

def test_write_evaluation_of_one_result(tmp_path, result):
    ev = evaluate(result, reference_zero(result.nodes), label="w/o filtering")
    written, ranked = write_evaluation(tmp_path / "out", [ev])
    assert sorted(p.name for p in written) == ["classes.png", "errors_density.png",
                                               "evaluation.csv", "metrics.json"]
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == sorted(p.name for p in written)
    rows = list(csv.DictReader(open(tmp_path / "out" / "evaluation.csv", newline="")))
    assert list(rows[0]) == ["node_id", "x", "y", "dz_m", "reference_m", "error_m", "class"]
    assert [r["class"] for r in rows] == ["3", "1", ""]
    assert rows[0]["error_m"] == "-0.5000" and rows[2]["dz_m"] == ""
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    variant = metrics["variants"][0]
    assert variant["metrics"]["rmse_cm"] == pytest.approx(25.0) and variant["tindex"] is None
    with pytest.raises(OutputError, match="--overwrite"):
        write_evaluation(tmp_path / "out", [ev])


def test_class_legend_follows_the_paper():
    assert figures.class_labels((0.15, 0.30, 0.45)) == ["≤ 15 cm", "15–30 cm", "30–45 cm",
                                                        "> 45 cm"]
    assert figures.class_colours(4) == ["#00a000", "#ffd700", "#ff8c00", "#dc0000"]
    assert len(figures.class_colours(6)) == 6


def test_figures_are_pngs(tmp_path, result):
    ev = evaluate(result, Reference(np.array([0.0, 0.05, 0.0]), "hand", "node_id"))
    write_evaluation(tmp_path, [ev])
    for name in ("classes.png", "errors_density.png"):
        data = (tmp_path / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000


# --------------------------------------------------------------------------- CLI

def test_cli_ranks_several_results(tmp_path, capsys):
    good = _write_run(tmp_path / "unet", [0.02, -0.03, 0.0], method="unet", ulim=0.15)
    bad = _write_run(tmp_path / "none", [0.60, 0.10, 0.0], method="none")
    out = tmp_path / "eval"
    assert _cli([bad, good, "--reference", "zero", "--out", out]) == 0
    assert sorted(p.name for p in out.iterdir()) == [
        "classes_1.png", "classes_2.png", "errors_density.png", "evaluation.csv",
        "metrics.json", "table.csv", "table.md"]
    table = (out / "table.md").read_text().splitlines()
    assert table[0] == ("| Method and Parameters | RMSE [cm] | Determined [%] | Outliers [%] "
                        "| TIndex |")
    # U-Net: errors 0.02, −0.03 -> RMSE sqrt((0.0004 + 0.0009) / 2) = 2.5495 cm, no outlier;
    # w/o filtering: 0.60 is an outlier, RMSE of 0.10 alone = 10 cm, 1 of 2 outliers.
    # Two variants: one is the ideal best (TIndex 1), the other the ideal worst (0).
    assert table[2] == "| U-Net, ulim = 15 cm | 2.5 | 66.7 | 0.0 | 1.000 |"
    assert table[3] == "| w/o filtering | 10.0 | 66.7 | 50.0 | 0.000 |"
    rows = list(csv.DictReader(open(out / "evaluation.csv", newline="")))
    assert len(rows) == 6 and rows[0]["variant"] == "w/o filtering"
    assert "TIndex 1.000" in capsys.readouterr().out


def test_cli_with_csv_reference_and_labels(tmp_path):
    folder = _write_run(tmp_path / "run", [0.10, 0.20, 0.0])
    ref = _write_csv(tmp_path / "ref.csv", ["node_id", "dz_m"], [["10_20", "0.10"]])
    out = tmp_path / "eval"
    assert _cli([folder, "--reference", ref, "--out", out, "--label", "mine", "-q"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())["variants"][0]
    assert metrics["label"] == "mine" and metrics["metrics"]["n_reference"] == 1
    assert metrics["metrics"]["rmse_m"] == 0.0 and metrics["reference"]["unmatched_rows"] == 0


def test_cli_bad_input_returns_2_and_writes_nothing(tmp_path, capsys):
    folder = _write_run(tmp_path / "run", [0.1, 0.2, 0.0])
    out = tmp_path / "eval"
    wrong_cols = _write_csv(tmp_path / "wrong.csv", ["id", "value"], [["10_20", "1"]])
    cases = [
        ([folder, "--reference", tmp_path / "missing.tif"], "does not exist"),
        ([folder, "--reference", wrong_cols], "found: id, value"),
        ([tmp_path / "no-run", "--reference", "zero"], "result folder"),
        ([folder, folder, "--reference", "zero"], "more than once"),
        ([folder, "--reference", "zero", "--label", "a", "--label", "b"], "--label"),
    ]
    for argv, words in cases:
        assert _cli([*argv, "--out", out]) == 2, words
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("subsidence: error: ") and words in err[0]
        assert not out.exists()


def test_cli_evaluates_a_real_run(tmp_path, bare_pair):
    """End to end: `subsidence run` on bare ground lowered by 0.30 m, against zero."""
    from app.cli import main

    run_dir = tmp_path / "run"
    assert main(["run", str(bare_pair["epoch1"]), str(bare_pair["epoch2"]), "--region",
                 bare_pair["region"], "--out", str(run_dir), "--method", "none", "-q"]) == 0
    out = tmp_path / "eval"
    assert _cli([run_dir, "--reference", "zero", "--out", out, "-q"]) == 0
    m = json.loads((out / "metrics.json").read_text())["variants"][0]["metrics"]
    # every node is determined with an error of about −0.30 m: class 1, not an outlier
    assert m["determined_pct"] == 100.0 and m["n_outliers"] == 0
    assert m["rmse_m"] == pytest.approx(0.30, abs=0.01)
    assert m["class_counts"][1] == m["n_determined"]


def test_metrics_by_land_cover_from_the_reference_csv(tmp_path, result):
    # result: dz −0.50, +0.25 and a sparse node; reference 0 everywhere.
    ref = _write_csv(tmp_path / "ref.csv", ["node_id", "dz_m", "land_cover"],
                     [["10_20", "0", "maize"], ["11_20", "0", "bare"], ["10_19", "0", "maize"]])
    reference = reference_from_csv(ref, result.nodes)
    assert reference.land_cover.tolist() == ["maize", "bare", "maize"]
    from core.evaluation import metrics_by_land_cover, worst_land_cover

    rows = {r.land_cover: r for r in metrics_by_land_cover(evaluate(result, reference))}
    assert sorted(rows) == ["bare", "maize"]
    # maize: one determined node (−0.50 m, an outlier) and one sparse node.
    assert rows["maize"].metrics.n_reference == 2 and rows["maize"].metrics.n_determined == 1
    assert rows["maize"].metrics.outliers_pct == 100.0
    assert rows["maize"].median_error_m == pytest.approx(-0.50)
    assert rows["bare"].median_error_m == pytest.approx(0.25)
    assert rows["bare"].metrics.rmse_m == pytest.approx(0.25)
    assert worst_land_cover(list(rows.values())).land_cover == "maize"
    # Without the column there is nothing per class.
    plain = reference_from_csv(_write_csv(tmp_path / "plain.csv", ["node_id", "dz_m"],
                                          [["10_20", "0"]]), result.nodes)
    assert plain.land_cover is None and metrics_by_land_cover(evaluate(result, plain)) == []


def test_cli_reports_the_worst_land_cover(tmp_path, capsys):
    folder = _write_run(tmp_path / "run", [0.10, -0.20, 0.0])
    ref = _write_csv(tmp_path / "ref.csv", ["x", "y", "dz_m", "land_cover"],
                     [["100", "200", "0", "cereal"], ["110", "200", "0", "rapeseed"],
                      ["100", "190", "0", "cereal"]])
    out = tmp_path / "eval"
    assert _cli([folder, "--reference", ref, "--out", out]) == 0
    assert "worst land cover rapeseed, median error -20.0 cm over 1 determined nodes" \
        in capsys.readouterr().out
    rows = list(csv.DictReader(open(out / "by_land_cover.csv", newline="")))
    assert [(r["land_cover"], r["median_error_cm"], r["nodes"]) for r in rows] == [
        ("cereal", "10.0", "2"), ("rapeseed", "-20.0", "1")]
    record = json.loads((out / "metrics.json").read_text())["variants"][0]
    assert [c["land_cover"] for c in record["by_land_cover"]] == ["cereal", "rapeseed"]
