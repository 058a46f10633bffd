"""The comparison of methods: one read, every variant, TOPSIS and the paper's table."""

import numpy as np
import pytest

from conftest import BARE
from core.comparison import compare, default_variants, write_comparison
from core.errors import ParameterError
from core.synthetic import Scene, write_las


@pytest.fixture(scope="module")
def canopy_pair(tmp_path_factory):
    """Bare epoch 1; epoch 2 lowered 0.30 m with as many canopy points 0.6 m up as ground points.

    The lowest point of almost every 5 cm cell is ground, so even a U-Net predicting
    no correction is close, a ground filter can be exact, and the median of all
    points sits halfway up the canopy.
    """
    folder = tmp_path_factory.mktemp("canopy")
    scene = Scene(BARE)
    x, y, z = scene.points(1)
    write_las(folder / "e1.las", x, y, z, BARE.crs)
    rng = np.random.default_rng(0)
    cx = rng.uniform(x.min(), x.max(), x.size)
    cy = rng.uniform(y.min(), y.max(), x.size)
    cz = scene.ground(cx, cy, 1) + 0.6 + rng.normal(0, 0.05, x.size)
    write_las(folder / "e2.las", np.r_[x, cx], np.r_[y, cy], np.r_[z, cz] - 0.30, BARE.crs)
    ref = folder / "reference.csv"
    return {"epoch1": folder / "e1.las", "epoch2": folder / "e2.las",
            "region": BARE.region_wkt, "reference": ref}


def _reference_csv(path, comp_nodes):
    rows = ["node_id,dz_m"] + [f"{i},-0.30" for i in comp_nodes.ids]
    path.write_text("\n".join(rows) + "\n")


def test_a_perfect_method_ranks_first_and_no_filtering_last(canopy_pair, zero_model, tmp_path):
    from core.nodes import make_nodes, read_region
    from core.config import PipelineConfig
    from pyproj import CRS

    nodes = make_nodes(read_region(canopy_pair["region"], CRS.from_epsg(2180)), PipelineConfig())
    _reference_csv(canopy_pair["reference"], nodes)
    variants = default_variants(("none", "unet", "smrf"), postfilter=True)
    comp = compare(canopy_pair["epoch1"], canopy_pair["epoch2"], canopy_pair["region"],
                   str(canopy_pair["reference"]), variants, model=zero_model)
    best = comp.ranked[0]
    # SMRF separates this canopy exactly; the U-Net keeps the lowest point's noise.
    assert best.metrics.rmse_cm < 0.5 and best.metrics.determined_pct == 100
    assert best.tindex == pytest.approx(1.0)
    assert comp.ranked[-1].label.startswith("w/o filtering")
    order = [v.label for v in comp.ranked]
    assert order.index("U-Net, ulim = 20 cm") < order.index("w/o filtering")
    assert comp.evaluations["w/o filtering"].metrics.outliers_pct > 20
    assert {v.label.split(",")[0] for v in comp.best} >= {"U-Net", "w/o filtering", "SMRF"}
    written = write_comparison(tmp_path / "cmp", comp)
    assert {p.name for p in written} >= {"table.md", "comparison.html", "variants.csv"}
    assert best.label in (tmp_path / "cmp" / "table.md").read_text().splitlines()[2]


def test_the_baseline_must_be_among_the_variants(canopy_pair, zero_model):
    with pytest.raises(ParameterError, match="w/o filtering"):
        compare(canopy_pair["epoch1"], canopy_pair["epoch2"], canopy_pair["region"], "zero",
                default_variants(("unet",)), model=zero_model)


def test_paper_sweeps():
    labels = [v.label for v in default_variants()]
    assert labels[0] == "w/o filtering"
    assert "U-Net, ulim = 20 cm" in labels and "SMRF, st = 0.001" in labels
    assert "CSF, rig = 3" in labels and "ATIN, ma = 35 deg, md = 20 cm" in labels
    assert len(labels) == 1 + 3 + 7 + 3 + 12
