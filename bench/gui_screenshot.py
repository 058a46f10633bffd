"""Start the real window, open the synthetic demo scene, run it, and save a screenshot.

Usage::

    xvfb-run -a -s "-screen 0 1366x768x24" python bench/gui_screenshot.py [--out shot.png]
    QT_QPA_PLATFORM=offscreen python bench/gui_screenshot.py [--out shot.png]

Under X (Xvfb) the whole screen is grabbed, as a user would see it; on the
offscreen platform the window renders itself. The run uses the method
``none`` unless ``--model`` names a checkpoint (e.g. the shipped
``resources/model/default.pt``). With ``--reference zero`` the nodes are
coloured by error class.
Prints what was shown (node counts, statistics) so a reader can check the
picture against it.
"""

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("gui-screenshot.png"))
    parser.add_argument("--model", type=Path, help="U-Net checkpoint (default: method none)")
    parser.add_argument("--reference", choices=("none", "zero"), default="none")
    parser.add_argument("--ulim", type=float, default=20.0, help="ulim in cm")
    parser.add_argument("--size", default="1366x768", help="window size, WxH")
    args = parser.parse_args()

    from PySide6.QtCore import QSettings
    from PySide6.QtGui import QGuiApplication

    from app.gui.main import configure_logging, display_problem, make_application
    from app.gui.mainwindow import MainWindow

    problem = display_problem()
    if problem:
        print(problem, file=sys.stderr)
        return 2
    configure_logging()
    app = make_application()
    scratch = Path(tempfile.mkdtemp(prefix="subsidence-shot-"))
    window = MainWindow(settings=QSettings(str(scratch / "settings.ini"),
                                           QSettings.Format.IniFormat))
    width, height = (int(v) for v in args.size.split("x"))
    window.resize(width, height)
    window.show()
    vm = window.vm
    vm.error.connect(lambda title, msg: print(f"dialog: {title}: {msg}", file=sys.stderr))

    def wait(condition, timeout=300.0):
        t0 = time.monotonic()
        while not condition():
            if time.monotonic() - t0 > timeout:
                raise TimeoutError("the demo did not finish in time")
            app.processEvents()
            time.sleep(0.01)

    t0 = time.monotonic()
    vm.load_demo(scratch / "demo")
    wait(lambda: vm.nodes is not None and all(vm.epoch(i) and vm.epoch(i).preview
                                              for i in (1, 2)))
    print(f"demo scene written and previewed in {time.monotonic() - t0:.1f} s")
    if args.model is not None:
        vm.set_method("unet")
        vm.set_model(args.model)
    else:
        vm.set_method("none")
    vm.set_ulim(args.ulim / 100)
    vm.settingsChanged.emit()
    t0 = time.monotonic()
    vm.start_run()
    wait(lambda: vm.display is not None and not vm.run_job.busy)
    print(f"run finished in {time.monotonic() - t0:.1f} s")
    if args.reference != "none":
        vm.set_reference(args.reference)
        vm.settingsChanged.emit()
    window.zoom_to_data()
    for _ in range(20):          # let the coalesced redraws and the layout settle
        app.processEvents()
        time.sleep(0.02)
    if QGuiApplication.platformName() == "xcb":
        image = window.screen().grabWindow(0)
    else:
        image = window.grab()
    image.save(str(args.out), "PNG")
    d = vm.display
    print(f"{len(d.nodes)} nodes, {int(d.determined.sum())} determined, "
          f"method {d.method}; statistics: {window.stats_panel.shown()}")
    print(f"legend: {window.canvas.legend_texts()}")
    print(f"screenshot ({QGuiApplication.platformName()}): {args.out.resolve()}")
    vm.shutdown()
    return 0


if __name__ == "__main__":
    os.environ.setdefault("QT_QPA_PLATFORM", "offscreen" if not os.environ.get("DISPLAY")
                          else "xcb")
    sys.exit(main())
