"""Tests of core.crs: resolving CRS statements, units and comparisons (no files needed)."""

from __future__ import annotations

import pytest
from pyproj import CRS
from pyproj.crs import BoundCRS
from pyproj.crs.coordinate_operation import ToWGS84Transformation

from core.crs import (GEOGRAPHIC_TYPE, GT_MODEL_TYPE, PROJ_LINEAR_UNITS, PROJECTED_CS_TYPE,
                      VERTICAL_CS_TYPE, VERTICAL_UNITS, describe, epsg_code, horizontal_problem,
                      parse_crs_text, resolve_cloud_crs, same_horizontal, same_vertical_datum,
                      split_crs)
from core.errors import CRSError

US_FOOT = 1200 / 3937
WHERE = "cloud.las"


def test_nothing_stated_is_unknown_in_metres():
    c = resolve_cloud_crs(WHERE)
    assert (c.crs, c.source, c.z_unit, c.z_to_metre, c.problem, c.warnings) == \
        (None, "none", "metre", 1.0, None, ())


def test_geotiff_projected_metres():
    c = resolve_cloud_crs(WHERE, geokeys={GT_MODEL_TYPE: 1, PROJECTED_CS_TYPE: 2180,
                                          PROJ_LINEAR_UNITS: 9001})
    assert c.source == "geotiff" and c.horizontal.to_epsg() == 2180
    assert c.problem is None and c.z_to_metre == 1.0 and c.warnings == ()


def test_geotiff_vertical_units_key_sets_z_unit():
    c = resolve_cloud_crs(WHERE, geokeys={PROJECTED_CS_TYPE: 32617, VERTICAL_UNITS: 9002})
    assert (c.z_unit, c.z_to_metre) == ("foot", 0.3048)
    assert c.problem is None


def test_geotiff_vertical_crs_with_feet_key():
    # "NAVD88 height" (EPSG:5703) is in metres, the units key says US survey feet: the key,
    # the explicit statement about stored Z, wins and the mismatch is noted.
    c = resolve_cloud_crs(WHERE, geokeys={PROJECTED_CS_TYPE: 32617, VERTICAL_CS_TYPE: 5703,
                                          VERTICAL_UNITS: 9003})
    assert c.crs.is_compound and c.vertical.to_epsg() == 5703
    assert c.z_unit == "US survey foot" and c.z_to_metre == pytest.approx(US_FOOT, rel=1e-12)
    assert any("VerticalUnitsGeoKey" in w for w in c.warnings)


def test_geotiff_units_contradicting_the_epsg_crs_is_a_problem():
    c = resolve_cloud_crs(WHERE, geokeys={PROJECTED_CS_TYPE: 26995, PROJ_LINEAR_UNITS: 9003})
    assert c.problem.startswith(f"{WHERE}: GeoTIFF keys: contradictory units")
    assert "US survey foot" in c.problem


@pytest.mark.parametrize("keys, problem", [
    ({GT_MODEL_TYPE: 1, PROJECTED_CS_TYPE: 32767, PROJ_LINEAR_UNITS: 9001}, None),
    ({GT_MODEL_TYPE: 1, PROJECTED_CS_TYPE: 32767, PROJ_LINEAR_UNITS: 9002}, "in foot"),
    ({GT_MODEL_TYPE: 2}, "geographic"),
    ({GT_MODEL_TYPE: 3}, "geocentric"),
    ({GEOGRAPHIC_TYPE: 4326}, "geographic"),
])
def test_geotiff_without_usable_epsg_code(keys, problem):
    c = resolve_cloud_crs(WHERE, geokeys=keys)
    assert c.horizontal is None or c.horizontal.is_geographic
    if problem is None:
        assert c.problem is None and c.source == "none"
    else:
        assert problem in c.problem and "metres is expected" in c.problem


def test_unknown_geotiff_codes_are_noted_not_fatal():
    c = resolve_cloud_crs(WHERE, geokeys={PROJECTED_CS_TYPE: 2180, PROJ_LINEAR_UNITS: 32632,
                                          VERTICAL_CS_TYPE: 5030})
    assert c.horizontal.to_epsg() == 2180 and c.problem is None
    assert len(c.warnings) == 2 and all(w.startswith(f"{WHERE}: GeoTIFF keys:") for w in c.warnings)


def test_wkt_compound_with_feet_vertical():
    c = resolve_cloud_crs(WHERE, wkt=CRS("EPSG:2991+EPSG:6360").to_wkt())
    assert c.source == "wkt" and c.horizontal.to_epsg() == 2991
    assert c.z_unit == "US survey foot" and c.z_to_metre == pytest.approx(US_FOOT, rel=1e-12)


@pytest.mark.parametrize("text", ["", "\0\0", "''", "PROJCS[nonsense"])
def test_unreadable_wkt_is_unknown_with_warning(text):
    c = resolve_cloud_crs(WHERE, wkt=text, wkt_authoritative=True)
    assert c.crs is None and c.source == "none" and c.problem is None
    assert len(c.warnings) == 1 and c.warnings[0].startswith(f"{WHERE}: WKT VLR:")


@pytest.mark.parametrize("authoritative, winner", [(True, 32634), (False, 2180)])
def test_disagreeing_statements_follow_the_authority(authoritative, winner):
    c = resolve_cloud_crs(WHERE, wkt=CRS(32634).to_wkt(), geokeys={PROJECTED_CS_TYPE: 2180},
                          wkt_authoritative=authoritative)
    assert c.horizontal.to_epsg() == winner
    assert c.source == ("wkt" if authoritative else "geotiff")
    (warning,) = c.warnings
    assert "disagree" in warning and "EPSG:32634" in warning and "EPSG:2180" in warning


def test_agreeing_statements_give_no_warning():
    c = resolve_cloud_crs(WHERE, wkt=CRS(2180).to_wkt("WKT1_ESRI"),
                          geokeys={PROJECTED_CS_TYPE: 2180}, wkt_authoritative=True)
    assert c.source == "wkt" and c.warnings == ()


def test_unreadable_authority_falls_back_to_the_other_statement():
    c = resolve_cloud_crs(WHERE, wkt="garbage", geokeys={PROJECTED_CS_TYPE: 2180},
                          wkt_authoritative=True)
    assert c.source == "geotiff" and c.horizontal.to_epsg() == 2180
    assert any("using the GeoTIFF keys" in w for w in c.warnings)


def test_override_wins_and_says_so():
    c = resolve_cloud_crs(WHERE, geokeys={PROJECTED_CS_TYPE: 2180}, override="EPSG:32634")
    assert c.source == "override" and c.horizontal.to_epsg() == 32634
    assert any("replaces" in w and "EPSG:2180" in w for w in c.warnings)
    same = resolve_cloud_crs(WHERE, geokeys={PROJECTED_CS_TYPE: 2180}, override=CRS(2180))
    assert same.source == "override" and same.warnings == ()


def test_override_fixes_an_unusable_crs():
    c = resolve_cloud_crs(WHERE, wkt=CRS(4978).to_wkt(), wkt_authoritative=True,
                          override="EPSG:32612")
    assert c.problem is None and c.source == "override"


def test_2d_override_keeps_the_file_z_unit_and_compound_override_sets_its_own():
    stated = {"wkt": CRS("EPSG:2991+EPSG:6360").to_wkt(), "wkt_authoritative": True}
    flat = resolve_cloud_crs(WHERE, **stated, override="EPSG:2991")
    assert flat.z_unit == "US survey foot"
    assert any("keeping the file's Z unit" in w for w in flat.warnings)
    metric = resolve_cloud_crs(WHERE, **stated, override="EPSG:2991+EPSG:5703")
    assert (metric.z_unit, metric.z_to_metre) == ("metre", 1.0)


@pytest.mark.parametrize("override, fragment", [("EPSG:4326", "geographic"),
                                                ("EPSG:2903", "US survey foot"),
                                                ("EPSG:5703", "no horizontal part")])
def test_unusable_override(override, fragment):
    c = resolve_cloud_crs(WHERE, override=override)
    assert c.problem.startswith(f"{WHERE}: --crs:") and fragment in c.problem
    assert "give --crs" not in c.problem


def test_parse_crs_text_errors_name_the_value():
    assert parse_crs_text("EPSG:2180").to_epsg() == 2180
    with pytest.raises(CRSError, match="'EPSG:0'"):
        parse_crs_text("EPSG:0")


@pytest.mark.parametrize("code, fragment", [(4326, "geographic (coordinates in degrees)"),
                                            (4978, "geocentric"), (2229, "US survey foot"),
                                            (2180, None)])
def test_horizontal_problem(code, fragment):
    problem = horizontal_problem(CRS(code))
    assert problem is None if fragment is None else fragment in problem


def test_same_horizontal_ignores_naming_axis_order_and_towgs84():
    epsg = CRS(2180)  # northing-first axis order in the EPSG definition, easting-first in ESRI's
    assert same_horizontal(epsg, CRS.from_wkt(epsg.to_wkt("WKT1_ESRI")))
    utm = CRS(26919)
    bound = BoundCRS(utm, CRS(4326), ToWGS84Transformation(utm.geodetic_crs, 0, 0, 0))
    assert same_horizontal(bound, utm)
    assert not same_horizontal(epsg, CRS(32634))


def test_split_and_vertical_datum():
    h, v = split_crs(CRS("EPSG:2991+EPSG:6360"))
    assert h.to_epsg() == 2991 and v.to_epsg() == 6360
    assert split_crs(CRS(2180)) == (CRS(2180), None)
    assert same_vertical_datum(v, CRS(5703))  # NAVD88 in feet and in metres
    assert not same_vertical_datum(v, CRS(9651))


def test_describe_and_epsg_code():
    assert describe(CRS(26910)) == "NAD83 / UTM zone 10N (EPSG:26910)"
    assert describe(None) == "no CRS"
    assert epsg_code(CRS("+proj=tmerc +lat_0=0 +lon_0=17 +k=0.7 +x_0=12 +units=m")) is None
