"""Coordinate reference systems of point clouds: resolution, units and comparison.

A LAS file states its CRS in a WKT VLR, in GeoTIFF keys, in both, or not at
all; the user may override it (the CLI's ``--crs``). This module turns those
statements into one :class:`CloudCRS`: the CRS, its horizontal and vertical
parts, the factor that brings Z to metres, and, when the CRS cannot feed the
method (geographic, geocentric, feet), the reason why. It knows nothing about
the LAS format itself; :mod:`core.reading` feeds it what the file holds.

The method grids in metres, so the horizontal CRS must be projected with metre
axes. Z may be in any linear unit; it is scaled to metres on reading.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass

from pyproj import CRS, Transformer
from pyproj.crs import CompoundCRS
from pyproj.database import get_units_map
from pyproj.exceptions import CRSError as PyprojCRSError
from pyproj.exceptions import ProjError

from core.errors import CRSError

# GeoTIFF key ids (OGC GeoTIFF 1.1, section 7) that the resolution reads.
GT_MODEL_TYPE = 1024
GEOGRAPHIC_TYPE = 2048
PROJECTED_CS_TYPE = 3072
PROJ_LINEAR_UNITS = 3076
VERTICAL_CS_TYPE = 4096
VERTICAL_UNITS = 4099

# GTModelTypeGeoKey values.
_MODEL_GEOGRAPHIC = 2
_MODEL_GEOCENTRIC = 3

# Key values in this range are EPSG codes; 32767 means "user-defined".
_EPSG_CODES = range(1024, 32767)

#: Relative tolerance when comparing unit factors (US survey foot is stored with
#: 15 or 17 significant digits by different writers).
_UNIT_RTOL = 1e-9

_OVERRIDE_LABEL = "--crs"


@dataclass(frozen=True)
class CloudCRS:
    """The CRS facts of one cloud, as resolved from the file or an override.

    Attributes
    ----------
    crs : pyproj.CRS or None
        The CRS as stated (may be compound or bound); ``None`` when unknown.
    horizontal : pyproj.CRS or None
        Its horizontal part, in which X/Y are expressed.
    vertical : pyproj.CRS or None
        Its vertical part, when one is stated.
    source : str
        ``"wkt"``, ``"geotiff"``, ``"override"`` or ``"none"``.
    z_unit : str
        Name of the unit Z is stored in, e.g. ``"metre"``, ``"US survey foot"``.
    z_to_metre : float
        Factor bringing stored Z to metres.
    problem : str or None
        Why this CRS cannot feed the method (one line naming the file), or
        ``None``. Set for geographic, geocentric and non-metre horizontal CRSs.
    warnings : tuple of str
        Things the run record should mention (unreadable VLRs, disagreements).
    """

    crs: CRS | None
    horizontal: CRS | None
    vertical: CRS | None
    source: str
    z_unit: str
    z_to_metre: float
    problem: str | None
    warnings: tuple[str, ...]


@dataclass(frozen=True)
class _Candidate:
    """What one statement (WKT VLR, GeoTIFF keys, override) says about the CRS."""

    label: str
    crs: CRS | None
    horizontal: CRS | None
    vertical: CRS | None
    z_unit: tuple[str, float] | None  # explicitly stated Z unit, if any
    problem: str | None  # a contradiction inside the statement itself
    notes: tuple[str, ...]

    @property
    def known(self) -> bool:
        """Whether the statement says anything usable or disqualifying."""
        return self.horizontal is not None or self.problem is not None


def parse_crs_text(text: str, what: str = _OVERRIDE_LABEL) -> CRS:
    """Parse a user-given CRS (EPSG code, WKT, PROJ string, ...) with pyproj.

    Parameters
    ----------
    text : str
        Anything :meth:`pyproj.CRS.from_user_input` accepts, e.g. ``"EPSG:2180"``.
    what : str
        Name of the option for the error message.

    Returns
    -------
    pyproj.CRS

    Raises
    ------
    CRSError
        If pyproj cannot make a CRS of it.
    """
    try:
        return CRS.from_user_input(text)
    except (PyprojCRSError, TypeError, ValueError) as exc:
        raise CRSError(f"{what} {text!r} is not a CRS pyproj understands "
                       f"(expected e.g. 'EPSG:2180'): {exc}") from exc


def describe(crs: CRS | None) -> str:
    """Short human name of a CRS, for messages.

    Parameters
    ----------
    crs : pyproj.CRS or None

    Returns
    -------
    str
        E.g. ``"NAD83 / UTM zone 10N (EPSG:26910)"``; the code only when the CRS
        identifies as one; ``"no CRS"`` for ``None``.
    """
    if crs is None:
        return "no CRS"
    core = crs.source_crs if crs.is_bound else crs
    code = epsg_code(core)
    return f"{crs.name} (EPSG:{code})" if code is not None else crs.name


def split_crs(crs: CRS) -> tuple[CRS | None, CRS | None]:
    """Split a CRS into its horizontal and vertical parts.

    A bound CRS keeps its bound (TOWGS84) wrapper on the horizontal part so
    that reprojection can use it; a bound compound CRS loses it.

    Parameters
    ----------
    crs : pyproj.CRS

    Returns
    -------
    horizontal, vertical : pyproj.CRS or None
    """
    core = crs.source_crs if crs.is_bound else crs
    if core.is_compound:
        parts = core.sub_crs_list
        horizontal = next((p for p in parts if not p.is_vertical), None)
        vertical = next((p for p in parts if p.is_vertical), None)
        return horizontal, vertical
    if core.is_vertical:
        return None, core
    if core.is_projected and len(core.axis_info) == 3:
        # A 3-D projected CRS: X/Y are its 2-D projection, Z its third axis.
        return crs.to_2d(), None
    return crs, None


def same_horizontal(a: CRS, b: CRS) -> bool:
    """Whether two horizontal CRSs place the same X/Y at the same spot.

    Bound wrappers are ignored, axis order is ignored (the engine always uses
    easting, northing), and two CRSs that both identify as the same EPSG code
    count as equal even if their WKT differs in naming (ESRI vs EPSG style).

    Parameters
    ----------
    a, b : pyproj.CRS

    Returns
    -------
    bool
    """
    a = a.source_crs if a.is_bound else a
    b = b.source_crs if b.is_bound else b
    if a.equals(b, ignore_axis_order=True):
        return True
    code = epsg_code(a)
    return code is not None and code == epsg_code(b)


def transformer(source: CRS, target: CRS, what: str,
                tolerance: float | None = None) -> Transformer | None:
    """The X/Y transformer (easting, northing) from ``source`` to ``target``.

    The one factory of the engine: ``None`` when :func:`same_horizontal` says
    nothing needs transforming, PROJ's best transformation otherwise.

    Parameters
    ----------
    source, target : pyproj.CRS
    what : str
        Names the data in messages (a file, "the region").
    tolerance : float, optional
        Accuracy in metres the transformation must reach (a reference the
        network learns from must be exact to about a cell); ``None`` accepts
        whatever PROJ offers.

    Raises
    ------
    CRSError
        PROJ knows no transformation, or none accurate to ``tolerance``.
    """
    if same_horizontal(source, target):
        return None
    try:
        found = Transformer.from_crs(source, target, always_xy=True)
    except ProjError as exc:
        raise CRSError(f"{what}: cannot reproject from {describe(source)} to "
                       f"{describe(target)}: {exc}") from None
    if tolerance is not None and not 0 <= found.accuracy <= tolerance:
        accuracy = ("of unknown accuracy" if found.accuracy < 0
                    else f"accurate to {found.accuracy:g} m")
        raise CRSError(
            f"{what} is in {describe(source)}; the best transformation PROJ knows to "
            f"{describe(target)} is {accuracy}, not the {tolerance:g} m needed here; reproject "
            "it with a precise transformation first")
    return found


def epsg_code(crs: CRS) -> int | None:
    """EPSG code that ``crs`` identifies as with high confidence, or ``None``.

    Parameters
    ----------
    crs : pyproj.CRS

    Returns
    -------
    int or None
    """
    try:
        return crs.to_epsg(min_confidence=90)
    except PyprojCRSError:
        return None


def same_vertical_datum(a: CRS, b: CRS) -> bool:
    """Whether two vertical CRSs share a datum (their units may differ).

    Parameters
    ----------
    a, b : pyproj.CRS
        Vertical CRSs.

    Returns
    -------
    bool
    """
    return a.datum == b.datum


def horizontal_problem(horizontal: CRS) -> str | None:
    """Why a horizontal CRS cannot carry the method's metre grids.

    Parameters
    ----------
    horizontal : pyproj.CRS

    Returns
    -------
    str or None
        A phrase such as ``"WGS 84 (EPSG:4326) is geographic (coordinates in
        degrees)"``; ``None`` for a projected CRS in metres.
    """
    if horizontal.is_geocentric:
        return f"{describe(horizontal)} is geocentric (X/Y/Z from the Earth's centre)"
    if horizontal.is_geographic:
        name, _ = _axis_unit(horizontal)
        return f"{describe(horizontal)} is geographic (coordinates in {name.lower()}s)"
    if not horizontal.is_projected:
        return f"{describe(horizontal)} is a {horizontal.type_name}, not a projected CRS"
    name, factor = _axis_unit(horizontal)
    if not math.isclose(factor, 1.0, rel_tol=_UNIT_RTOL):
        return f"{describe(horizontal)} is in {name}"
    return None


def resolve_cloud_crs(where: str, *, wkt: str | None = None,
                      geokeys: Mapping[int, int] | None = None,
                      wkt_authoritative: bool = False,
                      override: str | CRS | None = None) -> CloudCRS:
    """Resolve what a cloud's CRS statements and an optional override say.

    Parameters
    ----------
    where : str
        The file, for messages.
    wkt : str, optional
        Text of the WKT VLR, if the file has one.
    geokeys : mapping of int to int, optional
        Inline (short-valued) GeoTIFF keys by id, if the file has a
        GeoKeyDirectory VLR.
    wkt_authoritative : bool
        True when the LAS spec makes the WKT authoritative (global-encoding WKT
        bit set, or point format 6 and above); GeoTIFF keys are then only a
        fallback. When false, the roles swap.
    override : str or pyproj.CRS, optional
        The user's CRS; it wins over the file's. Without a vertical part it
        keeps the Z unit the file states, if any.

    Returns
    -------
    CloudCRS
        ``problem`` is set (not raised) for an unusable CRS, so that a header
        inspection can still show it; consumers raise :class:`CRSError`.

    Raises
    ------
    CRSError
        If ``override`` is not a CRS pyproj understands.
    """
    warnings: list[str] = []
    statements = {}
    if wkt is not None:
        statements["wkt"] = _from_wkt(wkt)
    if geokeys is not None:
        statements["geotiff"] = _from_geokeys(geokeys)
    for cand in statements.values():
        warnings.extend(f"{where}: {cand.label}: {note}" for note in cand.notes)

    order = ("wkt", "geotiff") if wkt_authoritative else ("geotiff", "wkt")
    present = [key for key in order if key in statements]
    known = [key for key in present if statements[key].known]
    # An unknown statement is still kept when nothing better exists: it may state Z's unit.
    source = known[0] if known else (present[0] if present else "none")
    chosen = statements.get(source)
    if known and known[0] != present[0]:
        warnings.append(f"{where}: no CRS could be read from the {statements[present[0]].label}, "
                        f"authoritative for this file; using the {chosen.label}")
    if len(known) == 2:
        other = statements[known[1]]
        if _disagree(chosen, other):
            why = ("the header's WKT bit or a point format of 6 or more makes the WKT "
                   "authoritative" if wkt_authoritative else
                   "without the header's WKT bit the GeoTIFF keys are authoritative")
            warnings.append(f"{where}: the {chosen.label} and {other.label} disagree "
                            f"({chosen.label}: {_summary(chosen)}; {other.label}: "
                            f"{_summary(other)}); using the {chosen.label}: {why}")

    if override is not None:
        crs = override if isinstance(override, CRS) else parse_crs_text(override)
        given = _from_crs(crs, _OVERRIDE_LABEL)
        if given.horizontal is None:
            given = _Candidate(given.label, given.crs, None, given.vertical, given.z_unit,
                               f"{describe(crs)} has no horizontal part", given.notes)
        if chosen is not None and chosen.known and (
                chosen.horizontal is None or given.horizontal is None
                or not same_horizontal(chosen.horizontal, given.horizontal)):
            warnings.append(f"{where}: {_OVERRIDE_LABEL} {describe(crs)} replaces the file's CRS "
                            f"({_summary(chosen)}, from the {chosen.label})")
        if given.z_unit is None and chosen is not None and chosen.z_unit is not None:
            warnings.append(f"{where}: {_OVERRIDE_LABEL} has no vertical part; keeping the file's "
                            f"Z unit ({chosen.z_unit[0]})")
            given = _Candidate(given.label, given.crs, given.horizontal, given.vertical,
                               chosen.z_unit, given.problem, given.notes)
        chosen, source = given, "override"

    if chosen is None or (not chosen.known and chosen.z_unit is None):
        return CloudCRS(None, None, None, "none", "metre", 1.0, None, tuple(warnings))

    problem = chosen.problem
    if problem is None and chosen.horizontal is not None:
        problem = horizontal_problem(chosen.horizontal)
    if problem is not None:
        hint = ("" if source == "override" else
                "; reproject the cloud, or give --crs if the file's CRS is wrong")
        problem = (f"{where}: {chosen.label}: {problem}; a projected CRS in metres is expected"
                   f"{hint}")

    if chosen.z_unit is not None:
        z_unit, z_to_metre = chosen.z_unit
    elif chosen.horizontal is not None and chosen.horizontal.is_projected:
        # No vertical statement: Z shares the horizontal unit (metre when usable).
        z_unit, z_to_metre = _axis_unit(chosen.horizontal)
    else:
        z_unit, z_to_metre = "metre", 1.0
    return CloudCRS(chosen.crs, chosen.horizontal, chosen.vertical,
                    source if chosen.known else "none", z_unit, z_to_metre, problem,
                    tuple(warnings))


def _from_crs(crs: CRS, label: str) -> _Candidate:
    """Candidate for a parsed pyproj CRS (from WKT or an override)."""
    horizontal, vertical = split_crs(crs)
    z_unit = None
    if vertical is not None:
        z_unit = _axis_unit(vertical)
    else:
        core = crs.source_crs if crs.is_bound else crs
        if core.is_projected and len(core.axis_info) == 3:
            z_unit = (core.axis_info[2].unit_name, core.axis_info[2].unit_conversion_factor)
    return _Candidate(label, crs, horizontal, vertical, z_unit, None, ())


def _from_wkt(text: str) -> _Candidate:
    """Candidate for the text of a WKT VLR; unreadable text gives an empty one."""
    label = "WKT VLR"
    text = text.strip("\0 \t\r\n")
    if not text:
        return _Candidate(label, None, None, None, None, None, ("is empty; CRS unknown",))
    try:
        crs = CRS.from_wkt(text)
    except PyprojCRSError as exc:
        return _Candidate(label, None, None, None, None, None,
                          (f"cannot be parsed ({exc}); CRS unknown",))
    return _from_crs(crs, label)


def _from_geokeys(keys: Mapping[int, int]) -> _Candidate:
    """Candidate for inline GeoTIFF keys.

    Only EPSG-coded CRSs are built; a user-defined CRS (code 32767) is reported
    as unknown, except that its stated linear unit can still disqualify it.
    """
    notes: list[str] = []
    problem = None
    horizontal = None
    pcs, gcs = keys.get(PROJECTED_CS_TYPE), keys.get(GEOGRAPHIC_TYPE)
    if pcs in _EPSG_CODES:
        horizontal = _epsg_crs(pcs, "ProjectedCSTypeGeoKey", notes)
    elif pcs is not None:
        notes.append(f"ProjectedCSTypeGeoKey {pcs} is a user-defined CRS, which cannot be read")
    if horizontal is None and gcs in _EPSG_CODES:
        horizontal = _epsg_crs(gcs, "GeographicTypeGeoKey", notes)
    model = keys.get(GT_MODEL_TYPE)
    if horizontal is None and model == _MODEL_GEOGRAPHIC:
        problem = "geographic coordinates (GTModelTypeGeoKey 2), in degrees"
    elif horizontal is None and model == _MODEL_GEOCENTRIC:
        problem = "geocentric coordinates (GTModelTypeGeoKey 3)"

    units = keys.get(PROJ_LINEAR_UNITS)
    if units is not None:
        unit = _linear_unit(units)
        if unit is None:
            notes.append(f"ProjLinearUnitsGeoKey {units} is not an EPSG linear unit; ignored")
        elif horizontal is not None and horizontal.is_projected:
            own = _axis_unit(horizontal)
            if not math.isclose(own[1], unit[1], rel_tol=_UNIT_RTOL):
                problem = (f"contradictory units: {describe(horizontal)} is in {own[0]} but "
                           f"ProjLinearUnitsGeoKey says {unit[0]}")
        elif horizontal is None and not math.isclose(unit[1], 1.0, rel_tol=_UNIT_RTOL):
            problem = f"a user-defined CRS in {unit[0]}"

    vertical = None
    vcs = keys.get(VERTICAL_CS_TYPE)
    if vcs in _EPSG_CODES:
        vertical = _epsg_crs(vcs, "VerticalCSTypeGeoKey", notes)
        if vertical is not None and not vertical.is_vertical:
            notes.append(f"VerticalCSTypeGeoKey {vcs} is not a vertical CRS; ignored")
            vertical = None
    z_unit = _axis_unit(vertical) if vertical is not None else None
    vunits = keys.get(VERTICAL_UNITS)
    if vunits is not None:
        stated = _linear_unit(vunits)
        if stated is None:
            notes.append(f"VerticalUnitsGeoKey {vunits} is not an EPSG linear unit; ignored")
        else:
            # Writers commonly pair an EPSG vertical CRS in metres with a
            # VerticalUnitsGeoKey in feet to say "this datum, in feet"; the
            # units key is the explicit statement about the stored Z.
            if z_unit is not None and not math.isclose(z_unit[1], stated[1], rel_tol=_UNIT_RTOL):
                notes.append(f"VerticalUnitsGeoKey says {stated[0]} but {describe(vertical)} is "
                             f"in {z_unit[0]}; Z taken as {stated[0]}")
            z_unit = stated

    crs = horizontal
    if horizontal is not None and vertical is not None:
        try:
            crs = CompoundCRS(f"{horizontal.name} + {vertical.name}", [horizontal, vertical])
        except PyprojCRSError as exc:
            notes.append(f"cannot combine {describe(horizontal)} and {describe(vertical)} ({exc})")
    elif vertical is not None:
        crs = vertical
    return _Candidate("GeoTIFF keys", crs, horizontal, vertical, z_unit, problem, tuple(notes))


def _epsg_crs(code: int, key: str, notes: list[str]) -> CRS | None:
    """EPSG CRS of a GeoTIFF key value, or ``None`` with a note."""
    try:
        return CRS.from_epsg(code)
    except PyprojCRSError:
        notes.append(f"{key} {code} is not an EPSG CRS; ignored")
        return None


def _disagree(a: _Candidate, b: _Candidate) -> bool:
    """Whether two statements differ in horizontal CRS, usability or Z unit."""
    if (a.horizontal is None) != (b.horizontal is None) \
            or (a.problem is None) != (b.problem is None):
        return True
    if a.horizontal is not None and not same_horizontal(a.horizontal, b.horizontal):
        return True
    za = a.z_unit[1] if a.z_unit else None
    zb = b.z_unit[1] if b.z_unit else None
    if za is None or zb is None:
        return False
    return not math.isclose(za, zb, rel_tol=_UNIT_RTOL)


def _summary(c: _Candidate) -> str:
    """One-phrase account of a statement for a disagreement warning."""
    text = describe(c.horizontal) if c.horizontal is not None else (c.problem or "no CRS")
    if c.z_unit is not None:
        text += f", Z in {c.z_unit[0]}"
    return text


def _axis_unit(crs: CRS) -> tuple[str, float]:
    """Name and metre factor of a CRS's first axis."""
    axis = crs.axis_info[0]
    return axis.unit_name, axis.unit_conversion_factor


@functools.cache
def _linear_units() -> dict[int, tuple[str, float]]:
    """EPSG linear units by code, from the PROJ database."""
    return {int(u.code): (u.name, u.conv_factor)
            for u in get_units_map(auth_name="EPSG", category="linear").values()
            if u.code.isdigit()}


def _linear_unit(code: int) -> tuple[str, float] | None:
    """Name and metre factor of an EPSG linear unit code, or ``None``."""
    return _linear_units().get(code)
