"""Seconds from launching a fresh interpreter to the window's first event-loop pass.

Usage: python bench/gui_startup.py [--repeat 5]

Also says whether torch was imported on the way (it must not be).
"""

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from test_gui_startup import PROBE  # noqa: E402  (one probe for the bench and the test)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    env = {**os.environ, "QT_QPA_PLATFORM": os.environ.get("QT_QPA_PLATFORM", "offscreen")}
    for _ in range(args.repeat):
        out = subprocess.run([sys.executable, "-c", PROBE, repr(time.time())], cwd=ROOT,
                             env=env, capture_output=True, text=True, check=True)
        r = json.loads(out.stdout.strip().splitlines()[-1])
        print(f"window on screen after {r['seconds']:.2f} s (torch imported: {r['torch']})")


if __name__ == "__main__":
    main()
