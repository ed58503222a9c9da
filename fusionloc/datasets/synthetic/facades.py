"""The geometry of a synthetic city's buildings: LoD2 and LoD3 boundary surfaces from their description
(``city.BuildingSpec``), in CityGML semantics, counter-clockwise seen from outside."""

from __future__ import annotations

import numpy as np

from fusionloc.datasets.synthetic import materials as M
from fusionloc.datasets.synthetic.city import Z_UP, BuildingSpec, CitySpec
from fusionloc.datasets.synthetic.geom import BuildingGeometry, Polygon, Surface, box_rings, oriented, quad
from fusionloc.types import SurfaceClass as SC


# --------------------------------------------------------------------------------------------- geometry
class _Facade:
    """Maps facade coordinates (u along the edge, v up, w out of the wall) of one footprint edge to 3D."""

    def __init__(self, a2, b2, base_z):
        self.a = np.array([a2[0], a2[1], base_z])
        d = np.array([b2[0] - a2[0], b2[1] - a2[1], 0.0])
        self.length = float(np.linalg.norm(d))
        self.e = d / self.length
        self.n = np.array([self.e[1], -self.e[0], 0.0])  # outward for a counter-clockwise footprint
        self._m = np.array([self.e, Z_UP, self.n])

    def p(self, uvw) -> np.ndarray:
        """a + u e + v z + w n (one small matrix product: called for every ring of every window)."""
        return self.a + np.asarray(uvw, float).reshape(-1, 3) @ self._m

    def ring(self, uv, w=0.0) -> np.ndarray:
        uv = np.asarray(uv, float)
        return self.p(np.column_stack([uv, np.full(len(uv), w)]))


def _rect(u0, u1, v0, v1):
    return np.array([[u0, v0], [u1, v0], [u1, v1], [u0, v1]], float)


class _Ids:
    def __init__(self, bid):
        self.bid = bid
        self.n: dict[str, int] = {}

    def __call__(self, kind: str) -> str:
        k = self.n.get(kind, 0)
        self.n[kind] = k + 1
        return f"{self.bid}_{kind}{k}"


def building_geometry(b: BuildingSpec, lod: int, *, materials: bool = False) -> BuildingGeometry:
    """LoD2 or LoD3 boundary surfaces of one building (CityGML semantics, counter-clockwise from outside)."""
    ids = _Ids(b.id)
    corners = b.corners()
    z0, H, rh = b.base_z, b.height, b.roof_height
    L, D = b.length, b.depth
    facades = [_Facade(corners[i], corners[(i + 1) % 4], z0) for i in range(4)]
    wall_mat = b.wall_mat if materials else 0
    surfaces: list[Surface] = []
    installations: list[Surface] = []
    lod3 = lod >= 3
    up = b.underpass if lod3 else None

    def poly(ring, holes=(), mat=wall_mat, kind="poly"):
        # millimetre corners, as the model files store them, so our meshes equal the read-back ones
        return Polygon(np.round(np.asarray(ring, float), 3), [np.round(np.asarray(h, float), 3) for h in holes],
                       ids(kind), mat)

    for i, f in enumerate(facades):
        Li = f.length
        if b.roof == "gabled" and i in (1, 3):
            uv = np.array([[0, 0], [Li, 0], [Li, H], [Li / 2, H + rh], [0, H]], float)
        else:
            uv = _rect(0, Li, 0, H)
        if up is not None and i in (0, 2):
            u0, u1 = (up[0], up[1]) if i == 0 else (L - up[1], L - up[0])
            uv = np.array([[0, 0], [u0, 0], [u0, up[2]], [u1, up[2]], [u1, 0], [Li, 0], [Li, H], [0, H]], float)
        ops = b.openings.get(i, []) if lod3 else []
        holes = [f.ring(_rect(o.u0, o.u1, o.v0, o.v1)[::-1]) for o in ops]
        wall = Surface(SC.WALL, [poly(f.ring(uv), holes)], ids("wall"))
        r = b.reveal
        for o in ops:
            # reveal faces (part of the wall) and the opening surface set back by the reveal
            corner = lambda u, v, w, f=f: f.p([u, v, w])[0]  # noqa: E731
            for (ua, va), (ub, vb), nrm in (((o.u0, o.v0), (o.u1, o.v0), Z_UP), ((o.u1, o.v1), (o.u0, o.v1), -Z_UP),
                                            ((o.u0, o.v1), (o.u0, o.v0), f.e), ((o.u1, o.v0), (o.u1, o.v1), -f.e)):
                ring = quad(corner(ua, va, 0), corner(ub, vb, 0), corner(ub, vb, -r), corner(ua, va, -r), nrm)
                wall.polygons.append(poly(ring))
            cls = SC.DOOR if o.kind == "door" else SC.WINDOW
            omat = (M.mat(M.WOOD, 0) if o.kind == "door" else M.mat(M.GLASS, 0)) if materials else 0
            opening = Surface(cls, [poly(f.ring(_rect(o.u0, o.u1, o.v0, o.v1), -r), mat=omat)],
                              ids("door" if o.kind == "door" else "window"))
            wall.openings.append(opening)
        surfaces.append(wall)

    # roof
    c = np.column_stack([corners, np.full(4, z0 + H)])
    roof_mat = b.roof_mat if materials else 0
    dvec = np.array([*b.d, 0.0])
    evec = np.array([*b.e, 0.0])
    if b.roof == "flat":
        surfaces.append(Surface(SC.ROOF, [poly(oriented(c, Z_UP), mat=roof_mat)], ids("roof")))
    else:
        top = Z_UP * rh
        if b.roof == "gabled":
            r0, r1 = c[0] + dvec * D / 2 + top, c[1] + dvec * D / 2 + top
            faces = [(quad(c[0], c[1], r1, r0, -dvec + Z_UP)), quad(c[2], c[3], r0, r1, dvec + Z_UP)]
        else:
            hip = min(D / 2, L / 2 - 0.5)
            r0 = c[0] + evec * hip + dvec * D / 2 + top
            r1 = c[0] + evec * (L - hip) + dvec * D / 2 + top
            faces = [quad(c[0], c[1], r1, r0, -dvec + Z_UP), quad(c[2], c[3], r0, r1, dvec + Z_UP),
                     oriented(np.array([c[1], c[2], r1]), evec + Z_UP),
                     oriented(np.array([c[3], c[0], r0]), -evec + Z_UP)]
        surfaces.append(Surface(SC.ROOF, [poly(fc, mat=roof_mat) for fc in faces], ids("roof")))

    # ground (and the underpass' walls and ceiling)
    g = np.column_stack([corners, np.full(4, z0)])
    if up is None:
        surfaces.append(Surface(SC.GROUND, [poly(oriented(g, -Z_UP), mat=0)], ids("ground")))
    else:
        u0, u1, hp = up
        fr = facades[0]

        def floor_rect(ua, ub, z):
            return np.array([fr.a + ua * evec + z * Z_UP, fr.a + ub * evec + z * Z_UP,
                             fr.a + ub * evec + D * dvec + z * Z_UP, fr.a + ua * evec + D * dvec + z * Z_UP])

        surfaces.append(Surface(SC.GROUND, [poly(oriented(floor_rect(0, u0, 0), -Z_UP), mat=0),
                                            poly(oriented(floor_rect(u1, L, 0), -Z_UP), mat=0)], ids("ground")))
        side_walls = []
        for u, nrm in ((u0, evec), (u1, -evec)):
            a0 = fr.a + u * evec
            side_walls.append(poly(quad(a0, a0 + D * dvec, a0 + D * dvec + hp * Z_UP, a0 + hp * Z_UP, nrm)))
        surfaces.append(Surface(SC.WALL, side_walls, ids("wall")))
        ceil_mat = M.mat(M.CONCRETE, 0) if materials else 0
        surfaces.append(Surface(SC.OUTER_CEILING, [poly(oriented(floor_rect(u0, u1, hp), -Z_UP), mat=ceil_mat)],
                                ids("ceiling")))

    # balconies (installations, LoD3 only)
    if lod3:
        fr = facades[0]
        slab_mat = M.mat(M.CONCRETE, 0) if materials else 0
        rail_mat = M.mat(M.METAL, 1) if materials else 0
        for bal in b.balconies:
            w = bal.u1 - bal.u0
            R = np.column_stack([fr.e, fr.n, Z_UP])
            centre = fr.p([(bal.u0 + bal.u1) / 2, bal.v + 0.075, bal.depth / 2])[0]
            rings = box_rings(centre, [w / 2, bal.depth / 2, 0.075], R)
            polys = [poly(r, mat=slab_mat) for r in rings]
            front = fr.p([(bal.u0 + bal.u1) / 2, bal.v + 0.65, bal.depth - 0.03])[0]
            polys += [poly(r, mat=rail_mat) for r in box_rings(front, [w / 2, 0.03, 0.5], R)]
            for uu in (bal.u0 + 0.03, bal.u1 - 0.03):
                sidec = fr.p([uu, bal.v + 0.65, bal.depth / 2])[0]
                polys += [poly(r, mat=rail_mat) for r in box_rings(sidec, [0.03, bal.depth / 2 - 0.06, 0.5], R)]
            installations.append(Surface(SC.INSTALLATION, polys, ids("balcony")))
    attrs = {"measuredHeight": round(H + rh, 3), "roofType": b.roof, "storeys": len(b.floor_heights)}
    return BuildingGeometry(b.id, 3 if lod3 else 2, surfaces, installations, attrs)


def lod2(spec: CitySpec) -> list[BuildingGeometry]:
    return [building_geometry(b, 2) for b in spec.buildings]


def lod3(spec: CitySpec) -> list[BuildingGeometry]:
    """The LoD3 model: LoD3 where the preset has it, the LoD2 geometry elsewhere."""
    return [building_geometry(b, 3 if b.lod3 else 2) for b in spec.buildings]
