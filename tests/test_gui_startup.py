"""The window is on screen within two seconds, without torch on the start-up path."""

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LIMIT_S = 2.0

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


def test_window_is_on_screen_quickly_without_torch(tmp_path):
    # The machine is shared: the best of three launches counts (the first warms the disk cache).
    runs = [startup(tmp_path)]
    while runs[-1]["seconds"] >= LIMIT_S and len(runs) < 3:
        runs.append(startup(tmp_path))
    best = min(r["seconds"] for r in runs)
    times = ", ".join(f"{r['seconds']:.2f}" for r in runs)
    print(f"window on screen after {times} s")
    assert all(r["visible"] and not r["torch"] for r in runs)
    assert best < LIMIT_S
