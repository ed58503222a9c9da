"""The readers' common intermediate form, and the steps from it to a SemanticMesh.

Every reader fills a :class:`RawModel`: polygons (rings in the file's own coordinates) with their building, surface,
class, LoD and CRS name, and/or ready-made triangle chunks (meshes).  :func:`build_mesh` then selects the LoD per
building, optionally generalises LoD3 to LoD2, triangulates, transforms to the project CRS and moves to the local
frame.  Keeping this in one place makes CityGML, CityJSON and OBJ behave identically.
"""

from __future__ import annotations

import logging
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from fusionloc.citymodel.triangulate import TriangulationStats, clean_ring, triangulate_polygon
from fusionloc.errors import InputError
from fusionloc.types import SemanticMesh, SurfaceClass

log = logging.getLogger(__name__)

OPENING_CLASSES = (SurfaceClass.WINDOW, SurfaceClass.DOOR)
#: classes a LoD3 -> LoD2 generalisation drops
GENERALISE_DROP = (SurfaceClass.WINDOW, SurfaceClass.DOOR, SurfaceClass.INSTALLATION)


@dataclass
class RawPolygon:
    building: int              # index into RawModel.building_ids
    surface: str               # surface id (semantic surface's id, else polygon id)
    cls: int                   # SurfaceClass
    lod: int
    rings: list                # [exterior (N,3), interior (M,3), ...] in the CRS named by ``srs``
    srs: str | None = None
    opening: str | None = None  # id of the Window/Door object this polygon belongs to
    part: int = -1             # BuildingPart (or CityJSON child object) it belongs to; -1 = the building itself


@dataclass
class RawTriangles:
    """Already-triangulated geometry (OBJ/PLY, CityJSON is polygonal): one chunk."""

    vertices: np.ndarray       # (V,3) float64 in ``srs``
    triangles: np.ndarray      # (T,3) int
    tri_class: np.ndarray      # (T,) uint8
    tri_building: np.ndarray   # (T,) int32 index into RawModel.building_ids (-1 none)
    tri_surface: list          # (T,) surface id strings, or a single id for all
    lod: int
    srs: str | None = None


@dataclass
class RawModel:
    path: str
    fmt: str
    building_ids: list = field(default_factory=list)
    polygons: list = field(default_factory=list)
    chunks: list = field(default_factory=list)
    default_srs: str | None = None
    warnings: Counter = field(default_factory=Counter)
    axis_order_of_crs: bool = False  # coordinates follow the CRS's axis order (GML), not always x/y

    def add_building(self, bid: str) -> int:
        self.building_ids.append(bid)
        return len(self.building_ids) - 1


@dataclass
class ModelStats:
    """What ``fusionloc model info`` prints."""

    file: str
    format: str
    buildings: int
    triangles: int
    classes: dict
    surfaces: dict
    openings: dict
    lods: list
    lods_available: list
    crs: str | None
    bbox: list
    origin: list
    degenerate_polygons: int
    buildings_without_lod: int
    warnings: dict

    def to_json(self) -> dict:
        return dict(self.__dict__)


def _select_lod(raw: RawModel, lod: int | None) -> tuple[list[RawPolygon], list[RawTriangles], dict]:
    """Per building part: the requested LoD or the best lower one (None = the highest it has).

    Parts choose independently, so a LoD3 part does not hide its LoD2-only sibling.  The building's own geometry
    (e.g. a LoD0 footprint of a building whose parts carry the solids) is dropped where a part has a higher LoD.
    """
    lods_of: dict[tuple, set] = {}
    for p in raw.polygons:
        lods_of.setdefault((p.building, p.part), set()).add(p.lod)
    chosen: dict[tuple, int] = {}
    missing_b: set = set()
    for key, ls in lods_of.items():
        cand = [x for x in ls if lod is None or x <= lod]
        if cand:
            chosen[key] = max(cand)
        else:
            missing_b.add(key[0])
    best_part: dict[int, int] = {}
    for (b, part), L in chosen.items():
        if part >= 0:
            best_part[b] = max(best_part.get(b, -1), L)
    for b, L in best_part.items():
        if chosen.get((b, -1), 99) < L:
            del chosen[(b, -1)]
    have = {b for b, _ in chosen}
    polys = [p for p in raw.polygons if chosen.get((p.building, p.part), -1) == p.lod]
    chunks = [c for c in raw.chunks if lod is None or c.lod <= lod]
    available = sorted({p.lod for p in raw.polygons} | {c.lod for c in raw.chunks})
    return polys, chunks, {"chosen": chosen, "missing": len(missing_b - have), "available": available}


def _generalise(polys: list[RawPolygon]) -> list[RawPolygon]:
    """LoD3 -> LoD2 look: drop openings and installations and close the holes they sat in.

    Wall holes are always closed (that is where windows and doors sit).  A hole in another surface (a roof
    window, a courtyard in a ground surface) is closed only if a dropped opening/installation lies in it, so a
    real courtyard stays open.
    """
    dropped: dict[int, list[np.ndarray]] = {}
    for p in polys:
        if p.lod == 3 and p.cls in GENERALISE_DROP:
            dropped.setdefault(p.building, []).append(np.asarray(p.rings[0]).mean(axis=0))
    out = []
    for p in polys:
        if p.lod != 3:
            out.append(p)
            continue
        if p.cls in GENERALISE_DROP:
            continue
        if p.cls == SurfaceClass.WALL or len(p.rings) == 1:
            rings = p.rings[:1]
        else:
            centres = np.asarray(dropped.get(p.building, np.zeros((0, 3)))).reshape(-1, 3)
            rings = [p.rings[0]]
            for h in p.rings[1:]:
                lo, hi = h.min(axis=0) - 0.5, h.max(axis=0) + 0.5
                if not np.any(np.all((centres >= lo) & (centres <= hi), axis=1)):
                    rings.append(h)
        out.append(RawPolygon(p.building, p.surface, p.cls, 2, rings, p.srs, None, p.part))
    return out


#: a building whose centre lies this far from the median centre of the model, and FAR_FACTOR times farther
#: than the median building does, is no part of this city (a typo in its coordinates or its srsName)
FAR_MIN_M = 10_000.0
FAR_FACTOR = 20.0
#: models wider than this get a warning (a state's LoD2 comes in tiles far smaller)
MAX_MODEL_EXTENT_M = 200_000.0


def _near_the_rest(V: np.ndarray, T: np.ndarray, B: np.ndarray, raw: RawModel) -> np.ndarray:
    """Per triangle: False for the triangles of buildings far from all the others (dropped, counted)."""
    keep = np.ones(len(T), bool)
    ok = B >= 0
    if not ok.any():
        return keep
    n = int(B[ok].max()) + 1
    p = V[T[ok, 0], :2]
    cnt = np.bincount(B[ok], minlength=n).astype(float)
    have = cnt > 0
    if have.sum() < 3:
        return keep
    centres = np.column_stack([np.bincount(B[ok], p[:, 0], n), np.bincount(B[ok], p[:, 1], n)])[have] / \
        cnt[have, None]
    d = np.hypot(*(centres - np.median(centres, axis=0)).T)
    far_ids = np.nonzero(have)[0][d > max(FAR_MIN_M, FAR_FACTOR * float(np.median(d)))]
    if len(far_ids):
        names = ", ".join(raw.building_ids[i] for i in far_ids[:3]) + (" ..." if len(far_ids) > 3 else "")
        raw.warnings[f"buildings more than {FAR_MIN_M / 1000:.0f} km from the rest of the model dropped "
                     f"({names})"] += len(far_ids)
        keep &= ~np.isin(B, far_ids)
    return keep


def _source_crs(raw: RawModel, groups: dict, source_crs, describe_without_crs: bool) -> dict | None:
    """Each polygon group's CRS: its srsName, else the file's, else ``source_crs``; None for a CRS-less model
    that is only described.  ``source_crs`` also stands in for a srsName that is named but unknown."""
    from fusionloc import geo

    crs_of: dict = {}
    for srs in groups:
        name = srs if srs is not None else raw.default_srs
        if name is None:
            name = source_crs
        if name is None:
            if describe_without_crs:
                raw.warnings["the file names no CRS: coordinates as written"] += 1
                return None
            raise InputError(raw.path, "the file names no CRS (srsName / referenceSystem); give one: source_crs "
                                       "in the configuration or --source-crs (e.g. EPSG:25832)")
        try:
            crs_of[srs] = geo.parse_srs(name, raw.path)
        except InputError:
            if source_crs is None or name == source_crs:
                raise
            raw.warnings[f"unknown CRS {name!r} read as the given source CRS {source_crs}"] += 1
            crs_of[srs] = geo.parse_srs(source_crs, raw.path)
    return crs_of


def build_mesh(raw: RawModel, lod: int | None = None, *, generalize_to_lod2: bool = False, source_crs=None,
               project_crs=None, origin=None, describe_without_crs: bool = False) -> tuple[SemanticMesh, ModelStats]:
    from fusionloc import geo

    path = raw.path
    # generalising *to* LoD2 starts from LoD3 where a building has it
    polys, chunks, sel = _select_lod(raw, 3 if generalize_to_lod2 and lod == 2 else lod)
    if generalize_to_lod2:
        polys = _generalise(polys)

    # ---- triangulate, grouped by the CRS each polygon names
    groups: dict[str | None, dict] = {}
    tstats = TriangulationStats()
    surface_index: dict[str, int] = {}
    surface_ids: list[str] = []

    def sid(s: str) -> int:
        i = surface_index.get(s)
        if i is None:
            i = surface_index[s] = len(surface_ids)
            surface_ids.append(s)
        return i

    def group(srs):
        g = groups.get(srs)
        if g is None:
            g = groups[srs] = {"v": [], "t": [], "cls": [], "bld": [], "srf": [], "lod": [], "nv": 0}
        return g

    openings: dict[int, set] = {int(c): set() for c in OPENING_CLASSES}
    for p in polys:
        tstats.polygons += 1
        ext = clean_ring(p.rings[0])
        if len(ext) == 3 and len(p.rings) == 1:
            res = _triangle(ext)
        elif len(ext) == 4 and len(p.rings) == 1:  # most walls and roof planes: split, no plane fit
            res = _quad(ext)
            if res is None:
                res = triangulate_polygon(ext, ())
        else:
            res = triangulate_polygon(ext, p.rings[1:])
        if res is None:
            tstats.degenerate += 1
            continue
        v, t = res
        g = group(p.srs)
        g["v"].append(v)
        g["t"].append(t + g["nv"])
        g["nv"] += len(v)
        n = len(t)
        g["cls"].append(np.full(n, p.cls, np.uint8))
        g["bld"].append(np.full(n, p.building, np.int32))
        g["srf"].append(np.full(n, sid(p.surface), np.int32))
        g["lod"].append(np.full(n, p.lod, np.uint8))
        tstats.triangles += n
        if p.opening is not None and p.cls in openings:
            openings[p.cls].add((p.building, p.opening))
    for c in chunks:
        g = group(c.srs)
        g["v"].append(np.asarray(c.vertices, np.float64))
        g["t"].append(np.asarray(c.triangles, np.int64) + g["nv"])
        g["nv"] += len(c.vertices)
        n = len(c.triangles)
        g["cls"].append(np.asarray(c.tri_class, np.uint8))
        g["bld"].append(np.asarray(c.tri_building, np.int32))
        if isinstance(c.tri_surface, str):
            g["srf"].append(np.full(n, sid(c.tri_surface), np.int32))
        else:
            g["srf"].append(np.array([sid(s) for s in c.tri_surface], np.int32).reshape(n))
        g["lod"].append(np.full(n, c.lod, np.uint8))
        tstats.triangles += n

    groups = {k: g for k, g in groups.items() if g["t"]}
    if not groups:
        what = f" at LoD {lod}" if lod is not None else ""
        if lod is not None and sel["available"]:
            why = (f"the file has LoD {', '.join(map(str, sel['available']))} only"
                   + ("; generalize_to_lod2 turns LoD3 into LoD2" if lod == 2 and 3 in sel["available"] else ""))
        else:
            why = f"empty model, or no building geometry; {tstats.degenerate} degenerate polygons skipped"
        raise InputError(path, f"the city model has no surfaces{what} ({why})")

    # ---- CRS: each group's source CRS, the project CRS, the local origin
    crs_of = _source_crs(raw, groups, source_crs, describe_without_crs and project_crs is None)
    first = next(iter(groups))
    if crs_of is None:
        dst = None
    elif project_crs is not None:
        dst = geo.parse_srs(project_crs, path)
    else:
        v0 = np.concatenate(groups[first]["v"])
        if raw.axis_order_of_crs and geo.lat_first(crs_of[first]) and np.all(np.abs(v0[:, 0]) <= 90.0):
            v0 = v0[:, [1, 0, 2]]
        dst = geo.default_project_crs(crs_of[first], v0)
    verts, tris, cls, bld, srf, tlod = [], [], [], [], [], []
    voff = 0
    for srs, g in groups.items():
        v = np.concatenate(g["v"])
        if dst is not None:
            if raw.axis_order_of_crs and geo.lat_first(crs_of[srs]) and np.all(np.abs(v[:, 0]) <= 90.0):
                v = v[:, [1, 0, 2]]  # GML lat/lon -> lon/lat (pyproj runs always_xy)
            note = geo.datum_shift_note(crs_of[srs], dst)
            if note:
                raw.warnings[note] += 1
            v = geo.transform_points(v, crs_of[srs], dst, path)
        verts.append(v)
        tris.append(np.concatenate(g["t"]) + voff)
        voff += len(v)
        cls.append(np.concatenate(g["cls"]))
        bld.append(np.concatenate(g["bld"]))
        srf.append(np.concatenate(g["srf"]))
        tlod.append(np.concatenate(g["lod"]))
    V = np.concatenate(verts)
    T = np.concatenate(tris)
    B = np.concatenate(bld)
    C = np.concatenate(cls)
    S_all, L_all = np.concatenate(srf), np.concatenate(tlod)
    if dst is not None and len({geo.crs_name(c) for c in crs_of.values()}) > 1:
        raw.warnings[f"polygons in {len(set(map(geo.crs_name, crs_of.values())))} different CRS (srsName): "
                     f"{', '.join(sorted(set(map(geo.crs_name, crs_of.values()))))}"] += 1
    keep = _near_the_rest(V, T, B, raw)
    if not keep.all():
        T, B, C, S_all, L_all = T[keep], B[keep], C[keep], S_all[keep], L_all[keep]
    used_v = np.zeros(len(V), bool)
    used_v[T.ravel()] = True
    lo, hi = V[used_v].min(axis=0), V[used_v].max(axis=0)
    if np.hypot(*(hi - lo)[:2]) > MAX_MODEL_EXTENT_M:
        raw.warnings[f"the model spans {np.hypot(*(hi - lo)[:2]) / 1000:.0f} km (a mixed or wrong srsName?)"] += 1
    org = geo.local_origin(V[used_v]) if origin is None else np.asarray(origin, np.float64).reshape(3)
    mesh = SemanticMesh(
        vertices=V - org,
        triangles=T.astype(np.int32),
        tri_class=C.astype(np.uint8),
        tri_building=B.astype(np.int32),
        tri_surface=S_all.astype(np.int32),
        tri_lod=L_all.astype(np.uint8),
        building_ids=tuple(raw.building_ids),
        surface_ids=tuple(surface_ids),
        crs=None if dst is None else geo.crs_name(dst),
        origin=org,
    )
    if not keep.all():
        mesh = mesh.select(np.ones(mesh.n_triangles, bool))  # the dropped buildings' vertices go too
    S = mesh.tri_surface
    classes, surfaces = {}, {}
    for c in np.unique(C):
        name = SurfaceClass(int(c)).citygml_name
        classes[name] = int(np.count_nonzero(C == c))
        surfaces[name] = int(len(np.unique(S[C == c])))
    stats = ModelStats(
        file=path, format=raw.fmt,
        buildings=int(len(np.unique(B[B >= 0]))),
        triangles=mesh.n_triangles,
        classes=classes, surfaces=surfaces,
        openings={"Window": len(openings[int(SurfaceClass.WINDOW)]), "Door": len(openings[int(SurfaceClass.DOOR)])},
        lods=sorted(int(x) for x in np.unique(mesh.tri_lod)),
        lods_available=sel["available"],
        crs=mesh.crs,
        bbox=[lo.tolist(), hi.tolist()],
        origin=org.tolist(),
        degenerate_polygons=tstats.degenerate,
        buildings_without_lod=sel["missing"],
        warnings=dict(raw.warnings),
    )
    if stats.degenerate_polygons:
        log.warning("%s: %d degenerate polygons skipped (fewer than 3 distinct points or no area)", path,
                    stats.degenerate_polygons)
    if stats.buildings_without_lod:
        log.warning("%s: %d buildings have neither LoD %s nor a lower one", path, stats.buildings_without_lod, lod)
    for k, v in stats.warnings.items():
        log.warning("%s: %d x %s", path, v, k)
    return mesh, stats


def summarize_mesh(mesh: SemanticMesh) -> dict:
    """The ``model info`` figures of a mesh already in memory (bbox in the mesh's CRS, absolute)."""
    C, B = mesh.tri_class, mesh.tri_building
    used = np.unique(mesh.triangles.ravel()) if mesh.n_triangles else np.zeros(0, int)
    v = mesh.vertices[used] + mesh.origin if len(used) else np.zeros((0, 3))
    return {
        "buildings": int(len(np.unique(B[B >= 0]))),
        "triangles": mesh.n_triangles,
        "classes": {SurfaceClass(int(c)).citygml_name: int(np.count_nonzero(C == c)) for c in np.unique(C)},
        "lods": sorted(int(x) for x in np.unique(mesh.tri_lod)),
        "crs": mesh.crs,
        "bbox": [v.min(axis=0).tolist(), v.max(axis=0).tolist()] if len(v) else None,
    }


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _quad(ring: np.ndarray):
    """A 4-corner polygon as two triangles along a diagonal that keeps both facing like the ring (the 0-2
    diagonal, else 1-3 for a concave corner); None when neither does (left to the general triangulation)."""
    r = (ring - ring[0]).tolist()
    n = [0.0, 0.0, 0.0]
    for k in range(4):  # Newell's normal
        (x1, y1, z1), (x2, y2, z2) = r[k], r[(k + 1) % 4]
        n[0] += (y1 - y2) * (z1 + z2)
        n[1] += (z1 - z2) * (x1 + x2)
        n[2] += (x1 - x2) * (y1 + y2)
    for tris in (((0, 1, 2), (0, 2, 3)), ((0, 1, 3), (1, 2, 3))):
        ok = True
        for i, j, k in tris:
            a, b, c = r[i], r[j], r[k]
            t = _cross([b[0] - a[0], b[1] - a[1], b[2] - a[2]], [c[0] - a[0], c[1] - a[1], c[2] - a[2]])
            if t[0] * n[0] + t[1] * n[1] + t[2] * n[2] <= 0 or t[0] ** 2 + t[1] ** 2 + t[2] ** 2 < 4e-16:
                ok = False
                break
        if ok:
            return np.asarray(ring, np.float64), np.array(tris, np.int32)
    return None


def _triangle(ring: np.ndarray):
    """Fast path for a polygon that is already a triangle."""
    v = np.asarray(ring[:3], np.float64)
    if np.linalg.norm(np.cross(v[1] - v[0], v[2] - v[0])) < 2e-8:
        return None
    return v, np.array([[0, 1, 2]], np.int32)
