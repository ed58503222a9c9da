"""Reader behaviour on small hand-written documents: xlinks, LoD choice, CRS, formats, and bad input."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from fusionloc.citymodel import load_city_model, model_stats
from fusionloc.errors import InputError
from fusionloc.types import SurfaceClass

NS2 = ('xmlns="http://www.opengis.net/citygml/2.0" xmlns:gml="http://www.opengis.net/gml" '
       'xmlns:bldg="http://www.opengis.net/citygml/building/2.0" xmlns:xlink="http://www.w3.org/1999/xlink"')
NS1 = NS2.replace("citygml/2.0", "citygml/1.0").replace("building/2.0", "building/1.0")


def _poly(pid, pts, holes=()):
    def pl(r):
        return " ".join(f"{x} {y} {z}" for x, y, z in list(r) + [r[0]])
    ints = "".join(f"<gml:interior><gml:LinearRing><gml:posList>{pl(h)}</gml:posList></gml:LinearRing>"
                   f"</gml:interior>" for h in holes)
    idattr = f' gml:id="{pid}"' if pid else ""
    return (f"<gml:Polygon{idattr}><gml:exterior><gml:LinearRing><gml:posList>{pl(pts)}</gml:posList>"
            f"</gml:LinearRing></gml:exterior>{ints}</gml:Polygon>")


def _box(x0, y0, w, d, h):
    """Wall/roof/ground rings of a box, counter-clockwise seen from outside."""
    a, b, c, e = (x0, y0), (x0 + w, y0), (x0 + w, y0 + d), (x0, y0 + d)
    walls = [[(*p, 0), (*q, 0), (*q, h), (*p, h)] for p, q in [(a, b), (b, c), (c, e), (e, a)]]
    roof = [(*a, h), (*b, h), (*c, h), (*e, h)]
    ground = [(*a, 0), (*e, 0), (*c, 0), (*b, 0)]
    return walls, roof, ground


def _doc(body, srs='srsName="EPSG:25832"', ns=NS2):
    env = f'<gml:boundedBy><gml:Envelope {srs}><gml:lowerCorner>0 0 0</gml:lowerCorner>' \
          f'<gml:upperCorner>1 1 1</gml:upperCorner></gml:Envelope></gml:boundedBy>' if srs else ""
    return f'<?xml version="1.0" encoding="UTF-8"?>\n<CityModel {ns}>{env}{body}</CityModel>'


def _building(bid, inner):
    return f'<cityObjectMember><bldg:Building gml:id="{bid}">{inner}</bldg:Building></cityObjectMember>'


def _lod2_with_solid_links(prefix, x0=0.0):
    walls, roof, ground = _box(x0, 0, 10, 8, 6)
    surfaces = "".join(
        f'<bldg:boundedBy><bldg:{kind} gml:id="{prefix}{kind}{i}"><bldg:lod2MultiSurface><gml:MultiSurface>'
        f'<gml:surfaceMember>{_poly(f"{prefix}P{kind}{i}", ring)}</gml:surfaceMember></gml:MultiSurface>'
        f'</bldg:lod2MultiSurface></bldg:{kind}></bldg:boundedBy>'
        for i, (kind, ring) in enumerate([("WallSurface", w) for w in walls] + [("RoofSurface", roof),
                                                                               ("GroundSurface", ground)]))
    ids = [f"{prefix}PWallSurface{i}" for i in range(4)] + [f"{prefix}PRoofSurface4", f"{prefix}PGroundSurface5"]
    solid = "<bldg:lod2Solid><gml:Solid><gml:exterior><gml:CompositeSurface>" + "".join(
        f'<gml:surfaceMember xlink:href="#{i}"/>' for i in ids) + \
        "</gml:CompositeSurface></gml:exterior></gml:Solid></bldg:lod2Solid>"
    return solid + surfaces


def _lod3_wall_with_window(prefix, x0=0.0):
    wall = [(x0, 0, 0), (x0 + 10, 0, 0), (x0 + 10, 0, 6), (x0, 0, 6)]
    hole = [(x0 + 2, 0, 2), (x0 + 2, 0, 3.5), (x0 + 3.2, 0, 3.5), (x0 + 3.2, 0, 2)]
    win = [(x0 + 2, 0.1, 2), (x0 + 3.2, 0.1, 2), (x0 + 3.2, 0.1, 3.5), (x0 + 2, 0.1, 3.5)]
    return (f'<bldg:boundedBy><bldg:WallSurface gml:id="{prefix}W3"><bldg:lod3MultiSurface><gml:MultiSurface>'
            f'<gml:surfaceMember>{_poly(f"{prefix}PW3", wall, [hole])}</gml:surfaceMember></gml:MultiSurface>'
            f'</bldg:lod3MultiSurface><bldg:opening><bldg:Window gml:id="{prefix}Win"><bldg:lod3MultiSurface>'
            f'<gml:MultiSurface><gml:surfaceMember>{_poly(None, win)}</gml:surfaceMember></gml:MultiSurface>'
            f'</bldg:lod3MultiSurface></bldg:Window></bldg:opening></bldg:WallSurface></bldg:boundedBy>')


@pytest.fixture()
def two_buildings(tmp_path):
    """A: LoD2 box (solid by xlinks to its semantic polygons) + a LoD3 wall with a window; B: LoD2 only."""
    body = _building("A", _lod2_with_solid_links("a") + _lod3_wall_with_window("a")) + \
        _building("B", _lod2_with_solid_links("b", x0=20.0))
    p = tmp_path / "two.gml"
    p.write_text(_doc(body))
    return p


def test_solid_xlinks_do_not_duplicate_semantic_polygons(two_buildings):
    m, s = model_stats(two_buildings, lod=2)
    # 2 boxes x 6 quads x 2 triangles, each polygon once although both the solid and the surface name it
    assert m.n_triangles == 24
    assert s.classes == {"WallSurface": 16, "RoofSurface": 4, "GroundSurface": 4}
    assert s.buildings == 2 and s.lods == [2]
    assert m.building_ids == ("A", "B")
    # the box is closed and 10 x 8 x 6: area 2*(80 + 60 + 48)
    assert m.triangle_areas()[m.tri_building == 0].sum() == pytest.approx(376.0)


def test_semantic_surfaces_linking_into_a_solid_get_their_class(tmp_path):
    walls, roof, ground = _box(0, 0, 4, 4, 3)
    rings = walls + [roof, ground]
    solid = "<bldg:lod2Solid><gml:Solid><gml:exterior><gml:CompositeSurface>" + "".join(
        f"<gml:surfaceMember>{_poly(f'S{i}', r)}</gml:surfaceMember>" for i, r in enumerate(rings)) + \
        "</gml:CompositeSurface></gml:exterior></gml:Solid></bldg:lod2Solid>"
    roof_link = ('<bldg:boundedBy><bldg:RoofSurface gml:id="R"><bldg:lod2MultiSurface><gml:MultiSurface>'
                 '<gml:surfaceMember xlink:href="#S4"/></gml:MultiSurface></bldg:lod2MultiSurface>'
                 '</bldg:RoofSurface></bldg:boundedBy>')
    p = tmp_path / "solid.gml"
    p.write_text(_doc(_building("X", solid + roof_link)))
    m, s = model_stats(p)
    assert m.n_triangles == 12
    assert s.classes == {"Other": 10, "RoofSurface": 2}
    assert "R" in m.surface_ids


def test_lod_choice_and_fallback_per_building(two_buildings):
    m, s = model_stats(two_buildings)  # highest per building: A LoD3, B LoD2
    lod_a = set(m.tri_lod[m.tri_building == 0])
    lod_b = set(m.tri_lod[m.tri_building == 1])
    assert lod_a == {3} and lod_b == {2}
    assert s.openings == {"Window": 1, "Door": 0}
    m3, _ = model_stats(two_buildings, lod=3)
    assert m3.n_triangles == m.n_triangles
    with pytest.raises(InputError, match="no surfaces at LoD 1"):
        load_city_model(two_buildings, lod=1)


def test_generalisation_closes_the_window_hole(two_buildings):
    m, s = model_stats(two_buildings, lod=3)
    g, sg = model_stats(two_buildings, lod=3, generalize_to_lod2=True)
    def wall_a(mesh):
        return mesh.triangle_areas()[(mesh.tri_building == 0) & (mesh.tri_class == 1)].sum()
    assert wall_a(m) == pytest.approx(60.0 - 1.8)
    assert wall_a(g) == pytest.approx(60.0)
    assert sg.openings == {"Window": 0, "Door": 0} and "Window" not in sg.classes
    assert set(g.tri_lod) == {2}


def test_crs_transform_origin_and_float64(two_buildings):
    m = load_city_model(two_buildings)
    assert m.crs == "EPSG:25832"
    assert np.array_equal(m.origin, [0.0, 0.0, 0.0]) and m.vertices.dtype == np.float64
    m2 = load_city_model(two_buildings, project_crs="EPSG:4326+5773", origin=[0.0, 0.0, 0.0])
    assert m2.crs.startswith("EPSG:")
    # a point of UTM 32N near (0, 0) lies far west of the zone: longitude ~ 4.5 deg E, latitude 0
    assert 4.0 < m2.vertices[:, 0].min() < 5.0 and abs(m2.vertices[:, 1]).max() < 1e-3


def test_file_without_crs_needs_source_crs(tmp_path):
    walls, roof, ground = _box(690000, 5336000, 5, 5, 3)
    p = tmp_path / "nocrs.gml"
    p.write_text(_doc(_building("N", "<bldg:lod1Solid><gml:Solid><gml:exterior><gml:CompositeSurface>" + "".join(
        f"<gml:surfaceMember>{_poly(None, r)}</gml:surfaceMember>" for r in walls + [roof, ground]) +
        "</gml:CompositeSurface></gml:exterior></gml:Solid></bldg:lod1Solid>"), srs=None))
    with pytest.raises(InputError, match="names no CRS") as e:
        load_city_model(p)
    assert str(p) in str(e.value)
    m = load_city_model(p, source_crs="EPSG:25832")
    assert m.crs == "EPSG:25832" and np.array_equal(m.origin, [690000.0, 5336000.0, 0.0])


def test_unknown_srs_names_the_file(tmp_path):
    p = tmp_path / "badsrs.gml"
    walls, _, _ = _box(0, 0, 1, 1, 1)
    p.write_text(_doc(_building("U", "<bldg:lod2MultiSurface><gml:MultiSurface><gml:surfaceMember>" +
                                _poly(None, walls[0]) + "</gml:surfaceMember></gml:MultiSurface>"
                                "</bldg:lod2MultiSurface>"), srs='srsName="urn:adv:crs:NOWHERE_42"'))
    with pytest.raises(InputError, match="unknown CRS") as e:
        load_city_model(p)
    assert str(e.value).startswith(str(p))


def test_citygml_1_0_namespace(tmp_path):
    p = tmp_path / "v1.gml"
    p.write_text(_doc(_building("V1", _lod2_with_solid_links("v")), ns=NS1))
    m, s = model_stats(p)
    assert s.classes == {"WallSurface": 8, "RoofSurface": 2, "GroundSurface": 2}


def test_empty_model_is_an_error(tmp_path):
    p = tmp_path / "empty.gml"
    p.write_text(_doc(""))
    with pytest.raises(InputError, match="no surfaces"):
        load_city_model(p)


# ------------------------------------------------------------------------------------------- security / bad files
LAUGHS = """<?xml version="1.0"?>
<!DOCTYPE lolz [<!ENTITY lol "lol"><!ENTITY lol1 "&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;">
<!ENTITY lol2 "&lol1;&lol1;&lol1;&lol1;&lol1;&lol1;&lol1;&lol1;&lol1;&lol1;">
<!ENTITY lol3 "&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;">]>
<CityModel xmlns="http://www.opengis.net/citygml/2.0"><name>&lol3;</name></CityModel>"""
XXE = """<?xml version="1.0"?>
<!-- a comment first -->
<!DOCTYPE CityModel [<!ENTITY xxe SYSTEM "file:///etc/passwd">]>
<CityModel xmlns="http://www.opengis.net/citygml/2.0"><name>&xxe;</name></CityModel>"""
UNDECLARED = """<?xml version="1.0"?><CityModel xmlns="http://www.opengis.net/citygml/2.0">&xxe;</CityModel>"""


@pytest.mark.parametrize("text, message", [
    (LAUGHS, "DOCTYPE"), (XXE, "DOCTYPE"), (UNDECLARED, "malformed XML"),
    ("", "empty"), ("<CityModel><unclosed>", "malformed XML"), ("not xml at all", "malformed XML"),
])
def test_unsafe_or_malformed_documents_are_refused(tmp_path, text, message):
    p = tmp_path / "bad.gml"
    p.write_text(text)
    with pytest.raises(InputError, match=message) as e:
        load_city_model(p)
    assert str(e.value).startswith(str(p)) and "\n" not in str(e.value)
    assert "root:" not in str(e.value)  # /etc/passwd never read into the message


def test_truncated_file_gives_one_line_cli_error(tmp_path, two_buildings):
    text = two_buildings.read_text()
    p = tmp_path / "truncated.gml"
    p.write_text(text[: len(text) * 2 // 3])
    r = subprocess.run([sys.executable, "-m", "fusionloc", "model", "info", str(p)], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2
    err = r.stderr.strip()
    assert err.startswith("fusionloc: error:") and str(p) in err and "malformed XML" in err
    assert len(err.splitlines()) == 1 and "Traceback" not in r.stderr


def test_bad_cityjson_and_obj(tmp_path):
    p = tmp_path / "cut.json"
    p.write_text('{"type": "CityJSON", "version": "2.0", "CityObjects": {')
    with pytest.raises(InputError, match="malformed JSON"):
        load_city_model(p)
    q = tmp_path / "bad.obj"
    q.write_text("v 0 0 0\nv 1 0 0\nf 1 2 3\n")
    with pytest.raises(InputError, match="vertex that does not exist"):
        load_city_model(q, source_crs="EPSG:25832")


# ------------------------------------------------------------------------------------------- CityJSON / meshes
def _cityjson_2(with_template=True):
    # a unit-cube-ish building as a Solid, semantics per face, integer vertices with transform
    V = [[0, 0, 0], [1000, 0, 0], [1000, 1000, 0], [0, 1000, 0], [0, 0, 1000], [1000, 0, 1000], [1000, 1000, 1000],
         [0, 1000, 1000], [5000, 5000, 0]]
    shell = [[[0, 3, 2, 1]], [[4, 5, 6, 7]], [[0, 1, 5, 4]], [[1, 2, 6, 5]], [[2, 3, 7, 6]], [[3, 0, 4, 7]]]
    d = {"type": "CityJSON", "version": "2.0",
         "transform": {"scale": [0.01, 0.01, 0.01], "translate": [690000.0, 5336000.0, 500.0]},
         "metadata": {"referenceSystem": "https://www.opengis.net/def/crs/EPSG/0/25832"},
         "CityObjects": {
             "b1": {"type": "Building", "children": ["b1-p"], "geometry": []},
             "b1-p": {"type": "BuildingPart", "parents": ["b1"], "geometry": [{
                 "type": "Solid", "lod": "2.2", "boundaries": [shell],
                 "semantics": {"surfaces": [{"type": "GroundSurface"}, {"type": "RoofSurface"},
                                            {"type": "WallSurface"}, {"type": "Window"}],
                               "values": [[0, 1, 2, 2, 3, None]]}}]}},
         "vertices": V}
    if with_template:
        d["geometry-templates"] = {"templates": [{"type": "MultiSurface", "lod": "2",
                                                  "boundaries": [[[0, 1, 2]]]}],
                                   "vertices-templates": [[0, 0, 0], [2, 0, 0], [0, 3, 0]]}
        d["CityObjects"]["b2"] = {"type": "Building", "geometry": [{
            "type": "GeometryInstance", "template": 0, "boundaries": [8],
            "transformationMatrix": [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]}]}
    return d


def test_cityjson_2_transform_semantics_parts_and_templates(tmp_path):
    p = tmp_path / "c.city.json"
    p.write_text(json.dumps(_cityjson_2()))
    m, s = model_stats(p)
    assert s.crs == "EPSG:25832" and s.buildings == 2 and m.building_ids == ("b1", "b2")
    assert s.classes == {"WallSurface": 4, "RoofSurface": 2, "GroundSurface": 2, "Window": 2, "Other": 3}
    assert s.openings["Window"] == 1
    cube = m.tri_building == 0
    assert m.triangle_areas()[cube].sum() == pytest.approx(6 * 100.0)  # 10 m cube; the null-semantics face is Other
    tv = m.triangle_vertices()[~cube][0] + m.origin
    assert np.allclose(tv, [[690050, 5336050, 500], [690052, 5336050, 500], [690050, 5336053, 500]])


def test_cityjsonseq(tmp_path):
    d = _cityjson_2(with_template=False)
    header = {k: v for k, v in d.items() if k not in ("CityObjects", "vertices")}
    header.update(CityObjects={}, vertices=[])
    feat = {"type": "CityJSONFeature", "id": "b1", "CityObjects": d["CityObjects"], "vertices": d["vertices"]}
    p = tmp_path / "c.city.jsonl"
    p.write_text(json.dumps(header) + "\n" + json.dumps(feat) + "\n")
    m, s = model_stats(p)
    assert s.buildings == 1 and s.triangles == 12 and s.crs == "EPSG:25832"


def test_obj_classes_from_group_names_and_ply(tmp_path):
    obj = tmp_path / "lod2_city.obj"
    obj.write_text(textwrap.dedent("""\
        v 0 0 0
        v 1 0 0
        v 1 0 1
        v 0 0 1
        o house_1
        g Wall
        f 1 2 3 4
        g RoofSurface
        f -4 -2 -1
        """))
    m, s = model_stats(obj, source_crs="EPSG:25832")
    assert s.classes == {"WallSurface": 2, "RoofSurface": 1} and m.building_ids == ("house_1",)
    assert s.lods == [2]
    ply = tmp_path / "m.ply"
    ply.write_text(textwrap.dedent("""\
        ply
        format ascii 1.0
        element vertex 4
        property float x
        property float y
        property float z
        element face 2
        property list uchar int vertex_indices
        property uchar class
        end_header
        0 0 0
        1 0 0
        1 1 0
        0 1 0
        3 0 1 2 2
        3 0 2 3 1
        """))
    m, s = model_stats(ply, source_crs="EPSG:25832")
    assert s.classes == {"WallSurface": 1, "RoofSurface": 1} and m.n_triangles == 2


def test_model_info_json_cli(two_buildings):
    from typer.testing import CliRunner

    from fusionloc.cli import app

    r = CliRunner().invoke(app, ["model", "info", str(two_buildings), "--json"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.output)
    assert {"buildings", "triangles", "classes", "openings", "lods", "crs", "bbox"} <= set(d)
    assert d["buildings"] == 2 and d["openings"] == {"Window": 1, "Door": 0} and d["lods"] == [2, 3]
    assert d["crs"] == "EPSG:25832"
    assert d["triangles"] == sum(d["classes"].values())
    r2 = CliRunner().invoke(app, ["model", "info", str(two_buildings), "--lod", "2"])
    assert r2.exit_code == 0 and "buildings  2" in r2.output and "0 windows" in r2.output


def test_geographic_gml_is_read_lat_lon_and_put_in_utm(tmp_path):
    # a 0.0001 deg square near the TUM main building, written lat lon h as GML does for EPSG:4979
    lat, lon = 48.1497, 11.5679
    ring = [(lat, lon, 520), (lat, lon + 1e-4, 520), (lat + 1e-4, lon + 1e-4, 520), (lat + 1e-4, lon, 520)]
    p = tmp_path / "geo.gml"
    p.write_text(_doc(_building("G", "<bldg:lod2MultiSurface><gml:MultiSurface><gml:surfaceMember>" +
                                _poly(None, ring) + "</gml:surfaceMember></gml:MultiSurface>"
                                "</bldg:lod2MultiSurface>"), srs='srsName="urn:ogc:def:crs:EPSG::4979"'))
    m, s = model_stats(p)
    assert s.crs == "EPSG:32632"
    lo = np.array(s.bbox[0])
    assert 690800 < lo[0] < 691200 and 5336000 < lo[1] < 5336300  # TUM in UTM 32N
    # 1e-4 deg of longitude x 1e-4 deg of latitude here: 7.43 m x 11.12 m (the grid is turned by ~1.9 deg)
    assert m.triangle_areas().sum() == pytest.approx(7.43 * 11.12, rel=0.01)


def test_binary_ply_and_summary(tmp_path):
    from fusionloc.citymodel import summarize_mesh

    V = np.array([[0, 0, 0], [4, 0, 0], [4, 0, 3], [0, 0, 3]], "<f8")
    header = (b"ply\nformat binary_little_endian 1.0\nelement vertex 4\nproperty double x\nproperty double y\n"
              b"property double z\nelement face 1\nproperty list uchar int vertex_indices\nproperty uchar label\n"
              b"end_header\n")
    face = np.array([4], "u1").tobytes() + np.array([0, 1, 2, 3], "<i4").tobytes() + np.array([1], "u1").tobytes()
    p = tmp_path / "quad.ply"
    p.write_bytes(header + V.tobytes() + face)
    m = load_city_model(p, source_crs="EPSG:25832", origin=[0, 0, 0])
    assert m.n_triangles == 2 and m.triangle_areas().sum() == pytest.approx(12.0)
    s = summarize_mesh(m)
    assert s["classes"] == {"WallSurface": 2} and s["bbox"] == [[0, 0, 0], [4, 0, 3]] and s["crs"] == "EPSG:25832"


def test_generalisation_keeps_a_courtyard_and_merges_building_parts(tmp_path):
    # a flat roof with a 4 x 4 courtyard hole and no opening in it; the building is written as a BuildingPart
    roof = [(0, 0, 6), (12, 0, 6), (12, 12, 6), (0, 12, 6)]
    yard = [(4, 4, 6), (4, 8, 6), (8, 8, 6), (8, 4, 6)]
    part = ('<bldg:consistsOfBuildingPart><bldg:BuildingPart gml:id="P1"><bldg:boundedBy><bldg:RoofSurface>'
            '<bldg:lod3MultiSurface><gml:MultiSurface><gml:surfaceMember>' + _poly("R1", roof, [yard]) +
            '</gml:surfaceMember></gml:MultiSurface></bldg:lod3MultiSurface></bldg:RoofSurface></bldg:boundedBy>'
            '</bldg:BuildingPart></bldg:consistsOfBuildingPart>')
    p = tmp_path / "yard.gml"
    p.write_text(_doc(_building("Y", part)))
    m, s = model_stats(p, generalize_to_lod2=True)
    assert s.buildings == 1 and m.building_ids == ("Y",)
    assert m.triangle_areas().sum() == pytest.approx(144.0 - 16.0)


@pytest.mark.parametrize("bad", ["1 2 x", "1 2 nan"])
def test_bad_coordinates_name_the_polygon(tmp_path, bad):
    p = tmp_path / "coords.gml"
    body = ('<bldg:lod2MultiSurface><gml:MultiSurface><gml:surfaceMember><gml:Polygon gml:id="BADPOLY">'
            '<gml:exterior><gml:LinearRing><gml:posList>0 0 0 1 0 0 ' + bad + ' 0 0 0</gml:posList>'
            '</gml:LinearRing></gml:exterior></gml:Polygon></gml:surfaceMember></gml:MultiSurface>'
            '</bldg:lod2MultiSurface>')
    p.write_text(_doc(_building("C", body)))
    with pytest.raises(InputError, match=r"\[BADPOLY\]"):
        load_city_model(p)


def test_orientable_surface_minus_flips_the_winding(tmp_path):
    ring = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)]  # counter-clockwise from above: normal +z
    body = ('<bldg:lod2MultiSurface><gml:MultiSurface><gml:surfaceMember><gml:OrientableSurface orientation="-">'
            '<gml:baseSurface>' + _poly("F", ring) + '</gml:baseSurface></gml:OrientableSurface></gml:surfaceMember>'
            '<gml:surfaceMember>' + _poly("G", [(x + 2, y, z) for x, y, z in ring]) + '</gml:surfaceMember>'
            '</gml:MultiSurface></bldg:lod2MultiSurface>')
    p = tmp_path / "orient.gml"
    p.write_text(_doc(_building("O", body)))
    m = load_city_model(p)
    tv = m.triangle_vertices()
    nz = np.cross(tv[:, 1] - tv[:, 0], tv[:, 2] - tv[:, 0])[:, 2]
    flipped = tv[:, :, 0].mean(axis=1) < 1.5
    assert np.all(nz[flipped] < 0) and np.all(nz[~flipped] > 0)


def test_cityjson_multisolid_and_obj_materials(tmp_path):
    d = _cityjson_2(with_template=False)
    g = d["CityObjects"]["b1-p"]["geometry"][0]
    g["type"] = "MultiSolid"
    g["boundaries"] = [g["boundaries"]]
    g["semantics"]["values"] = [g["semantics"]["values"]]
    p = tmp_path / "ms.json"
    p.write_text(json.dumps(d))
    m, s = model_stats(p)
    assert s.classes == {"WallSurface": 4, "RoofSurface": 2, "GroundSurface": 2, "Window": 2, "Other": 2}
    obj = tmp_path / "mtl.obj"
    obj.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nusemtl roof_tiles\nf 1 2 3\nusemtl glass_window\nf 1 3 2\n")
    m, s = model_stats(obj, source_crs="EPSG:25832")
    assert s.classes == {"RoofSurface": 1, "Window": 1} and m.building_ids == ()


def test_utf16_doctype_is_refused(tmp_path):
    p = tmp_path / "u16.gml"
    p.write_bytes(XXE.replace('<?xml version="1.0"?>', '<?xml version="1.0" encoding="UTF-16"?>').encode("utf-16"))
    with pytest.raises(InputError, match="DOCTYPE"):
        load_city_model(p)


@pytest.mark.parametrize("mutate", [
    lambda d: d["CityObjects"]["b2"]["geometry"][0].update(boundaries=[99]),      # reference point missing
    lambda d: d["CityObjects"]["b1-p"]["geometry"][0].update(boundaries=[[[[0, 1, 77]]]]),  # vertex missing
    lambda d: d.update(vertices=[[0, 0]]),                                        # 2D vertices
])
def test_broken_cityjson_is_one_input_error(tmp_path, mutate):
    d = _cityjson_2()
    mutate(d)
    p = tmp_path / "broken.json"
    p.write_text(json.dumps(d))
    with pytest.raises(InputError) as e:
        load_city_model(p)
    assert str(e.value).startswith(str(p)) and "\n" not in str(e.value)


def test_bad_template_reference_is_a_counted_warning(tmp_path):
    d = _cityjson_2()
    d["CityObjects"]["b2"]["geometry"][0]["template"] = "x"
    p = tmp_path / "tpl.json"
    p.write_text(json.dumps(d))
    m, s = model_stats(p)
    assert s.buildings == 1 and s.warnings == {"geometries without a LoD skipped": 1}


def test_mesh_lod_from_file_name_then_request(tmp_path):
    text = "v 0 0 0\nv 1 0 0\nv 1 1 0\nf 1 2 3\n"
    (tmp_path / "city_LoD2.obj").write_text(text)
    (tmp_path / "city.obj").write_text(text)
    assert set(load_city_model(tmp_path / "city_LoD2.obj", lod=3, source_crs="EPSG:25832").tri_lod) == {2}
    assert set(load_city_model(tmp_path / "city.obj", lod=3, source_crs="EPSG:25832").tri_lod) == {3}
    assert set(load_city_model(tmp_path / "city.obj", source_crs="EPSG:25832").tri_lod) == {2}
    with pytest.raises(InputError, match="no surfaces at LoD 1"):
        load_city_model(tmp_path / "city_LoD2.obj", lod=1, source_crs="EPSG:25832")


def test_building_parts_choose_their_lod_independently(tmp_path):
    # part P1 has LoD2 and LoD3, part P2 LoD2 only, the building itself a LoD1 block: LoD3 keeps P2 at LoD2
    # and drops the LoD1 block that the parts refine
    walls, roof, ground = _box(0, 0, 4, 4, 3)
    lod1 = "<bldg:lod1Solid><gml:Solid><gml:exterior><gml:CompositeSurface>" + "".join(
        f"<gml:surfaceMember>{_poly(None, r)}</gml:surfaceMember>" for r in walls + [roof, ground]) + \
        "</gml:CompositeSurface></gml:exterior></gml:Solid></bldg:lod1Solid>"
    def part(pid, inner):
        return (f'<bldg:consistsOfBuildingPart><bldg:BuildingPart gml:id="{pid}">{inner}'
                f'</bldg:BuildingPart></bldg:consistsOfBuildingPart>')
    body = lod1 + part("P1", _lod2_with_solid_links("p1") + _lod3_wall_with_window("p1")) + \
        part("P2", _lod2_with_solid_links("p2", x0=20.0))
    p = tmp_path / "parts.gml"
    p.write_text(_doc(_building("B", body)))
    m, s = model_stats(p, lod=3)
    assert s.buildings == 1 and m.building_ids == ("B",)
    assert s.lods == [2, 3]
    xs = m.triangle_vertices()[:, :, 0].mean(axis=1)
    assert set(m.tri_lod[xs > 15]) == {2} and set(m.tri_lod[xs < 15]) == {3}
    m1, s1 = model_stats(p, lod=1)
    assert s1.lods == [1] and m1.n_triangles == 12
    m2, s2 = model_stats(p, lod=2)
    assert s2.lods == [2] and m2.n_triangles == 24


def test_generalise_with_lod2_request_starts_from_lod3(two_buildings):
    a = load_city_model(two_buildings, lod=2, generalize_to_lod2=True)
    b = load_city_model(two_buildings, lod=3, generalize_to_lod2=True)
    assert a.n_triangles == b.n_triangles and set(a.tri_lod) == {2}
    assert not np.any(a.tri_class == SurfaceClass.WINDOW)


def test_gzip_compressed_models(tmp_path, two_buildings):
    import gzip

    gz = tmp_path / "two.gml.gz"
    gz.write_bytes(gzip.compress(two_buildings.read_bytes()))
    assert load_city_model(gz).n_triangles == load_city_model(two_buildings).n_triangles
    cj = tmp_path / "c.city.json.gz"
    cj.write_bytes(gzip.compress(json.dumps(_cityjson_2()).encode()))
    assert model_stats(cj)[1].buildings == 2
    cut = tmp_path / "cut.gml.gz"
    cut.write_bytes(gzip.compress(two_buildings.read_bytes())[:300])
    with pytest.raises(InputError) as e:
        load_city_model(cut)
    assert str(e.value).startswith(str(cut)) and "\n" not in str(e.value)
    laughs = tmp_path / "laughs.gml.gz"
    laughs.write_bytes(gzip.compress(LAUGHS.encode()))
    with pytest.raises(InputError, match="DOCTYPE"):
        load_city_model(laughs)
