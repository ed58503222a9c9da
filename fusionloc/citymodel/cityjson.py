"""CityJSON 1.0 / 1.1 / 2.0 and CityJSONSeq (.jsonl) reader.

CityJSON stores one shared vertex list (integers with a ``transform`` scale/translate), boundaries as nested
vertex-index arrays, semantics as a ``surfaces`` list plus a ``values`` array of the boundaries' shape, and
repeated geometry as templates (``GeometryInstance``: template vertices, a 4x4 matrix and a reference point).
BuildingParts and installations are merged into their top-level Building (parts choose their LoD on their own);
each integer LoD keeps the most refined geometry (3D BAG's 1.2/1.3 -> the 1.3 one).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from fusionloc.citymodel._io import GZIP_ERRORS, open_text
from fusionloc.citymodel.raw import RawModel, RawPolygon
from fusionloc.errors import InputError
from fusionloc.types import SurfaceClass

_BUILDING_TYPES = {"Building", "BuildingPart", "BuildingInstallation", "BuildingConstructiveElement"}
_INTERIOR_TYPES = {"BuildingStorey", "BuildingRoom", "BuildingUnit", "BuildingFurniture"}
_SURFACE_CLASS = {
    "WallSurface": SurfaceClass.WALL, "RoofSurface": SurfaceClass.ROOF, "GroundSurface": SurfaceClass.GROUND,
    "ClosureSurface": SurfaceClass.CLOSURE, "OuterCeilingSurface": SurfaceClass.OUTER_CEILING,
    "OuterFloorSurface": SurfaceClass.OUTER_FLOOR, "Window": SurfaceClass.WINDOW, "Door": SurfaceClass.DOOR,
}


def _lod_value(lod) -> float:
    try:
        return float(lod)
    except (TypeError, ValueError):
        return -1.0


def _surfaces_of(geom: dict):
    """Yield (surface [rings of vertex indices], semantic value or None) for any surface geometry type."""
    t = geom.get("type")
    b = geom.get("boundaries", [])
    vals = (geom.get("semantics") or {}).get("values")
    if t in ("MultiSurface", "CompositeSurface"):
        for i, s in enumerate(b):
            yield s, _pick(vals, i)
    elif t == "Solid":
        for i, shell in enumerate(b):
            for j, s in enumerate(shell):
                yield s, _pick(_pick(vals, i), j)
    elif t in ("MultiSolid", "CompositeSolid"):
        for k, solid in enumerate(b):
            for i, shell in enumerate(solid):
                for j, s in enumerate(shell):
                    yield s, _pick(_pick(_pick(vals, k), i), j)


def _pick(vals, i):
    if vals is None or not isinstance(vals, list) or i >= len(vals):
        return None
    return vals[i]


class _Reader:
    def __init__(self, path: Path):
        self.path = path
        self.raw = RawModel(path=str(path), fmt="CityJSON")
        self.building_index: dict[str, int] = {}
        self.part_index: dict[str, int] = {}
        self.templates = None
        self.template_vertices = None

    def _header(self, d: dict) -> None:
        if d.get("type") != "CityJSON":
            raise InputError(self.path, f"not a CityJSON document (type {d.get('type')!r})")
        self.version = str(d.get("version", ""))
        if self.version.split(".")[:2] not in (["1", "0"], ["1", "1"], ["2", "0"]):
            raise InputError(self.path, f"'version' {d.get('version')!r} is not a CityJSON version this reader "
                                        f"knows (1.0, 1.1, 2.0)")
        self.raw.fmt = f"CityJSON {self.version}".strip()
        tr = d.get("transform")
        if tr is not None:
            if not isinstance(tr, dict) or "scale" not in tr or "translate" not in tr:
                raise InputError(self.path, "'transform' needs both 'scale' and 'translate' (3 numbers each)")
            self.scale = self._triple(tr["scale"], "transform.scale")
            self.translate = self._triple(tr["translate"], "transform.translate")
            if np.any(self.scale == 0):
                raise InputError(self.path, "'transform.scale' holds a 0")
        else:
            self.scale, self.translate = np.ones(3), np.zeros(3)
        rs = (d.get("metadata") or {}).get("referenceSystem")
        if isinstance(rs, str) and rs.strip():
            self.raw.default_srs = rs
        gt = d.get("geometry-templates")
        if gt:
            self.templates = gt.get("templates", [])
            self.template_vertices = np.asarray(gt.get("vertices-templates", []), np.float64).reshape(-1, 3)

    def _triple(self, v, field: str) -> np.ndarray:
        try:
            a = np.asarray(v, np.float64)
        except (TypeError, ValueError):
            a = np.zeros(0)
        if a.shape != (3,) or not np.all(np.isfinite(a)):
            raise InputError(self.path, f"'{field}' must be 3 finite numbers, not {v!r}")
        return a

    def _vertices(self, verts) -> np.ndarray:
        try:
            v = np.asarray(verts, np.float64).reshape(-1, 3)
        except (ValueError, TypeError):
            raise InputError(self.path, "the vertices are not a list of [x, y, z] numbers") from None
        if not np.all(np.isfinite(v)):
            raise InputError(self.path, "'vertices' holds a value that is not a finite number")
        return v * self.scale + self.translate

    def _root(self, objs: dict, oid: str) -> str:
        seen = set()
        while True:
            parents = objs.get(oid, {}).get("parents") or []
            if not parents or oid in seen or parents[0] not in objs:
                return oid
            seen.add(oid)
            oid = parents[0]

    def _objects(self, objs: dict, V: np.ndarray, prefix: str = "") -> None:
        for oid, obj in objs.items():
            typ = obj.get("type", "")
            if typ in _INTERIOR_TYPES:
                continue
            if typ not in _BUILDING_TYPES:
                if obj.get("geometry"):
                    self.raw.warnings["non-building city objects skipped"] += 1
                continue
            root = self._root(objs, oid)
            b = self.building_index.get(root)
            if b is None:
                b = self.building_index[root] = self.raw.add_building(root)
            part = -1 if root == oid else self._part(oid)
            if typ in ("BuildingInstallation", "BuildingConstructiveElement"):
                # installations go with the (part of the) building they are attached to
                parent = (obj.get("parents") or [root])[0]
                part = -1 if parent == root or parent not in objs else self._part(parent)
            base = SurfaceClass.INSTALLATION if typ in ("BuildingInstallation", "BuildingConstructiveElement") \
                else SurfaceClass.OTHER
            geoms = [g for g in obj.get("geometry", []) or [] if isinstance(g, dict)]
            # per integer LoD keep the most refined geometry of this object
            best: dict[int, tuple[float, int]] = {}
            for gi, g in enumerate(geoms):
                lv = _lod_value(g.get("lod"))
                if g.get("type") == "GeometryInstance" and self.templates is not None:
                    t = g.get("template")
                    if isinstance(t, int) and 0 <= t < len(self.templates):
                        lv = _lod_value(self.templates[t].get("lod"))
                if lv < 0:
                    self.raw.warnings["geometries without a LoD skipped"] += 1
                    continue
                L = int(np.floor(lv))
                if L > 3:
                    continue
                if L not in best or lv > best[L][0]:
                    best[L] = (lv, gi)
            for L, (_, gi) in best.items():
                self._geometry(geoms[gi], V, b, oid, gi, L, base, part)

    def _part(self, oid: str) -> int:
        i = self.part_index.get(oid)
        if i is None:
            i = self.part_index[oid] = len(self.part_index)
        return i

    def _geometry(self, g: dict, V: np.ndarray, b: int, oid: str, gi: int, lod: int, base, part: int) -> None:
        if g.get("type") == "GeometryInstance":
            if self.templates is None:
                self.raw.warnings["geometry instances without templates skipped"] += 1
                return
            ti = g.get("template")
            if not isinstance(ti, int) or not 0 <= ti < len(self.templates):
                raise InputError(self.path, f"'template' {ti!r} is not one of the {len(self.templates)} "
                                            f"geometry-templates", obj=oid)
            t = self.templates[ti]
            r = int(g["boundaries"][0])
            if not 0 <= r < len(V):
                raise InputError(self.path, f"a GeometryInstance's reference point {r} does not exist", obj=oid)
            ref = V[r]
            M = np.asarray(g.get("transformationMatrix", np.eye(4).ravel()), np.float64).reshape(4, 4)
            TV = self.template_vertices
            verts = (np.column_stack([TV, np.ones(len(TV))]) @ M.T)[:, :3] + ref
            g = t
        else:
            verts = V
        surfaces = (g.get("semantics") or {}).get("surfaces") or []
        for k, (surf, sem) in enumerate(_surfaces_of(g)):
            cls = base
            sem_id = None
            if sem is not None and isinstance(sem, int) and 0 <= sem < len(surfaces):
                st = str(surfaces[sem].get("type", ""))
                if base == SurfaceClass.OTHER:
                    cls = _SURFACE_CLASS.get(st, SurfaceClass.OTHER)
                sem_id = f"{oid}/g{gi}/s{sem}"
            try:
                idx = [np.asarray(r, np.int64) for r in surf if len(r)]
                if any(i.ndim != 1 or i.min() < 0 or i.max() >= len(verts) for i in idx):
                    raise IndexError
                rings = [verts[i] for i in idx]
            except (IndexError, TypeError, ValueError):
                raise InputError(self.path, f"a boundary refers to a vertex that does not exist (indices run "
                                            f"0 .. {len(verts) - 1})", obj=oid) from None
            if not rings:
                continue
            opening = sem_id if cls in (SurfaceClass.WINDOW, SurfaceClass.DOOR) else None
            self.raw.polygons.append(RawPolygon(building=b, surface=sem_id or f"{oid}/g{gi}/p{k}", cls=int(cls),
                                                lod=lod, rings=rings, srs=None, opening=opening, part=part))

    def read(self, seq: bool) -> RawModel:
        try:
            if seq:
                with open_text(self.path) as f:
                    lines = [ln for ln in f if ln.strip()]
                if not lines:
                    raise InputError(self.path, "the file is empty")
                self._header(json.loads(lines[0]))
                for n, ln in enumerate(lines[1:], start=2):
                    feat = json.loads(ln)
                    if feat.get("type") != "CityJSONFeature":
                        raise InputError(self.path, f"line {n} is not a CityJSONFeature")
                    self._objects(feat.get("CityObjects", {}), self._vertices(feat.get("vertices", [])))
            else:
                with open_text(self.path) as f:
                    d = json.load(f)
                if not isinstance(d, dict):
                    raise InputError(self.path, "not a CityJSON document")
                self._header(d)
                self._objects(d.get("CityObjects", {}), self._vertices(d.get("vertices", [])))
        except json.JSONDecodeError as e:
            raise InputError(self.path, f"malformed JSON: {e}") from None
        except GZIP_ERRORS as e:
            raise InputError(self.path, f"broken gzip file ({e})") from None
        except UnicodeDecodeError:
            raise InputError(self.path, "not UTF-8 text") from None
        except (AttributeError, KeyError, TypeError, IndexError, ValueError) as e:
            raise InputError(self.path, f"unexpected CityJSON structure ({type(e).__name__}: {e})") from None
        return self.raw


def read_cityjson(path, seq: bool = False) -> RawModel:
    """Read CityJSON (or CityJSONSeq with ``seq=True``) into a RawModel."""
    return _Reader(Path(path)).read(seq)
