"""Project promises that are cheap to check: core stays headless, CI follows the README."""

import pkgutil
import re
import subprocess
import sys
from pathlib import Path

import core

ROOT = Path(__file__).resolve().parents[1]


def test_core_imports_no_qt_and_no_app():
    """Importing every core module in a fresh interpreter loads no GUI package."""
    modules = [m.name for m in pkgutil.iter_modules(core.__path__, "core.")]
    code = ("import sys\n" + "".join(f"import {m}\n" for m in modules) +
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in "
            "('PySide6', 'PyQt5', 'PyQt6', 'pyqtgraph', 'app'))\n"
            "print(','.join(bad))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""
    assert len(modules) >= 10


def test_core_modules_import_without_torch():
    """Only the network and inference steps need torch, so the GUI can start without it."""
    light = [m.name for m in pkgutil.iter_modules(core.__path__, "core.")
             if m.name not in ("core.network",)]
    code = ("import sys\n" + "".join(f"import {m}\n" for m in light) +
            "print('torch' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def _readme_commands():
    blocks = re.findall(r"```bash\n(.*?)```", (ROOT / "README.md").read_text(), re.S)
    return [b.strip() for b in blocks[:3]]


def test_ci_runs_the_readme_install_and_test_commands():
    install, demo, tests = _readme_commands()
    ci = (ROOT / ".ci" / "run").read_text()
    assert install in ci
    assert tests in ci
    assert demo.split("--out")[0].strip() in ci


def test_the_validation_world_is_independent_of_the_engine():
    """``validation/`` imports nothing of ``core`` or ``app``, and the engine never imports it."""
    import validation

    names = [m.name for m in pkgutil.iter_modules(validation.__path__, "validation.")]
    code = ("import sys\n" + "".join(f"import {m}\n" for m in names) +
            "print(','.join(sorted(m for m in sys.modules if m.split('.')[0] in "
            "('core', 'app'))))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, cwd=ROOT)
    assert out.stdout.strip() == "" and len(names) >= 3
    for source in [*(ROOT / "core").glob("*.py"), *(ROOT / "app").rglob("*.py")]:
        assert not re.search(r"^\s*(from|import) validation", source.read_text(), re.M), source
