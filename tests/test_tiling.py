"""Tiled U-Net processing: tile plans, scratch files, workers and Dask give the untiled result."""

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from core import memory, pipeline
from core.config import PipelineConfig
from core.correction import unet_step, unet_tiles
from core.errors import CancelledError, OutputError, ParameterError
from core.grid import GridSpec
from core.inference import load_model
from core.gridding import UniAccumulator
from core.nodes import NodeSquares
from core.synthetic import SceneSpec, write_scene
from core.tiling import FileStore, Tiling, check_scratch_space, plan_tiles

#: A cropped 40 m scene with holes (smaller than the 10 m halo) and a basin;
#: its data reach 12 m beyond the region, past the 10 m margin.
SCENE = SceneSpec(seed=5, size=40.0, margin=12.0, density=800.0, basin_depth=0.6)
CONFIG = PipelineConfig()


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return write_scene(tmp_path_factory.mktemp("tiling"), SCENE, compress=False)


@pytest.fixture(scope="module")
def untiled(scene):
    return pipeline.run(scene["epoch1"], scene["epoch2"], scene["region"], CONFIG,
                        tiling=Tiling(tile_size=0))


def _checked(scene):
    return pipeline.check_inputs(scene["epoch1"], scene["epoch2"], scene["region"], CONFIG)


def assert_same_nodes(a, b, atol=1e-6):
    """Equal statuses and cell counts; elevations equal to the inpainting solver's tolerance."""
    np.testing.assert_array_equal(a.status, b.status)
    np.testing.assert_array_equal(a.cells1, b.cells1)
    np.testing.assert_array_equal(a.used1, b.used1)
    np.testing.assert_array_equal(a.used2, b.used2)
    np.testing.assert_allclose(a.dz, b.dz, rtol=0, atol=atol, equal_nan=True)
    np.testing.assert_allclose(a.z1, b.z1, rtol=0, atol=atol, equal_nan=True)


def test_tiles_partition_the_nodes_and_windows_hold_their_patches(scene):
    checked = _checked(scene)
    nodes, grid = checked.nodes, checked.grid
    tiles = plan_tiles(nodes, grid, CONFIG, tile_size=20.0)
    assert len(tiles) > 1
    owners = np.concatenate([t.nodes for t in tiles])
    np.testing.assert_array_equal(np.sort(owners), np.arange(len(nodes)))
    whole = NodeSquares.of(nodes, grid, CONFIG)
    f = CONFIG.sparse_factor
    for t in tiles:
        w = t.window
        # On the sparse lattice (so 1 m blocks line up) and inside the run's grid.
        assert w.col0 % f == 0 and (w.row0 + 1) % f == 0 and w.ncols % f == 0 and w.nrows % f == 0
        gx0, gy0, gx1, gy1 = grid.bounds
        x0, y0, x1, y1 = w.bounds
        assert gx0 <= x0 and gy0 <= y0 and x1 <= gx1 and y1 <= gy1
        sub = NodeSquares.of(pipeline_subset(nodes, t.nodes), w, CONFIG)
        np.testing.assert_array_equal(sub.fits, whole.fits[t.nodes])


def pipeline_subset(nodes, which):
    from core.nodes import NodeGrid

    return NodeGrid(nodes.ix[which], nodes.iy[which], nodes.spacing, nodes.origin, nodes.crs)


def test_one_tile_without_a_size_covers_the_whole_grid(scene):
    checked = _checked(scene)
    nodes, grid = checked.nodes, checked.grid
    (tile,) = plan_tiles(nodes, grid, CONFIG, tile_size=None)
    assert tile.window == grid and tile.nodes.size == len(nodes)


def test_in_memory_tiles_give_the_untiled_result(scene):
    checked = _checked(scene)
    prep = pipeline.prepare(checked, CONFIG, collect=None, progress=pipeline.Progress(),
                            timer=pipeline.Timer())
    loaded, device = load_model(None, CONFIG)
    whole = unet_step(prep, CONFIG, loaded, device, pipeline.Progress(), pipeline.Timer())
    out = unet_tiles(prep, CONFIG, loaded, device, pipeline.Progress(), pipeline.Timer(),
                     Tiling(tile_size=20.0))
    tiled = out.displacement
    assert out.tiling["tiles"] > 1
    assert (whole.status == "ok").sum() >= 9
    assert_same_nodes(whole, tiled)


def test_scratch_file_run_gives_the_untiled_result_and_cleans_up(scene, untiled, tmp_path):
    tiled = pipeline.run(scene["epoch1"], scene["epoch2"], scene["region"], CONFIG,
                         tiling=Tiling(tile_size=20.0, scratch=tmp_path))
    assert_same_nodes(untiled.displacement, tiled.displacement)
    assert list(tmp_path.iterdir()) == []
    rec = tiled.record
    assert rec["tiling"]["tiles"] > 1 and rec["tiling"]["tile_size"] == 20.0
    assert rec["memory"]["peak_rss_bytes"] > 0
    assert rec["inputs"]["epoch1"]["points_on_grid"] == \
        untiled.record["inputs"]["epoch1"]["points_on_grid"]
    assert rec["inputs"]["epoch2"]["empty_cells_fraction"] == pytest.approx(
        untiled.record["inputs"]["epoch2"]["empty_cells_fraction"], abs=1e-12)


def test_worker_processes_give_the_serial_result(scene, untiled, tmp_path):
    tiled = pipeline.run(scene["epoch1"], scene["epoch2"], scene["region"], CONFIG,
                         tiling=Tiling(tile_size=20.0, workers=2, scratch=tmp_path))
    assert tiled.record["tiling"]["workers"] == 2
    assert tiled.record["tiling"]["worker_peak_rss_bytes"] > 0
    assert_same_nodes(untiled.displacement, tiled.displacement)


def test_dask_local_cluster_gives_the_serial_result(scene, untiled, tmp_path):
    pytest.importorskip("distributed", reason="the dask extra is not installed")
    tiled = pipeline.run(scene["epoch1"], scene["epoch2"], scene["region"], CONFIG,
                         tiling=Tiling(tile_size=20.0, workers=2, scheduler="local",
                                       scratch=tmp_path))
    assert tiled.record["tiling"]["scheduler"] == "local"
    assert_same_nodes(untiled.displacement, tiled.displacement)


def test_cancelling_a_tiled_run_stops_it_and_removes_the_scratch_files(scene, tmp_path):
    messages = []

    def progress(fraction, message):
        messages.append(message)

    def cancelled():
        return any("tiles done" in m or "U-Net" in m for m in messages)

    with pytest.raises(CancelledError):
        pipeline.run(scene["epoch1"], scene["epoch2"], scene["region"], CONFIG,
                     tiling=Tiling(tile_size=20.0, scratch=tmp_path),
                     progress=progress, cancelled=cancelled)
    assert list(tmp_path.iterdir()) == []


def test_file_store_holds_the_same_lowest_points_as_memory(tmp_path):
    grid = GridSpec(0.05, 100, 299, 40, 30)
    rng = np.random.default_rng(3)
    x = rng.uniform(5.0, 7.0, 5000)
    y = rng.uniform(13.5, 15.0, 5000)
    z = rng.normal(200.0, 1.0, 5000)
    memory, store = UniAccumulator(grid), FileStore(tmp_path / "uni.f64", grid)
    for part in np.array_split(np.arange(x.size), 3):
        flat = memory.cell_index(x[part], y[part])
        memory.add(z[part], flat)
        store.add(z[part], flat)
    store.finish()
    uni = memory.result()
    np.testing.assert_array_equal(store.source.window(grid), uni.z.values)
    assert store.points == uni.points
    assert store.empty_fraction() == pytest.approx(float(uni.empty.mean()), abs=1e-15)
    window = GridSpec(0.05, 110, 290, 10, 8)
    np.testing.assert_array_equal(store.source.window(window), uni.z.values[9:17, 10:20])


def test_scratch_space_is_checked_before_reading(tmp_path, monkeypatch):
    import shutil
    from collections import namedtuple

    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda p: usage(10**9, 10**9, 1000))
    with pytest.raises(OutputError, match="--scratch"):
        check_scratch_space(tmp_path, GridSpec(0.05, 0, 99, 100, 100))


@pytest.mark.parametrize("kwargs, match", [
    (dict(tile_size=-1.0), "tile size"), (dict(tile_size=float("nan")), "tile size"),
    (dict(halo=2.5), "halo"), (dict(workers=0), "workers")])
def test_bad_tiling_settings_are_refused(kwargs, match):
    with pytest.raises(ParameterError, match=match):
        Tiling(**kwargs)


def test_unreachable_dask_scheduler_is_one_clear_error(scene, tmp_path):
    pytest.importorskip("distributed", reason="the dask extra is not installed")
    with pytest.raises(ParameterError, match="Dask scheduler"):
        pipeline.run(scene["epoch1"], scene["epoch2"], scene["region"], CONFIG,
                     tiling=Tiling(tile_size=20.0, scheduler="tcp://127.0.0.1:9",
                                   scratch=tmp_path))


def test_cli_tiled_run_records_tiles_and_peak_memory(bare_pair, tmp_path):
    import json

    from app.cli import main

    out = tmp_path / "out"
    code = main(["run", str(bare_pair["epoch1"]), str(bare_pair["epoch2"]),
                 "--region", bare_pair["region"], "--out", str(out), "--tile-size", "10",
                 "--workers", "1", "--scratch", str(tmp_path), "-q"])
    assert code == 0
    record = json.loads((out / "run.json").read_text())
    assert record["tiling"]["tiles"] > 1 and record["tiling"]["workers"] == 1
    assert record["memory"]["peak_rss_bytes"] > 0
    rows = (out / "displacement.csv").read_text().splitlines()
    assert len(rows) > 1


def test_cli_refuses_a_bad_tile_size_in_one_line(bare_pair, tmp_path, capsys):
    from app.cli import main

    code = main(["run", str(bare_pair["epoch1"]), str(bare_pair["epoch2"]),
                 "--region", bare_pair["region"], "--out", str(tmp_path / "o"),
                 "--tile-size", "-5"])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "tile size" in err[0]


def test_dense_mode_returns_a_known_shift_inside_the_region_only(bare_pair, zero_model):
    import shapely

    res = pipeline.run(bare_pair["epoch1"], bare_pair["epoch2"], bare_pair["region"], CONFIG,
                       model=zero_model, dense=1.0)
    dz = res.dense.dz
    assert dz.grid.res == 1.0
    finite = np.isfinite(dz.values)
    assert finite.sum() >= 300     # most of the 20 m x 20 m region's 400 blocks
    np.testing.assert_allclose(dz.values[finite], -0.30, atol=1e-9)
    x0, y0, x1, y1 = dz.grid.bounds
    rows, cols = np.nonzero(finite)
    cx, cy = x0 + cols + 0.5, y1 - rows - 0.5
    region = shapely.from_wkt(bare_pair["region"])
    assert shapely.contains_xy(region, cx, cy).all()
    assert res.record["dense"]["determined_blocks"] == int(finite.sum())


def test_dense_mode_tiled_equals_untiled(scene, tmp_path):
    kwargs = dict(config=CONFIG, dense=2.0)
    whole = pipeline.run(scene["epoch1"], scene["epoch2"], scene["region"], **kwargs)
    tiled = pipeline.run(scene["epoch1"], scene["epoch2"], scene["region"], **kwargs,
                         tiling=Tiling(tile_size=20.0, scratch=tmp_path))
    a, b = whole.dense.dz, tiled.dense.dz
    assert a.grid == b.grid
    np.testing.assert_array_equal(np.isfinite(a.values), np.isfinite(b.values))
    assert np.isfinite(a.values).sum() > 200
    # The inpainting solver's 1e-10 relative tolerance, carried through the network
    # and a block median, reaches about a micrometre.
    np.testing.assert_allclose(a.values, b.values, rtol=0, atol=1e-5, equal_nan=True)


@pytest.mark.parametrize("bad", ["0.3", "0.07", "50"])
def test_cli_refuses_a_dense_resolution_it_cannot_produce(bare_pair, tmp_path, capsys, bad):
    from app.cli import main

    code = main(["run", str(bare_pair["epoch1"]), str(bare_pair["epoch2"]),
                 "--region", bare_pair["region"], "--out", str(tmp_path / "o"), "--dense", bad])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "dense resolution" in err[0]
    assert not (tmp_path / "o").exists()


def test_cli_dense_writes_a_georeferenced_raster(bare_pair, zero_model, tmp_path):
    import rasterio

    from app.cli import main

    out = tmp_path / "out"
    assert main(["run", str(bare_pair["epoch1"]), str(bare_pair["epoch2"]), "--region",
                 bare_pair["region"], "--out", str(out), "--model", str(zero_model),
                 "--dense", "1", "-q"]) == 0
    with rasterio.open(out / "displacement_dense.tif") as src:
        assert src.crs.to_epsg() == 2180 and src.res == (1.0, 1.0)
        band = src.read(1, masked=True)
    assert band.count() >= 300
    np.testing.assert_allclose(band.compressed(), -0.30, atol=1e-6)


def test_sigterm_unwinds_a_cli_run_and_leaves_no_scratch_files(scene, tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    scratch = tmp_path / "scratch"
    scratch.mkdir()
    cmd = [sys.executable, "-m", "app.cli", "run", str(scene["epoch1"]), str(scene["epoch2"]),
           "--region", str(scene["region"]), "--out", str(tmp_path / "out"),
           "--tile-size", "10", "--workers", "1", "--scratch", str(scratch)]
    proc = subprocess.Popen(cmd, cwd=Path(pipeline.__file__).parents[1],
                            stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not any(scratch.iterdir()) and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(1.0)
    os.kill(proc.pid, signal.SIGTERM)
    err = proc.communicate(timeout=120)[1]
    assert proc.returncode == 130, err
    assert "interrupted" in err
    assert list(scratch.iterdir()) == []
    assert not (tmp_path / "out" / "run.json").exists()


def test_tiles_too_large_for_memory_are_refused_before_any_point_is_read(bare_pair, monkeypatch,
                                                                         tmp_path):
    from core import gridding, reading

    def no_reading(*args, **kwargs):
        raise AssertionError("points were read before the memory check")

    for module, name in ((gridding, "cloud_cells"), (reading, "read_points"),
                         (reading, "read_records")):
        monkeypatch.setattr(module, name, no_reading)
    monkeypatch.setattr(memory, "available_memory", lambda: 10 * 2**20)
    with pytest.raises(ParameterError, match="2 parallel tiles need .* fewer --workers"):
        pipeline.run(bare_pair["epoch1"], bare_pair["epoch2"], bare_pair["region"], CONFIG,
                     tiling=Tiling(tile_size=10.0, workers=2, scratch=tmp_path))
    assert list(tmp_path.iterdir()) == []


#: Sparse ALS: three in four 5 cm cells are empty and the model, trained on
#: photogrammetry, is unsure of it; these limits keep nodes to compare.
COPC_CONFIG = replace(CONFIG, node_spacing=4.0, ulim=100.0, max_empty_fraction=0.9)


@pytest.fixture(scope="module")
def copc_pair(tmp_path_factory):
    """The shared COPC (UTM 12N, 390 points/m²), a plain LAZ of the same points with Z
    0.30 m lower, and a 12 x 16 m region inside the data with its 10 m margin."""
    import laspy

    from tests.conftest import shared

    folder = tmp_path_factory.mktemp("copc")
    copc = shared("format_edge_cases/pdal/lone-star.copc.laz")
    las = laspy.read(copc)
    # Same scales and offsets, so the stored X/Y and the cells are the COPC's;
    # without the COPC records it is a plain LAZ, read in one streaming pass.
    las.header.vlrs = [v for v in las.header.vlrs if v.user_id != "copc"]
    las.evlrs = [v for v in las.evlrs if v.user_id != "copc"]
    las.z = las.z - 0.30
    plain = folder / "lowered.laz"
    las.write(plain)
    x0, y0 = las.header.mins[:2] + 10.0
    region = folder / "region.wkt"
    region.write_text(f"POLYGON (({x0} {y0}, {x0 + 12} {y0}, {x0 + 12} {y0 + 16}, "
                      f"{x0} {y0 + 16}, {x0} {y0}))")
    return copc, plain, region


def test_copc_epochs_are_read_per_tile_without_scratch_rasters(copc_pair, tmp_path,
                                                               monkeypatch):
    from core import reading

    copc, plain, region = copc_pair
    config = COPC_CONFIG
    whole = pipeline.run(copc, copc, region, config, crs="EPSG:32612",
                         tiling=Tiling(tile_size=0))
    windows = []
    original = reading._copc_chunks

    def spy(info, box, *args):
        windows.append(box)
        yield from original(info, box, *args)

    monkeypatch.setattr(reading, "_copc_chunks", spy)
    stores = []
    monkeypatch.setattr(pipeline, "FileStore",
                        lambda *a: stores.append(a) or FileStore(*a))
    tiled = pipeline.run(copc, copc, region, config, crs="EPSG:32612",
                         tiling=Tiling(tile_size=4.0, scratch=tmp_path))
    tiles = tiled.record["tiling"]["tiles"]
    assert tiles > 1 and len(windows) == 2 * tiles and stores == []
    assert tiled.record["inputs"]["epoch1"]["read_per_tile"] is True
    assert list(tmp_path.iterdir()) == []
    ok = whole.displacement.status == "ok"
    assert ok.sum() >= 6
    # Identical epochs: every determined node moved by exactly nothing.
    np.testing.assert_array_equal(whole.displacement.dz[ok], 0.0)
    # Three in four cells are inpainted here, and a tile sees each gap only to its window's
    # edge: the solver's tolerance, carried through the network, reaches micrometres.
    assert_same_nodes(whole.displacement, tiled.displacement, atol=1e-5)


def test_copc_and_scratch_epochs_mix_and_a_known_shift_comes_back(copc_pair, tmp_path):
    copc, plain, region = copc_pair
    mixed = pipeline.run(copc, plain, region, COPC_CONFIG, crs="EPSG:32612",
                         tiling=Tiling(tile_size=4.0, scratch=tmp_path)).displacement
    ok = mixed.status == "ok"
    assert ok.sum() >= 6
    # hdgauss of the lowered cloud differs in the last float32 bit, the network's
    # corrections by micrometres.
    np.testing.assert_allclose(mixed.dz[ok], -0.30, rtol=0, atol=1e-5)
    assert list(tmp_path.iterdir()) == []


def test_a_copc_window_is_the_full_read_gridded_and_honours_cancel(copc_pair):
    from core.reading import inspect_cloud
    from core.tiling import CloudSource

    copc, plain, region = copc_pair
    info = inspect_cloud(copc, crs_override="EPSG:32612")
    xmin, ymin = info.bounds[:2]
    window = GridSpec.covering(xmin + 3.0, ymin + 4.0, xmin + 9.0, ymin + 7.0, 0.05)
    full = UniAccumulator(window)
    for x, y, z in pipeline.reading.read_points(info):
        full.add(z, full.cell_index(x, y))
    source = CloudSource(info, info.horizontal_crs, 20_000)
    np.testing.assert_array_equal(source.window(window), full.result().z.values)
    with pytest.raises(CancelledError):
        source.window(window, pipeline.Progress.of(cancelled=lambda: True))
    # A window beside the data is an empty tile, not an error.
    beside = GridSpec.covering(xmin - 9.0, ymin - 9.0, xmin - 5.0, ymin - 5.0, 0.05)
    assert np.isnan(source.window(beside)).all()


def test_peak_memory_is_the_run_s_own_not_its_parent_s():
    """A child started by a process holding much memory reports its own peak."""
    import subprocess
    import sys

    from core.memory import peak_rss

    code = "from core.memory import peak_rss; print(peak_rss())"
    ballast = np.ones(400 * 2**20 // 8)  # 400 MiB resident in this process
    child = int(subprocess.run([sys.executable, "-c", code], check=True, capture_output=True,
                               text=True).stdout)
    assert peak_rss() >= ballast.nbytes
    assert child < ballast.nbytes / 2
