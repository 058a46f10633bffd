"""Outputs of a run: node CSV, displacement GeoTIFF and the run record.

All files of a run are first written under temporary names in the output
folder and renamed into place only when every one of them is complete, so a
failed or cancelled run leaves no partial output. Existing outputs are never
replaced unless the caller asks to overwrite.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import os
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
from pyproj import CRS

from core.displacement import Displacement
from core.errors import OutputError
from core.grid import Raster

CSV_NAME = "displacement.csv"
TIFF_NAME = "displacement.tif"
#: Dense mode's displacement raster (R × R blocks); written only when asked for.
DENSE_TIFF_NAME = "displacement_dense.tif"
RECORD_NAME = "run.json"
OUTPUT_NAMES = (CSV_NAME, TIFF_NAME, RECORD_NAME)

#: GeoTIFF nodata for undetermined nodes; far outside any real displacement.
TIFF_NODATA = -9999.0

CSV_COLUMNS = ("node_id", "x", "y", "z1_m", "z2_m", "dz_m", "u1_m", "u2_m",
               "cells1", "cells2", "used1", "used2", "status", "uncertainty")


def check_outputs(out_dir: Path, overwrite: bool, names=OUTPUT_NAMES) -> None:
    """Refuse early when outputs exist (without ``overwrite``) or the folder is unusable."""
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise OutputError(f"{out_dir}: output path exists and is not a folder")
    if not overwrite:
        existing = [n for n in names if (out_dir / n).exists()]
        if existing:
            raise OutputError(
                f"{out_dir}: {', '.join(existing)} already exist(s); pass --overwrite to "
                "replace them")


def _fmt(values: np.ndarray, decimals: int) -> list[str]:
    """Fixed-point text with ``.`` as separator, empty for NaN."""
    return ["" if not math.isfinite(v) else f"{v:.{decimals}f}" for v in values.tolist()]


def uncertainty_kind(result: Displacement) -> str:
    """What ``u1_m``/``u2_m`` are: ``aleatoric+tta`` (or ``+tta4``), ``aleatoric``, or ``""``.

    The empty string is for methods without an uncertainty.
    """
    if result.predictions is None:
        return ""
    mode = result.config.epistemic
    return "aleatoric" if mode == "none" else f"aleatoric+{mode}"


def write_csv(path: Path, result: Displacement,
              extra_columns: dict[str, list[str]] | None = None) -> None:
    """Write one row per node (metres, ``.`` decimals, empty fields when undetermined).

    The last of :data:`CSV_COLUMNS` says which uncertainty ``u1_m``/``u2_m``
    carry (see :func:`uncertainty_kind`); ``extra_columns`` (name → one text
    per node, e.g. a reference's errors) follow it.
    """
    nodes = result.nodes
    extra = dict(extra_columns or {})
    for name, values in extra.items():
        if name in CSV_COLUMNS or len(values) != len(nodes):
            raise ValueError(f"extra column {name!r} clashes with a column or does not have "
                             f"one value per node ({len(values)} for {len(nodes)})")
    columns = [nodes.ids.tolist(), _fmt(nodes.x, 3), _fmt(nodes.y, 3),
               _fmt(result.z1, 4), _fmt(result.z2, 4), _fmt(result.dz, 4),
               _fmt(result.u1, 4), _fmt(result.u2, 4),
               result.cells1.tolist(), result.cells2.tolist(),
               result.used1.tolist(), result.used2.tolist(), result.status.tolist(),
               [uncertainty_kind(result)] * len(nodes), *extra.values()]
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow((*CSV_COLUMNS, *extra))
    writer.writerows(zip(*columns))
    Path(path).write_text(buf.getvalue(), encoding="utf-8")


def node_raster(result: Displacement) -> tuple[np.ndarray, tuple[float, ...]]:
    """``dz`` on the node lattice, one pixel per node centred on it.

    Returns the float32 array (``NaN`` where undetermined or no node) and the
    GDAL geotransform-ordered affine coefficients ``(a, b, c, d, e, f)``.
    """
    nodes = result.nodes
    s = nodes.spacing
    ix0, iy1 = int(nodes.ix.min()), int(nodes.iy.max())
    ncols = int(nodes.ix.max()) - ix0 + 1
    nrows = iy1 - int(nodes.iy.min()) + 1
    band = np.full((nrows, ncols), np.nan, dtype=np.float32)
    band[iy1 - nodes.iy, nodes.ix - ix0] = result.dz
    ox, oy = nodes.origin
    return band, (s, 0.0, ox + (ix0 - 0.5) * s, 0.0, -s, oy + (iy1 + 0.5) * s)


def write_geotiff(path: Path, result: Displacement, crs: CRS | None) -> None:
    """Write ``dz`` at the node spacing as a single-band float32 GeoTIFF."""
    from affine import Affine

    band, coeffs = node_raster(result)
    _write_dz_band(path, band, Affine(*coeffs), crs)


def write_raster_geotiff(path: Path, dz: Raster) -> None:
    """Write a ``dz`` raster (e.g. dense mode's) as a single-band float32 GeoTIFF.

    The file carries the raster's grid transform and CRS; ``NaN`` cells are
    written as :data:`TIFF_NODATA`.
    """
    _write_dz_band(path, np.asarray(dz.values, dtype=np.float32), dz.grid.transform,
                   dz.grid.crs)


def _write_dz_band(path: Path, band: np.ndarray, transform, crs: CRS | None) -> None:
    """Write a float32 ``dz`` band with nodata, CRS and transform."""
    import rasterio
    from rasterio.crs import CRS as RioCRS

    band = np.where(np.isfinite(band), band, np.float32(TIFF_NODATA))
    rio_crs = None
    if crs is not None:
        epsg = crs.to_epsg()
        rio_crs = RioCRS.from_epsg(epsg) if epsg else RioCRS.from_wkt(crs.to_wkt())
    profile = dict(driver="GTiff", width=band.shape[1], height=band.shape[0], count=1,
                   dtype="float32", nodata=TIFF_NODATA, crs=rio_crs,
                   transform=transform, compress="deflate")
    with rasterio.open(path, "w", **profile) as dst:
        dst.write(band, 1)
        dst.set_band_description(1, "dz_m")
        dst.update_tags(1, units="metre", quantity="vertical displacement, epoch 2 - epoch 1")


def _jsonable(value):
    """Replace non-finite floats by ``None`` and numpy scalars by Python ones."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_record(path: Path, record: dict) -> None:
    """Write the run record as indented JSON."""
    text = json.dumps(_jsonable(record), indent=2, allow_nan=False)
    Path(path).write_text(text + "\n", encoding="utf-8")


def _file_mode() -> int:
    """Permissions a new file gets under the process's umask (0o644 under 022)."""
    try:
        # Linux states the umask; reading it does not change it under other threads.
        with open("/proc/self/status", encoding="ascii") as f:
            umask = next(int(line.split()[1], 8) for line in f if line.startswith("Umask:"))
    except (OSError, StopIteration, ValueError):
        umask = os.umask(0o022)
        os.umask(umask)
    return 0o666 & ~umask


def write_atomically(out_dir: Path, writers: dict[str, Callable[[Path], None]],
                     overwrite: bool) -> list[Path]:
    """Run each ``writers[name](tmp_path)``, then move every file into ``out_dir``.

    Nothing appears under its final name unless all writers succeed. Folders
    created here (``out_dir`` and any missing parents) are removed again when
    they do not.
    """
    out_dir = Path(out_dir)
    check_outputs(out_dir, overwrite, tuple(writers))
    # Deepest first, up to the first folder that exists.
    created = [p for p in (out_dir, *out_dir.parents) if not p.exists()]
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"{out_dir}: cannot create output folder ({exc.strerror})") from None
    staged: list[tuple[Path, Path]] = []
    try:
        for name, write in writers.items():
            fd, tmp = tempfile.mkstemp(prefix=f".{name}.", suffix=".partial", dir=out_dir)
            os.close(fd)
            staged.append((Path(tmp), out_dir / name))
            write(Path(tmp))
        mode = _file_mode()
        for tmp, final in staged:
            # mkstemp makes private files; outputs get the usual rights for new files.
            os.chmod(tmp, mode)
            os.replace(tmp, final)
    except BaseException as exc:
        for tmp, _ in staged:
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
        for folder in created:
            with contextlib.suppress(OSError):
                folder.rmdir()
        if isinstance(exc, OSError) and not isinstance(exc, OutputError):
            raise OutputError(f"{out_dir}: cannot write outputs ({exc})") from None
        raise
    return [final for _, final in staged]


def write_outputs(out_dir: Path, result: Displacement, crs: CRS | None, record: dict,
                  overwrite: bool = False, dense: Raster | None = None,
                  extra_columns: dict[str, list[str]] | None = None) -> list[Path]:
    """Write ``displacement.csv``, ``displacement.tif`` and ``run.json`` atomically.

    A dense-mode ``dz`` raster, if given, goes to :data:`DENSE_TIFF_NAME` in the same group;
    ``extra_columns`` are added to the CSV (see :func:`write_csv`).
    """
    writers = {
        CSV_NAME: lambda p: write_csv(p, result, extra_columns),
        TIFF_NAME: lambda p: write_geotiff(p, result, crs),
    }
    if dense is not None:
        writers[DENSE_TIFF_NAME] = lambda p: write_raster_geotiff(p, dense)
    writers[RECORD_NAME] = lambda p: write_record(p, record)
    return write_atomically(out_dir, writers, overwrite)
