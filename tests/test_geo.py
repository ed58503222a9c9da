"""srsName parsing and CRS transforms (known answers from the EPSG definitions)."""

import numpy as np
import pytest
from pyproj import CRS

from fusionloc.errors import InputError
from fusionloc.geo import crs_name, default_project_crs, local_origin, parse_srs, transform_points


@pytest.mark.parametrize("srs, expected", [
    ("EPSG:25832", "EPSG:25832"),
    ("epsg:32632", "EPSG:32632"),
    ("urn:ogc:def:crs:EPSG::25832", "EPSG:25832"),
    ("urn:ogc:def:crs:EPSG:6.12:25832", "EPSG:25832"),
    ("http://www.opengis.net/def/crs/EPSG/0/7415", "EPSG:7415"),
    ("https://www.opengis.net/def/crs/EPSG/0/28992", "EPSG:28992"),
    ("urn:ogc:def:crs,crs:EPSG::25832,crs:EPSG::7837", "EPSG:25832+7837"),
    ("urn:ogc:def:crs,crs:EPSG:7.7:31468,crs:EPSG:7.7:5783", "EPSG:31468+5783"),
    ("urn:adv:crs:ETRS89_UTM32*DE_DHHN92_NH", "EPSG:25832+5783"),
    ("urn:adv:crs:ETRS89_UTM33*DE_DHHN2016_NH", "EPSG:25833+7837"),
    ("urn:adv:crs:DE_DHDN_3GK4*DE_DHHN92_NH", "EPSG:31468+5783"),
    ("urn:adv:crs:DE_DHDN_3GK3", "EPSG:31467"),
    ("urn:adv:crs:DE_DHDN_3GK4_BY120*DE_DHHN92_NH", "EPSG:31468+5783"),
    ("urn:adv:crs:ETRS89_UTM32", "EPSG:25832"),
    (25832, "EPSG:25832"),
])
def test_parse_srs_spellings(srs, expected):
    crs = parse_srs(srs)
    assert crs_name(crs) == expected or CRS(expected).equals(crs)
    assert parse_srs(crs_name(crs)).equals(crs)


@pytest.mark.parametrize("srs", ["urn:adv:crs:NOT_A_CRS", "EPSG:999999", "nonsense", ""])
def test_unknown_srs_is_input_error_naming_file(srs):
    with pytest.raises(InputError) as e:
        parse_srs(srs, path="city.gml")
    assert str(e.value).startswith("city.gml:")
    assert "\n" not in str(e.value)


def test_gk4_to_utm32_known_point():
    # Munich, TUM main building (approx.): GK4 (DHDN) -> UTM 32N (ETRS89).  The two grids differ by a known
    # offset of ~ -3.78 km east / +1.3 km north here; heights (DHHN92) pass through.
    src = parse_srs("urn:adv:crs:DE_DHDN_3GK4*DE_DHHN92_NH")
    dst = parse_srs("EPSG:25832")
    out = transform_points(np.array([[4468000.0, 5334000.0, 520.0]]), src, dst)
    # independent reference: via geographic coordinates in two steps
    from pyproj import Transformer
    lon, lat = Transformer.from_crs("EPSG:31468", "EPSG:4258", always_xy=True).transform(4468000.0, 5334000.0)
    e, n = Transformer.from_crs("EPSG:4258", "EPSG:25832", always_xy=True).transform(lon, lat)
    assert abs(out[0, 0] - e) < 0.01 and abs(out[0, 1] - n) < 0.01
    assert abs(out[0, 2] - 520.0) < 0.05
    assert 690000 < out[0, 0] < 692000 and 5335000 < out[0, 1] < 5336000


def test_identity_and_geographic_default():
    crs = parse_srs("EPSG:25832")
    pts = np.array([[1.0, 2.0, 3.0]])
    assert np.array_equal(transform_points(pts, crs, crs), pts)
    wgs = parse_srs("EPSG:4979")
    utm = default_project_crs(wgs, np.array([[11.57, 48.15, 500.0]]))
    assert crs_name(utm) == "EPSG:32632"
    assert crs_name(default_project_crs(crs)) == "EPSG:25832"


def test_local_origin_is_rounded_bbox_min():
    o = local_origin(np.array([[690921.31, 5336017.5, 516.06], [690935.0, 5336030.2, 530.0]]))
    assert o.dtype == np.float64
    assert np.array_equal(o, [690921.0, 5336017.0, 516.0])


def test_true_north_in_a_grid_is_minus_the_meridian_convergence():
    """East of UTM 32's central meridian (9 deg E) true north lies west of grid north; pyproj's own
    meridian convergence (Proj.get_factors) is the independent answer, in UTM and in Gauss-Krueger."""
    from pyproj import Proj

    from fusionloc.geo import parse_srs, true_north_azimuth_deg

    lon, lat = np.array([11.57, 7.0]), np.array([48.15, 52.5])
    for code in ("EPSG:25832", "EPSG:31468"):
        got = true_north_azimuth_deg(parse_srs(code), lon, lat)
        want = -np.asarray(Proj(code).get_factors(lon, lat).meridian_convergence)
        assert np.allclose(got, want, atol=2e-3), (code, got, want)
    assert true_north_azimuth_deg(parse_srs("EPSG:25832"), 11.57, 48.15)[0] < -1.5
