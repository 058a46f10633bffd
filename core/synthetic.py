"""Synthetic two-epoch scenes: farmland over a mining basin, as UAV clouds.

A scene is gently sloped terrain with microrelief; epoch 2 is lowered by a
mining basin with a Knothe-type influence profile. Photogrammetric points lie
on the ground on bare soil and on the canopy in crop fields, except where the
ground shows through, and there are holes where image matching failed. The
true ground and true displacement of every node are known.

Everything is vectorised and deterministic for a seed.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from pyproj import CRS

from core.errors import OutputError, ParameterError


@dataclass(frozen=True)
class SceneSpec:
    """Parameters of a synthetic scene.

    Attributes
    ----------
    seed : int
        Random seed; equal specs give identical scenes.
    size : float
        Side of the square region polygon (m).
    margin : float
        Data beyond the region on every side (m), for the processing windows.
    origin : (float, float)
        South-west corner of the region (EPSG:2180 coordinates by default).
    crs : str
        CRS written into the files.
    density : float
        Mean points per m² per epoch.
    base_elevation : float
        Terrain elevation at the origin (m).
    slope : (float, float)
        Terrain gradient in x and y (m/m).
    microrelief : float
        Amplitude of short-wave terrain undulation (m).
    basin_depth : float
        Maximum subsidence of epoch 2 (m, positive down).
    basin_radius : float
        Radius of main influence of the basin (m).
    noise : float
        Standard deviation of point noise on bare ground (m).
    crop_fraction : float
        Share of the area under crop (a band of fields through the scene).
    crop_height : (float, float)
        Canopy height in epoch 1 and epoch 2 (m).
    ground_visible : float
        Probability that a point in a crop field reaches the ground.
    hole_fraction : float
        Share of the area without points (matching failures).
    """

    seed: int = 0
    size: float = 40.0
    margin: float = 12.0
    origin: tuple[float, float] = (566_000.0, 244_000.0)
    crs: str = "EPSG:2180"
    density: float = 800.0
    base_elevation: float = 250.0
    slope: tuple[float, float] = (0.010, -0.006)
    microrelief: float = 0.03
    basin_depth: float = 0.8
    basin_radius: float = 30.0
    noise: float = 0.02
    crop_fraction: float = 0.4
    crop_height: tuple[float, float] = (0.10, 0.60)
    ground_visible: float = 0.15
    hole_fraction: float = 0.03

    def __post_init__(self) -> None:
        for name in ("size", "density", "basin_radius"):
            if not getattr(self, name) > 0:
                raise ParameterError(f"{name} must be positive, got {getattr(self, name)!r}")
        for name in ("crop_fraction", "ground_visible", "hole_fraction"):
            if not 0 <= getattr(self, name) <= 1:
                raise ParameterError(f"{name} must be in [0, 1], got {getattr(self, name)!r}")

    @property
    def centre(self) -> tuple[float, float]:
        """Centre of the region, where the basin is deepest."""
        return (self.origin[0] + self.size / 2, self.origin[1] + self.size / 2)

    @property
    def region_wkt(self) -> str:
        """The square region polygon as WKT."""
        x0, y0 = self.origin
        x1, y1 = x0 + self.size, y0 + self.size
        return f"POLYGON (({x0} {y0}, {x1} {y0}, {x1} {y1}, {x0} {y1}, {x0} {y0}))"


def ground(spec: SceneSpec, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """True epoch-1 ground elevation at ``(x, y)``."""
    dx, dy = x - spec.origin[0], y - spec.origin[1]
    relief = spec.microrelief * (np.sin(dx / 3.1) * np.cos(dy / 4.3) + 0.5 * np.sin(dx / 0.9 + dy / 1.7))
    return spec.base_elevation + spec.slope[0] * dx + spec.slope[1] * dy + relief


def subsidence(spec: SceneSpec, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """True vertical displacement (negative down) of epoch 2 at ``(x, y)``.

    Knothe's influence function for a point-like extraction:
    ``w(r) = -W exp(-π r² / R²)``.
    """
    cx, cy = spec.centre
    r2 = (x - cx) ** 2 + (y - cy) ** 2
    return -spec.basin_depth * np.exp(-np.pi * r2 / spec.basin_radius ** 2)


def _in_crop(spec: SceneSpec, x: np.ndarray) -> np.ndarray:
    """Crop fields: a band across the scene covering ``crop_fraction`` of its width."""
    width = spec.size + 2 * spec.margin
    start = spec.origin[0] - spec.margin + 0.5 * (1 - spec.crop_fraction) * width
    return (x >= start) & (x < start + spec.crop_fraction * width)


def epoch_points(spec: SceneSpec, epoch: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points ``(x, y, z)`` of epoch 1 or 2."""
    if epoch not in (1, 2):
        raise ParameterError(f"epoch must be 1 or 2, got {epoch!r}")
    rng = np.random.default_rng([spec.seed, epoch])
    side = spec.size + 2 * spec.margin
    n = rng.poisson(spec.density * side * side)
    x = spec.origin[0] - spec.margin + rng.random(n) * side
    y = spec.origin[1] - spec.margin + rng.random(n) * side
    # Holes are discs at random places; a different set in each epoch.
    n_holes = max(1, int(spec.hole_fraction * side * side / (np.pi * 1.5 ** 2)))
    hx = spec.origin[0] - spec.margin + rng.random(n_holes) * side
    hy = spec.origin[1] - spec.margin + rng.random(n_holes) * side
    keep = np.ones(n, dtype=bool)
    for cx, cy in zip(hx, hy):  # a few dozen discs: the loop is over holes, not points
        keep &= (x - cx) ** 2 + (y - cy) ** 2 > 1.5 ** 2
    x, y = x[keep], y[keep]
    z = ground(spec, x, y)
    if epoch == 2:
        z = z + subsidence(spec, x, y)
    crop = _in_crop(spec, x)
    height = spec.crop_height[epoch - 1]
    on_canopy = crop & (rng.random(x.size) >= spec.ground_visible)
    canopy = height * (0.7 + 0.3 * rng.random(x.size))
    z = z + np.where(on_canopy, canopy, 0.0)
    sigma = spec.noise + np.where(on_canopy, 0.1 * height, 0.0)
    z = z + rng.normal(0.0, 1.0, x.size) * sigma
    return x, y, z


def write_las(path: Path, x: np.ndarray, y: np.ndarray, z: np.ndarray, crs: str | CRS | None,
              classification: np.ndarray | None = None) -> None:
    """Write points as LAS 1.4 (point format 6, mm scale); ``.laz`` compresses."""
    import laspy

    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales = np.array([0.001, 0.001, 0.001])
    header.offsets = np.floor([x.min(), y.min(), z.min()]) if x.size else np.zeros(3)
    if crs is not None:
        header.add_crs(CRS.from_user_input(crs))
    las = laspy.LasData(header)
    las.x, las.y, las.z = x, y, z
    if classification is not None:
        las.classification = classification
    las.write(str(path))


def write_scene(folder: Path, spec: SceneSpec, compress: bool = True) -> dict[str, Path]:
    """Write both epochs, the region and the truth of ``spec`` into ``folder``.

    Returns the paths under the keys ``epoch1``, ``epoch2``, ``region`` and
    ``truth`` (a JSON with the spec, for evaluation).
    """
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"{folder}: cannot create scene folder ({exc.strerror})") from None
    ext = "laz" if compress else "las"
    paths = {"epoch1": folder / f"epoch1.{ext}", "epoch2": folder / f"epoch2.{ext}",
             "region": folder / "region.geojson", "truth": folder / "truth.json"}
    for epoch in (1, 2):
        write_las(paths[f"epoch{epoch}"], *epoch_points(spec, epoch), spec.crs)
    x0, y0 = spec.origin
    ring = [[x0, y0], [x0 + spec.size, y0], [x0 + spec.size, y0 + spec.size],
            [x0, y0 + spec.size], [x0, y0]]
    epsg = CRS.from_user_input(spec.crs).to_epsg()
    region = {"type": "FeatureCollection",
              "crs": {"type": "name", "properties": {"name": f"urn:ogc:def:crs:EPSG::{epsg}"}},
              "features": [{"type": "Feature", "properties": {"name": "synthetic region"},
                            "geometry": {"type": "Polygon", "coordinates": [ring]}}]}
    paths["region"].write_text(json.dumps(region), encoding="utf-8")
    paths["truth"].write_text(json.dumps({"spec": asdict(spec)}, indent=2), encoding="utf-8")
    return paths
