"""One network input: inference, synthetic training and real training see the same cloud alike.

The three paths grid a cloud, remove its outliers and smooth it in their own
setting (a tile of a run, a scene whose ground is known, a tile of a real
training set). Given the same cloud on the same window they must hand the
network bit-identical ``hdgauss``, or the network is trained on one input and
run on another.
"""

import laspy
import numpy as np
from pyproj import CRS

from core import correction, reading
from core.config import PipelineConfig
from core.gridding import grid_cloud
from core.nodes import NodeGrid
from core.progress import Progress
from core.targets import TargetConfig, TargetSet, check_set, context_margin, set_images
from core.tiling import Tile
from core.training import image_from_points

CONFIG = PipelineConfig()
EPSG = CRS.from_epsg(2180)
X0, Y0, SIDE = 566_000.0, 244_000.0, 12.0


def _ground(x, y):
    return 200.0 + 0.03 * (x - X0) - 0.02 * (y - Y0)


def _write(path, x, y, z, cls):
    header = laspy.LasHeader(point_format=1, version="1.2")
    header.scales, header.offsets = [0.001] * 3, [X0, Y0, 0.0]
    header.add_crs(EPSG)
    las = laspy.LasData(header)
    las.x, las.y, las.z = x, y, z
    las.classification = np.full(x.size, cls, np.uint8)
    las.write(path)
    return path


def _cloud(tmp_path):
    """A UAV epoch with crop, a hole and blunders over a tilted plane; an ALS of the plane."""
    rng = np.random.default_rng(3)
    n = int(300 * SIDE**2)
    x, y = rng.uniform(X0 + 0.01, X0 + SIDE - 0.01, n), rng.uniform(Y0 + 0.01, Y0 + SIDE - 0.01, n)
    z = _ground(x, y) + np.where(x - X0 > 7.0, rng.uniform(0.0, 0.6, n), 0.0)
    blunder = rng.random(n) < 0.002
    z[blunder] += rng.choice([-3.0, 4.0], int(blunder.sum()))
    hole = np.hypot(x - X0 - 4.0, y - Y0 - 6.0) < 0.8
    uav = _write(tmp_path / "uav.las", x[~hole], y[~hole], z[~hole], 1)
    ax, ay = rng.uniform(X0 - 6, X0 + SIDE + 6, 8000), rng.uniform(Y0 - 6, Y0 + SIDE + 6, 8000)
    als = _write(tmp_path / "als.las", ax, ay, _ground(ax, ay), 2)
    return uav, als


def test_the_three_paths_give_the_network_bit_identical_input(tmp_path, monkeypatch):
    uav, als = _cloud(tmp_path)
    targets = TargetConfig(tile_size=SIDE)
    real = set_images(check_set(TargetSet(uav, als), CONFIG, targets), CONFIG, targets).images
    assert len(real) == 1
    # The window real training smooths the tile in: the tile plus its context.
    ctx = context_margin(CONFIG, targets)
    info = reading.inspect_cloud(uav)
    window = _grid(ctx)
    inner = (slice(round(ctx / CONFIG.cell_size), -round(ctx / CONFIG.cell_size)),) * 2

    x, y, z = (np.concatenate(a) for a in zip(*reading.read_points(info)))
    # Just inside the window: the synthetic path snaps its bounds out to whole sparse cells.
    x0, y0, x1, y1 = window.bounds
    synthetic = image_from_points((x, y, z), _ground, (x0 + 0.01, y0 + 0.01, x1 - 0.01, y1 - 0.01),
                                  CONFIG, "same cloud")

    seen = {}

    def spy(net_input, squares, which, *args):
        seen["input"] = net_input.copy()
        nan = np.full((len(which), CONFIG.output_cells ** 2), np.nan, np.float32)
        return nan, nan, None

    monkeypatch.setattr("core.inference.predict_squares", spy)
    raw = grid_cloud(info, window).z.values
    nodes = NodeGrid(np.array([566_006]), np.array([244_006]), 1.0, (0.0, 0.0), EPSG)
    tile = Tile(0, np.array([0]), window, window.bounds)
    correction.process_tile(tile, nodes, (raw, raw), CONFIG, None, "cpu", Progress())

    have = np.isfinite(real[0].hdgauss)
    assert have.mean() > 0.9
    assert synthetic.hdgauss.shape == seen["input"].shape == window.shape
    assert np.array_equal(synthetic.hdgauss, seen["input"])
    assert np.array_equal(seen["input"][inner][have], real[0].hdgauss[have])
    # Not a vacuous match: the blunders and the crop leave their mark on the input.
    assert np.ptp(real[0].hdgauss[have]) > 0.1


def _grid(ctx):
    from core.grid import GridSpec

    res = CONFIG.cell_size
    col0, row_n = round((X0 - ctx) / res), round((Y0 + SIDE + ctx) / res)
    side = round((SIDE + 2 * ctx) / res)
    return GridSpec(res, col0, row_n - 1, side, side, EPSG)
