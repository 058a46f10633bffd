"""Project files, node colouring and panel statistics: the Qt-free parts of the GUI."""

import json

import numpy as np
import pytest

from app.gui.nodeview import effective_mode, planned, result_view
from app.gui.project import Project, read_project, result_name, to_json, write_project
from app.gui.statistics import histogram, summarize
from core.config import PipelineConfig
from core.displacement import baseline_displacement
from core.errors import InputFileError, MissingFileError
from core.evaluation import evaluate, reference_zero
from core.nodes import NodeGrid


def test_project_round_trip_with_relative_paths(tmp_path):
    data = tmp_path / "site"
    data.mkdir()
    for name in ("e1.laz", "e2.laz", "model.pt"):
        (data / name).write_bytes(b"x")
    p = Project(epoch1=str(data / "e1.laz"), epoch2=str(data / "e2.laz"),
                region_wkt="POLYGON ((0 0, 1 0, 1 1, 0 0))", spacing=5.0, origin=[0.05, 0.1],
                model=str(data / "model.pt"), ulim_cm=15.0, reference="zero",
                result="p.result.npz", result_inputs={"spacing": 5.0})
    path = data / "p.subsidence"
    write_project(path, p, path)
    stored = json.loads(path.read_text())
    assert stored["epoch1"]["relative"] == "e1.laz" and stored["format"] == "subsidence-project"
    moved = tmp_path / "moved"
    data.rename(moved)                        # the whole folder moves: relative paths still work
    back = read_project(moved / "p.subsidence")
    assert back.epoch1 == str(moved / "e1.laz") and back.model == str(moved / "model.pt")
    assert (back.spacing, back.origin, back.ulim_cm, back.reference) == (5.0, [0.05, 0.1], 15.0,
                                                                         "zero")
    assert back.result_inputs == {"spacing": 5.0}


def test_reference_file_paths_are_stored_like_inputs(tmp_path):
    ref = tmp_path / "ref.csv"
    ref.write_text("node_id,dz_m\n")
    text = to_json(Project(reference=str(ref)), tmp_path / "p.subsidence")
    assert json.loads(text)["reference"]["relative"] == "ref.csv"


def test_bad_project_files(tmp_path):
    with pytest.raises(MissingFileError):
        read_project(tmp_path / "none.subsidence")
    bad = tmp_path / "bad.subsidence"
    bad.write_text('{"format": "subsidence-project", "version": 99}')
    with pytest.raises(InputFileError, match="version 99"):
        read_project(bad)


def test_result_name_sits_beside_the_project():
    assert result_name("/a/site.subsidence") == "site.result.npz"


def _baseline():
    """Four nodes: dz of -0.5, 0.1, 0.2 m and one sparse (undetermined) node."""
    nodes = NodeGrid(np.arange(4), np.zeros(4, dtype=np.int64), 10.0, (0.0, 0.0), None)
    pts1 = (np.arange(4), np.array([10.0, 10.0, 10.0, 10.0]))
    pts2 = (np.arange(4), np.array([9.5, 10.1, 10.2, 10.0]))
    cells = np.array([400, 400, 400, 10])
    return baseline_displacement(nodes, cells, np.full(4, 400), pts1, pts2, PipelineConfig())


def test_colouring_follows_the_reference_and_the_request():
    d = _baseline()
    ev = evaluate(d, reference_zero(d.nodes))
    assert effective_mode("auto", d, None) == "displacement"
    assert effective_mode("auto", d, ev) == "error"
    assert effective_mode("uncertainty", d, None) == "displacement"   # 'none' has no u
    view = result_view(d, ev, "auto")
    assert view.class_counts == ev.metrics.class_counts and view.n_undetermined == 1
    view = result_view(d, None, "displacement")
    assert view.levels[0] == -view.levels[1] and view.levels[1] == pytest.approx(0.5, rel=0.1)
    assert planned(d.nodes.x, d.nodes.y).mode == "planned"


def test_displacement_summary_and_histogram():
    d = _baseline()
    s = summarize(d.dz, d.determined, d.status)
    assert s.n_determined == 3 and s.n_nodes == 4
    assert s.mean == pytest.approx((-0.5 + 0.1 + 0.2) / 3) and s.minimum == pytest.approx(-0.5)
    assert s.status_counts == {"ok": 3, "sparse": 1}
    h = histogram(d.dz, bins=7)
    assert h.counts.sum() == 3 and h.edges[0] == pytest.approx(-0.5)
    flat = histogram(np.array([0.3, 0.3]))
    assert flat.counts.tolist() == [2]
