"""CityGML 1.0 / 2.0 / 3.0 reader: streaming and secure.

- Streaming: lxml ``iterparse``; each top-level Building is read into polygons (numpy rings) when its end tag
  arrives and its elements are then freed, so memory follows the polygons, not the XML tree.
- Secure: documents with a DOCTYPE (the carrier of entity definitions: billion laughs, external entities) are
  refused before parsing; the parser itself never resolves entities, loads DTDs or touches the network.
- Semantics: Building/BuildingPart, boundedBy/boundary surfaces (Wall, Roof, Ground, Closure, OuterCeiling,
  OuterFloor), openings (Window, Door; 3.0 WindowSurface/DoorSurface), installations, every ``lodN<Geometry>``
  property (solids, multi-surfaces, 2.0 lod0FootPrint/RoofEdge).  Element local names are matched, so the same
  code reads the 1.0, 2.0 and 3.0 namespaces.
- xlinks: a polygon referenced from a solid and from a semantic surface is emitted once per LoD, with the
  semantic class; references to aggregates (MultiSurface, CompositeSurface, Shell, Solid) are expanded.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from lxml import etree

from fusionloc.citymodel._io import GZIP_ERRORS, open_binary
from fusionloc.citymodel.raw import RawModel, RawPolygon
from fusionloc.errors import InputError
from fusionloc.types import SurfaceClass

GML_ID = ("{http://www.opengis.net/gml}id", "{http://www.opengis.net/gml/3.2}id")
XLINK_HREF = "{http://www.w3.org/1999/xlink}href"

_SEMANTIC = {
    "WallSurface": SurfaceClass.WALL,
    "RoofSurface": SurfaceClass.ROOF,
    "GroundSurface": SurfaceClass.GROUND,
    "ClosureSurface": SurfaceClass.CLOSURE,
    "OuterCeilingSurface": SurfaceClass.OUTER_CEILING,
    "OuterFloorSurface": SurfaceClass.OUTER_FLOOR,
    "Window": SurfaceClass.WINDOW,
    "WindowSurface": SurfaceClass.WINDOW,
    "Door": SurfaceClass.DOOR,
    "DoorSurface": SurfaceClass.DOOR,
    "BuildingInstallation": SurfaceClass.INSTALLATION,
    "OuterBuildingInstallation": SurfaceClass.INSTALLATION,
    "BuildingConstructiveElement": SurfaceClass.INSTALLATION,
}
_OPENINGS = {"Window", "Door", "WindowSurface", "DoorSurface"}
_INSTALLATIONS = {"BuildingInstallation", "OuterBuildingInstallation", "BuildingConstructiveElement"}
_POLYGONS = {"Polygon", "PolygonPatch", "Triangle", "Rectangle"}
_AGGREGATES = {"MultiSurface", "CompositeSurface", "Shell", "Solid", "Surface", "OrientableSurface",
               "TriangulatedSurface", "Tin", "MultiGeometry", "CompositeSolid", "MultiSolid"}
# lodN properties that carry surfaces (curves, terrain intersections and implicit geometry do not)
_LOD_PROP = re.compile(r"^lod([0-4])(Solid|MultiSurface|Geometry|FootPrint|RoofEdge|CompositeSurface|Surface)$")
_LOD_OTHER = re.compile(r"^lod([0-4])\w+$")
_SKIP = {"appearance", "Appearance", "address", "Address", "genericAttribute", "externalReference",
         "boundedBy_Envelope", "Envelope", "name", "description"}
_BUILDING = "Building"
_EVENT_TAGS = ["{*}Building", "{*}Envelope", "{*}cityObjectMember", "{*}featureMember", "{*}member",
               "{*}featureMembers"]
_BUILDING_PART = "BuildingPart"


_LOCAL_CACHE: dict = {}


def _local(tag) -> str:
    name = _LOCAL_CACHE.get(tag)
    if name is None:
        name = tag.rsplit("}", 1)[-1] if isinstance(tag, str) else ""
        if isinstance(tag, str):
            _LOCAL_CACHE[tag] = name
    return name


def _gml_id(el) -> str | None:
    for k in GML_ID:
        v = el.get(k)
        if v is not None:
            return v
    return None


def check_prolog(path: Path) -> None:
    """Refuse documents that declare a DOCTYPE (internal entities: billion laughs; external: file/URL reads).

    A DOCTYPE may only stand before the root element, so reading up to the first element start suffices.
    """
    with open_binary(path) as f:
        head = b""
        while True:
            try:
                chunk = f.read(65536)
            except GZIP_ERRORS as e:
                raise InputError(path, f"broken gzip file ({_one_line(e)})") from None
            if not chunk:
                break
            head += chunk
            if head[:2] in (b"\xff\xfe", b"\xfe\xff"):  # UTF-16: look at it as text
                head = head.decode("utf-16", "ignore").encode("utf-8")
            # strip XML declaration, comments and processing instructions, then look at what comes first
            text = re.sub(rb"<\?.*?\?>|<!--.*?-->", b"", head, flags=re.S)
            m = re.search(rb"<\s*(!?)([A-Za-z_][\w:.-]*)?", text)
            if m is None:
                if len(head) > 4 << 20:
                    break
                continue
            if m.group(1) == b"!":
                raise InputError(path, "the document declares a DOCTYPE/ENTITY; refused (entity expansion and "
                                       "external entities are not allowed in city models)")
            return
    if not head.strip():
        raise InputError(path, "the file is empty")


@dataclass(frozen=True)
class _Ctx:
    building: int
    cls: int = int(SurfaceClass.OTHER)
    surface: str | None = None
    lod: int | None = None
    opening: str | None = None
    srs: str | None = None
    dim: int = 3
    flip: bool = False
    installation: bool = False
    part: int = -1


class _Reader:
    def __init__(self, path: Path):
        self.path = path
        self.raw = RawModel(path=str(path), fmt="CityGML", axis_order_of_crs=True)
        self.geom: dict[str, tuple] = {}         # polygon key -> (rings, srs)
        self.aggregates: dict[str, list] = {}    # aggregate gml:id -> refs [("poly", key) | ("href", id)]
        self.occ: list[tuple[str, _Ctx]] = []    # (polygon key, context) direct occurrences
        self.hrefs: list[tuple[str, _Ctx]] = []  # (target id, context)
        self.auto = 0
        self.version = None

    # ------------------------------------------------------------------ coordinates
    def _coords(self, el, ctx: _Ctx, owner: str) -> np.ndarray | None:
        """The points of a LinearRing (posList, pos list or coordinates), (N,3)."""
        dim = self._dim(el.get("srsDimension"), ctx.dim)
        vals: list[float] = []
        try:
            for c in el:
                name = _local(c.tag)
                if name == "posList":
                    d = c.get("srsDimension") or c.get("dimension")
                    if d:
                        dim = self._dim(d, dim)
                    vals.extend(np.array((c.text or "").split(), dtype=np.float64).tolist())  # C-speed parse
                elif name == "pos":
                    p = [float(x) for x in (c.text or "").split()]
                    if len(p) in (2, 3):
                        dim = len(p)
                    vals.extend(p)
                elif name == "coordinates":
                    cs, ts = c.get("cs", ","), c.get("ts", " ")
                    for tup in (c.text or "").strip().split(ts):
                        if tup.strip():
                            p = [float(x) for x in tup.split(cs)]
                            dim = len(p)
                            vals.extend(p)
                elif name == "pointProperty" or name == "Point":
                    self.raw.warnings["ring points as gml:Point skipped"] += 1
        except ValueError:
            raise InputError(self.path, "a coordinate is not a number", obj=owner) from None
        if dim not in (2, 3) or len(vals) % dim:
            self.raw.warnings["rings with a coordinate count not a multiple of srsDimension"] += 1
            return None
        a = np.asarray(vals, np.float64).reshape(-1, dim)
        if not np.all(np.isfinite(a)):
            raise InputError(self.path, "a coordinate is not finite (nan/inf)", obj=owner)
        if dim == 2:
            a = np.column_stack([a, np.zeros(len(a))])
        return a

    def _polygon(self, el, ctx: _Ctx) -> str | None:
        pid = _gml_id(el)
        if pid is not None and pid in self.geom:
            self.raw.warnings["duplicate polygon gml:ids (renamed)"] += 1
            pid = None
        key = pid or f"_auto{self._next()}"
        owner = pid or ctx.surface or self.raw.building_ids[ctx.building]
        exterior, interiors = None, []
        srs = el.get("srsName") or ctx.srs
        dim = self._dim(el.get("srsDimension"), ctx.dim)
        c2 = replace(ctx, dim=dim)
        for part in el:
            name = _local(part.tag)
            if name in ("exterior", "outerBoundaryIs", "interior", "innerBoundaryIs"):
                for ring in part:
                    if _local(ring.tag) == "LinearRing":
                        r = self._coords(ring, c2, owner)
                        if r is None:
                            continue
                        if name in ("exterior", "outerBoundaryIs"):
                            if exterior is not None:
                                self.raw.warnings["polygons with two exterior rings (second ignored)"] += 1
                            else:
                                exterior = r
                        else:
                            interiors.append(r)
                    elif _local(ring.tag) == "Ring":
                        self.raw.warnings["curved rings (gml:Ring) skipped"] += 1
        if exterior is None:
            self.raw.warnings["polygons without an exterior ring skipped"] += 1
            return None
        rings = [exterior, *interiors]
        if ctx.flip:
            rings = [r[::-1] for r in rings]
        self.geom[key] = (rings, srs)
        return key

    def _dim(self, value, default: int) -> int:
        if not value:
            return default
        try:
            return int(value)
        except ValueError:
            raise InputError(self.path, f"srsDimension {value!r} is not an integer") from None

    def _next(self) -> int:
        self.auto += 1
        return self.auto

    # ------------------------------------------------------------------ the building walk
    def _walk(self, el, ctx: _Ctx) -> list:
        """Record the polygons below ``el``; returns refs for the enclosing aggregate."""
        refs: list = []
        for child in el:
            tag = child.tag
            if not isinstance(tag, str):
                continue
            name = _local(tag)
            if name in _SKIP:
                continue
            c = ctx
            srs = child.get("srsName")
            if srs:
                c = replace(c, srs=srs)
            dim = child.get("srsDimension")
            if dim:
                c = replace(c, dim=self._dim(dim, c.dim))
            href = child.get(XLINK_HREF)
            if name in _POLYGONS:
                if c.lod is None:
                    self.raw.warnings["polygons outside a lodN property skipped"] += 1
                    continue
                key = self._polygon(child, c)
                if key is not None:
                    self.occ.append((key, c))
                    refs.append(("poly", key))
                continue
            if name == _BUILDING_PART:
                c = replace(c, part=self._next())
            if name in _SEMANTIC:
                gid = _gml_id(child) or f"{self.raw.building_ids[ctx.building]}_{name}{self._next()}"
                cls = _SEMANTIC[name]
                if name in _OPENINGS:
                    c = replace(c, cls=int(cls), surface=gid, opening=c.opening or gid)
                elif name in _INSTALLATIONS:
                    c = replace(c, cls=int(cls), surface=gid, installation=True)
                elif not c.installation and c.opening is None:
                    c = replace(c, cls=int(cls), surface=gid)
                self._walk(child, c)
                continue
            m = _LOD_PROP.match(name)
            if m:
                lod = int(m.group(1))
                if lod == 4:
                    self.raw.warnings["LoD4 (indoor) geometry skipped"] += 1
                    continue
                c = replace(c, lod=lod)
                if c.cls == SurfaceClass.OTHER and m.group(2) in ("FootPrint", "RoofEdge"):
                    c = replace(c, cls=int(SurfaceClass.GROUND if m.group(2) == "FootPrint" else SurfaceClass.ROOF))
            elif _LOD_OTHER.match(name):
                if "Implicit" in name:
                    self.raw.warnings["implicit geometries skipped"] += 1
                continue  # curves, terrain intersections
            elif name in ("OrientableSurface", "TexturedSurface") and child.get("orientation") == "-":
                c = replace(c, flip=not c.flip)
            if href is not None:
                if c.lod is not None:
                    self.hrefs.append((href.lstrip("#"), c))
                    refs.append(("href", href.lstrip("#")))
                continue
            sub = self._walk(child, c)
            if name in _AGGREGATES:
                gid = _gml_id(child)
                if gid is not None:
                    self.aggregates[gid] = sub
            refs.extend(sub)
        return refs

    def _building(self, el) -> None:
        bid = _gml_id(el) or f"building_{len(self.raw.building_ids)}"
        b = self.raw.add_building(bid)
        srs = el.get("srsName")
        if srs is None:
            # the feature's own envelope names the CRS in many files (e.g. the TUM campus model)
            for env in el.iter("{*}Envelope"):
                srs = env.get("srsName")
                break
        self._walk(el, _Ctx(building=b, srs=srs or self.raw.default_srs))

    # ------------------------------------------------------------------ whole document
    def read(self) -> RawModel:
        check_prolog(self.path)
        others = 0
        stream = None
        try:
            # events only for the elements we act on: the Python loop is then cheap
            stream = open_binary(self.path)
            ctx = etree.iterparse(stream, events=("end",), tag=_EVENT_TAGS, resolve_entities=False,
                                  no_network=True, load_dtd=False, dtd_validation=False, huge_tree=False,
                                  remove_comments=True, remove_pis=True)
            root = None
            first = True
            for _, el in ctx:
                if first:  # second line of defence: lxml saw a DOCTYPE the prolog scan missed
                    first = False
                    if el.getroottree().docinfo.doctype:
                        raise InputError(self.path, "the document declares a DOCTYPE; refused")
                name = _local(el.tag)
                parent = el.getparent()
                if name == "Envelope" and self.raw.default_srs is None and el.get("srsName"):
                    self.raw.default_srs = el.get("srsName")
                if name == _BUILDING and _is_citygml(el.tag) and not _inside_building(parent):
                    self._building(el)
                    el.clear(keep_tail=False)
                if parent is not None and parent.getparent() is None:
                    # a top-level member is complete: free it and everything before it
                    root = parent
                    if name not in ("boundedBy",) and not _contains_geometry_read(el):
                        others += _has_lod(el)
                    el.clear(keep_tail=False)
                    while el.getprevious() is not None:
                        del root[0]
        except etree.XMLSyntaxError as e:
            raise InputError(self.path, f"malformed XML: {_one_line(e)}") from None
        except GZIP_ERRORS as e:
            raise InputError(self.path, f"broken gzip file ({_one_line(e)})") from None
        except OSError as e:
            raise InputError(self.path, f"cannot read: {_one_line(e)}") from None
        finally:
            if stream is not None:
                stream.close()
        if others:
            self.raw.warnings["non-building city objects skipped"] += others
        self._resolve()
        return self.raw

    def _resolve(self) -> None:
        """xlinks -> occurrences; one polygon per (polygon, LoD), the semantic occurrence winning."""
        occ = list(self.occ)

        def expand(target, c, depth=0):
            if depth > 32:
                return
            if target in self.geom:
                occ.append((target, c))
            elif target in self.aggregates:
                for kind, ref in self.aggregates[target]:
                    if kind == "poly":
                        occ.append((ref, c))
                    else:
                        expand(ref, c, depth + 1)
            else:
                self.raw.warnings["unresolved xlinks"] += 1

        for target, c in self.hrefs:
            expand(target, c)
        best: dict[tuple, _Ctx] = {}
        order: list[tuple] = []
        for key, c in occ:
            k = (key, c.lod)
            old = best.get(k)
            if old is None:
                best[k] = c
                order.append(k)
            elif old.cls == SurfaceClass.OTHER and c.cls != SurfaceClass.OTHER:
                best[k] = c
        for k in order:
            key, lod = k
            c = best[k]
            rings, srs = self.geom[key]
            surface = c.surface or (key if not key.startswith("_auto") else
                                    f"{self.raw.building_ids[c.building]}{key}")
            self.raw.polygons.append(RawPolygon(building=c.building, surface=surface, cls=c.cls, lod=lod,
                                                rings=rings, srs=srs or c.srs or self.raw.default_srs,
                                                opening=c.opening, part=c.part))
        self.geom.clear()
        self.aggregates.clear()


def _is_citygml(tag: str) -> bool:
    return "citygml" in tag


def _inside_building(el) -> bool:
    while el is not None:
        if _local(el.tag) == _BUILDING:
            return True
        el = el.getparent()
    return False


def _contains_geometry_read(el) -> bool:
    return any(_local(x.tag) == _BUILDING for x in el.iter())


def _has_lod(el) -> int:
    for x in el.iter():
        if _LOD_PROP.match(_local(x.tag)):
            return 1
    return 0


def _one_line(e) -> str:
    return " ".join(str(e).split())


def read_citygml(path) -> RawModel:
    """Read a CityGML file into a RawModel (see module doc)."""
    return _Reader(Path(path)).read()
