"""A small synthetic street for the model_edges tests and bench (no dependency on the simulator).

A straight street along +x with box buildings on both sides; LoD3 facades carry recessed windows (with
reveals) and doors; the LoD2 version is the same boxes without openings.  The "real" image is rendered
from the LoD3 mesh plus a road plane as a shaded grey image with per-building albedo, dark windows,
texture noise and sensor noise, so its edges differ from the model's in the ways a photo does.
"""

from __future__ import annotations

import numpy as np

from fusionloc.geometry import R_BODY_CAM_FORWARD, body_pose_from_heading, make_T
from fusionloc.types import CameraModel, SemanticMesh, SurfaceClass

C = SurfaceClass


class _Builder:
    def __init__(self):
        self.v: list[np.ndarray] = []
        self.t: list[tuple] = []
        self.cls: list[int] = []
        self.bld: list[int] = []
        self.n = 0

    def quad(self, p0, p1, p2, p3, cls, bld):
        """Quad p0..p3 (counter-clockwise seen from outside)."""
        self.v.extend([np.asarray(p, float) for p in (p0, p1, p2, p3)])
        i = self.n
        self.t += [(i, i + 1, i + 2), (i, i + 2, i + 3)]
        self.cls += [int(cls)] * 2
        self.bld += [bld] * 2
        self.n += 4

    def mesh(self, n_buildings: int) -> SemanticMesh:
        tri = np.asarray(self.t, np.int32)
        return SemanticMesh(vertices=np.asarray(self.v), triangles=tri, tri_class=np.asarray(self.cls, np.uint8),
                            tri_building=np.asarray(self.bld, np.int32), tri_surface=np.arange(len(tri), dtype=np.int32),
                            tri_lod=np.full(len(tri), 3, np.uint8),
                            building_ids=tuple(f"B{i}" for i in range(n_buildings)),
                            surface_ids=tuple(f"S{i}" for i in range(len(tri))))


def _facade(b: _Builder, origin, along, out, width, height, bld, lod3, rng):
    """A facade rectangle in the plane through ``origin`` spanned by ``along`` and up, normal ``out``.

    LoD3: windows (0.15 m recess with reveals) on a storey grid and a door; LoD2: one quad."""
    up = np.array([0.0, 0.0, 1.0])
    P = lambda s, z, d=0.0: origin + along * s + up * z - out * d  # noqa: E731
    door_pick = int(rng.integers(1 << 30))  # drawn for LoD2 too, so both LoDs get the same buildings
    if not lod3:
        b.quad(P(0, 0), P(width, 0), P(width, height), P(0, height), C.WALL, bld)
        return
    storey = 3.2
    n_rows = max(1, int((height - 1.0) // storey))
    ww, wh = 1.2, 1.5
    n_cols = max(1, int((width - 1.0) // 2.6))
    pitch = width / n_cols
    cols = [(pitch * (k + 0.5) - ww / 2, pitch * (k + 0.5) + ww / 2) for k in range(n_cols)]
    rows = [(storey * r + 0.9, storey * r + 0.9 + wh) for r in range(1, n_rows)]
    door_col = door_pick % n_cols
    # ground floor: a door in one column, windows elsewhere
    openings = []
    for k, (s0, s1) in enumerate(cols):
        if k == door_col:
            openings.append((s0 + 0.1, s1 - 0.1, 0.0, 2.2, C.DOOR))
        else:
            openings.append((s0, s1, 0.9, 0.9 + wh, C.WINDOW))
        for z0, z1 in rows:
            openings.append((s0, s1, z0, z1, C.WINDOW))
    # wall = facade minus openings: vertical strips between columns, and per column the pieces between openings
    edges_s = [0.0] + [x for c in cols for x in c] + [width]
    for i in range(0, len(edges_s) - 1, 2):
        s0, s1 = edges_s[i], edges_s[i + 1]
        if s1 > s0:
            b.quad(P(s0, 0), P(s1, 0), P(s1, height), P(s0, height), C.WALL, bld)
    for k, (s0, s1) in enumerate(cols):
        ops = sorted([o for o in openings if abs(o[0] - s0) < 0.2 or abs(o[1] - s1) < 0.2], key=lambda o: o[2])
        z = 0.0
        for o in ops:
            os0, os1, z0, z1, cl = o
            # side fillers when the opening is narrower than the column (the door)
            if os0 > s0:
                b.quad(P(s0, z0), P(os0, z0), P(os0, z1), P(s0, z1), C.WALL, bld)
                b.quad(P(os1, z0), P(s1, z0), P(s1, z1), P(os1, z1), C.WALL, bld)
            if z0 > z:
                b.quad(P(s0, z), P(s1, z), P(s1, z0), P(s0, z0), C.WALL, bld)
            d = 0.15
            b.quad(P(os0, z0, d), P(os1, z0, d), P(os1, z1, d), P(os0, z1, d), cl, bld)  # recessed pane
            # reveals (facing into the opening)
            b.quad(P(os0, z0), P(os0, z0, d), P(os0, z1, d), P(os0, z1), C.WALL, bld)
            b.quad(P(os1, z1), P(os1, z1, d), P(os1, z0, d), P(os1, z0), C.WALL, bld)
            b.quad(P(os0, z1), P(os0, z1, d), P(os1, z1, d), P(os1, z1), C.WALL, bld)
            if z0 > 0:
                b.quad(P(os1, z0), P(os1, z0, d), P(os0, z0, d), P(os0, z0), C.WALL, bld)
            z = z1
        if z < height:
            b.quad(P(s0, z), P(s1, z), P(s1, height), P(s0, height), C.WALL, bld)


def street(lod3: bool = True, seed: int = 0, length: float = 120.0, half_width: float = 8.0) -> SemanticMesh:
    """Boxes along both sides of a street on the x axis (facades at y = +-half_width)."""
    rng = np.random.default_rng(seed)
    b = _Builder()
    bld = 0
    for side in (+1, -1):
        x = -20.0
        while x < length:
            w = float(rng.uniform(9, 16))
            h = float(rng.uniform(9, 19))
            depth = float(rng.uniform(8, 12))
            y0 = side * (half_width + float(rng.uniform(0, 1.5)))
            y1 = y0 + side * depth
            x0, x1 = x, x + w
            if side > 0:  # facade faces -y: along = +x... outward normal -y
                _facade(b, np.array([x0, y0, 0.0]), np.array([1.0, 0, 0]), np.array([0, -1.0, 0]), w, h, bld, lod3, rng)
            else:
                _facade(b, np.array([x1, y0, 0.0]), np.array([-1.0, 0, 0]), np.array([0, 1.0, 0]), w, h, bld, lod3, rng)
            # side walls, back wall, roof
            c = lambda xx, yy, zz: np.array([xx, yy, zz])  # noqa: E731
            b.quad(c(x0, y1, 0), c(x0, y0, 0), c(x0, y0, h), c(x0, y1, h), C.WALL, bld)
            b.quad(c(x1, y0, 0), c(x1, y1, 0), c(x1, y1, h), c(x1, y0, h), C.WALL, bld)
            b.quad(c(x1, y1, 0), c(x0, y1, 0), c(x0, y1, h), c(x1, y1, h), C.WALL, bld)
            b.quad(c(x0, y0, h), c(x1, y0, h), c(x1, y1, h), c(x0, y1, h), C.ROOF, bld)
            bld += 1
            x = x1 + (float(rng.uniform(2, 6)) if rng.random() < 0.4 else 0.0)
    return b.mesh(bld)


def with_road(mesh: SemanticMesh, length: float = 200.0) -> SemanticMesh:
    """The true world: the model plus a road plane (what no city model holds)."""
    b = _Builder()
    b.quad([-60, -40, 0.0], [length, -40, 0.0], [length, 40, 0.0], [-60, 40, 0.0], C.ROAD, -1)
    road = b.mesh(0)
    road = SemanticMesh(road.vertices, road.triangles, road.tri_class, road.tri_building, road.tri_surface,
                        road.tri_lod, (), ("road0", "road1"))
    return SemanticMesh.concatenate([mesh, road])


def camera(width: int = 616, height: int = 514) -> CameraModel:
    f = 0.8 * width  # ~64 deg horizontal field of view
    return CameraModel(width, height, f, f, (width - 1) / 2, (height - 1) / 2)


def true_pose(x: float, y: float = -1.5, yaw_deg: float = 0.0) -> np.ndarray:
    """T_world_cam of a forward camera 1.6 m up on a car at (x, y) heading yaw, tilted 4 deg up."""
    T_wb = body_pose_from_heading(np.array([x, y, 1.6]), np.deg2rad(yaw_deg), pitch=np.deg2rad(-4.0))
    return T_wb @ make_T(R_BODY_CAM_FORWARD, np.zeros(3))


def photo(render, seed: int = 0) -> np.ndarray:
    """A photo-like grey-shaded RGB image of a render of the true world (albedo x shading + noise)."""
    rng = np.random.default_rng(seed)
    H, W = render.hit.shape
    light = np.array([0.4, -0.6, 0.7])
    light /= np.linalg.norm(light)
    shade = 0.45 + 0.55 * np.clip(render.normal @ light, 0, 1)
    n_b = int(render.building.max()) + 2
    albedo_b = np.random.default_rng(seed + 7).uniform(0.45, 0.95, n_b)
    albedo = albedo_b[np.clip(render.building, 0, None)]
    cls = render.surface_class
    albedo = np.where(cls == C.WINDOW, 0.18, albedo)
    albedo = np.where(cls == C.DOOR, 0.30, albedo)
    albedo = np.where(cls == C.ROOF, 0.35, albedo)
    albedo = np.where(cls == C.ROAD, 0.28, albedo)
    val = albedo * shade
    # fine texture on the surfaces (stays below the Canny thresholds mostly) and a bright sky gradient
    tex = rng.normal(0, 0.03, (H // 4 + 1, W // 4 + 1))
    tex = np.kron(tex, np.ones((4, 4)))[:H, :W]
    val = val + tex
    sky = 0.85 + 0.1 * np.linspace(0, 1, H)[:, None] * np.ones((1, W))
    val = np.where(render.hit, val, sky)
    val = val + rng.normal(0, 0.015, (H, W))
    g = (np.clip(val, 0, 1) * 255).astype(np.uint8)
    return np.repeat(g[..., None], 3, axis=2)


def perturb(T: np.ndarray, rng: np.random.Generator, off_m: float = 5.0, off_deg: float = 5.0) -> np.ndarray:
    """The pipeline's prior perturbation: a random rotation of off_deg and a random shift of off_m."""
    from fusionloc.geometry import perturb_pose

    return perturb_pose(T, rng, off_m, off_deg)
