"""A tiny street scene for the matcher tests: box buildings with protruding window boxes on both sides."""

from __future__ import annotations

import numpy as np

from fusionloc.geometry import look_at
from fusionloc.types import CameraModel, SemanticMesh, SurfaceClass

_FACES = [  # quads of a unit box by corner index (x, y, z bits), outward
    ((0, 2, 6, 4), SurfaceClass.WALL), ((1, 5, 7, 3), SurfaceClass.WALL), ((0, 4, 5, 1), SurfaceClass.WALL),
    ((2, 3, 7, 6), SurfaceClass.WALL), ((4, 6, 7, 5), SurfaceClass.ROOF), ((0, 1, 3, 2), SurfaceClass.GROUND)]


def box(lo, hi, building: int, cls_override=None):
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
                    parts.append(box((wx, ya, wz), (wx + 1.2, yb, wz + 1.5), b, SurfaceClass.WINDOW))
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
    img[render.surface_class == SurfaceClass.WINDOW] *= 0.4  # glass is dark
    H, W = render.hit.shape
    sky = np.linspace(200, 150, H, dtype=np.float32)[:, None, None] * np.array([0.8, 0.9, 1.0], np.float32)
    img = np.where(render.hit[..., None], img, sky)
    img += rng.normal(0, 3.0, img.shape).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)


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
    lod2 = lod3.select(lod3.tri_class != SurfaceClass.WINDOW)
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
