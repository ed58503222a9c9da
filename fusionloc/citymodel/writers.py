"""Writers for CityGML 2.0 and CityJSON 2.0 building models (used by the synthetic city).

Input: a list of buildings as boundary surfaces with polygons in the local frame
(fusionloc.datasets.synthetic.geom.BuildingGeometry); the files hold project-CRS coordinates
(local + origin), rounded to millimetres so that both formats carry exactly the same corners.

CityGML: one bldg:Building per building (gml:id), bldg:boundedBy/bldg:WallSurface|RoofSurface|... with
lod2MultiSurface or lod3MultiSurface, every gml:Polygon with a gml:id, interior rings for openings, and
bldg:opening/bldg:Window|bldg:Door under the wall; installations as bldg:outerBuildingInstallation.
CityJSON: one Building per building (MultiSurface with semantics; Window/Door surfaces carry ``parent``),
installations as BuildingInstallation children; integer vertices with a transform (scale 0.001).
"""

from __future__ import annotations

import json
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from fusionloc.types import SurfaceClass

NS = {
    "core": "http://www.opengis.net/citygml/2.0",
    "bldg": "http://www.opengis.net/citygml/building/2.0",
    "gml": "http://www.opengis.net/gml",
    "xlink": "http://www.w3.org/1999/xlink",
    "xsi": "http://www.w3.org/2001/XMLSchema-instance",
}
SCHEMA_LOCATION = ("http://www.opengis.net/citygml/building/2.0 "
                   "http://schemas.opengis.net/citygml/building/2.0/building.xsd")
_ROOF_CODES = {"flat": "1000", "gabled": "1030", "hipped": "1040"}  # AdV/SIG3D roof type codes


def srs_urn(crs: str | None) -> str | None:
    if not crs:
        return None
    if crs.upper().startswith("EPSG:"):
        return f"urn:ogc:def:crs:EPSG::{crs.split(':', 1)[1]}"
    return crs


def _quantize(ring: np.ndarray) -> np.ndarray:
    return np.round(np.asarray(ring, float), 3)


def _poslist(ring: np.ndarray, origin: np.ndarray) -> str:
    r = _quantize(ring) + origin
    r = np.vstack([r, r[:1]])
    return " ".join(f"{v:.3f}" for v in r.ravel())


def _polygon_xml(poly, origin, ind: str) -> str:
    pid = f' gml:id={quoteattr(poly.id)}' if poly.id else ""
    parts = [f"{ind}<gml:surfaceMember><gml:Polygon{pid}>",
             f"{ind}  <gml:exterior><gml:LinearRing><gml:posList srsDimension=\"3\">"
             f"{_poslist(poly.outer, origin)}</gml:posList></gml:LinearRing></gml:exterior>"]
    for h in poly.holes:
        parts.append(f"{ind}  <gml:interior><gml:LinearRing><gml:posList srsDimension=\"3\">"
                     f"{_poslist(h, origin)}</gml:posList></gml:LinearRing></gml:interior>")
    parts.append(f"{ind}</gml:Polygon></gml:surfaceMember>")
    return "\n".join(parts)


def _multisurface(polys, origin, lod: int, ind: str, tag: str | None = None) -> str:
    tag = tag or f"bldg:lod{lod}MultiSurface"
    inner = "\n".join(_polygon_xml(p, origin, ind + "    ") for p in polys)
    return f"{ind}<{tag}>\n{ind}  <gml:MultiSurface>\n{inner}\n{ind}  </gml:MultiSurface>\n{ind}</{tag}>"


def _bbox(buildings) -> tuple[np.ndarray, np.ndarray]:
    pts = [p.outer for b in buildings for s in b.all_surfaces() for p in s.polygons]
    if not pts:
        return np.zeros(3), np.zeros(3)
    a = _quantize(np.concatenate(pts))
    return a.min(axis=0), a.max(axis=0)


def write_citygml(path, buildings, crs: str | None = None, origin=None) -> Path:
    """Write buildings (BuildingGeometry list, local frame) as a CityGML 2.0 file in project-CRS coordinates."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    origin = np.zeros(3) if origin is None else np.asarray(origin, float)
    srs = srs_urn(crs)
    lo, hi = _bbox(buildings)
    lo, hi = lo + origin, hi + origin
    srs_attr = f' srsName={quoteattr(srs)}' if srs else ""
    ns = " ".join(f'xmlns:{k}="{v}"' for k, v in NS.items())
    out = ['<?xml version="1.0" encoding="UTF-8"?>',
           f'<core:CityModel {ns} xsi:schemaLocation="{SCHEMA_LOCATION}">',
           f'  <gml:boundedBy><gml:Envelope{srs_attr} srsDimension="3">'
           f'<gml:lowerCorner>{lo[0]:.3f} {lo[1]:.3f} {lo[2]:.3f}</gml:lowerCorner>'
           f'<gml:upperCorner>{hi[0]:.3f} {hi[1]:.3f} {hi[2]:.3f}</gml:upperCorner></gml:Envelope></gml:boundedBy>']
    for b in buildings:
        lod = b.lod
        out.append("  <core:cityObjectMember>")
        out.append(f"    <bldg:Building gml:id={quoteattr(b.id)}>")
        roof = b.attributes.get("roofType")
        if roof in _ROOF_CODES:
            out.append(f"      <bldg:roofType>{_ROOF_CODES[roof]}</bldg:roofType>")
        if "measuredHeight" in b.attributes:
            out.append(f'      <bldg:measuredHeight uom="m">{b.attributes["measuredHeight"]}</bldg:measuredHeight>')
        if "storeys" in b.attributes:
            out.append(f"      <bldg:storeysAboveGround>{int(b.attributes['storeys'])}</bldg:storeysAboveGround>")
        for inst in b.installations:
            out.append("      <bldg:outerBuildingInstallation>")
            out.append(f"        <bldg:BuildingInstallation gml:id={quoteattr(inst.id)}>")
            out.append(_multisurface(inst.polygons, origin, lod, "          ", f"bldg:lod{lod}Geometry"))
            out.append("        </bldg:BuildingInstallation>")
            out.append("      </bldg:outerBuildingInstallation>")
        for s in b.surfaces:
            name = SurfaceClass(s.cls).citygml_name
            out.append("      <bldg:boundedBy>")
            out.append(f"        <bldg:{name} gml:id={quoteattr(s.id)}>")
            out.append(_multisurface(s.polygons, origin, lod, "          "))
            for o in s.openings:
                oname = SurfaceClass(o.cls).citygml_name
                out.append("          <bldg:opening>")
                out.append(f"            <bldg:{oname} gml:id={quoteattr(o.id)}>")
                out.append(_multisurface(o.polygons, origin, lod, "              "))
                out.append(f"            </bldg:{oname}>")
                out.append("          </bldg:opening>")
            out.append(f"        </bldg:{name}>")
            out.append("      </bldg:boundedBy>")
        out.append("    </bldg:Building>")
        out.append("  </core:cityObjectMember>")
    out.append("</core:CityModel>\n")
    path.write_text("\n".join(out), encoding="utf-8")
    return path


def _crs_url(crs: str | None) -> str | None:
    if crs and crs.upper().startswith("EPSG:"):
        return f"https://www.opengis.net/def/crs/EPSG/0/{crs.split(':', 1)[1]}"
    return crs


def write_cityjson(path, buildings, crs: str | None = None, origin=None, scale: float = 0.001) -> Path:
    """Write buildings as CityJSON 2.0 (integer vertices, transform translate = origin)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    origin = np.zeros(3) if origin is None else np.asarray(origin, float)
    vindex: dict[tuple[int, int, int], int] = {}
    verts: list[tuple[int, int, int]] = []

    def ring_ids(ring) -> list[int]:
        q = np.rint(_quantize(ring) / scale).astype(np.int64)
        ids = []
        for v in map(tuple, q.tolist()):
            k = vindex.get(v)
            if k is None:
                k = vindex[v] = len(verts)
                verts.append(v)
            ids.append(k)
        return ids

    def geometry(surfaces, lod, with_parents: bool) -> dict:
        boundaries, values, sem = [], [], []
        for s in surfaces:
            si = len(sem)
            sem.append({"type": SurfaceClass(s.cls).citygml_name, "id": s.id})
            for p in s.polygons:
                boundaries.append([ring_ids(p.outer)] + [ring_ids(h) for h in p.holes])
                values.append(si)
            if with_parents and s.openings:
                kids = []
                for o in s.openings:
                    oi = len(sem)
                    kids.append(oi)
                    sem.append({"type": SurfaceClass(o.cls).citygml_name, "id": o.id, "parent": si})
                    for p in o.polygons:
                        boundaries.append([ring_ids(p.outer)] + [ring_ids(h) for h in p.holes])
                        values.append(oi)
                sem[si]["children"] = kids
        return {"type": "MultiSurface", "lod": str(lod), "boundaries": boundaries,
                "semantics": {"surfaces": sem, "values": values}}

    objects = {}
    for b in buildings:
        attrs = {k: v for k, v in b.attributes.items()}
        obj = {"type": "Building", "attributes": attrs, "geometry": [geometry(b.surfaces, b.lod, True)]}
        if b.installations:
            obj["children"] = [inst.id for inst in b.installations]
        objects[b.id] = obj
        for inst in b.installations:
            g = geometry([inst], b.lod, False)
            del g["semantics"]  # an installation is its own city object; no boundary-surface semantics
            objects[inst.id] = {"type": "BuildingInstallation", "parents": [b.id], "geometry": [g]}
    lo, hi = _bbox(buildings)
    doc = {
        "type": "CityJSON",
        "version": "2.0",
        "transform": {"scale": [scale, scale, scale], "translate": [float(x) for x in origin]},
        "metadata": {"geographicalExtent": [*(lo + origin).tolist(), *(hi + origin).tolist()]},
        "CityObjects": objects,
        "vertices": [list(v) for v in verts],
    }
    url = _crs_url(crs)
    if url:
        doc["metadata"]["referenceSystem"] = url
    path.write_text(json.dumps(doc, separators=(",", ":")), encoding="utf-8")
    return path
