"""Region polygon and node grid (paper, 2.1.4).

The region is read from GeoJSON, WKT, a shapefile or a GeoPackage and brought
into the working CRS. Nodes form a regular lattice ``origin + k * spacing``
and are kept where they fall inside (or on the edge of) the region. Each node
owns the square of ``output_cells`` × ``output_cells`` ``uni`` cells centred on
it (1 m × 1 m); :class:`NodeSquares` maps nodes to those cells.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import shapely
from pyproj import CRS
from pyproj.exceptions import CRSError as PyprojCRSError
from shapely.geometry.base import BaseGeometry

from core.crs import transformer
from core.config import PipelineConfig
from core.errors import CRSError, MissingFileError, ParameterError, RegionError
from core.grid import GridSpec

log = logging.getLogger(__name__)

_WKT_PREFIXES = ("POLYGON", "MULTIPOLYGON", "GEOMETRYCOLLECTION")
_OGR_SUFFIXES = (".shp", ".gpkg", ".fgb", ".gml", ".kml")
#: Largest node count a single run accepts; beyond it the spacing is surely a typo.
MAX_NODES = 5_000_000


@dataclass(frozen=True)
class Region:
    """The area of interest, in the working CRS.

    Attributes
    ----------
    geometry : shapely Polygon or MultiPolygon
        Valid, non-empty polygonal geometry.
    crs : pyproj.CRS or None
        The working CRS the geometry is expressed in.
    source : str
        Where it came from (path, or ``"WKT"`` for an inline string).
    warnings : tuple of str
        Repairs and assumptions made while reading.
    """

    geometry: BaseGeometry
    crs: CRS | None
    source: str
    warnings: tuple[str, ...] = ()

    @property
    def area(self) -> float:
        """Area in CRS units squared (m²)."""
        return float(self.geometry.area)


def _parse_crs(value, what: str) -> CRS:
    try:
        return CRS.from_user_input(value)
    except PyprojCRSError as exc:
        raise CRSError(f"{what}: cannot interpret CRS {value!r} ({exc})") from None


def _geojson_geometry(data: dict, source: str) -> tuple[BaseGeometry, CRS | None]:
    """Polygonal union of a GeoJSON object and its legacy ``crs`` member, if any."""
    crs = None
    named = (data.get("crs") or {}).get("properties", {}).get("name")
    if named:
        crs = _parse_crs(named, source)
    kind = data.get("type")
    if kind == "FeatureCollection":
        geoms = [f.get("geometry") for f in data.get("features", [])]
    elif kind == "Feature":
        geoms = [data.get("geometry")]
    elif kind is not None:
        geoms = [data]
    else:
        raise RegionError(f"{source}: not a GeoJSON object (no 'type' member)")
    shapes = []
    for g in geoms:
        if not g:
            continue
        try:
            shapes.append(shapely.geometry.shape(g))
        except (ValueError, TypeError, AttributeError, KeyError) as exc:
            raise RegionError(f"{source}: unreadable GeoJSON geometry ({exc})") from None
    if not shapes:
        raise RegionError(f"{source}: the GeoJSON holds no geometry")
    return shapely.union_all(shapes), crs


def _read_ogr(path: Path) -> tuple[BaseGeometry, CRS | None]:
    import pyogrio  # optional heavy import, only for OGR formats

    try:
        meta, _, wkb, _ = pyogrio.raw.read(path, read_geometry=True)
    except Exception as exc:  # pyogrio raises its own DataSourceError family and OSError
        raise RegionError(f"{path}: cannot read region layer ({exc})") from None
    geoms = [g for g in shapely.from_wkb(wkb) if g is not None]
    if not geoms:
        raise RegionError(f"{path}: the layer holds no geometry")
    crs = _parse_crs(meta["crs"], str(path)) if meta.get("crs") else None
    return shapely.union_all(geoms), crs


def _looks_geographic(geom: BaseGeometry) -> bool:
    xmin, ymin, xmax, ymax = geom.bounds
    return -180 <= xmin <= xmax <= 180 and -90 <= ymin <= ymax <= 90


def _polygonal(geom: BaseGeometry, source: str, warnings: list[str]) -> BaseGeometry:
    """Repair invalid geometry, keep its polygonal part, refuse when nothing is left."""
    if geom.is_empty:
        raise RegionError(f"{source}: the region polygon is empty")
    if not geom.is_valid:
        reason = shapely.is_valid_reason(geom)
        geom = shapely.make_valid(geom)
        msg = f"{source}: region polygon was invalid ({reason}); repaired with make_valid"
        warnings.append(msg)
        log.warning(msg)
    parts = [g for g in shapely.get_parts(geom) if g.geom_type in ("Polygon", "MultiPolygon")]
    poly = shapely.union_all(parts) if parts else shapely.Polygon()
    if poly.is_empty or poly.area <= 0:
        raise RegionError(f"{source}: the region has no area (got {geom.geom_type})")
    return poly


def read_region(source: str | Path, target_crs: CRS | None,
                region_crs: str | CRS | None = None) -> Region:
    """Read a region polygon and express it in the working CRS.

    Parameters
    ----------
    source : str or Path
        A GeoJSON (``.geojson``/``.json``), WKT (``.wkt``/``.txt``), shapefile or
        GeoPackage path, or an inline WKT string starting with ``POLYGON``.
    target_crs : pyproj.CRS or None
        The working CRS of the epochs.
    region_crs : str or pyproj.CRS, optional
        The polygon's CRS when the file does not say (overrides the file).

    Returns
    -------
    Region

    Raises
    ------
    RegionError
        Unreadable, empty or area-less geometry.
    CRSError
        The polygon's CRS cannot be brought into ``target_crs``.
    """
    warnings: list[str] = []
    is_geojson = False
    text = str(source).strip()
    if text.upper().startswith(_WKT_PREFIXES):
        label = "WKT"
        try:
            geom, crs = shapely.from_wkt(text), None
        except shapely.errors.GEOSException as exc:
            raise RegionError(f"region WKT is unreadable ({exc})") from None
    else:
        path = Path(source)
        label = str(path)
        if not path.exists():
            raise MissingFileError(f"{path}: region file does not exist")
        if path.suffix.lower() in _OGR_SUFFIXES:
            geom, crs = _read_ogr(path)
        else:
            try:
                content = path.read_text(encoding="utf-8-sig")
            except (OSError, UnicodeDecodeError) as exc:
                raise RegionError(f"{path}: cannot read region file ({exc})") from None
            stripped = content.lstrip()
            if stripped.startswith("{"):
                is_geojson = True
                try:
                    geom, crs = _geojson_geometry(json.loads(content), label)
                except json.JSONDecodeError as exc:
                    raise RegionError(f"{path}: invalid GeoJSON ({exc})") from None
            elif stripped.upper().startswith(_WKT_PREFIXES):
                try:
                    geom, crs = shapely.from_wkt(stripped), None
                except shapely.errors.GEOSException as exc:
                    raise RegionError(f"{path}: unreadable WKT ({exc})") from None
            else:
                raise RegionError(
                    f"{path}: expected GeoJSON, WKT, a shapefile or a GeoPackage")
    if region_crs is not None:
        crs = _parse_crs(region_crs, label)
    geom = _polygonal(geom, label, warnings)
    if is_geojson and crs is None and target_crs is not None and target_crs.is_projected \
            and _looks_geographic(geom):
        # RFC 7946 GeoJSON is lon/lat by definition; older files state their CRS instead.
        crs = CRS.from_epsg(4326)
        msg = f"{label}: polygon carries no CRS and its coordinates look like lon/lat; read as EPSG:4326"
        warnings.append(msg)
        log.warning(msg)
    to_target = (transformer(crs, target_crs, label)
                 if crs is not None and target_crs is not None else None)
    if to_target is not None:
        geom = shapely.transform(geom, lambda xy: np.column_stack(
            to_target.transform(xy[:, 0], xy[:, 1])))
        if not np.all(np.isfinite(geom.bounds)):
            raise CRSError(f"{label}: the polygon cannot be transformed from "
                           f"{crs.to_string()} to {target_crs.to_string()}")
        geom = _polygonal(geom, label, warnings)
    elif crs is None and target_crs is not None:
        msg = f"{label}: polygon carries no CRS; assumed to be in the epochs' CRS"
        warnings.append(msg)
        log.warning(msg)
    return Region(geom, target_crs, label, tuple(warnings))


def region_geojson(geometry: BaseGeometry, crs: CRS | None, properties: dict) -> dict:
    """A region as a GeoJSON FeatureCollection that :func:`read_region` reads back.

    An EPSG CRS is named in the legacy ``crs`` member, as QGIS writes it, so the
    projected coordinates are not taken for RFC 7946 lon/lat.
    """
    from core.crs import epsg_code

    data = {"type": "FeatureCollection",
            "features": [{"type": "Feature", "properties": properties,
                          "geometry": shapely.geometry.mapping(geometry)}]}
    code = epsg_code(crs) if crs is not None else None
    if code is not None:
        data["crs"] = {"type": "name", "properties": {"name": f"urn:ogc:def:crs:EPSG::{code}"}}
    return data


@dataclass(frozen=True)
class NodeGrid:
    """Nodes of a regular lattice inside a region.

    ``x = origin_x + ix * spacing`` and ``y = origin_y + iy * spacing``. The id
    ``"{ix}_{iy}"`` depends only on the lattice, so a node keeps its id when the
    polygon changes.
    """

    ix: np.ndarray
    iy: np.ndarray
    spacing: float
    origin: tuple[float, float]
    crs: CRS | None

    @property
    def x(self) -> np.ndarray:
        """Easting of each node."""
        return self.origin[0] + self.ix * self.spacing

    @property
    def y(self) -> np.ndarray:
        """Northing of each node."""
        return self.origin[1] + self.iy * self.spacing

    @property
    def ids(self) -> np.ndarray:
        """Stable string id of each node."""
        return np.char.add(np.char.add(self.ix.astype(str), "_"), self.iy.astype(str))

    def __len__(self) -> int:
        return int(self.ix.size)


def make_nodes(region: Region, config: PipelineConfig) -> NodeGrid:
    """Lattice nodes inside ``region``, ordered north to south, then west to east.

    Raises
    ------
    ParameterError
        The spacing is smaller than a node square, or gives absurdly many nodes.
    RegionError
        No node falls inside the region.
    """
    s = config.node_spacing
    if s < config.square_size:
        raise ParameterError(
            f"node spacing {s} m is smaller than the {config.square_size} m node square; "
            "squares would overlap")
    ox, oy = config.node_origin
    xmin, ymin, xmax, ymax = region.geometry.bounds
    ix = np.arange(np.ceil((xmin - ox) / s), np.floor((xmax - ox) / s) + 1, dtype=np.int64)
    iy = np.arange(np.floor((ymax - oy) / s), np.ceil((ymin - oy) / s) - 1, -1, dtype=np.int64)
    if ix.size * iy.size > MAX_NODES:
        raise ParameterError(
            f"a {s} m node spacing gives {ix.size * iy.size} candidate nodes over the region; "
            f"at most {MAX_NODES} are supported")
    gx, gy = np.meshgrid(ix, iy)
    gx, gy = gx.ravel(), gy.ravel()
    inside = shapely.intersects_xy(region.geometry, ox + gx * s, oy + gy * s)
    if not inside.any():
        raise RegionError(
            f"{region.source}: no node of the {s} m grid falls inside the region "
            f"(area {region.area:.1f} m²)")
    return NodeGrid(gx[inside], gy[inside], s, (ox, oy), region.crs)


@dataclass(frozen=True)
class NodeSquares:
    """The ``uni`` cells of each node's square and patch on a raster grid.

    Attributes
    ----------
    grid : GridSpec
        The ``uni`` raster grid.
    row, col : ndarray of int
        Array index of the cell just south-east of each node: nodes sit on
        cell corners, and this cell's north-west corner is the node. Windows
        of even side ``2k`` span ``k`` cells on each side of the node.
    half : int
        Half the square side in cells (10).
    fits : ndarray of bool
        Nodes whose whole network patch lies on the grid. The grid is cut to
        the data, so the others lie outside it and are never evaluated.
    """

    grid: GridSpec
    row: np.ndarray
    col: np.ndarray
    half: int
    fits: np.ndarray

    @classmethod
    def of(cls, nodes: NodeGrid, grid: GridSpec, config: PipelineConfig) -> NodeSquares:
        """Locate the squares of ``nodes`` on ``grid``."""
        # Nodes sit on cell corners, so rounding (not flooring) recovers the corner exactly.
        col = np.rint(nodes.x / grid.res).astype(np.int64) - grid.col0
        row = grid.row0 - (np.rint(nodes.y / grid.res).astype(np.int64) - 1)
        reach = config.patch_cells // 2
        fits = (row - reach >= 0) & (row + reach <= grid.nrows) \
            & (col - reach >= 0) & (col + reach <= grid.ncols)
        return cls(grid, row, col, config.output_cells // 2, fits)

    def window_index(self, size: int, which: np.ndarray | None = None
                     ) -> tuple[np.ndarray, np.ndarray]:
        """Index arrays ``(rows, cols)`` of shape ``(n, size, size)`` centred on nodes.

        ``which`` (indices or a mask) selects nodes; they must fit the grid.
        """
        row = self.row if which is None else self.row[which]
        col = self.col if which is None else self.col[which]
        k = np.arange(size) - size // 2
        return row[:, None, None] + k[None, :, None], col[:, None, None] + k[None, None, :]

    def take(self, values: np.ndarray, fill) -> np.ndarray:
        """Each node's square of ``values`` as an ``(n, side*side)`` array.

        Rows of nodes that do not fit the grid hold ``fill``.
        """
        side = 2 * self.half
        out = np.full((len(self.row), side * side), fill, dtype=values.dtype)
        rows, cols = self.window_index(side, self.fits)
        out[self.fits] = values[rows, cols].reshape(-1, side * side)
        return out

    def owner(self) -> np.ndarray:
        """Raster of the node index owning each cell (``-1`` outside all squares)."""
        owner = np.full(self.grid.shape, -1, dtype=np.int32)
        rows, cols = self.window_index(2 * self.half, self.fits)
        owner[rows, cols] = np.flatnonzero(self.fits)[:, None, None]
        return owner
