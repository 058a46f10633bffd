"""Tests of core.csf: the CSF ground filter of the paper's comparison (2.2)."""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

from core.csf import CSFParams, cloth_nodes, csf_ground
from core.errors import CancelledError, EngineError, ParameterError
from core.progress import Progress

pytest.importorskip("CSF")


@pytest.fixture(scope="module")
def box_scene() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """40 m x 40 m of flat ground (z = 0, 1 cm noise, 5 points/m^2, seed 0) with a
    10 m x 10 m box 3 m tall in the middle whose footprint holds only roof points.

    Returns ``(x, y, z, is_box)``.
    """
    rng = np.random.default_rng(0)
    n = 8000
    x, y = rng.uniform(0, 40, n), rng.uniform(0, 40, n)
    is_box = (np.abs(x - 20) < 5) & (np.abs(y - 20) < 5)
    z = np.where(is_box, 3.0, 0.0) + rng.normal(0, 0.01, n)
    return x, y, z, is_box


@pytest.mark.parametrize("rigidness", [1, 2, 3])
def test_flat_ground_and_box(box_scene, rigidness):
    x, y, z, is_box = box_scene
    ground = csf_ground(x, y, z, CSFParams(rigidness=rigidness))
    assert ground[~is_box].mean() >= 0.95
    assert (~ground[is_box]).mean() >= 0.95


def test_large_projected_coordinates_give_the_same_result(box_scene):
    x, y, z, _ = box_scene
    near = csf_ground(x, y, z)
    far = csf_ground(x + 500_000.0, y + 5_600_000.0, z + 250.0)
    # Not bit-equal: the package's OpenMP threads vary results by a few points.
    assert np.mean(near == far) > 0.999


def test_nothing_lands_in_the_working_directory(box_scene, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    x, y, z, _ = box_scene
    csf_ground(x, y, z)
    assert list(tmp_path.iterdir()) == []


def test_native_console_output_goes_to_the_log(box_scene, capfd, caplog):
    x, y, z, _ = box_scene
    with caplog.at_level(logging.DEBUG, logger="core.csf"):
        csf_ground(x, y, z)
    out, err = capfd.readouterr()
    assert out == "" and err == ""
    assert any("Configuring cloth" in r.getMessage() for r in caplog.records)


def test_points_kilometres_apart_are_refused_with_bounds_and_node_count():
    x = np.array([0.0, 3000.0, 1500.0])
    nodes = cloth_nodes((0.0, 0.0, 3000.0, 3000.0), 0.5)
    assert nodes == 6004 * 6004
    bounds = r"x 0\.00\.\.3000\.00, y 0\.00\.\.3000\.00"
    with pytest.raises(ParameterError, match=rf"{bounds}.*{nodes} nodes.*max_cloth_nodes"):
        csf_ground(x, x, np.zeros(3))


def test_scattered_points_are_refused_as_too_sparse():
    # 300 m apart: a modest cloth of 364,816 nodes, but 182,408 per point.
    x = np.array([0.0, 300.0])
    with pytest.raises(ParameterError, match=r"2 point\(s\).*364816 nodes.*max_nodes_per_point"):
        csf_ground(x, x, np.zeros(2))


def test_zero_and_single_points():
    assert csf_ground(np.zeros(0), np.zeros(0), np.zeros(0)).shape == (0,)
    assert csf_ground(np.array([10.0]), np.array([20.0]), np.array([1.0])).tolist() == [True]


def test_bad_points_are_refused():
    with pytest.raises(ParameterError, match="equal length"):
        csf_ground(np.zeros(3), np.zeros(3), np.zeros(2))
    with pytest.raises(ParameterError, match="non-finite x"):
        csf_ground(np.array([np.inf, 0.0]), np.zeros(2), np.zeros(2))


@pytest.mark.parametrize("changes, word", [
    ({"rigidness": 4}, "rigidness"), ({"rigidness": True}, "rigidness"),
    ({"cloth_resolution": 0.0}, "cloth_resolution"), ({"iterations": 0}, "iterations"),
    ({"slope_smooth": 1}, "slope_smooth"), ({"max_cloth_nodes": -1}, "max_cloth_nodes")])
def test_params_are_validated(changes, word):
    with pytest.raises(ParameterError, match=word):
        CSFParams(**changes)


def test_progress_reports_the_stages_and_a_cancel_before_the_start(box_scene):
    x, y, z, _ = box_scene
    seen = []
    csf_ground(x, y, z, progress=Progress.of(lambda f, m: seen.append((f, m))))
    fractions = [f for f, _ in seen]
    assert fractions[0] == 0.0 and fractions[-1] == 1.0 and fractions == sorted(fractions)
    assert "CSF: simulating the cloth" in [m for _, m in seen]
    with pytest.raises(CancelledError):
        csf_ground(x, y, z, progress=Progress.of(cancelled=lambda: True))


@pytest.fixture(scope="module")
def hills() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """200,000 points over 200 m x 200 m of 5 m hills (seed 0): the cloth
    simulation takes seconds, not the tenth of one that flat ground takes."""
    rng = np.random.default_rng(0)
    n = 200_000
    x, y = rng.uniform(0, 200, n), rng.uniform(0, 200, n)
    return x, y, 5 * np.sin(x / 15) * np.cos(y / 17) + rng.normal(0, 0.02, n)


def worker_pids(records) -> list[int]:
    """Process ids of the CSF workers that the log says were started."""
    return [int(m.split()[3]) for m in (r.getMessage() for r in records)
            if m.startswith("CSF: worker process") and m.endswith("started")]


def test_cancel_during_the_simulation_stops_the_worker(hills, tmp_path, monkeypatch, caplog):
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # where the worker's folder goes
    asked = []

    def report(fraction, message):
        if message.startswith("CSF: simulating the cloth") and not asked:
            asked.append(time.monotonic())

    with caplog.at_level(logging.DEBUG, logger="core.csf"), pytest.raises(CancelledError):
        csf_ground(*hills, progress=Progress.of(report, cancelled=lambda: bool(asked)))
    # Within a poll or two, not at the end of a multi-second simulation.
    assert time.monotonic() - asked[0] < 1.0
    assert any("Simulating" in r.getMessage() for r in caplog.records)  # the package's own line
    [pid] = worker_pids(caplog.records)
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)  # terminated and reaped: no such process
    assert "stopped" in caplog.records[-1].getMessage()
    assert list(tmp_path.iterdir()) == []


def test_a_killed_worker_gives_a_clear_error(hills, caplog):
    def report(fraction, message):
        if message.startswith("CSF: simulating the cloth"):
            [pid] = worker_pids(caplog.records)
            os.kill(pid, signal.SIGKILL)  # as the kernel's out-of-memory killer would

    with caplog.at_level(logging.DEBUG, logger="core.csf"), \
            pytest.raises(EngineError, match=r"killed by signal 9 \(SIGKILL; out of memory"):
        csf_ground(*hills, progress=Progress.of(report))


def test_the_worker_gives_the_in_process_classification(box_scene, tmp_path, monkeypatch):
    """The worker's mask equals the package called directly, both on one OpenMP thread."""
    x, y, z, _ = box_scene
    monkeypatch.setenv("OMP_NUM_THREADS", "1")  # inherited by the worker
    params = CSFParams(rigidness=2)
    via_worker = csf_ground(x, y, z, params)
    points = np.column_stack([x, y, z])
    points -= (points.min(axis=0) + points.max(axis=0)) / 2  # as csf_ground centres them
    np.save(tmp_path / "points.npy", points)
    # A fresh interpreter: this one's OpenMP already runs with its own threads.
    code = ("import sys, numpy as np; from core.csf import CSFParams, _classify; "
            "np.save(sys.argv[2], _classify(np.load(sys.argv[1]), CSFParams(rigidness=2)))")
    subprocess.run([sys.executable, "-c", code, tmp_path / "points.npy", tmp_path / "direct.npy"],
                   cwd=Path(__file__).resolve().parents[1], check=True, capture_output=True)
    direct = np.load(tmp_path / "direct.npy")
    assert direct.sum() > 0.5 * x.size
    np.testing.assert_array_equal(via_worker, direct)


def test_the_result_does_not_depend_on_the_callers_openmp_threads(monkeypatch):
    """The package's parallel cloth update races; the worker runs it on one thread.

    On this scene two threads used to keep other ground points than one.
    """
    from dataclasses import replace

    from core.synthetic import Scene, SceneSpec

    x, y, z = Scene(SceneSpec.random(5, size=12.0, margin=3.0)).points(2)
    params = replace(CSFParams(), rigidness=1)
    masks = []
    for threads in ("2", "1", "2"):
        monkeypatch.setenv("OMP_NUM_THREADS", threads)
        masks.append(csf_ground(x, y, z, params))
    assert masks[0].sum() > 1000
    assert all(np.array_equal(masks[0], m) for m in masks[1:])
