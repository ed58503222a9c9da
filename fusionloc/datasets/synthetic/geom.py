"""Polygon records of the synthetic world and their conversion to a SemanticMesh.

A building is a list of semantic surfaces (CityGML boundary surfaces); each surface holds planar polygons
(exterior ring + interior rings, 3D, counter-clockwise seen from outside) and, for walls, its openings
(Window/Door surfaces).  Everything is in the local frame (metres).  ``mat`` is a material index used only
by the true-world renderer (images.py); the model writers ignore it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fusionloc.citymodel.triangulate import triangulate_polygon
from fusionloc.types import SemanticMesh, SurfaceClass


@dataclass
class Polygon:
    outer: np.ndarray  # (N,3), not closed
    holes: list[np.ndarray] = field(default_factory=list)
    id: str = ""
    mat: int = 0


@dataclass
class Surface:
    cls: SurfaceClass
    polygons: list[Polygon]
    id: str = ""
    openings: list[Surface] = field(default_factory=list)


@dataclass
class BuildingGeometry:
    """One building at one LoD: boundary surfaces (with openings) and installations."""

    id: str
    lod: int
    surfaces: list[Surface]
    installations: list[Surface] = field(default_factory=list)
    attributes: dict = field(default_factory=dict)

    def all_surfaces(self):
        """Every surface, openings and installations included (depth-first)."""
        for s in self.surfaces:
            yield s
            yield from s.openings
        yield from self.installations


def newell(ring: np.ndarray) -> np.ndarray:
    """Newell's normal (length = twice the area); plain floats: called for every small polygon."""
    r = ring.tolist() if isinstance(ring, np.ndarray) else ring
    nx = ny = nz = 0.0
    x2, y2, z2 = r[0]
    for k in range(len(r) - 1, -1, -1):
        x1, y1, z1 = r[k]
        nx += (y1 - y2) * (z1 + z2)
        ny += (z1 - z2) * (x1 + x2)
        nz += (x1 - x2) * (y1 + y2)
        x2, y2, z2 = x1, y1, z1
    return np.array([nx, ny, nz])


def oriented(ring: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """The ring, reversed if its right-hand normal points against ``normal``."""
    ring = np.asarray(ring, float)
    return ring[::-1].copy() if np.dot(newell(ring), normal) < 0 else ring


def quad(p0, p1, p2, p3, normal=None) -> np.ndarray:
    r = np.array([p0, p1, p2, p3], float)
    return r if normal is None else oriented(r, np.asarray(normal, float))


_BOX_S1 = np.array([-1.0, 1.0, 1.0, -1.0])[:, None]
_BOX_S2 = np.array([-1.0, -1.0, 1.0, 1.0])[:, None]


def box_rings(centre, half, R=np.eye(3)) -> list[np.ndarray]:
    """The 6 outward-facing quads of an oriented box (half extents along R's columns)."""
    c = np.asarray(centre, float)
    h = np.asarray(half, float)
    R = np.asarray(R, float)
    if np.all(h > 0):  # the winding follows from the handedness of R (no per-face normal test)
        flip = np.linalg.det(R) < 0
        out = []
        for ax in range(3):
            a1, a2 = (ax + 1) % 3, (ax + 2) % 3
            e1, e2 = R[:, a1] * h[a1], R[:, a2] * h[a2]
            for sgn in (-1.0, 1.0):
                r = (c + R[:, ax] * sgn * h[ax]) + _BOX_S1 * e1 + _BOX_S2 * e2
                out.append(r if (sgn > 0) != flip else r[::-1].copy())
        return out
    out = []
    for ax in range(3):
        for sgn in (-1.0, 1.0):
            n = R[:, ax] * sgn
            a1, a2 = [(ax + 1) % 3, (ax + 2) % 3]
            fc = c + n * h[ax]
            e1, e2 = R[:, a1] * h[a1], R[:, a2] * h[a2]
            out.append(quad(fc - e1 - e2, fc + e1 - e2, fc + e1 + e2, fc - e1 + e2, n))
    return out


def cylinder_rings(base, radius, height, n=8, top=True, radius_top=None) -> list[np.ndarray]:
    """Side quads (and top cap) of a vertical prism approximating a cylinder or cone frustum."""
    b = np.asarray(base, float)
    rt = radius if radius_top is None else radius_top
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ring_b = b + np.column_stack([radius * np.cos(a), radius * np.sin(a), np.zeros(n)])
    ring_t = b + np.column_stack([rt * np.cos(a), rt * np.sin(a), np.full(n, height)])
    out = []
    for i in range(n):
        j = (i + 1) % n
        mid = 0.5 * (ring_b[i] + ring_b[j]) - b
        mid[2] = 0.0
        out.append(quad(ring_b[i], ring_b[j], ring_t[j], ring_t[i], mid))
    if top and rt > 0:
        out.append(oriented(ring_t, np.array([0, 0, 1.0])))
    return out


_TRI3 = np.array([[0, 1, 2]], np.int32)
_TRI4 = np.array([[0, 1, 2], [0, 2, 3]], np.int32)


class MeshBuilder:
    """Collects polygons and triangulates them into one SemanticMesh (plus a per-triangle material array).

    Triangles and quads without holes are split directly; other polygons go through the project's
    triangulator (fusionloc.citymodel.triangulate), so the meshes match what the readers make.
    """

    def __init__(self):
        self._verts: list[np.ndarray] = []
        self._tris: list[np.ndarray] = []
        self._attrs: list[tuple[int, int, int, int, int, int]] = []  # cls, building, surface, lod, mat, count
        self._nv = 0
        self.building_ids: list[str] = []
        self.surface_ids: list[str] = []
        self._bindex: dict[str, int] = {}

    def _building(self, bid: str | None) -> int:
        if bid is None:
            return -1
        if bid not in self._bindex:
            self._bindex[bid] = len(self.building_ids)
            self.building_ids.append(bid)
        return self._bindex[bid]

    def add_polygon(self, poly: Polygon, cls: int, building: str | None, lod: int, surface_id: str | None = None):
        outer = np.asarray(poly.outer, float)
        if not poly.holes and len(outer) in (3, 4):
            v = outer
            t = _TRI3 if len(outer) == 3 else _TRI4
        else:
            res = triangulate_polygon(outer, poly.holes)
            if res is None:
                return
            v, t = res
        sid = -1
        if surface_id is not None:
            sid = len(self.surface_ids)
            self.surface_ids.append(surface_id)
        self._verts.append(v)
        self._tris.append(t + self._nv)
        self._nv += len(v)
        self._attrs.append((int(cls), self._building(building), sid, lod, poly.mat, len(t)))

    def add_rings(self, rings, cls: int, mat: int = 0, building: str | None = None, lod: int = 3):
        for r in rings:
            self.add_polygon(Polygon(r, mat=mat), cls, building, lod)

    def add_building(self, b: BuildingGeometry):
        for s in b.all_surfaces():
            for p in s.polygons:
                self.add_polygon(p, s.cls, b.id, b.lod, p.id or s.id)

    def build(self, crs: str | None = None, origin=None) -> tuple[SemanticMesh, np.ndarray]:
        if not self._tris:
            return SemanticMesh.empty(crs, origin), np.zeros(0, np.int32)
        a = np.array(self._attrs, np.int64)
        counts = a[:, 5]
        rep = lambda col: np.repeat(a[:, col], counts)  # noqa: E731
        mesh = SemanticMesh(
            vertices=np.concatenate(self._verts).astype(np.float64),
            triangles=np.concatenate(self._tris).astype(np.int32),
            tri_class=rep(0).astype(np.uint8),
            tri_building=rep(1).astype(np.int32),
            tri_surface=rep(2).astype(np.int32),
            tri_lod=rep(3).astype(np.uint8),
            building_ids=tuple(self.building_ids),
            surface_ids=tuple(self.surface_ids),
            crs=crs,
            origin=np.zeros(3) if origin is None else np.asarray(origin, float),
        )
        return mesh, rep(4).astype(np.int32)


def buildings_to_mesh(buildings: list[BuildingGeometry], crs: str | None = None, origin=None) -> SemanticMesh:
    mb = MeshBuilder()
    for b in buildings:
        mb.add_building(b)
    return mb.build(crs, origin)[0]
