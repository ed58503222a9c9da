"""The readers on the real city models in ../shared/data/citymodels (skipped without them).

Known answers come from the files themselves, counted independently of the reader (plain lxml here), from the
FZK-Haus being one building written in two CityGML versions, and from Route 3's OBJ being the same campus as
TUM_Munich.gml in another CRS.
"""

from __future__ import annotations

import numpy as np
import pytest
from lxml import etree

from fusionloc.citymodel import load_city_model, model_stats
from fusionloc.citymodel.triangulate import triangulate_polygon
from fusionloc.types import SurfaceClass

GML = "{http://www.opengis.net/gml}"
BLDG = "{http://www.opengis.net/citygml/building/2.0}"


@pytest.fixture(scope="module")
def ingolstadt(citymodels):
    files = sorted((citymodels / "ingolstadt-lod3").glob("*/*.xml"))
    if not files:
        pytest.skip("Ingolstadt LoD3 files not found")
    return files


# ------------------------------------------------------------------------------------------- Ingolstadt LoD3
@pytest.mark.slow
def test_ingolstadt_window_and_door_counts_match_the_files(ingolstadt):
    total = {"Window": 0, "Door": 0}
    for f in ingolstadt:
        tree = etree.parse(str(f))
        expected = {"Window": len(tree.findall(f".//{BLDG}Window")), "Door": len(tree.findall(f".//{BLDG}Door"))}
        mesh, stats = model_stats(f)
        assert stats.openings == expected, f.name
        assert stats.lods == [3] and stats.buildings == 1
        assert mesh.crs == "EPSG:32632"
        for k in total:
            total[k] += expected[k]
        # windows and doors are real triangles of the mesh
        if expected["Window"]:
            assert np.count_nonzero(mesh.tri_class == SurfaceClass.WINDOW) > 0
    assert total["Window"] > 400 and total["Door"] > 20  # the set really has openings


def _ring(lr) -> np.ndarray:
    r = np.array(lr.find(f"{GML}posList").text.split(), float).reshape(-1, 3)
    return r[:-1] if len(r) > 1 and np.array_equal(r[0], r[-1]) else r  # GML repeats the first point


def _newell(r: np.ndarray) -> np.ndarray:
    c = r - r.mean(axis=0)
    return np.cross(c, np.roll(c, -1, axis=0)).sum(axis=0)


def _rings_cross(rings2d) -> bool:
    """True if two non-adjacent edges of the rings cross properly (an invalid, self-intersecting polygon)."""
    segs = [(k, i, len(r), r[i], r[(i + 1) % len(r)]) for k, r in enumerate(rings2d) for i in range(len(r))]
    def o(a, b, c):
        return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
    for a in range(len(segs)):
        ka, ia, na, p, q = segs[a]
        for b in range(a + 1, len(segs)):
            kb, ib, _, r, s = segs[b]
            if ka == kb and (abs(ia - ib) <= 1 or abs(ia - ib) == na - 1):
                continue
            if o(r, s, p) * o(r, s, q) < 0 and o(p, q, r) * o(p, q, s) < 0:
                return True
    return False


@pytest.mark.slow
def test_ingolstadt_every_polygon_triangulates_to_its_area_with_holes(ingolstadt):
    """Area in the polygon's best-fit plane: exterior minus holes (shoelace) == sum of the triangles (1e-6)."""
    n = degenerate = invalid = 0
    for f in ingolstadt:
        for p in etree.parse(str(f)).iter(f"{GML}Polygon"):
            ext = _ring(p.find(f"{GML}exterior/{GML}LinearRing"))
            holes = [_ring(x) for x in p.findall(f"{GML}interior/{GML}LinearRing")]
            n += 1
            N = _newell(ext)
            res = triangulate_polygon(ext, holes)
            if res is None:
                degenerate += 1
                assert np.linalg.norm(N) < 1e-6, p.get(f"{GML}id")  # only area-less polygons may be skipped
                continue
            _, _, vt = np.linalg.svd(ext - ext.mean(axis=0))
            nrm = vt[2] if N @ vt[2] > 0 else -vt[2]
            expected = 0.5 * (N @ nrm) - sum(0.5 * abs(_newell(h) @ nrm) for h in holes)
            v, t = res
            tv = v[t]
            got = 0.5 * np.abs(np.cross(tv[:, 1] - tv[:, 0], tv[:, 2] - tv[:, 0]) @ nrm).sum()
            if abs(got - expected) > 1e-6 * expected:
                # only self-intersecting rings (no defined area) may disagree
                o = ext.mean(axis=0)
                rings2d = [(r - o) @ vt[:2].T for r in [ext, *holes]]
                assert _rings_cross(rings2d), (f.name, p.get(f"{GML}id"), expected, got)
                invalid += 1
    assert n > 20000
    assert degenerate < 0.02 * n and invalid < 0.002 * n


def test_ingolstadt_generalised_to_lod2_has_no_openings_and_closed_walls(ingolstadt):
    f = next(x for x in ingolstadt if x.name == "4018115.xml") if any(x.name == "4018115.xml" for x in ingolstadt) \
        else ingolstadt[1]
    m3 = load_city_model(f)
    m2 = load_city_model(f, generalize_to_lod2=True, origin=m3.origin)
    for c in (SurfaceClass.WINDOW, SurfaceClass.DOOR, SurfaceClass.INSTALLATION):
        assert not np.any(m2.tri_class == c)
    assert set(np.unique(m2.tri_lod)) == {2}
    # the closed walls are larger than the walls with holes: the holes' area came back
    w3 = m3.triangle_areas()[m3.tri_class == SurfaceClass.WALL].sum()
    w2 = m2.triangle_areas()[m2.tri_class == SurfaceClass.WALL].sum()
    assert w2 > w3 + 1.0
    def roofs(m):
        return m.triangle_areas()[m.tri_class == SurfaceClass.ROOF].sum()
    assert roofs(m2) == pytest.approx(roofs(m3), rel=1e-9) or roofs(m2) > roofs(m3)


# ------------------------------------------------------------------------------------------- FZK-Haus 2.0 / 3.0
def _tri_set(mesh):
    tv = mesh.triangle_vertices() + mesh.origin
    keys = [tuple(sorted(map(tuple, np.round(t, 3)))) + (int(c),) for t, c in zip(tv, mesh.tri_class)]
    return sorted(keys)


@pytest.mark.parametrize("lod, v2, v3", [
    (1, "fzk_haus_lod1_v2.gml", "FZK-Haus-LoD1-KIT-IAI-KHH-B36-V1__v3.gml"),
    (2, "fzk_haus_lod2_v2.gml", "FZK-Haus-LoD2-KIT-IAI-KHH-B36-V1__v3.gml"),
    (3, "fzk_haus_lod3_v2.gml", "FZK-Haus-LoD3-KIT-IAI-KHH-B36-V1__v3.gml"),
])
def test_fzk_haus_citygml2_and_3_give_the_same_triangles(citymodels, lod, v2, v3):
    d = citymodels / "fzk-haus"
    m2, s2 = model_stats(d / v2, lod=lod)
    m3, s3 = model_stats(d / v3, lod=lod)
    assert s2.lods == s3.lods == [lod]
    assert m2.crs == m3.crs == "EPSG:5555"  # ETRS89 / UTM 32N + DHHN92, from the AdV name
    assert m2.n_triangles == m3.n_triangles > 0
    assert _tri_set(m2) == _tri_set(m3)
    assert s2.classes == s3.classes
    if lod == 3:
        assert s2.openings == s3.openings == {"Window": 11, "Door": 2}


def test_fzk_haus_lod_fallback(citymodels):
    # asking the LoD2 file for LoD3 falls back to LoD2; asking the LoD3 file for LoD1 finds nothing lower
    m, s = model_stats(citymodels / "fzk-haus" / "fzk_haus_lod2_v2.gml", lod=3)
    assert s.lods == [2] and s.buildings == 1
    from fusionloc.errors import InputError
    with pytest.raises(InputError, match="no surfaces at LoD 1"):
        load_city_model(citymodels / "fzk-haus" / "fzk_haus_lod3_v2.gml", lod=1)


# ------------------------------------------------------------------------------------------- TUM campus vs Route 3
@pytest.mark.slow
def test_tum_munich_gk4_transformed_lies_on_route3_obj(citymodels, route3):
    """Wall corners of TUM_Munich.gml (GK4 + DHHN92) in EPSG:25832 against the vertices of Route 3's UTM mesh."""
    from scipy.spatial import cKDTree

    tum, stats = model_stats(citymodels / "tum-campus-lod2-gk4" / "TUM_Munich.gml", project_crs="EPSG:25832")
    assert stats.buildings == 290
    assert stats.surfaces == {"WallSurface": 3654, "RoofSurface": 915, "GroundSurface": 290}
    obj = load_city_model(route3 / "mesh" / "TUM_LoD2.obj", source_crs="EPSG:25832", origin=tum.origin)
    assert obj.crs == tum.crs == "EPSG:25832"
    corners = np.unique(np.round(tum.vertices[tum.triangles[tum.tri_class == SurfaceClass.WALL]].reshape(-1, 3), 3),
                        axis=0)
    lo, hi = obj.vertices.min(axis=0), obj.vertices.max(axis=0)
    corners = corners[np.all((corners[:, :2] > lo[:2] + 5) & (corners[:, :2] < hi[:2] - 5), axis=1)]
    d, i = cKDTree(obj.vertices).query(corners)
    same = d < 2.0  # corners of buildings present in both releases
    dh = np.linalg.norm(corners[same, :2] - obj.vertices[i[same], :2], axis=1)
    print(f"\nTUM_Munich.gml: {same.sum()} of {len(corners)} wall corners matched; "
          f"horizontal distance median {np.median(dh):.3f} m, p95 {np.percentile(dh, 95):.3f} m, "
          f"max {dh.max():.3f} m; mean offset {np.mean(corners[same] - obj.vertices[i[same]], axis=0).round(3)}")
    assert same.sum() > 2000
    assert np.median(dh) < 0.5 and np.percentile(dh, 95) < 1.0


# ------------------------------------------------------------------------------------------- others
def test_arcis21_utm_building(citymodels):
    m, s = model_stats(citymodels / "arcis21-lod2-utm" / "DEBY_LOD2_4959457.gml")
    assert s.crs == "EPSG:25832" and s.buildings == 1 and s.lods == [2]
    assert set(s.classes) == {"WallSurface", "RoofSurface", "GroundSurface"}
    assert 690900 < s.bbox[0][0] < 691100 and 5335900 < s.bbox[0][1] < 5336200


def test_both_cityjson_files_load(citymodels):
    d = citymodels / "cityjson"
    m, s = model_stats(d / "3dbag_one_building_v1.0.json")
    assert s.crs == "EPSG:7415" and s.buildings == 1
    assert s.lods_available == [0, 1, 2] and s.lods == [2]
    assert {"WallSurface", "RoofSurface", "GroundSurface"} <= set(s.classes)
    m1, s1 = model_stats(d / "3dbag_one_building_v1.0.json", lod=1)
    assert s1.lods == [1] and s1.triangles < s.triangles
    from fusionloc.errors import InputError
    with pytest.raises(InputError, match="names no CRS"):
        load_city_model(d / "denhaag_DH_01_subs_v1.1.city.json")
    m, s = model_stats(d / "denhaag_DH_01_subs_v1.1.city.json", source_crs="EPSG:7415")
    assert s.buildings >= 2 and s.lods == [2] and s.crs == "EPSG:7415"
    assert 78000 < s.bbox[0][0] < 79000 and 457000 < s.bbox[0][1] < 459000  # The Hague in RD


def test_fzk_haus_lod0_footprint_and_roof_edge(citymodels):
    m, s = model_stats(citymodels / "fzk-haus" / "fzk_haus_lod0_v2.gml")
    assert s.lods == [0] and s.classes == {"RoofSurface": 2, "GroundSurface": 2}
    # the FZK-Haus footprint is 12 m x 10 m; the roof edge (with overhang) 13 m x 11 m
    a = m.triangle_areas()
    assert a[m.tri_class == SurfaceClass.GROUND].sum() == pytest.approx(120.0, rel=1e-6)
    assert a[m.tri_class == SurfaceClass.ROOF].sum() == pytest.approx(143.0, rel=1e-6)
