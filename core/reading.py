"""Reading LAS/LAZ point clouds: header checks, CRS, and streamed, clipped points.

:func:`inspect_cloud` reads only a file's header (point count, CRS, Z unit,
bounds, date); :func:`reconcile_crs` decides in which CRS two epochs are
compared; :func:`extent_in` gives a header extent in that CRS;
:func:`read_points` streams a cloud's points in chunks, in metres,
clipped to a box and reprojected when needed, so that nothing ever holds all
points of a file in memory; :func:`read_records` streams the stored integer
X/Y instead, for callers that bin points without reprojection. In a COPC file
(a LAZ whose chunks are the nodes of an octree) a read with a box decodes only
the nodes that overlap the box.

The format is laspy's (LAZ through lazrs). Before laspy sees a file, a few
fixed header fields are checked by hand: laspy trusts the header and hangs on
an absurd VLR count, and silently reads fewer points from a truncated file.
Every failure becomes one of :mod:`core.errors`' classes with a one-line
message naming the file.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import logging
import math
import stat
import struct
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import laspy
import numpy as np
from laspy.copc import Bounds, CopcInfoVlr, load_octree_for_query
from laspy.vlrs.known import GeoKeyDirectoryVlr, WktCoordinateSystemVlr
from pyproj import CRS, Transformer
from pyproj.exceptions import ProjError

from core.config import is_count
from core.crs import describe, epsg_code, resolve_cloud_crs, same_horizontal, same_vertical_datum
from core.crs import transformer as crs_transformer
from core.errors import (CancelledError, CRSError, EmptyDataError, InputFileError,
                         MissingFileError, ParameterError, PointCloudFormatError)
from core.progress import Progress

logger = logging.getLogger(__name__)

#: ``(xmin, ymin, xmax, ymax)``.
BBox = tuple[float, float, float, float]
#: One chunk of points: float64 ``x``, ``y``, ``z``.
Chunk = tuple[np.ndarray, np.ndarray, np.ndarray]
#: One chunk of stored points: int32 records ``X``, ``Y`` and float64 ``z`` in metres.
RecordChunk = tuple[np.ndarray, np.ndarray, np.ndarray]

#: lazrs backends, parallel first; both are tried in this order by laspy.
_LAZ_BACKENDS = (laspy.LazBackend.LazrsParallel, laspy.LazBackend.Lazrs)
#: Only coordinates are needed; LAS 1.4 LAZ (point formats 6+) can skip the rest.
_DECOMPRESS = laspy.DecompressionSelection.XY_RETURNS_CHANNEL | laspy.DecompressionSelection.Z

#: Exceptions that must pass through the broad catch around laspy/lazrs calls.
#: The catch has to be on BaseException: lazrs panics arrive as pyo3's
#: PanicException, which does not derive from Exception.
_NOT_FORMAT_ERRORS = (KeyboardInterrupt, SystemExit, GeneratorExit, MemoryError, CancelledError)

# Public header layout (ASPRS LAS 1.0-1.4): minimum header size per minor version.
_HEADER_SIZE = {0: 227, 1: 227, 2: 227, 3: 235, 4: 375}
_SIGNATURE = b"LASF"


def _shown(data: bytes) -> str:
    """Bytes as a surveyor reads them: quoted text when printable, else hexadecimal."""
    if not data:
        return "nothing (the file is empty)"
    text = data.decode("ascii", errors="replace")
    if text.isprintable() and "\ufffd" not in text:
        return f'"{text}"'
    return f"the bytes {data.hex(' ').upper()}"
_VLR_HEADER_BYTES = 54
_EVLR_HEADER_BYTES = 60
#: Record size of point formats 0-10.
_POINT_SIZES = (20, 28, 26, 34, 57, 63, 30, 36, 38, 59, 67)
_WKT_BIT = 0x10
#: The LASzip VLR and its compressor codes; lazrs decodes the chunked ones (2, 3).
_LASZIP_USER = b"laszip encoded"
_LASZIP_RECORD = 22204
_LASZIP_COMPRESSORS = {0: "'none'", 1: "'point-wise' (LASzip 1.x)", 2: "'point-wise chunked'",
                       3: "'layered chunked'"}
_LASZIP_CHUNKED = (2, 3)
#: Bits 6/7 of the point format id mark LAZ compression; the low six give the format.
_COMPRESSED_BITS = 0xC0
_FORMAT_BITS = 0x3F
#: Header dates before this are unset fields (COPC writers store 0001-01-01).
_FIRST_YEAR = 1990

#: Largest plausible |x|, |y| in a projected CRS in metres: projected coordinates
#: stay within a few Earth circumferences (4e7 m) even with large false origins.
_PLAUSIBLE_XY = 1e8
#: Largest plausible |z| in metres (100 km above or below the ellipsoid).
_PLAUSIBLE_Z = 1e5

#: Stored coordinates are int32; one past the largest stands for "never".
_RECORD_MIN = -2**31
_RECORD_END = 2**31
#: Points processed together after decoding (131 072): the temporaries of a slice
#: stay in the CPU cache, which those of a whole decoded chunk do not.
_SLICE = 2**17
#: COPC node boxes are widened by this many scale steps before they are matched
#: against a query box, against rounding between the writer's voxel assignment
#: and laspy's node bounds; the points are then clipped exactly.
_COPC_PAD_STEPS = 4


@dataclass(frozen=True)
class CloudInfo:
    """Header facts of one point cloud file.

    Attributes
    ----------
    path : pathlib.Path
        The file.
    version : str
        LAS version, e.g. ``"1.4"``.
    point_format : int
        LAS point data format id (0-10).
    point_count : int
        Number of points the header declares.
    compressed : bool
        Whether the points are LAZ-compressed.
    crs : pyproj.CRS or None
        The CRS found in the file or given as override; may be compound.
    horizontal_crs : pyproj.CRS or None
        Its horizontal part, the CRS of X/Y.
    vertical_crs : pyproj.CRS or None
        Its vertical part, when one is stated.
    crs_source : str
        ``"wkt"``, ``"geotiff"``, ``"override"`` or ``"none"``.
    crs_problem : str or None
        Why the CRS cannot feed the method (geographic, geocentric, feet), as
        a one-line message; :func:`reconcile_crs` and :func:`read_points`
        raise it as :class:`~core.errors.CRSError`.
    z_unit : str
        Unit of the stored Z, e.g. ``"metre"``, ``"US survey foot"``.
    z_to_metre : float
        Factor :func:`read_points` applies to bring Z to metres.
    bounds : tuple of float
        Header ``(xmin, ymin, zmin, xmax, ymax, zmax)`` in file units.
    creation_date : datetime.date or None
        Header creation date, if set.
    warnings : tuple of str
        Things the run record should mention.
    copc : bool
        Whether the file is a COPC (Cloud Optimized Point Cloud): its points
        sit in octree nodes, so a read with a box decodes only the nodes
        that overlap it.
    scales, offsets : tuple of float
        Header X/Y/Z scales and offsets: a stored integer ``X`` is the
        coordinate ``X * scale + offset`` in file units.
    """

    path: Path
    version: str
    point_format: int
    point_count: int
    compressed: bool
    crs: CRS | None
    horizontal_crs: CRS | None
    vertical_crs: CRS | None
    crs_source: str
    crs_problem: str | None
    z_unit: str
    z_to_metre: float
    bounds: tuple[float, float, float, float, float, float]
    creation_date: dt.date | None
    warnings: tuple[str, ...]
    copc: bool
    scales: tuple[float, float, float]
    offsets: tuple[float, float, float]

    @property
    def z_note(self) -> str | None:
        """``"Z converted from US survey foot to metre"``, or ``None`` for metres."""
        if self.z_to_metre == 1.0:
            return None
        return f"Z converted from {self.z_unit} to metre (x {self.z_to_metre:.10g})"

    def to_record(self) -> dict:
        """Plain-JSON header facts for the run record."""
        return {"path": str(self.path), "version": self.version,
                "point_format": self.point_format, "point_count": self.point_count,
                "compressed": self.compressed, "copc": self.copc,
                "scales": list(self.scales), "offsets": list(self.offsets),
                "crs": describe(self.crs) if self.crs is not None else None,
                "crs_wkt": self.crs.to_wkt() if self.crs is not None else None,
                "crs_source": self.crs_source, "z_unit": self.z_unit,
                "z_to_metre": self.z_to_metre, "z_note": self.z_note,
                "bounds": list(self.bounds),
                "creation_date": self.creation_date.isoformat() if self.creation_date else None,
                "warnings": list(self.warnings)}


@dataclass(frozen=True)
class EpochCRS:
    """The CRS in which two epochs are compared.

    Attributes
    ----------
    crs : pyproj.CRS or None
        Horizontal CRS of the comparison (epoch 1's); ``None`` when neither
        epoch states one.
    transform_epoch2 : bool
        Whether epoch 2's X/Y must be reprojected into ``crs``.
    warnings : tuple of str
        Things the run record should mention.
    """

    crs: CRS | None
    transform_epoch2: bool
    warnings: tuple[str, ...]


@dataclass(frozen=True)
class _RawHeader:
    """The fixed public-header fields checked before laspy opens a file."""

    global_encoding: int
    point_format: int
    compressed: bool
    point_count: int
    creation_date: dt.date | None
    size: int
    scales: tuple[float, float, float]
    offsets: tuple[float, float, float]


def inspect_cloud(path: str | Path, crs_override: str | CRS | None = None) -> CloudInfo:
    """Read a cloud's header: point count, CRS, Z unit, bounds and date.

    Cheap (no point is decoded). The CRS is taken from the file's VLRs as the
    LAS spec says: the WKT VLR when the header's WKT bit is set or the point
    format is 6 or more, otherwise the GeoTIFF keys; the other statement is a
    fallback, and a disagreement is recorded in ``warnings``. An unreadable
    CRS statement leaves the CRS unknown, with a warning.

    Parameters
    ----------
    path : str or pathlib.Path
        A LAS or LAZ file, version 1.0 to 1.4.
    crs_override : str or pyproj.CRS, optional
        A CRS that replaces the file's (the CLI's ``--crs``); a warning is
        recorded when it differs from the file's.

    Returns
    -------
    CloudInfo
        An unusable CRS is reported in ``crs_problem``, not raised, so that
        the header can still be shown.

    Raises
    ------
    MissingFileError
        If ``path`` does not exist.
    InputFileError
        If it cannot be read.
    PointCloudFormatError
        If it is not a valid LAS/LAZ file (wrong signature, inconsistent or
        truncated header, uncompressed points missing, COPC index outside
        the file).
    CRSError
        If ``crs_override`` is not a CRS pyproj understands.
    """
    path = Path(path)
    raw = _read_raw_header(path)
    with _open_reader(path) as reader:
        header = reader.header
        vlrs = list(header.vlrs) + list(header.evlrs or ())
        bounds = tuple(float(v) for v in (*header.mins, *header.maxs))
        version = f"{header.version.major}.{header.version.minor}"
        scales = tuple(float(v) for v in header.scales)
        offsets = tuple(float(v) for v in header.offsets)
    # The COPC spec puts its info VLR first; laspy's CopcReader insists on that.
    copc = raw.compressed and bool(vlrs) and isinstance(vlrs[0], CopcInfoVlr)
    if copc:
        _check_copc_info(path, vlrs[0], raw.size)
    wkt = next((v.string for v in vlrs if isinstance(v, WktCoordinateSystemVlr)), None)
    directory = next((v for v in vlrs if isinstance(v, GeoKeyDirectoryVlr)), None)
    geokeys = None
    if directory is not None:
        geokeys = {}
        for key in directory.geo_keys:
            # Only inline (short) values matter here; id 0 is padding written by some tools.
            if key.tiff_tag_location == 0 and key.id != 0:
                geokeys.setdefault(key.id, key.value_offset)
    wkt_authoritative = bool(raw.global_encoding & _WKT_BIT) or raw.point_format >= 6
    crs = resolve_cloud_crs(str(path), wkt=wkt, geokeys=geokeys,
                            wkt_authoritative=wkt_authoritative, override=crs_override)
    for warning in crs.warnings:
        logger.debug("%s", warning)
    return CloudInfo(path=path, version=version, point_format=raw.point_format,
                     point_count=raw.point_count, compressed=raw.compressed,
                     crs=crs.crs, horizontal_crs=crs.horizontal, vertical_crs=crs.vertical,
                     crs_source=crs.source, crs_problem=crs.problem, z_unit=crs.z_unit,
                     z_to_metre=crs.z_to_metre, bounds=bounds, creation_date=raw.creation_date,
                     warnings=crs.warnings, copc=copc, scales=scales, offsets=offsets)


def reconcile_crs(info1: CloudInfo, info2: CloudInfo) -> EpochCRS:
    """Decide the CRS in which two epochs are compared.

    Same horizontal CRS: that CRS. Both known but different: epoch 2 is
    reprojected into epoch 1's horizontal CRS (Z is left unchanged; a
    warning is recorded when the vertical datums differ). Neither known: the
    epochs are compared as they are, with a warning.

    Parameters
    ----------
    info1, info2 : CloudInfo
        Epoch 1 and epoch 2, from :func:`inspect_cloud`.

    Returns
    -------
    EpochCRS

    Raises
    ------
    CRSError
        If either epoch's CRS is unusable, if only one epoch has a CRS, or if
        pyproj cannot transform between them.
    """
    for info in (info1, info2):
        if info.crs_problem is not None:
            raise CRSError(info.crs_problem)
    h1, h2 = info1.horizontal_crs, info2.horizontal_crs
    if h1 is None and h2 is None:
        return EpochCRS(None, False, (
            f"neither epoch states a CRS ({info1.path}, {info2.path}); assuming both use "
            "the same coordinates in metres",))
    if h1 is None or h2 is None:
        missing, known = (info1, info2) if h1 is None else (info2, info1)
        n_missing, n_known = (1, 2) if h1 is None else (2, 1)
        code = epsg_code(known.horizontal_crs)
        example = f"--crs EPSG:{code}" if code is not None else f"--crs with epoch {n_known}'s WKT"
        raise CRSError(
            f"epoch {n_missing} ({missing.path}) has no CRS, epoch {n_known} is "
            f"{describe(known.horizontal_crs)}; give {example} if both are in that CRS")

    warnings = []
    v1, v2 = info1.vertical_crs, info2.vertical_crs
    if v1 is not None and v2 is not None and not same_vertical_datum(v1, v2):
        warnings.append(f"the epochs' vertical datums differ (epoch 1 {describe(v1)}, epoch 2 "
                        f"{describe(v2)}); Z is not transformed, so displacements include the "
                        "datum offset")
    elif (v1 is None) != (v2 is None):
        stated, n = (v1, 1) if v1 is not None else (v2, 2)
        warnings.append(f"only epoch {n} states a vertical CRS ({describe(stated)}); both "
                        "epochs' Z are assumed to be heights on it")
    if same_horizontal(h1, h2):
        return EpochCRS(h1, False, tuple(warnings))
    transformer = crs_transformer(h2, h1, str(info2.path))
    warnings.append(f"epoch 2 is reprojected from {describe(h2)} to epoch 1's {describe(h1)} "
                    f"({transformer.description}); Z passes through unchanged")
    if "ballpark" in transformer.description.lower():
        warnings.append("the reprojection's datum shift is a ballpark approximation: epoch 2 "
                        "may be misplaced horizontally by metres")
    return EpochCRS(h1, True, tuple(warnings))


def extent_in(info: CloudInfo, crs: CRS | None) -> BBox:
    """A cloud's header X/Y bounds as ``(xmin, ymin, xmax, ymax)`` in ``crs``.

    A cheap estimate for coverage checks before any point is read: header
    bounds are what the writer stated, and a reprojected box is the densified
    envelope of the file's box.

    Parameters
    ----------
    info : CloudInfo
    crs : pyproj.CRS or None
        The comparison CRS (:attr:`EpochCRS.crs`); ``None`` keeps file units.

    Returns
    -------
    tuple of float

    Raises
    ------
    CRSError
        If ``crs`` is given for a file without CRS, or the reprojection fails.
    """
    xmin, ymin, _, xmax, ymax, _ = info.bounds
    if crs is None or (info.horizontal_crs is not None
                       and same_horizontal(info.horizontal_crs, crs)):
        return (xmin, ymin, xmax, ymax)
    if info.horizontal_crs is None:
        raise CRSError(f"{info.path}: the file has no CRS, so its extent cannot be given in "
                       f"{describe(crs)}; give --crs")
    transformer = crs_transformer(info.horizontal_crs, crs, str(info.path))
    try:
        box = transformer.transform_bounds(xmin, ymin, xmax, ymax, densify_pts=21)
    except ProjError as exc:
        raise CRSError(f"{info.path}: its extent cannot be reprojected to {describe(crs)}: "
                       f"{exc}") from exc
    return tuple(float(v) for v in box)


def read_points(info: CloudInfo, bbox: BBox | None = None, target_crs: CRS | None = None,
                chunk_points: int = 1_000_000,
                progress: Progress | None = None) -> Iterator[Chunk]:
    """Stream a cloud's points in chunks, in metres, clipped and reprojected.

    The arguments are checked at once; the file is read as the returned
    iterator is consumed, one chunk of ``chunk_points`` points at a time, so
    the caller accumulates what it needs and no list of all points exists.
    A COPC file read with a box decodes only the octree nodes that overlap
    the box, in whole nodes of about ``chunk_points`` points together, and
    yields the points a full read would yield for that box, in the same order.

    Parameters
    ----------
    info : CloudInfo
        The cloud, from :func:`inspect_cloud`.
    bbox : tuple of float, optional
        ``(xmin, ymin, xmax, ymax)`` in the output CRS; points on its edges are
        kept. ``None`` keeps all points.
    target_crs : pyproj.CRS, optional
        Output horizontal CRS; X/Y are reprojected when it differs from the
        file's (Z is not). ``None`` keeps the file's CRS.
    chunk_points : int
        Points decoded per chunk.
    progress : Progress, optional
        Stepped once per chunk with the fraction of the file (of a COPC, of
        the overlapping nodes) read; its cancel check stops the reading with
        :class:`~core.errors.CancelledError`.

    Yields
    ------
    x, y, z : numpy.ndarray
        float64 arrays of the points inside ``bbox`` of one slice of a
        decoded chunk (at most 131 072 points, so that what the caller does
        with them stays in the CPU cache); Z in metres. Slices with no point
        inside are skipped.

    Raises
    ------
    CRSError
        At the call, if the file's CRS is unusable, or ``target_crs`` is given
        for a file without CRS, or pyproj cannot transform between them.
    EmptyDataError
        At the call if the header declares no points; at the end of the
        iteration if no point fell inside ``bbox``.
    PointCloudFormatError
        During the iteration, if the points cannot be decoded, fewer than
        declared are present, or their coordinates are absurd.
    ParameterError
        At the call, for a malformed ``bbox`` or ``chunk_points``.
    """
    box = _check_read(info, bbox, chunk_points)
    transformer = None
    prefilter = box
    if needs_reprojection(info, target_crs):
        transformer = crs_transformer(info.horizontal_crs, target_crs, str(info.path))
        if box is not None:
            prefilter = _box_in_source(box, target_crs, info.horizontal_crs)
    return _points(info, box, prefilter, transformer, chunk_points, progress or Progress())


def read_records(info: CloudInfo, bbox: BBox | None = None, chunk_points: int = 1_000_000,
                 progress: Progress | None = None) -> Iterator[RecordChunk]:
    """Stream a cloud's stored integer X/Y and its Z in metres, clipped to a box.

    The points, chunks and checks are those of :func:`read_points` without
    ``target_crs``; only X/Y come as the file stores them, so that a caller
    binning points can work on the integers: ``X * scales[0] + offsets[0]``
    in float64 is the ``x`` that :func:`read_points` yields.

    Parameters
    ----------
    info : CloudInfo
        The cloud, from :func:`inspect_cloud`.
    bbox : tuple of float, optional
        ``(xmin, ymin, xmax, ymax)`` in the file's CRS and units, edges
        included; ``None`` keeps all points.
    chunk_points : int
        Points decoded per chunk.
    progress : Progress, optional
        As for :func:`read_points`.

    Yields
    ------
    X, Y : numpy.ndarray of int32
        Stored coordinates of one chunk's points inside ``bbox``.
    z : numpy.ndarray of float64
        Their Z in metres.

    Raises
    ------
    CRSError, EmptyDataError, PointCloudFormatError, ParameterError
        As :func:`read_points`.
    """
    box = _check_read(info, bbox, chunk_points)
    return _kept_records(info, box, chunk_points, progress or Progress())


def read_fields(info: CloudInfo, fields: tuple[str, ...], chunk_points: int = 1_000_000,
                progress: Progress | None = None
                ) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray, dict]]:
    """Stream every point with some of its LAS fields, in the file's CRS.

    The chunks and checks are those of :func:`read_points` without a box or
    a reprojection (the caller keeps some points and reprojects only those).

    Parameters
    ----------
    info : CloudInfo
        The cloud, from :func:`inspect_cloud`.
    fields : tuple of str
        laspy dimension names, e.g. ``("classification", "return_number")``.
    chunk_points : int
        Points decoded per chunk.
    progress : Progress, optional
        As for :func:`read_points`.

    Yields
    ------
    x, y, z : numpy.ndarray
        float64 coordinates of a slice of a chunk, Z in metres.
    values : dict
        The named fields of the same points.

    Raises
    ------
    CRSError, EmptyDataError, PointCloudFormatError, ParameterError
        As :func:`read_points`.
    """
    _check_read(info, None, chunk_points)
    return _field_chunks(info, tuple(fields), chunk_points, progress or Progress())


#: The LAS fields :func:`last_returns` judges.
RETURN_FIELDS = ("classification", "return_number", "number_of_returns", "withheld")


def last_returns(values: dict, classes) -> np.ndarray:
    """Mask of the points of ``classes`` that are last returns and not withheld.

    ``values`` holds :data:`RETURN_FIELDS` (from :func:`read_fields`). A last
    return has ``return_number`` equal to ``number_of_returns``, so writers
    that leave both 0 count as single returns. This is the one rule for what
    an ALS file's ground is, for references and for real terrain alike.
    """
    wanted = np.zeros(256, dtype=bool)
    wanted[list(classes)] = True
    return (wanted[np.asarray(values["classification"], dtype=np.int64)]
            & (np.asarray(values["return_number"]) == np.asarray(values["number_of_returns"]))
            & ~np.asarray(values["withheld"], dtype=bool))


def _field_chunks(info: CloudInfo, fields: tuple[str, ...], chunk_points: int,
                  progress: Progress) -> Iterator[tuple]:
    """The chunk loop of :func:`read_fields`."""
    (sx, sy, _), (ox, oy, _) = info.scales, info.offsets
    for X, Y, z, extra in _records(info, None, chunk_points, progress, _Tally(info.point_count),
                                   fields):
        yield _scaled(X, sx, ox), _scaled(Y, sy, oy), z, extra


def copc_points_in(info: CloudInfo, bbox: BBox, target_crs: CRS | None = None) -> int:
    """Points of the COPC octree nodes a read of ``bbox`` would decode.

    Reads only the hierarchy, so it is cheap: an upper bound of the points
    inside the box (nodes reach beyond it), zero when none can be there.
    ``bbox`` is in ``target_crs`` (the file's CRS when ``None``).

    Raises
    ------
    ParameterError
        ``info`` is not a COPC file, or ``bbox`` is malformed.
    PointCloudFormatError
        The hierarchy cannot be read or points outside the file.
    """
    if not info.copc:
        raise ParameterError(f"{info.path}: not a COPC file, so it has no octree to count")
    box = _check_bbox(bbox)
    if needs_reprojection(info, target_crs):
        box = _box_in_source(box, target_crs, info.horizontal_crs)
        if box is None:
            return info.point_count
    raw = _read_raw_header(info.path)
    with _open_reader(info.path, copc=True) as reader:
        return sum(node.point_count for node in _copc_nodes(reader, info, box, raw.size))


def needs_reprojection(info: CloudInfo, target_crs: CRS | None) -> bool:
    """Whether reading ``info`` into ``target_crs`` reprojects X/Y.

    Raises
    ------
    CRSError
        If ``target_crs`` is given for a file without CRS.
    """
    if target_crs is None:
        return False
    if info.horizontal_crs is None:
        raise CRSError(f"{info.path}: the file has no CRS, so it cannot be brought into "
                       f"{describe(target_crs)}; give --crs")
    return not same_horizontal(info.horizontal_crs, target_crs)


def first_records(scale: float, offset: float,
                  reached: Callable[[np.ndarray], np.ndarray], n: int = 1) -> np.ndarray:
    """The first stored integer at which each of ``n`` conditions on its coordinate holds.

    Every float64 operation on coordinates (``X * scale + offset``, then any
    rounding after it) is monotone in ``X``, so a condition such as
    ``x >= 12.5`` or ``floor(x / res) >= k`` switches on once and stays on.
    Finding where, exactly, lets a caller test or bin the integers and get
    what the same test on the floats would give.

    Parameters
    ----------
    scale, offset : float
        The axis's header scale and offset.
    reached : callable
        Takes ``n`` coordinates (float64), one candidate per condition, and
        returns which of the ``n`` conditions hold; each must be false below
        some integer and true from it on.
    n : int
        Number of conditions.

    Returns
    -------
    numpy.ndarray of int64
        Per condition, the smallest int32 value at which it holds; ``2**31``
        where it holds for none.
    """
    lo = np.full(n, _RECORD_MIN, dtype=np.int64)
    hi = np.full(n, _RECORD_END, dtype=np.int64)
    while True:
        active = lo < hi
        if not active.any():
            return lo
        mid = (lo + hi) // 2
        hit = np.asarray(reached(_scaled(mid, scale, offset)), dtype=bool)
        hi = np.where(active & hit, mid, hi)
        lo = np.where(active & ~hit, mid + 1, lo)


@dataclass
class _Tally:
    """What one read has seen, for its progress, its closing checks and its messages."""

    total: int
    whole: bool = True
    read: int = 0
    lo: list = field(default_factory=lambda: [math.inf, math.inf])
    hi: list = field(default_factory=lambda: [-math.inf, -math.inf])


def _check_read(info: CloudInfo, bbox: BBox | None, chunk_points: int) -> BBox | None:
    """The checks every read makes at the call; returns the validated box."""
    if info.point_count == 0:
        raise EmptyDataError(f"{info.path}: the file holds no points")
    if info.crs_problem is not None:
        raise CRSError(info.crs_problem)
    if not is_count(chunk_points) or chunk_points <= 0:
        raise ParameterError(f"chunk_points must be a positive integer, got {chunk_points!r}")
    return _check_bbox(bbox)


def _points(info: CloudInfo, box: BBox | None, prefilter: BBox | None,
            transformer: Transformer | None, chunk_points: int,
            progress: Progress) -> Iterator[Chunk]:
    """The chunk loop of :func:`read_points`."""
    path = info.path
    tally = _Tally(info.point_count)
    (sx, sy, _), (ox, oy, _) = info.scales, info.offsets
    n_kept = 0
    for X, Y, z, _ in _records(info, prefilter, chunk_points, progress, tally):
        x, y = _scaled(X, sx, ox), _scaled(Y, sy, oy)
        if transformer is not None:
            x, y = _transform(transformer, x, y, path)
            good = np.isfinite(x) & np.isfinite(y)
            if not good.all():
                logger.warning("%s: %d points could not be reprojected and are dropped",
                               path, int((~good).sum()))
                x, y, z = x[good], y[good], z[good]
            if box is not None:
                keep = _inside(x, y, box)
                x, y, z = x[keep], y[keep], z[keep]
        if len(x):
            n_kept += len(x)
            yield x, y, z
    _check_kept(info, tally, n_kept, box)


def _kept_records(info: CloudInfo, box: BBox | None, chunk_points: int,
                  progress: Progress) -> Iterator[RecordChunk]:
    """The chunk loop of :func:`read_records`."""
    tally = _Tally(info.point_count)
    n_kept = 0
    for X, Y, z, _ in _records(info, box, chunk_points, progress, tally):
        n_kept += len(X)
        yield X, Y, z
    _check_kept(info, tally, n_kept, box)


def _records(info: CloudInfo, box: BBox | None, chunk_points: int, progress: Progress,
             tally: _Tally, fields: tuple[str, ...] = ()) -> Iterator[tuple]:
    """Decoded, checked chunks of stored X/Y, Z in metres and ``fields``, clipped to ``box``.

    ``box`` is in file units and clipped on the integers (:func:`first_records`).
    Each decoded chunk comes out in slices of at most ``_SLICE`` points;
    slices left empty are skipped. Yields ``(X, Y, z, {field: values})``.
    Fills ``tally`` as it goes.
    """
    path = info.path
    raw = _read_raw_header(path)
    if (raw.point_count, raw.point_format, raw.scales, raw.offsets) != \
            (info.point_count, info.point_format, info.scales, info.offsets):
        raise PointCloudFormatError(
            f"{path}: the file changed since it was inspected (now {raw.point_count} points "
            f"of format {raw.point_format}, was {info.point_count} of format "
            f"{info.point_format}, or its scales or offsets differ)")
    (sx, sy, _), (ox, oy, _) = info.scales, info.offsets
    limits = None
    if box is not None:
        limits = (*_record_range(sx, ox, box[0], box[2]), *_record_range(sy, oy, box[1], box[3]))
    if info.copc and box is not None:
        tally.whole = False
        chunks = _copc_chunks(info, box, chunk_points, tally, raw.size)
    else:
        chunks = _file_chunks(info, chunk_points, tally)
    for points in chunks:
        tally.read += len(points)
        progress.step(tally.read / tally.total,
                      f"reading {path.name}: {tally.read:,} of {tally.total:,} points")
        for start in range(0, len(points), _SLICE):
            part = slice(start, start + _SLICE)
            # Contiguous copies: every later pass over a strided record field costs more.
            X, Y, Z = (np.ascontiguousarray(a[part]) for a in (points.X, points.Y, points.Z))
            extra = {name: np.asarray(getattr(points, name)[part]) for name in fields}
            yield from _clipped(info, X, Y, Z, limits, tally, extra)
    if tally.read < tally.total:
        raise PointCloudFormatError(
            f"{path}: header claims {tally.total} points but only {tally.read} could be read "
            "(the file is truncated)")


def _clipped(info: CloudInfo, X: np.ndarray, Y: np.ndarray, Z: np.ndarray,
             limits: tuple[int, int, int, int] | None, tally: _Tally,
             extra: dict) -> Iterator[tuple]:
    """One slice of stored points, checked, clipped to ``limits``, with Z in metres."""
    (sx, sy, sz), (ox, oy, oz) = info.scales, info.offsets
    (xlo, xhi), (ylo, yhi) = (X.min(), X.max()), (Y.min(), Y.max())
    xs, ys = _span(xlo, xhi, sx, ox), _span(ylo, yhi, sy, oy)
    _check_plausible(info.path, xs, ys, _span(Z.min(), Z.max(), sz, oz) * info.z_to_metre)
    tally.lo = [min(tally.lo[0], xs[0]), min(tally.lo[1], ys[0])]
    tally.hi = [max(tally.hi[0], xs[1]), max(tally.hi[1], ys[1])]
    if limits is not None:
        x0, x1, y0, y1 = limits
        if not (x0 <= xlo and xhi <= x1 and y0 <= ylo and yhi <= y1):
            keep = (X >= x0) & (X <= x1) & (Y >= y0) & (Y <= y1)
            X, Y, Z = X[keep], Y[keep], Z[keep]
            extra = {name: values[keep] for name, values in extra.items()}
            if not len(X):
                return
    z = _scaled(Z, sz, oz)
    if info.z_to_metre != 1.0:
        z *= info.z_to_metre
    yield X, Y, z, extra


def _check_kept(info: CloudInfo, tally: _Tally, n_kept: int, box: BBox | None) -> None:
    """Refuse a read that kept no point, saying where the cloud lies."""
    path = info.path
    if n_kept == 0 and box is None:
        raise EmptyDataError(f"{path}: none of its {tally.read} points could be reprojected")
    if n_kept == 0:
        # A COPC box read decodes only some nodes; the header bounds describe the whole.
        lo, hi = (tally.lo, tally.hi) if tally.whole else (info.bounds[:2], info.bounds[3:5])
        raise EmptyDataError(
            f"{path}: none of its {info.point_count} points lies inside the box "
            f"x {box[0]:.2f}..{box[2]:.2f}, y {box[1]:.2f}..{box[3]:.2f}; the cloud spans "
            f"x {lo[0]:.2f}..{hi[0]:.2f}, y {lo[1]:.2f}..{hi[1]:.2f} in its own CRS")
    logger.debug("%s: %d of %d points read inside the box", path, n_kept, tally.read)


def _file_chunks(info: CloudInfo, chunk_points: int, tally: _Tally) -> Iterator:
    """laspy's point chunks of the whole file, decoding failures turned into ours."""
    with _open_reader(info.path) as reader:
        chunks = iter(reader.chunk_iterator(chunk_points))
        while True:
            try:
                chunk = next(chunks)
            except StopIteration:
                return
            except _NOT_FORMAT_ERRORS:
                raise
            except BaseException as exc:
                raise PointCloudFormatError(
                    f"{info.path}: points cannot be decoded after {tally.read} of "
                    f"{tally.total}: {_one_line(exc)}") from exc
            yield chunk


def _copc_chunks(info: CloudInfo, box: BBox, chunk_points: int, tally: _Tally,
                 size: int) -> Iterator:
    """Point chunks of the COPC nodes overlapping ``box``, in file order.

    Sets ``tally.total`` to the points of those nodes; ``size`` is the file's.
    """
    path = info.path
    with _open_reader(path, copc=True) as reader:
        nodes = _copc_nodes(reader, info, box, size)
        tally.total = sum(node.point_count for node in nodes)
        batch, count = [], 0
        for i, node in enumerate(nodes):
            batch.append(node)
            count += node.point_count
            if count < chunk_points and i + 1 < len(nodes):
                continue
            try:
                # laspy's decoder of a list of nodes; CopcReader.query would decode
                # every node of the box at once, with no progress or cancel between.
                points = reader._fetch_and_decompress_points_of_nodes(batch)
            except _NOT_FORMAT_ERRORS:
                raise
            except BaseException as exc:
                raise PointCloudFormatError(
                    f"{path}: COPC nodes cannot be decoded after {tally.read} of the "
                    f"{tally.total} points in the box's nodes: {_one_line(exc)}") from exc
            batch, count = [], 0
            yield points


def _copc_nodes(reader: laspy.CopcReader, info: CloudInfo, box: BBox, size: int) -> list:
    """The non-empty COPC nodes whose (slightly widened) boxes overlap ``box``, in file order."""
    path = info.path
    pad = _COPC_PAD_STEPS * max(abs(info.scales[0]), abs(info.scales[1]))
    query = Bounds(np.array([box[0] - pad, box[1] - pad, -np.inf]),
                   np.array([box[2] + pad, box[3] + pad, np.inf]))
    reader.root_page.entries = _CheckedEntries(reader.root_page.entries)
    try:
        nodes = load_octree_for_query(reader.source, reader.copc_info, reader.root_page,
                                      query_bounds=query)
    except _NOT_FORMAT_ERRORS:
        raise
    except BaseException as exc:
        raise PointCloudFormatError(f"{path}: the COPC hierarchy cannot be read: "
                                    f"{_one_line(exc)}") from exc
    nodes = sorted((node for node in nodes if node.point_count > 0),
                   key=lambda node: node.offset)
    start = reader.header.offset_to_point_data
    for node in nodes:
        if node.offset < start or node.offset + node.byte_size > size:
            raise PointCloudFormatError(
                f"{path}: COPC node {node.key} claims bytes {node.offset}.."
                f"{node.offset + node.byte_size} of the {size}-byte file, outside its point "
                "data (the file is truncated or its hierarchy is corrupt)")
    return nodes


class _CheckedEntries(dict):
    """COPC hierarchy entries that refuse a page pointer going nowhere.

    For an entry that points to another hierarchy page, laspy's octree loader
    reads that page and looks the entry up again; a page that does not list
    it (damaged, or beyond the end of the file) makes laspy read it forever.
    No node is looked up more than twice otherwise.
    """

    def __init__(self, entries: dict) -> None:
        super().__init__(entries)
        self._asked = Counter()

    def __getitem__(self, key):
        self._asked[key] += 1
        if self._asked[key] > 2:
            raise ValueError(f"the hierarchy page of node {key} does not list it")
        return super().__getitem__(key)


def _scaled(values: np.ndarray, scale: float, offset: float) -> np.ndarray:
    """Integer LAS coordinates to float64 (the same operations as laspy's ``x``)."""
    out = values.astype(np.float64)
    out *= scale
    out += offset
    return out


def _span(lo: int, hi: int, scale: float, offset: float) -> np.ndarray:
    """``(min, max)`` of scaled integers whose extremes are ``lo``, ``hi`` (scaling is monotone)."""
    return np.sort(_scaled(np.array([lo, hi]), scale, offset))


def _record_range(scale: float, offset: float, lo: float, hi: float) -> tuple[int, int]:
    """The stored integers whose coordinate lies in ``[lo, hi]``, as ``(first, last)``.

    ``first > last`` when there are none.
    """
    if scale > 0:
        first, after = first_records(scale, offset, lambda v: (v[0] >= lo, v[1] > hi), 2)
    else:
        first, after = first_records(scale, offset, lambda v: (v[0] <= hi, v[1] < lo), 2)
    if first >= after:
        return 1, 0
    return int(first), int(after) - 1


def _inside(x: np.ndarray, y: np.ndarray, box: BBox) -> np.ndarray:
    """Mask of points inside ``box``, edges included."""
    return (x >= box[0]) & (x <= box[2]) & (y >= box[1]) & (y <= box[3])


def _check_bbox(bbox: BBox | None) -> BBox | None:
    """Validate a box as four finite numbers with positive width and height."""
    if bbox is None:
        return None
    try:
        box = tuple(float(v) for v in bbox)
    except (TypeError, ValueError) as exc:
        raise ParameterError(f"bbox must be (xmin, ymin, xmax, ymax), got {bbox!r}") from exc
    if len(box) != 4 or not all(math.isfinite(v) for v in box) \
            or box[0] >= box[2] or box[1] >= box[3]:
        raise ParameterError(
            f"bbox must be four finite numbers (xmin, ymin, xmax, ymax) with xmin < xmax and "
            f"ymin < ymax, got {bbox!r}")
    return box


def _check_plausible(path: Path, xs: np.ndarray, ys: np.ndarray, zs: np.ndarray) -> None:
    """Refuse coordinates that no real survey in a metric CRS produces.

    ``xs``, ``ys``, ``zs`` are a chunk's ``(min, max)`` (Z in metres). Synthetic
    or corrupt files (e.g. coordinates spanning the whole int32 range) would
    otherwise ask the gridding for an astronomical raster. The data are
    checked rather than the header bounds, which some writers get wrong.
    """
    xy = float(max(np.abs(xs).max(), np.abs(ys).max()))
    zz = float(np.abs(zs).max())
    if xy > _PLAUSIBLE_XY or zz > _PLAUSIBLE_Z:
        raise PointCloudFormatError(
            f"{path}: points reach |x|, |y| = {xy:.3g} and |z| = {zz:.3g} m, beyond any real "
            f"survey (expected |x|, |y| <= {_PLAUSIBLE_XY:.0e} and |z| <= {_PLAUSIBLE_Z:.0e} m); "
            "the coordinates or their scale are corrupt")


def _transform(transformer: Transformer, x: np.ndarray, y: np.ndarray,
               path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Apply ``transformer``; failures of single points come back as inf."""
    try:
        tx, ty = transformer.transform(x, y, errcheck=False)
    except ProjError as exc:
        raise CRSError(f"{path}: reprojection failed: {exc}") from exc
    return np.asarray(tx, dtype=np.float64), np.asarray(ty, dtype=np.float64)


def _box_in_source(box: BBox, target: CRS, source: CRS) -> BBox | None:
    """A box in ``source`` that surely holds the ``target`` box, for a cheap prefilter.

    The densified bounds are padded by 1 % (and 1 m) against the curvature
    between densification points; ``None`` (no prefilter) if they cannot be
    computed.
    """
    try:
        back = crs_transformer(target, source, "the box")
        xmin, ymin, xmax, ymax = back.transform_bounds(*box, densify_pts=21)
    except (CRSError, ProjError):
        return None
    if not all(math.isfinite(v) for v in (xmin, ymin, xmax, ymax)):
        return None
    pad = 0.01 * max(xmax - xmin, ymax - ymin) + 1.0
    return (xmin - pad, ymin - pad, xmax + pad, ymax + pad)


@contextlib.contextmanager
def _open_reader(path: Path, copc: bool = False) -> Iterator:
    """Open a checked file with laspy (its COPC reader if ``copc``), failures turned into ours."""
    try:
        stream = path.open("rb")
    except OSError as exc:
        raise InputFileError(f"{path}: cannot be opened: {exc.strerror or exc}") from exc
    try:
        if copc:
            reader = laspy.CopcReader(stream, close_fd=True, decompression_selection=_DECOMPRESS)
        else:
            reader = laspy.open(stream, closefd=True, laz_backend=_LAZ_BACKENDS,
                                decompression_selection=_DECOMPRESS)
    except _NOT_FORMAT_ERRORS:
        stream.close()
        raise
    except BaseException as exc:
        stream.close()
        what = "COPC index" if copc else "header"
        raise PointCloudFormatError(f"{path}: laspy cannot read the {what}: "
                                    f"{_one_line(exc)}") from exc
    with reader:
        yield reader


def _read_raw_header(path: Path) -> _RawHeader:
    """Check the fixed public-header fields that laspy trusts blindly.

    Raises
    ------
    MissingFileError, InputFileError, PointCloudFormatError
    """
    try:
        info = path.stat()
    except FileNotFoundError as exc:
        raise MissingFileError(f"{path}: file does not exist") from exc
    except OSError as exc:
        raise InputFileError(f"{path}: cannot be accessed: {exc.strerror or exc}") from exc
    if stat.S_ISDIR(info.st_mode):
        raise PointCloudFormatError(f"{path}: is a directory, expected a LAS/LAZ file")
    if not stat.S_ISREG(info.st_mode):
        # A FIFO or device would block the read below.
        raise PointCloudFormatError(f"{path}: is not a regular file, expected a LAS/LAZ file")
    size = info.st_size
    try:
        with path.open("rb") as stream:
            head = stream.read(_HEADER_SIZE[4])
    except OSError as exc:
        raise InputFileError(f"{path}: cannot be read: {exc.strerror or exc}") from exc

    def bad(what: str) -> PointCloudFormatError:
        return PointCloudFormatError(f"{path}: {what}")

    if size == 0:
        raise bad("the file is empty, expected a LAS/LAZ file")
    if head[:4] != _SIGNATURE:
        raise bad(f"not a LAS/LAZ file: it starts with {_shown(head[:4])}, where a LAS file "
                  f"starts with {_shown(_SIGNATURE)}")
    if len(head) < _HEADER_SIZE[0]:
        raise bad(f"the file is {size} bytes, too short for a LAS header "
                  f"({_HEADER_SIZE[0]} bytes at least)")
    major, minor = head[24], head[25]
    if major != 1 or minor not in _HEADER_SIZE:
        raise bad(f"LAS version {major}.{minor} is not supported (expected 1.0 to 1.4)")
    (global_encoding,) = struct.unpack_from("<H", head, 6)
    day, year = struct.unpack_from("<HH", head, 90)
    header_size, offset, n_vlrs, format_id, record_length, count = \
        struct.unpack_from("<HIIBHI", head, 94)
    scales = struct.unpack_from("<3d", head, 131)
    offsets = struct.unpack_from("<3d", head, 155)

    need = _HEADER_SIZE[minor]
    if header_size < need:
        raise bad(f"header size is {header_size} bytes, LAS 1.{minor} needs at least {need}")
    if offset < header_size:
        raise bad(f"point data offset {offset} lies inside the {header_size}-byte header")
    if offset > size:
        raise bad(f"point data offset {offset} lies beyond the end of the {size}-byte file")
    room = offset - header_size
    if n_vlrs * _VLR_HEADER_BYTES > room:
        raise bad(f"header claims {n_vlrs} VLRs but only {room} bytes lie between header "
                  f"and points ({_VLR_HEADER_BYTES} bytes at least per VLR)")
    point_format = format_id & _FORMAT_BITS
    compressed = bool(format_id & _COMPRESSED_BITS)
    if point_format >= len(_POINT_SIZES):
        raise bad(f"point format {point_format} is not defined (expected 0 to 10)")
    if record_length < _POINT_SIZES[point_format]:
        raise bad(f"point record length {record_length} is shorter than the "
                  f"{_POINT_SIZES[point_format]} bytes of point format {point_format}")
    if minor >= 4:
        evlr_start, n_evlrs, count64 = struct.unpack_from("<QIQ", head, 235)
        if count and count != count64:
            raise bad(f"header point counts disagree: legacy {count}, 64-bit {count64}")
        count = count64
        if n_evlrs and (evlr_start < offset or evlr_start + n_evlrs * _EVLR_HEADER_BYTES > size):
            raise bad(f"header claims {n_evlrs} extended VLRs from byte {evlr_start}, which "
                      f"do not fit in the {size}-byte file")
    if compressed:
        _check_laszip(path, header_size, n_vlrs, offset)
    if not compressed and offset + count * record_length > size:
        have = (size - offset) // record_length
        raise bad(f"header claims {count} points but the file holds only {have} "
                  "(the file is truncated)")
    for axis, scale, shift in zip("xyz", scales, offsets):
        if not (math.isfinite(scale) and scale != 0 and math.isfinite(shift)):
            raise bad(f"{axis} scale {scale!r} and offset {shift!r} must be finite, the scale "
                      "non-zero")
    return _RawHeader(global_encoding, point_format, compressed, count,
                      _creation_date(year, day), size, scales, offsets)


def _check_copc_info(path: Path, copc: CopcInfoVlr, size: int) -> None:
    """Refuse a COPC whose hierarchy (the octree index) does not lie inside the file.

    laspy would read a short page from a truncated or corrupt file without
    complaint and silently miss the nodes it lists.
    """
    start, length = copc.hierarchy_root_offset, copc.hierarchy_root_size
    if start + length > size:
        raise PointCloudFormatError(
            f"{path}: COPC hierarchy of {length} bytes at byte {start} does not fit in the "
            f"{size}-byte file (the file is truncated or its COPC info is corrupt)")


def _check_laszip(path: Path, header_size: int, n_vlrs: int, offset: int) -> None:
    """Refuse LAZ files whose LASzip VLR is missing or names a compressor lazrs lacks.

    lazrs decodes only the chunked compressors; on the point-wise one of early
    LASzip it panics from native code mid-read, so this is caught up front.
    """
    try:
        with path.open("rb") as stream:
            stream.seek(header_size)
            block = stream.read(offset - header_size)
    except OSError as exc:
        raise InputFileError(f"{path}: cannot be read: {exc.strerror or exc}") from exc
    at = 0
    for _ in range(n_vlrs):
        if at + _VLR_HEADER_BYTES > len(block):
            break
        user_id = block[at + 2:at + 18].rstrip(b"\0")
        record_id, length = struct.unpack_from("<HH", block, at + 18)
        data = block[at + _VLR_HEADER_BYTES:at + _VLR_HEADER_BYTES + length]
        if user_id == _LASZIP_USER and record_id == _LASZIP_RECORD and len(data) >= 2:
            (compressor,) = struct.unpack_from("<H", data, 0)
            if compressor not in _LASZIP_CHUNKED:
                name = _LASZIP_COMPRESSORS.get(compressor, f"number {compressor}")
                raise PointCloudFormatError(
                    f"{path}: LAZ compressor {name} is not supported (expected a chunked "
                    "LASzip compressor); decompress or recompress the file with LAStools or PDAL")
            return
        at += _VLR_HEADER_BYTES + length
    raise PointCloudFormatError(f"{path}: compressed points but no LASzip VLR describing them")


def _creation_date(year: int, day: int) -> dt.date | None:
    """Header creation date from year and day of year; ``None`` when unset or invalid."""
    if not (_FIRST_YEAR <= year <= dt.MAXYEAR and 1 <= day <= 366):
        return None
    date = dt.date(year, 1, 1) + dt.timedelta(days=day - 1)
    # Day 366 of a common year is invalid, not 1 January of the next.
    return date if date.year == year else None


def _one_line(exc: BaseException) -> str:
    """An exception as one line: its type and the first line of its message."""
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__
