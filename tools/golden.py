"""Golden outputs that prove a refactoring changed no result.

``python tools/golden.py write DIR`` runs a fixed set of jobs and keeps their
outputs in ``DIR``; ``python tools/golden.py check DIR`` runs them again in a
temporary folder and fails, naming the first differing file, unless every
output is identical: CSV and Markdown text byte for byte (timings and paths
excepted, which no refactoring can keep), GeoTIFF bands and training images
bit for bit, ``NaN`` where ``NaN``.

The jobs: the demo (U-Net and no filtering), a tiled U-Net run with dense
mode, ``compare`` with every method, a synthetic training image and a real
(ALS-referenced) training image.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
#: Output suffixes compared as text and as arrays.
TEXT = {".csv", ".md"}
ARRAYS = {".tif", ".npz"}


def _cli(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "app.cli", *args, "-q"], cwd=ROOT, check=True)


def _training_images(out: Path) -> None:
    """A synthetic scene's training image and an ALS-referenced one of the same cloud."""
    import laspy
    from pyproj import CRS

    from core.config import PipelineConfig
    from core.synthetic import Scene, SceneSpec
    from core.targets import TargetConfig, TargetSet, check_set, set_images
    from core.training import image_from_scene

    config = PipelineConfig()
    spec = SceneSpec.random(3, size=24.0, margin=2.0)
    synthetic = image_from_scene(spec, 1, config)
    scene = Scene(spec)
    x, y, z = scene.points(1)
    folder = out / "real_set"
    folder.mkdir()
    for name, (px, py, pz) in (("uav.las", (x, y, z)), ("als.las", _als(scene, spec))):
        header = laspy.LasHeader(point_format=1, version="1.2")
        header.scales, header.offsets = [0.001] * 3, [float(np.floor(px.min())),
                                                      float(np.floor(py.min())), 0.0]
        header.add_crs(CRS.from_user_input(spec.crs))
        las = laspy.LasData(header)
        las.x, las.y, las.z = px, py, pz
        las.classification = np.full(px.size, 2, np.uint8)
        las.write(folder / name)
    targets = TargetConfig(tile_size=14.0)
    real = set_images(check_set(TargetSet(folder / "uav.las", folder / "als.las"), config,
                                targets), config, targets)
    arrays = {"synthetic_hdgauss": synthetic.hdgauss, "synthetic_target": synthetic.target}
    for i, im in enumerate(real.images):
        arrays[f"real{i}_hdgauss"], arrays[f"real{i}_target"] = im.hdgauss, im.target
    np.savez(out / "training_images.npz", **arrays)
    shutil.rmtree(folder)


def _als(scene, spec):
    rng = np.random.default_rng(11)
    x0, y0, x1, y1 = spec.bounds
    x, y = rng.uniform(x0 - 2, x1 + 2, 4000), rng.uniform(y0 - 2, y1 + 2, 4000)
    return x, y, scene.ground(x, y, 1)


def produce(out: Path) -> None:
    """Run every job, writing its outputs under ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    _cli("demo", "--out", str(out / "demo"), "--size", "24")
    scene = out / "demo" / "scene"
    epochs = [str(scene / "epoch1.laz"), str(scene / "epoch2.laz")]
    region = str(scene / "region.geojson")
    _cli("run", *epochs, "--region", region, "--out", str(out / "tiled"), "--tile-size", "12",
         "--workers", "1", "--dense", "2", "--spacing", "4")
    _cli("synth", "--out", str(out / "small"), "--seed", "5", "--size", "12", "--margin", "3",
         "--random", "--spacing", "4")
    small = out / "small"
    _cli("compare", str(small / "epoch1.laz"), str(small / "epoch2.laz"), "--region",
         str(small / "region.geojson"), "--reference", str(small / "truth.csv"), "--spacing",
         "4", "--workers", "1", "--out", str(out / "compare"))
    _training_images(out)


def _arrays(path: Path) -> dict[str, np.ndarray]:
    if path.suffix == ".npz":
        with np.load(path) as f:
            return {k: f[k] for k in f.files}
    import rasterio

    with rasterio.open(path) as src:
        return {"bands": src.read(), "transform": np.array(src.transform),
                "crs": np.array(str(src.crs))}


def _same(a: Path, b: Path) -> str | None:
    if a.suffix in TEXT:
        return None if a.read_bytes() == b.read_bytes() else "text differs"
    xa, xb = _arrays(a), _arrays(b)
    if xa.keys() != xb.keys():
        return f"arrays {sorted(xa)} against {sorted(xb)}"
    for k in xa:
        if xa[k].shape != xb[k].shape or not np.array_equal(xa[k], xb[k],
                                                            equal_nan=xa[k].dtype.kind == "f"):
            return f"array {k} differs"
    return None


def compared(folder: Path) -> list[Path]:
    """The outputs of ``folder`` that a check compares (relative paths)."""
    return sorted(p.relative_to(folder) for p in folder.rglob("*")
                  if p.suffix in TEXT | ARRAYS and p.name != "timings.csv")


def check(golden: Path) -> int:
    """Compare a fresh run against ``golden``; 0 when identical.

    On a difference the fresh outputs stay in ``DIR-fresh`` beside the goldens.
    """
    with tempfile.TemporaryDirectory(prefix="golden-") as tmp:
        fresh = Path(tmp)
        produce(fresh)
        want, got = compared(golden), compared(fresh)
        problems = ([f"different outputs: {sorted(set(want) ^ set(got))}"] if want != got else
                    [f"{rel}: {p}" for rel in want if (p := _same(golden / rel, fresh / rel))])
        if problems:
            kept = golden.with_name(golden.name + "-fresh")
            shutil.rmtree(kept, ignore_errors=True)
            shutil.copytree(fresh, kept)
            print("\n".join(problems) + f"\nfresh outputs in {kept}")
            return 1
    print(f"{len(want)} outputs identical")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point: ``write DIR`` or ``check DIR``."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("action", choices=("write", "check"))
    p.add_argument("folder", type=Path)
    args = p.parse_args(argv)
    if args.action == "write":
        produce(args.folder)
        print(f"{len(compared(args.folder))} outputs in {args.folder}")
        return 0
    return check(args.folder)


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    sys.exit(main())
