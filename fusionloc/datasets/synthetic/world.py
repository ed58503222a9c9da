"""The true world: richer than any city model.

LoD3 geometry of every building (windows everywhere, also where the model is only LoD2) built from a copy of
the description whose walls deviate by decimetres, plus what no model holds: window frames, mullions and sills,
roads with lane markings, sidewalks with kerbs, terrain, parked cars, trees, street lights and furniture.
Returns a SemanticMesh and a per-triangle material code (materials.py) for the image renderer.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fusionloc.datasets.synthetic import materials as M
from fusionloc.datasets.synthetic.city import SIDEWALK_Z, Z_UP, CitySpec, perturbed
from fusionloc.datasets.synthetic.facades import _Facade, building_geometry
from fusionloc.datasets.synthetic.geom import MeshBuilder, box_rings, cylinder_rings, oriented
from fusionloc.types import SemanticMesh
from fusionloc.types import SurfaceClass as SC


@dataclass
class TrueWorld:
    mesh: SemanticMesh
    material: np.ndarray  # (T,) material code per triangle
    buildings_mesh: SemanticMesh  # buildings only (for GNSS sky tests)


def _strip(mb: MeshBuilder, route, s0, s1, off0, off1, z, cls, mat, ds=2.0):
    """A ribbon between lateral offsets off0 < off1 along the route from s0 to s1, facing up."""
    if s1 - s0 < 0.05:
        return
    s = np.linspace(s0, s1, max(2, int((s1 - s0) / ds) + 1))
    p, _, n = route.frame(s)
    a = np.column_stack([p + off0 * n, np.full(len(s), z)])
    b = np.column_stack([p + off1 * n, np.full(len(s), z)])
    for i in range(len(s) - 1):
        mb.add_rings([oriented(np.array([a[i], a[i + 1], b[i + 1], b[i]]), Z_UP)], cls, mat)


def _kerb(mb: MeshBuilder, route, s0, s1, off, side, ds=2.0):
    """The vertical kerb face at lateral offset ``off`` facing the road."""
    if s1 - s0 < 0.05:
        return
    s = np.linspace(s0, s1, max(2, int((s1 - s0) / ds) + 1))
    p, _, n = route.frame(s)
    q = p + off * n
    for i in range(len(s) - 1):
        r = np.array([[*q[i], 0.0], [*q[i + 1], 0.0], [*q[i + 1], SIDEWALK_Z], [*q[i], SIDEWALK_Z]])
        nn = np.array([*(-side * n[i]), 0.0])
        mb.add_rings([oriented(r, nn)], SC.SIDEWALK, M.mat(M.CONCRETE, 0))


def _free_intervals(s0, s1, blocked, half):
    """[s0, s1] minus the intervals (c - half, c + half) around each blocked c."""
    out, cur = [], s0
    for c in sorted(blocked):
        if c + half < cur or c - half > s1:
            continue
        if c - half > cur:
            out.append((cur, c - half))
        cur = max(cur, c + half)
    if cur < s1:
        out.append((cur, s1))
    return out


def _car(mb, rng, centre, heading):
    R = np.array([[np.cos(heading), -np.sin(heading), 0], [np.sin(heading), np.cos(heading), 0], [0, 0, 1.0]])
    L, W = rng.uniform(3.9, 4.8), rng.uniform(1.7, 1.9)
    paint = M.mat(M.CAR_PAINT, int(rng.integers(M.N_VARIANTS)))
    c = np.asarray(centre, float)
    mb.add_rings(box_rings(c + [0, 0, 0.3 + 0.35], [L / 2, W / 2, 0.35], R), SC.VEHICLE, paint)
    cab = c + R @ np.array([-0.15 * L, 0, 0]) + [0, 0, 1.0 + 0.25]
    rings = box_rings(cab, [0.28 * L, W / 2 - 0.08, 0.25], R)
    for k, r in enumerate(rings):
        mb.add_rings([r], SC.VEHICLE, M.mat(M.CAR_GLASS, 0) if k in (0, 1, 2, 3) else paint)
    for dx in (-0.32 * L, 0.32 * L):
        for dy in (-W / 2 + 0.1, W / 2 - 0.1):
            wc = c + R @ np.array([dx, dy, 0]) + [0, 0, 0.32]
            mb.add_rings(box_rings(wc, [0.32, 0.1, 0.32], R), SC.VEHICLE, M.mat(M.TYRE, 0))


def _tree(mb, rng, base):
    h = rng.uniform(3.0, 4.5)
    mb.add_rings(cylinder_rings(base, 0.15, h, n=6, top=False), SC.VEGETATION, M.mat(M.BARK, 0))
    fol = M.mat(M.FOLIAGE, int(rng.integers(4)))
    for _ in range(int(rng.integers(3, 6))):
        c = np.asarray(base, float) + [rng.normal(0, 0.7), rng.normal(0, 0.7), h + rng.uniform(0.5, 2.5)]
        r = rng.uniform(1.2, 2.2)
        _blob(mb, rng, c, r, fol)


def _blob(mb, rng, c, r, mat):
    """An irregular icosahedron-like blob (foliage)."""
    t = (1 + 5 ** 0.5) / 2
    v = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t], [0, -1, -t], [0, 1, -t],
                  [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]], float)
    f = [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4], [11, 10, 2], [10, 7, 6],
         [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10],
         [8, 6, 7], [9, 8, 1]]
    v = v / np.linalg.norm(v, axis=1, keepdims=True)
    v = c + v * r * rng.uniform(0.75, 1.15, (12, 1)) * np.array([1, 1, 0.8])
    mb.add_rings([oriented(v[tri], v[tri].mean(0) - c) for tri in f], SC.VEGETATION, mat)


def _street_light(mb, rng, base, towards):
    h = rng.uniform(6.0, 8.0)
    mb.add_rings(cylinder_rings(base, 0.09, h, n=6), SC.POLE, M.mat(M.METAL, 0))
    arm = np.asarray(base, float) + [0, 0, h] + 0.8 * np.array([*towards, 0.0])
    R = np.array([[towards[0], -towards[1], 0], [towards[1], towards[0], 0], [0, 0, 1.0]])
    mb.add_rings(box_rings(arm, [0.9, 0.12, 0.08], R), SC.POLE, M.mat(M.METAL, 0))


def _sign(mb, base, towards):
    mb.add_rings(cylinder_rings(base, 0.04, 2.6, n=6), SC.POLE, M.mat(M.METAL, 2))
    t = np.array([*towards, 0.0])
    R = np.column_stack([np.cross(Z_UP, t), t, Z_UP])
    mb.add_rings(box_rings(np.asarray(base, float) + [0, 0, 2.3] + 0.06 * t, [0.32, 0.02, 0.32], R),
                 SC.POLE, M.mat(M.SIGN, 0))


def _traffic_light(mb, base, towards):
    """A pole with a three-lamp head facing ``towards`` (2D unit vector)."""
    mb.add_rings(cylinder_rings(base, 0.07, 3.2, n=6), SC.POLE, M.mat(M.METAL, 1))
    t = np.array([*towards, 0.0])
    R = np.column_stack([np.cross(Z_UP, t), t, Z_UP])
    head = np.asarray(base, float) + [0, 0, 3.6] + 0.05 * t
    mb.add_rings(box_rings(head, [0.17, 0.12, 0.45], R), SC.POLE, M.mat(M.METAL, 1))
    for k, dz in enumerate((0.28, 0.0, -0.28)):  # red, amber, green lenses
        lens = head + t * 0.125 + [0, 0, dz]
        mb.add_rings(box_rings(lens, [0.09, 0.01, 0.09], R), SC.POLE, M.mat(M.SIGN, 1 if k == 0 else 2))


def _bench(mb, base, heading):
    R = np.array([[np.cos(heading), -np.sin(heading), 0], [np.sin(heading), np.cos(heading), 0], [0, 0, 1.0]])
    b = np.asarray(base, float)
    mb.add_rings(box_rings(b + [0, 0, 0.45], [0.9, 0.22, 0.04], R), SC.FURNITURE, M.mat(M.WOOD, 1))
    mb.add_rings(box_rings(b + R @ np.array([0, 0.2, 0.75]), [0.9, 0.03, 0.2], R), SC.FURNITURE, M.mat(M.WOOD, 1))
    for dx in (-0.75, 0.75):
        mb.add_rings(box_rings(b + R @ np.array([dx, 0, 0.22]), [0.04, 0.2, 0.22], R), SC.FURNITURE,
                     M.mat(M.METAL, 1))


def _bin(mb, base):
    mb.add_rings(cylinder_rings(base, 0.25, 0.9, n=8), SC.FURNITURE, M.mat(M.METAL, 0))


def _window_details(mb, b, f: _Facade, o, reveal, frame_mat):
    """Frame, mullion/transom and sill of one opening (true world only)."""
    w = -reveal + 0.04
    fw = 0.07
    u0, u1, v0, v1 = o.u0, o.u1, o.v0, o.v1
    strips = [(u0, u0 + fw, v0, v1), (u1 - fw, u1, v0, v1), (u0, u1, v0, v0 + fw), (u0, u1, v1 - fw, v1)]
    if o.kind != "door":
        uc = (u0 + u1) / 2
        strips.append((uc - fw / 2, uc + fw / 2, v0, v1))
        if o.kind == "window":
            vt = v0 + 0.7 * (v1 - v0)
            strips.append((u0, u1, vt - fw / 2, vt + fw / 2))
    for a0, a1, c0, c1 in strips:
        r = f.ring(np.array([[a0, c0], [a1, c0], [a1, c1], [a0, c1]]), w)
        mb.add_rings([r], SC.WINDOW_FRAME, frame_mat, b.id)
    if o.kind == "window":
        R = np.column_stack([f.e, f.n, Z_UP])
        c = f.p([(u0 + u1) / 2, v0 - 0.04, 0.0])[0]
        mb.add_rings(box_rings(c, [(u1 - u0) / 2 + 0.06, 0.07, 0.04], R), SC.WINDOW_FRAME, M.mat(M.CONCRETE, 0),
                     b.id)


def build_true_world(spec: CitySpec, seed: int = 0, s_range: tuple[float, float] | None = None) -> TrueWorld:
    """The true world of a city (deterministic for ``seed``)."""
    rng = np.random.default_rng(np.random.SeedSequence([spec.seed, seed, 4242]))
    mbb = MeshBuilder()  # buildings
    cfg = spec.config
    for b in spec.buildings:
        tb = perturbed(b, rng, 0.1)
        if not cfg.window_detail:
            tb.openings = {}
        g = building_geometry(tb, 3, materials=True)
        mbb.add_building(g)
        corners = tb.corners()
        for i, ops in tb.openings.items():
            f = _Facade(corners[i], corners[(i + 1) % 4], tb.base_z)
            for o in ops:
                _window_details(mbb, tb, f, o, tb.reveal, tb.frame_mat)
    bmesh, bmat = mbb.build(spec.crs, spec.origin)

    mb = MeshBuilder()
    route = spec.route
    s0, s1 = (0.0, route.length) if s_range is None else s_range
    hr, bl = spec.half_road, spec.building_line
    lw, nl = cfg.lane_width, cfg.lanes_per_direction
    inter = route.intersections
    cross_half, cross_walk = 5.0, 2.5
    # main road, markings, sidewalks, kerbs
    _strip(mb, route, s0, s1, -hr, hr, 0.0, SC.ROAD, M.mat(M.ASPHALT, 0))
    free = _free_intervals(s0, s1, inter, cross_half + cross_walk)
    road_free = _free_intervals(s0, s1, inter, cross_half + 1.0)
    for a, b_ in road_free:
        for sgn in (-1, 1):
            _strip(mb, route, a, b_, sgn * 0.08 - 0.06, sgn * 0.08 + 0.06, 0.004, SC.ROAD, M.mat(M.MARKING, 0))
            # lane separators (dashed) and edge lines
            for k in range(1, nl):
                off = sgn * k * lw
                for d0 in np.arange(a, b_ - 3.0, 9.0):
                    _strip(mb, route, d0, d0 + 3.0, off - 0.06, off + 0.06, 0.004, SC.ROAD, M.mat(M.MARKING, 0),
                           ds=3.0)
            off = sgn * nl * lw
            _strip(mb, route, a, b_, off - 0.07, off + 0.07, 0.004, SC.ROAD, M.mat(M.MARKING, 0))
    for si in inter:  # stop lines
        for sgn, s_stop in ((-1, si - cross_half - 1.5), (1, si + cross_half + 1.5)):
            if s0 < s_stop < s1:
                lo, hi = sorted((0.0, sgn * nl * lw))  # our lanes (right) before, the oncoming ones after
                _strip(mb, route, s_stop - 0.25, s_stop + 0.25, lo, hi, 0.004, SC.ROAD, M.mat(M.MARKING, 0))
            # a traffic light at the kerb next to the stop line, facing the traffic that stops there
            p, t, n = route.frame(s_stop)
            base = [*(p + sgn * (hr + 0.5) * n), SIDEWALK_Z]
            if cfg.traffic_lights and s0 < s_stop < s1:
                _traffic_light(mb, base, sgn * t)
    for side in (-1, 1):
        for a, b_ in free:
            lo, hi = sorted((side * hr, side * (bl + cfg.setback[1] + 0.5 if not cfg.square else bl)))
            _strip(mb, route, a, b_, lo, hi, SIDEWALK_Z, SC.SIDEWALK, M.mat(M.PAVING, 0))
            _kerb(mb, route, a, b_, side * hr, side)
    # cross streets
    for si in inter:
        p, t, n = route.frame(si)
        for direction in (-1, 1):
            a = p + direction * n * (hr - 0.5)
            b2 = p + direction * n * 80.0
            for off0, off1, z, cls, m in ((-cross_half, cross_half, -0.002, SC.ROAD, M.mat(M.ASPHALT, 0)),
                                          (cross_half, cross_half + cross_walk, SIDEWALK_Z, SC.SIDEWALK,
                                           M.mat(M.PAVING, 0)),
                                          (-cross_half - cross_walk, -cross_half, SIDEWALK_Z, SC.SIDEWALK,
                                           M.mat(M.PAVING, 0))):
                for f0 in np.arange(0.0, 1.0, 0.1):  # 8 m pieces (see the terrain tiles)
                    a0, a1 = a + f0 * (b2 - a), a + (f0 + 0.1) * (b2 - a)
                    r = np.array([[*(a0 + off0 * t), z], [*(a1 + off0 * t), z], [*(a1 + off1 * t), z],
                                  [*(a0 + off1 * t), z]])
                    mb.add_rings([oriented(r, Z_UP)], cls, m)
    # terrain under everything
    lo = route.xy.min(0) - 120
    hi = route.xy.max(0) + 120
    ground_mat = M.mat(M.PAVING, 1) if cfg.square else M.mat(M.GRASS, 0)
    # in 20 m tiles: huge triangles overlap every box of the ray caster's BVH and slow every ray
    xs = np.arange(lo[0], hi[0] + 20.0, 20.0)
    ys = np.arange(lo[1], hi[1] + 20.0, 20.0)
    for x0, x1 in zip(xs[:-1], xs[1:]):
        for y0, y1 in zip(ys[:-1], ys[1:]):
            mb.add_rings([np.array([[x0, y0, -0.05], [x1, y0, -0.05], [x1, y1, -0.05], [x0, y1, -0.05]])],
                         SC.TERRAIN, ground_mat)
    # parked cars in the parking strips, trees and lights on the sidewalk
    park_off = nl * lw + cfg.parking_width / 2
    for side in (-1, 1):
        for a, b_ in free:
            s = a + rng.uniform(1, 6)
            while s < b_ - 5:
                if rng.random() < cfg.parked_cars * 6.0:
                    p, t, n = route.frame(s)
                    h = np.arctan2(t[1], t[0]) + (np.pi if rng.random() < 0.5 else 0) + rng.normal(0, 0.02)
                    _car(mb, rng, [*(p + side * (park_off + rng.normal(0, 0.1)) * n), 0.0], h)
                s += rng.uniform(5.5, 7.0)
            s = a + rng.uniform(2, 10)
            while s < b_ - 1:
                p, t, n = route.frame(s)
                r = rng.random()
                base = [*(p + side * (hr + 0.6) * n), SIDEWALK_Z]
                if r < cfg.poles * 10:
                    _street_light(mb, rng, base, -side * n)
                elif r < cfg.poles * 10 + cfg.trees * 10:
                    _tree(mb, rng, [*(p + side * (hr + 1.3) * n), SIDEWALK_Z])
                elif r < cfg.poles * 10 + cfg.trees * 10 + 0.12:
                    _sign(mb, base, t * side)
                elif r < cfg.poles * 10 + cfg.trees * 10 + 0.22:
                    inner = [*(p + side * (bl - 0.7) * n), SIDEWALK_Z]
                    if rng.random() < 0.5:
                        _bench(mb, inner, np.arctan2(t[1], t[0]))
                    else:
                        _bin(mb, inner)
                s += 10.0
    if cfg.square:  # trees on the plaza between the sidewalk and the distant buildings
        for _ in range(int(route.length / 12)):
            s = rng.uniform(s0, s1)
            side = rng.choice([-1, 1])
            p, t, n = route.frame(s)
            off = rng.uniform(bl + 3, bl + cfg.setback[0] - 2)
            _tree(mb, rng, [*(p + side * off * n), -0.05])
    smesh, smat = mb.build(spec.crs, spec.origin)
    mesh = SemanticMesh.concatenate([bmesh, smesh])
    material = np.concatenate([bmat, smat]) if smesh.n_triangles else bmat
    return TrueWorld(mesh=mesh, material=material.astype(np.int32), buildings_mesh=bmesh)
