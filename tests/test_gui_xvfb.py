"""The real window on a real X server: Qt's xcb plugin under Xvfb, not the offscreen one.

Skipped where Xvfb is not installed (``.ci/run`` installs it with the xcb
libraries the README lists, so CI always runs it).
"""

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.skipif(shutil.which("Xvfb") is None, reason="Xvfb is not installed")

PROBE = r"""
import json, sys
from app.gui.main import create_window, make_application, platform_problem
problem = platform_problem()
if problem:
    print(json.dumps({"problem": problem}))
    sys.exit(0)
app = make_application()
window = create_window(None)
window.show()
def shown():
    print(json.dumps({"platform": app.platformName(), "visible": window.isVisible(),
                      "exposed": window.windowHandle().isExposed(),
                      "size": [window.width(), window.height()]}))
    window.vm.shutdown()
    app.quit()
from PySide6.QtCore import QTimer
QTimer.singleShot(500, shown)
app.exec()
"""


@pytest.fixture
def xserver(tmp_path):
    """A private Xvfb display, stopped afterwards."""
    for number in range(91, 120):
        if not Path(f"/tmp/.X11-unix/X{number}").exists() and not Path(f"/tmp/.X{number}-lock").exists():
            break
    proc = subprocess.Popen(["Xvfb", f":{number}", "-screen", "0", "1366x768x24", "-nolisten",
                             "tcp"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 30
        while not Path(f"/tmp/.X11-unix/X{number}").exists():
            if proc.poll() is not None or time.monotonic() > deadline:
                pytest.fail(f"Xvfb :{number} did not start")
            time.sleep(0.05)
        yield f":{number}"
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def test_the_window_opens_through_the_xcb_plugin(xserver, tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "QT_QPA_PLATFORM"}
    env.update(DISPLAY=xserver, XDG_CONFIG_HOME=str(tmp_path), SUBSIDENCE_STATE_DIR=str(tmp_path))
    out = subprocess.run([sys.executable, "-c", PROBE], cwd=ROOT, env=env, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    shown = json.loads(out.stdout.strip().splitlines()[-1])
    assert "problem" not in shown, shown.get("problem")
    assert shown["platform"] == "xcb" and shown["visible"] and shown["exposed"]
    assert shown["size"][0] <= 1366 and shown["size"][1] <= 768
