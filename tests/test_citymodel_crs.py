"""The CRS names German states publish in, the DHDN datum shift, CRS-less models, gzipped CityGML 3.0."""

from __future__ import annotations

import gzip
import shutil

import numpy as np
import pytest
from pyproj import Transformer

from fusionloc.citymodel import load_city_model, model_stats
from fusionloc.errors import InputError
from fusionloc.geo import crs_name, dhdn_grid, parse_srs

GK4_DHN92 = "urn:adv:crs:DE_DHDN_3GK4*DE_DHN92_NH"


def _box_citygml(path, srs: str, x0: float, y0: float, z0: float, n: int = 2):
    """``n`` 10 m x 8 m x 12 m box buildings 30 m apart, LoD2 walls, roof and ground, in CRS ``srs``."""
    def poly(pts):
        ring = list(pts) + [pts[0]]
        return ("<gml:Polygon><gml:exterior><gml:LinearRing><gml:posList srsDimension=\"3\">"
                + " ".join(f"{x:.3f} {y:.3f} {z:.3f}" for x, y, z in ring)
                + "</gml:posList></gml:LinearRing></gml:exterior></gml:Polygon>")

    members = []
    for b in range(n):
        x, y = x0 + 30.0 * b, y0
        c = [(x, y), (x + 10, y), (x + 10, y + 8), (x, y + 8)]
        lo, hi = z0, z0 + 12.0
        surfaces = [("GroundSurface", [(px, py, lo) for px, py in c[::-1]]),
                    ("RoofSurface", [(px, py, hi) for px, py in c])]
        for i in range(4):
            (ax, ay), (bx, by) = c[i], c[(i + 1) % 4]
            surfaces.append(("WallSurface", [(ax, ay, lo), (bx, by, lo), (bx, by, hi), (ax, ay, hi)]))
        bounded = "".join(f"<bldg:boundedBy><bldg:{k}><bldg:lod2MultiSurface><gml:MultiSurface><gml:surfaceMember>"
                          f"{poly(p)}</gml:surfaceMember></gml:MultiSurface></bldg:lod2MultiSurface></bldg:{k}>"
                          f"</bldg:boundedBy>" for k, p in surfaces)
        members.append(f"<core:cityObjectMember><bldg:Building gml:id=\"B{b}\">{bounded}</bldg:Building>"
                       f"</core:cityObjectMember>")
    path.write_text(
        '<?xml version="1.0" encoding="UTF-8"?>\n'
        '<core:CityModel xmlns:core="http://www.opengis.net/citygml/2.0" '
        'xmlns:bldg="http://www.opengis.net/citygml/building/2.0" xmlns:gml="http://www.opengis.net/gml">'
        f'<gml:boundedBy><gml:Envelope srsName="{srs}" srsDimension="3"><gml:lowerCorner>{x0} {y0} {z0}'
        f'</gml:lowerCorner><gml:upperCorner>{x0 + 30 * n} {y0 + 8} {z0 + 12}</gml:upperCorner></gml:Envelope>'
        '</gml:boundedBy>' + "".join(members) + "</core:CityModel>")
    return path


@pytest.mark.parametrize("srs, expected", [
    (GK4_DHN92, "EPSG:31468+5783"),
    ("DE_DHDN_3GK4*DE_DHN92_NH", "EPSG:31468+5783"),
    ("urn:adv:crs:DE_DHDN_3GK2*DE_DHHN2016_NH", "EPSG:31466+7837"),
    ("urn:adv:crs:DE_DHDN_3GK5_BY120*DE_DHHN92_NH", "EPSG:31469+5783"),
    ("urn:adv:crs:DE_DHDN_3GK3*DE_NN", "EPSG:31467+7699"),
    ("ETRS89_UTM33*DE_DHHN2016_NH", "EPSG:25833+7837"),
    ("ETRS89_UTM32", "EPSG:25832"),
])
def test_adv_names_map_to_epsg(srs, expected):
    assert crs_name(parse_srs(srs)) == expected


@pytest.mark.filterwarnings("ignore:Best transformation is not available")
def test_gk4_dhn92_citygml_lands_where_pyproj_puts_it(tmp_path):
    p = _box_citygml(tmp_path / "gk4.gml", GK4_DHN92, 4468000.0, 5334000.0, 520.0)
    mesh, stats = model_stats(p, project_crs="EPSG:25832")
    assert stats.buildings == 2 and mesh.crs == "EPSG:25832"
    # the same corner through pyproj directly (the transform PROJ picks, grid or Helmert)
    e, n = Transformer.from_crs("EPSG:31468", "EPSG:25832", always_xy=True).transform(4468000.0, 5334000.0)
    lo = np.asarray(stats.bbox[0])
    assert abs(lo[0] - e) < 0.5 and abs(lo[1] - n) < 0.5 and abs(lo[2] - 520.0) < 0.01
    shift = [k for k in stats.warnings if k.startswith("DHDN -> ETRS89")]
    if dhdn_grid() is None:  # without the AdV grid the Helmert fallback is counted, with its accuracy
        assert shift and "1 m" in shift[0]
    else:
        assert not shift
    own, own_stats = model_stats(p)  # in its own CRS: no datum shift, no warning
    assert own.crs == "EPSG:31468+5783" and not any(k.startswith("DHDN") for k in own_stats.warnings)


def test_source_crs_overrides_a_named_but_unknown_crs(tmp_path):
    p = _box_citygml(tmp_path / "odd.gml", "urn:adv:crs:DE_NOT_A_CRS", 691000.0, 5336000.0, 520.0)
    with pytest.raises(InputError, match="--source-crs"):
        load_city_model(p)
    mesh, stats = model_stats(p, source_crs="EPSG:25832")
    assert mesh.crs == "EPSG:25832" and stats.buildings == 2
    assert any("read as the given source CRS EPSG:25832" in k for k in stats.warnings)


@pytest.mark.slow
def test_model_info_describes_a_model_without_crs(tmp_path):
    import json

    from typer.testing import CliRunner

    from fusionloc.citymodel.writers import write_cityjson
    from fusionloc.cli import app
    from fusionloc.datasets.synthetic.city import generate_city
    from fusionloc.datasets.synthetic.facades import lod2

    p = write_cityjson(tmp_path / "nocrs.city.json", lod2(generate_city(seed=0, length=80.0))[:3], crs=None)
    r = CliRunner().invoke(app, ["model", "info", str(p), "--json"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.output.strip().splitlines()[-1])
    assert d["crs"] is None and d["buildings"] == 3
    with pytest.raises(InputError, match="names no CRS"):  # a run still needs one
        load_city_model(p)


@pytest.mark.shared
@pytest.mark.slow
def test_tum_campus_gk4(citymodels):
    mesh, stats = model_stats(citymodels / "tum-campus-lod2-gk4" / "TUM_Munich.gml")
    assert stats.buildings == 290 and mesh.crs == "EPSG:31468+5783"
    utm, _ = model_stats(citymodels / "tum-campus-lod2-gk4" / "TUM_Munich.gml", project_crs="EPSG:25832")
    lo = np.asarray(utm.origin)
    assert 690000 < lo[0] < 692000 and 5335000 < lo[1] < 5337000  # the TUM campus in UTM 32N


@pytest.mark.shared
def test_gzipped_citygml3_loads_like_the_plain_file(citymodels, tmp_path):
    src = citymodels / "fzk-haus" / "FZK-Haus-LoD2-KIT-IAI-KHH-B36-V1__v3.gml"
    gz = tmp_path / "FZK-Haus-LoD2__v3.gml.gz"
    with open(src, "rb") as f, gzip.open(gz, "wb") as g:
        shutil.copyfileobj(f, g)
    plain, s_plain = model_stats(src)
    packed, s_packed = model_stats(gz)
    assert s_packed.buildings == s_plain.buildings == 1
    assert s_packed.crs == s_plain.crs == "EPSG:5555"  # ETRS89 / UTM 32N + DHHN92
    assert np.array_equal(packed.vertices, plain.vertices)
