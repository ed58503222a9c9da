"""The synthetic scenes the tests (and bench/frontend.py) build, in one place; no dependency on the simulator.

- ``box_mesh``: axis-aligned LoD2 boxes on z = 0, for the virtual camera's known-geometry tests;
- the window-box street (``street_mesh``, ``camera``, ``true_pose``, ``real_image``, ``write_box_drive``): box
  buildings with protruding window boxes on both sides of a street along +x, for the matchers and the frontend;
- the recessed-window street (``street``, ``with_road``, ``car_pose``, ``photo``): LoD3 facades with recessed
  windows, reveals and doors (LoD2: the same boxes without openings), photographed as a shaded grey image with a
  road, for model_edges.
"""

from __future__ import annotations

import numpy as np

from fusionloc.geometry import R_BODY_CAM_FORWARD, body_pose_from_heading, look_at, make_T
from fusionloc.types import CameraModel, SemanticMesh, SurfaceClass

C = SurfaceClass


class MeshBuilder:
    """Collects quads (two triangles each) with a class and a building index, and makes a SemanticMesh."""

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

    def mesh(self, building_ids: tuple[str, ...], lod: int = 3, surface_per_quad: bool = False,
             surface_prefix: str = "S", **kw) -> SemanticMesh:
        """``surface_per_quad``: one surface per quad (else per triangle); ``kw``: crs, origin."""
        tri = np.asarray(self.t, np.int32)
        n = len(tri)
        surface = np.arange(n, dtype=np.int32) // 2 if surface_per_quad else np.arange(n, dtype=np.int32)
        surface_ids = () if surface_per_quad else tuple(f"{surface_prefix}{i}" for i in range(n))
        return SemanticMesh(vertices=np.asarray(self.v, float), triangles=tri,
                            tri_class=np.asarray(self.cls, np.uint8), tri_building=np.asarray(self.bld, np.int32),
                            tri_surface=surface, tri_lod=np.full(n, lod, np.uint8), building_ids=building_ids,
                            surface_ids=surface_ids, **kw)


# ---- axis-aligned boxes (the virtual camera's tests) ---------------------------------------------------------

def box_mesh(boxes: list[tuple[float, float, float, float, float]]) -> SemanticMesh:
    """Axis-aligned boxes (x0, x1, y0, y1, height) standing on z = 0: four walls and a flat roof each."""
    b = MeshBuilder()
    for k, (x0, x1, y0, y1, h) in enumerate(boxes):
        c = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
        for (ax, ay), (bx, by) in zip(c, c[1:] + c[:1]):
            b.quad((ax, ay, 0), (bx, by, 0), (bx, by, h), (ax, ay, h), C.WALL, k)
        b.quad(*[(x, y, h) for x, y in c], C.ROOF, k)
    return b.mesh(tuple(f"b{i}" for i in range(len(boxes))), lod=2, surface_per_quad=True, crs="EPSG:25832",
                  origin=np.array([690000.0, 5335000.0, 500.0]))


# ---- the window-box street (matchers, frontend, compare-lod, along-track) -------------------------------------

_FACES = [  # quads of a unit box by corner index (x, y, z bits), outward
    ((0, 2, 6, 4), C.WALL), ((1, 5, 7, 3), C.WALL), ((0, 4, 5, 1), C.WALL),
    ((2, 3, 7, 6), C.WALL), ((4, 6, 7, 5), C.ROOF), ((0, 1, 3, 2), C.GROUND)]


def box(lo, hi, building: int, cls_override=None):
    """One box as (corners, triangles, classes, building), with its ground face."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    corners = np.array([[hi[0] if i & 1 else lo[0], hi[1] if i & 2 else lo[1], hi[2] if i & 4 else lo[2]]
                        for i in range(8)])
    tris, cls = [], []
    for (a, b, c, d), k in _FACES:
        tris += [(a, b, c), (a, c, d)]
        cls += [cls_override if cls_override is not None else k] * 2
    return corners, np.array(tris), np.array(cls, np.uint8), building


def street_mesh(seed: int = 0) -> SemanticMesh:
    """Buildings on both sides of a street along +x (y in [-8, 8] is free), facades with window boxes."""
    rng = np.random.default_rng(seed)
    parts = []
    b = 0
    for side in (-1, 1):
        x = -10.0
        while x < 80:
            w = rng.uniform(8, 14)
            h = rng.uniform(8, 20)
            depth = rng.uniform(8, 12)
            y0 = 8.0 + rng.uniform(0, 2)
            ylo, yhi = (y0, y0 + depth) if side > 0 else (-y0 - depth, -y0)
            parts.append(box((x, ylo, 0), (x + w, yhi, h), b))
            fy = ylo if side > 0 else yhi  # the facade towards the street
            for wx in np.arange(x + 1.5, x + w - 1.5, 2.6):
                for wz in np.arange(2.0, h - 1.5, 3.0):
                    out = -0.3 * side
                    ya, yb = sorted((fy, fy + out))
                    parts.append(box((wx, ya, wz), (wx + 1.2, yb, wz + 1.5), b, C.WINDOW))
            x += w + rng.uniform(0.5, 3)
            b += 1
    verts, tris, cls, bld = [], [], [], []
    off = 0
    for c, t, k, bi in parts:
        verts.append(c)
        tris.append(t + off)
        off += len(c)
        cls.append(k)
        bld.append(np.full(len(t), bi, np.int32))
    ntri = sum(len(t) for t in tris)
    return SemanticMesh(vertices=np.concatenate(verts), triangles=np.concatenate(tris).astype(np.int32),
                        tri_class=np.concatenate(cls), tri_building=np.concatenate(bld),
                        tri_surface=np.arange(ntri, dtype=np.int32), tri_lod=np.full(ntri, 3, np.uint8),
                        building_ids=tuple(f"b{i}" for i in range(b)),
                        surface_ids=tuple(f"s{i}" for i in range(ntri)))


def camera(width: int = 320, height: int = 256) -> CameraModel:
    """A pinhole camera of about 64° horizontal field of view, principal point at the centre."""
    f = 0.8 * width
    return CameraModel(width, height, f, f, (width - 1) / 2, (height - 1) / 2)


def true_pose(x: float = 5.0) -> np.ndarray:
    """Camera 1.8 m above the street centre looking down the street and slightly up."""
    eye = np.array([x, 0.5, 1.8])
    return look_at(eye, eye + np.array([20.0, 0.0, 1.5]))


def real_image(render, seed: int = 0) -> np.ndarray:
    """A 'photo' of the scene: the normal colouring with a gain, offset, dark windows, a sky gradient and noise."""
    from fusionloc.render.images import normal_image

    rng = np.random.default_rng(seed)
    img = normal_image(render).astype(np.float32) * 0.8 + 20.0
    img[render.surface_class == C.WINDOW] *= 0.4  # glass is dark
    H, W = render.hit.shape
    sky = np.linspace(200, 150, H, dtype=np.float32)[:, None, None] * np.array([0.8, 0.9, 1.0], np.float32)
    img = np.where(render.hit[..., None], img, sky)
    img += rng.normal(0, 3.0, img.shape).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)


def frame_scene() -> dict:
    """One frame of the window-box street: its virtual camera, the true pose, the photo and building mask, and a
    prior 0.6 / -0.5 / 0.3 m and about 1° off."""
    from fusionloc.geometry import so3_exp
    from fusionloc.render.camera import VirtualCamera
    from fusionloc.render.images import building_mask

    vc = VirtualCamera(street_mesh())
    cam = camera()
    T = true_pose()
    r = vc.render(cam, T)
    T_prior = make_T(so3_exp(np.radians(1.0) * np.array([0.6, 0.0, 0.8])) @ T[:3, :3],
                     T[:3, 3] + np.array([0.6, -0.5, 0.3]))
    return dict(vc=vc, cam=cam, T=T, img=real_image(r), mask=building_mask(r), T_prior=T_prior)


def write_ply(path, mesh: SemanticMesh) -> None:
    """ASCII PLY with a per-face ``class`` property (what fusionloc's mesh reader takes)."""
    with open(path, "w") as f:
        f.write(f"ply\nformat ascii 1.0\nelement vertex {len(mesh.vertices)}\nproperty double x\nproperty double y\n"
                f"property double z\nelement face {mesh.n_triangles}\nproperty list uchar int vertex_indices\n"
                "property uchar class\nend_header\n")
        for v in mesh.vertices:
            f.write(f"{v[0]:.4f} {v[1]:.4f} {v[2]:.4f}\n")
        for t, c in zip(mesh.triangles, mesh.tri_class):
            f.write(f"3 {t[0]} {t[1]} {t[2]} {int(c)}\n")


def write_box_drive(root, frames: int = 3, width: int = 320, height: int = 256):
    """A drive folder over the street scene: LoD3 = boxes with window boxes, LoD2 = the boxes alone; images are
    'photos' of the LoD3 scene from the reference poses; masks binary 0/255."""
    from pathlib import Path

    from PIL import Image

    from fusionloc.datasets.drive import write_drive_tables
    from fusionloc.geometry import inv_T
    from fusionloc.render.camera import VirtualCamera
    from fusionloc.render.images import building_mask
    from fusionloc.types import GnssFix, Trajectory

    root = Path(root)
    (root / "images").mkdir(parents=True, exist_ok=True)
    (root / "masks").mkdir(exist_ok=True)
    (root / "models").mkdir(exist_ok=True)
    lod3 = street_mesh()
    lod2 = lod3.select(lod3.tri_class != C.WINDOW)
    write_ply(root / "models" / "lod3.ply", lod3)
    write_ply(root / "models" / "lod2.ply", lod2)
    vc = VirtualCamera(lod3)
    cam = camera(width, height)
    T_body_cam = np.eye(4)
    T_body_cam[:3, :3] = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    rows, poses, ts = [], [], []
    for k in range(frames):
        T_cam = true_pose(3.0 + 4.0 * k)
        r = vc.render(cam, T_cam)
        Image.fromarray(real_image(r, k)).save(root / "images" / f"{k:04d}.png")
        Image.fromarray(building_mask(r).astype(np.uint8) * 255).save(root / "masks" / f"{k:04d}.png")
        rows.append((0.5 * k, f"images/{k:04d}.png", f"masks/{k:04d}.png"))
        poses.append(T_cam @ inv_T(T_body_cam))
        ts.append(0.5 * k)
    ref = Trajectory(np.array(ts), np.array(poses), name="reference")
    gnss = [GnssFix(t, P[:3, 3].copy(), np.array([1.0, 1.0, 2.0])) for t, P in zip(ts, poses)]
    write_drive_tables(root, name="box_street", crs="EPSG:25832", origin=np.zeros(3), camera=cam, T_body_cam=T_body_cam,
                       lever_arm=np.zeros(3), frames=rows, gnss=gnss, reference=ref,
                       models={2: "models/lod2.ply", 3: "models/lod3.ply"})
    return root


# ---- the recessed-window street (model_edges and bench/frontend.py) -------------------------------------------

def _facade(b: MeshBuilder, origin, along, out, width, height, bld, lod3, rng):
    """A facade rectangle in the plane through ``origin`` spanned by ``along`` and up, normal ``out``.

    LoD3: windows (0.15 m recess with reveals) on a storey grid and a door; LoD2: one quad."""
    up = np.array([0.0, 0.0, 1.0])

    def P(s, z, d=0.0):
        return origin + along * s + up * z - out * d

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
    for s0, s1 in cols:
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
    b = MeshBuilder()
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
            if side > 0:  # the facade faces -y
                _facade(b, np.array([x0, y0, 0.0]), np.array([1.0, 0, 0]), np.array([0, -1.0, 0]), w, h, bld, lod3, rng)
            else:
                _facade(b, np.array([x1, y0, 0.0]), np.array([-1.0, 0, 0]), np.array([0, 1.0, 0]), w, h, bld, lod3, rng)
            # side walls, back wall, roof
            b.quad((x0, y1, 0), (x0, y0, 0), (x0, y0, h), (x0, y1, h), C.WALL, bld)
            b.quad((x1, y0, 0), (x1, y1, 0), (x1, y1, h), (x1, y0, h), C.WALL, bld)
            b.quad((x1, y1, 0), (x0, y1, 0), (x0, y1, h), (x1, y1, h), C.WALL, bld)
            b.quad((x0, y0, h), (x1, y0, h), (x1, y1, h), (x0, y1, h), C.ROOF, bld)
            bld += 1
            x = x1 + (float(rng.uniform(2, 6)) if rng.random() < 0.4 else 0.0)
    return b.mesh(tuple(f"B{i}" for i in range(bld)))


def with_road(mesh: SemanticMesh, length: float = 200.0) -> SemanticMesh:
    """The true world: the model plus a road plane (what no city model holds)."""
    b = MeshBuilder()
    b.quad([-60, -40, 0.0], [length, -40, 0.0], [length, 40, 0.0], [-60, 40, 0.0], C.ROAD, -1)
    road = b.mesh((), surface_prefix="road")
    return SemanticMesh.concatenate([mesh, road])


def car_pose(x: float, y: float = -1.5, yaw_deg: float = 0.0) -> np.ndarray:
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
