"""Updates per second of the ulim slider in the window for 10 000 nodes.

Usage: QT_QPA_PLATFORM=offscreen python bench/gui_slider.py [--nodes 10000] [--moves 40]

Builds a synthetic U-Net result (random per-cell predictions, as
bench/rethreshold.py), shows it with the stable-area reference, then moves
the slider step by step; each step re-thresholds, re-evaluates, redraws the
map, legend and statistics and paints the window. The issue asks for at
least 20 updates per second.
"""

import argparse
import os
import time

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--nodes", type=int, default=10_000)
    parser.add_argument("--moves", type=int, default=40)
    args = parser.parse_args()
    os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")

    from pyproj import CRS
    from PySide6.QtCore import QSettings
    from shapely.geometry import box

    from app.gui.main import make_application
    from app.gui.mainwindow import MainWindow
    from core.config import PipelineConfig
    from core.displacement import EpochCells, unet_displacement
    from core.nodes import NodeGrid, Region
    from core.pipeline import RunResult

    app = make_application()
    n, config = args.nodes, PipelineConfig()
    side = int(np.ceil(np.sqrt(n)))
    rng = np.random.default_rng(0)
    cells = config.output_cells ** 2

    def epoch():
        uni = 250 + rng.normal(scale=0.3, size=(n, cells))
        corr = rng.gamma(1.0, 0.2, size=(n, cells)).astype(np.float32)
        logvar = rng.normal(-3.5, 1.0, size=(n, cells)).astype(np.float32)
        return EpochCells.build(uni, corr, logvar, config.max_correction)

    crs = CRS.from_epsg(2180)
    k = np.arange(n)
    nodes = NodeGrid(56_600 + k % side, 24_400 + k // side, 10.0, (0.0, 0.0), crs)
    d = unet_displacement(nodes, np.full(n, cells), np.full(n, cells), (epoch(), epoch()), config)
    region = Region(box(nodes.x.min(), nodes.y.min(), nodes.x.max(), nodes.y.max()), crs, "bench")
    window = MainWindow(settings=QSettings("/tmp/subsidence-bench.ini",
                                           QSettings.Format.IniFormat))
    window.resize(1366, 768)
    window.show()
    vm = window.vm
    vm.set_result(RunResult(d, crs, region, {"parameters": config.to_dict()}), vm.inputs())
    vm.set_reference("zero")
    window.zoom_to_data()
    app.processEvents()
    times = []
    for cm in np.linspace(10, 30, args.moves).round().astype(int):
        t = time.perf_counter()
        window.run_panel.ulim_slider.setValue(int(cm))
        app.processEvents()          # coalesced ulim -> rethreshold -> statistics
        app.processEvents()          # coalesced node redraw
        window.repaint()
        times.append(time.perf_counter() - t)
    per = float(np.median(times))
    print(f"{n} nodes: {per * 1000:.1f} ms per slider update (median), "
          f"{1 / per:.0f} updates/s; slowest {max(times) * 1000:.1f} ms")
    print(f"legend: {window.canvas.legend_texts()}")
    vm.shutdown()


if __name__ == "__main__":
    main()
