"""Scaling of a U-Net run with area: time per stage and peak memory, untiled and tiled.

Usage: python bench/scaling.py [--hectares 1 4 16] [--density 400] [--tile-size 100]
                               [--workers 1] [--untiled-up-to 4] [--keep DIR]

For each area it writes a synthetic scene (square region, LAS), then runs the
engine tiled and, up to ``--untiled-up-to`` hectares (an untiled 16 ha run
needs about 14 GB), untiled, each in a fresh process so the peak
resident memory (``run.json``'s ``memory.peak_rss_bytes``, the high-water mark
of the process's own address space, not counting this one's) belongs to that
run alone. Scenes already in ``--keep`` are reused. It prints one row per run and, per
mode, the time and memory ratios between consecutive areas next to the area
ratio, plus the largest node difference between the tiled and untiled runs.
"""

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from core.synthetic import SceneSpec, write_scene

_STAGES = ("grid", "outliers", "smoothing", "inference")


def _run_once(paths: dict, tiling: dict, out: Path) -> dict:
    """One engine run in a child process; returns its run record and node table."""
    code = (
        "import json, sys, numpy as np\n"
        "from core import pipeline\n"
        "from core.tiling import Tiling\n"
        "a = json.loads(sys.argv[1])\n"
        "r = pipeline.run(a['epoch1'], a['epoch2'], a['region'], tiling=Tiling(**a['tiling']))\n"
        "d = r.displacement\n"
        "np.savez(a['out'] + '.npz', dz=d.dz, status=d.status)\n"
        "open(a['out'] + '.json', 'w').write(json.dumps(r.record))\n")
    args = {k: str(v) for k, v in paths.items()}
    args.update(tiling=tiling, out=str(out))
    subprocess.run([sys.executable, "-c", code, json.dumps(args)], check=True)
    record = json.loads(out.with_suffix(".json").read_text())
    nodes = np.load(out.with_suffix(".npz"))
    return {"record": record, "dz": nodes["dz"], "status": nodes["status"]}


def _stage_seconds(record: dict) -> dict:
    t = record["timings_s"]
    return {s: sum(v for k, v in t.items() if k.startswith(s)) for s in _STAGES} | \
        {"total": t["total"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--hectares", type=float, nargs="+", default=[1, 4, 16])
    parser.add_argument("--density", type=float, default=400.0, help="points per m² per epoch")
    parser.add_argument("--tile-size", type=float, default=100.0)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--untiled-up-to", type=float, default=4.0,
                        help="largest area (ha) also run untiled")
    parser.add_argument("--keep", type=Path,
                        help="folder to keep the scenes in (scenes already there are reused)")
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        root = args.keep or Path(tmp)
        for ha in args.hectares:
            size = float(np.sqrt(ha * 10_000))
            spec = SceneSpec(seed=7, size=size, margin=12.0, density=args.density,
                             basin_radius=max(60.0, size / 2))
            folder = root / f"scene{ha:g}ha"
            paths = {"epoch1": folder / "epoch1.las", "epoch2": folder / "epoch2.las",
                     "region": folder / "region.geojson"}
            if not all(p.exists() for p in paths.values()):
                write_scene(folder, spec, compress=False)
            tiled = _run_once(paths, {"tile_size": args.tile_size, "workers": args.workers,
                                      "scratch": str(folder)}, folder / "tiled")
            runs = [("tiled", tiled)]
            if ha <= args.untiled_up_to:
                untiled = _run_once(paths, {"tile_size": 0}, folder / "untiled")
                runs.insert(0, ("untiled", untiled))
                same = (untiled["status"] == tiled["status"]).all()
                both = np.isfinite(untiled["dz"]) & np.isfinite(tiled["dz"])
                delta = np.abs(untiled["dz"][both] - tiled["dz"][both])
                print(f"{ha:g} ha: statuses equal {bool(same)}, max |dz tiled - untiled| "
                      f"{(delta.max() if delta.size else 0.0) * 1000:.4f} mm, nodes differing "
                      f"by > 1 um: {int(np.count_nonzero(delta > 1e-6))}", flush=True)
            for mode, res in runs:
                rec = res["record"]
                rows.append({"ha": ha, "mode": mode, "nodes": len(res["dz"]),
                             "points": rec["inputs"]["epoch1"]["points_on_grid"],
                             "tiles": (rec["tiling"] or {}).get("tiles", 1),
                             "peak_gib": rec["memory"]["peak_rss_bytes"] / 2**30,
                             **_stage_seconds(rec)})
    print()
    print("| ha | mode | nodes | points/epoch | tiles | grid s | outliers s | smoothing s "
          "| inference s | total s | peak GiB |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['ha']:g} | {r['mode']} | {r['nodes']} | {r['points']:,} | {r['tiles']} "
              f"| {r['grid']:.1f} | {r['outliers']:.1f} | {r['smoothing']:.1f} "
              f"| {r['inference']:.1f} | {r['total']:.1f} | {r['peak_gib']:.2f} |")
    print()
    for mode in ("untiled", "tiled"):
        series = [r for r in rows if r["mode"] == mode]
        for a, b in zip(series, series[1:]):
            print(f"{mode}: area x{b['ha'] / a['ha']:.1f} -> time x{b['total'] / a['total']:.2f}, "
                  f"peak memory x{b['peak_gib'] / a['peak_gib']:.2f}")


if __name__ == "__main__":
    main()
