"""The window comes up without torch on the start-up path (``bench/gui_startup.py`` times it)."""

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

PROBE = r"""
import time, sys, json
t0 = float(sys.argv[1])
from app.gui.main import create_window, make_application
app = make_application()
window = create_window(None)
window.show()
def shown():
    print(json.dumps({"seconds": time.time() - t0, "torch": "torch" in sys.modules,
                      "visible": window.isVisible()}))
    window.vm.shutdown()
    app.quit()
from PySide6.QtCore import QTimer
QTimer.singleShot(0, shown)
app.exec()
"""


def startup(tmp_path) -> dict:
    """Seconds from launching a fresh interpreter to the window's first event-loop pass."""
    import time

    env = {**os.environ, "QT_QPA_PLATFORM": "offscreen", "XDG_CONFIG_HOME": str(tmp_path)}
    out = subprocess.run([sys.executable, "-c", PROBE, repr(time.time())], cwd=ROOT, env=env,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_window_is_shown_without_importing_torch(tmp_path):
    run = startup(tmp_path)
    print(f"window on screen after {run['seconds']:.2f} s")
    assert run["visible"] and not run["torch"]
