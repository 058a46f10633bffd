"""The CLI under hostile but ordinary conditions: bad arguments, empty names, signals, full stderr.

Each test is one class of failure (issue 14), checked at its root: one line on
stderr, exit 2 (or 130 for an interrupt), nothing written.
"""

import errno
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from app import cli
from app.console import ConsoleProgress

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("argv, words", [
    (["run", "--demo", "--out", "o", "--ulim", "abc"], "--ulim: expected a number, got 'abc'"),
    (["run", "--demo", "--out", "o", "--method", "magic"], "invalid choice: 'magic'"),
    (["compare", "a.laz"], "the following arguments are required"),
    (["bogus"], "invalid choice: 'bogus'"),
])
def test_an_argument_error_is_one_line_with_a_pointer_to_help(argv, words, capsys):
    with pytest.raises(SystemExit) as stop:
        cli.main(argv)
    assert stop.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("subsidence: error: ")
    assert words in err and "--help)" in err and "usage:" not in err


@pytest.mark.parametrize("command", [
    ["run", "--demo", "--out", ""],
    ["synth", "--out", "  "],
    ["train", "--out", ""],
    ["calibrate", "model.pt", "--out", ""],
])
def test_an_empty_output_name_is_refused_and_nothing_is_written(command, tmp_path, monkeypatch,
                                                                 capsys):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as stop:
        cli.main(command)
    assert stop.value.code == 2
    assert "empty name" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_an_interrupt_while_the_parser_is_built_is_one_line(monkeypatch, capsys):
    """Ctrl-C in the first second lands in the subcommands' imports."""
    def interrupted():
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "build_parser", interrupted)
    assert cli.main(["run", "--demo", "--out", "x"]) == 130
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "interrupted" in err


def test_the_signal_handlers_are_restored_after_a_command(tmp_path):
    before = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGHUP)}
    cli.main(["synth", "--out", str(tmp_path / "s"), "--size", "6", "--margin", "1",
              "--density", "50", "-q"])
    assert {s: signal.getsignal(s) for s in before} == before


class _FullDisk:
    """A stderr on a full device."""

    def write(self, text):
        raise OSError(errno.ENOSPC, "No space left on device")

    def flush(self):
        raise OSError(errno.ENOSPC, "No space left on device")


def test_progress_on_a_full_stderr_goes_quiet_instead_of_killing_the_run(monkeypatch):
    progress = ConsoleProgress(enabled=True)
    monkeypatch.setattr(sys, "stderr", _FullDisk())
    progress(0.1, "reading: 10 of 100")
    progress(0.5, "gridding: half")
    assert not progress.enabled


def test_a_closed_terminal_unwinds_a_run_like_ctrl_c(tmp_path):
    """SIGHUP (the terminal closed) stops a run cleanly, leaving no output and exit 130."""
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "app.cli", "run", "--demo", "--out", str(out),
                             "--epistemic", "tta"], cwd=ROOT, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})
    # Wait for the run to be under way (its first progress line), then hang up.
    deadline = time.monotonic() + 120
    first = proc.stderr.readline()
    while not first and time.monotonic() < deadline:
        first = proc.stderr.readline()
    time.sleep(1.0)
    os.kill(proc.pid, signal.SIGHUP)
    err = first + proc.communicate(timeout=300)[1]
    assert proc.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err
    assert not out.exists() or list(out.iterdir()) == []


@pytest.mark.parametrize("epoch_crs, said", [
    (None, "neither epoch states a CRS"),
    ("EPSG:2180", "polygon carries no CRS; assumed to be in the epochs' CRS"),
])
def test_assumptions_about_missing_crss_are_said_on_stderr(tmp_path, epoch_crs, said):
    """Epochs or a region without a CRS: the run goes on, and says what it assumed."""
    import numpy as np

    from core.synthetic import SceneSpec, epoch_points, write_las

    spec = SceneSpec(seed=2, size=10.0, margin=2.0, density=100)
    for e in (1, 2):
        write_las(tmp_path / f"e{e}.las", *epoch_points(spec, e), epoch_crs)
    x0, y0, x1, y1 = (np.array(spec.bounds) + [2, 2, -2, -2]).tolist()
    region = f"POLYGON(({x0} {y0}, {x1} {y0}, {x1} {y1}, {x0} {y1}, {x0} {y0}))"
    run = subprocess.run([sys.executable, "-m", "app.cli", "run", str(tmp_path / "e1.las"),
                          str(tmp_path / "e2.las"), "--region", region, "--method", "none",
                          "--spacing", "2", "--out", str(tmp_path / "out")],
                         cwd=ROOT, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    warnings = [line for line in run.stderr.splitlines() if "WARNING" in line]
    assert any(said in w for w in warnings), run.stderr
