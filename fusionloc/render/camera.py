"""The virtual camera: ray cast a SemanticMesh with open3d's RaycastingScene.

The scene is built once per mesh and reused for every frame.  Vertices go to open3d as float32 in the
local frame (never absolute CRS coordinates: 0.5 m steps in UTM northing at float32).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d

from fusionloc.types import NO_HIT_CLASS, CameraModel, SemanticMesh


@dataclass(frozen=True)
class Render:
    """Per-pixel ray-cast results of one virtual image (H x W).

    hit:           (H,W) bool, the ray hit a triangle
    t_hit:         (H,W) float32 distance along the unit ray (inf where no hit)
    depth:         (H,W) float32 z in the camera frame (inf where no hit)
    xyz:           (H,W,3) float64 world point (local frame), barycentric lift of the hit triangle (NaN where no hit)
    normal:        (H,W,3) float32 unit triangle normal in world axes (0 where no hit)
    triangle_id:   (H,W) int32 triangle index into the mesh (-1 where no hit)
    building:      (H,W) int32 index into mesh.building_ids (-1 where no hit)
    surface_class: (H,W) uint8 SurfaceClass (NO_HIT_CLASS = 255 where no hit)
    camera, T_world_cam: what was rendered
    """

    hit: np.ndarray
    t_hit: np.ndarray
    depth: np.ndarray
    xyz: np.ndarray
    normal: np.ndarray
    triangle_id: np.ndarray
    building: np.ndarray
    surface_class: np.ndarray
    camera: CameraModel
    T_world_cam: np.ndarray


def pixel_rays_cam(camera: CameraModel) -> np.ndarray:
    """(H,W,3) unit ray directions in the camera frame through every pixel centre, distortion removed."""
    u, v = np.meshgrid(np.arange(camera.width, dtype=np.float64), np.arange(camera.height, dtype=np.float64))
    uv = np.stack([u.ravel(), v.ravel()], axis=1)
    if np.any(camera.dist_array != 0):
        xy = cv2.undistortPointsIter(uv.reshape(-1, 1, 2), camera.K, camera.dist_array, None, None,
                                     (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-9)).reshape(-1, 2)
    else:
        xy = np.column_stack([(uv[:, 0] - camera.cx) / camera.fx, (uv[:, 1] - camera.cy) / camera.fy])
    d = np.column_stack([xy, np.ones(len(xy))])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return d.reshape(camera.height, camera.width, 3)


class VirtualCamera:
    """Ray caster over one SemanticMesh.  ``render`` is a pure function of (camera, pose)."""

    def __init__(self, mesh: SemanticMesh):
        if mesh.n_triangles == 0:
            from fusionloc.errors import FusionlocError

            raise FusionlocError("cannot render an empty city model (0 triangles)")
        self.mesh = mesh
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                                 o3d.core.Tensor(mesh.triangles.astype(np.uint32)))
        self._ray_cache: dict[CameraModel, np.ndarray] = {}

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> dict[str, np.ndarray]:
        """Cast (N,3) rays (local frame).  Returns t_hit (inf = miss), triangle_id (-1 = miss), uv, normal."""
        rays = np.concatenate([origins, directions], axis=-1).astype(np.float32)
        out = self.scene.cast_rays(o3d.core.Tensor(rays))
        tri = out["primitive_ids"].numpy().astype(np.int64)
        tri[tri == o3d.t.geometry.RaycastingScene.INVALID_ID] = -1
        return {
            "t_hit": out["t_hit"].numpy(),
            "triangle_id": tri.astype(np.int32),
            "uv": out["primitive_uvs"].numpy(),
            "normal": out["primitive_normals"].numpy(),
        }

    def occluded(self, origins: np.ndarray, directions: np.ndarray, tfar: float = np.inf) -> np.ndarray:
        """(N,) bool: a ray from origin along direction hits something before ``tfar``."""
        rays = np.concatenate([origins, directions], axis=-1).astype(np.float32)
        return self.scene.test_occlusions(o3d.core.Tensor(rays), tnear=0.0, tfar=float(tfar)).numpy().astype(bool)

    def lift(self, triangle_id: np.ndarray, uv: np.ndarray) -> np.ndarray:
        """World points from open3d's barycentric (u, v): (1-u-v)*v0 + u*v1 + v*v2, in float64."""
        tri = self.mesh.triangles[np.clip(triangle_id, 0, None)]
        v0, v1, v2 = (self.mesh.vertices[tri[..., k]] for k in range(3))
        u, v = uv[..., 0:1].astype(np.float64), uv[..., 1:2].astype(np.float64)
        xyz = (1.0 - u - v) * v0 + u * v1 + v * v2
        xyz[triangle_id < 0] = np.nan
        return xyz

    def render(self, camera: CameraModel, T_world_cam: np.ndarray) -> Render:
        rays_cam = self._ray_cache.get(camera)
        if rays_cam is None:
            rays_cam = pixel_rays_cam(camera)
            self._ray_cache = {camera: rays_cam}  # keep one camera's rays
        R, t = T_world_cam[:3, :3], T_world_cam[:3, 3]
        d_world = rays_cam.reshape(-1, 3) @ R.T
        o = np.broadcast_to(t, d_world.shape)
        res = self.cast(o, d_world)
        H, W = camera.height, camera.width
        tri = res["triangle_id"].reshape(H, W)
        hit = tri >= 0
        t_hit = res["t_hit"].reshape(H, W)
        t_hit = np.where(hit, t_hit, np.inf).astype(np.float32)
        depth = (t_hit * rays_cam[..., 2]).astype(np.float32)
        xyz = self.lift(tri, res["uv"].reshape(H, W, 2))
        normal = np.where(hit[..., None], res["normal"].reshape(H, W, 3), 0.0).astype(np.float32)
        safe = np.clip(tri, 0, None)
        building = np.where(hit, self.mesh.tri_building[safe], -1).astype(np.int32)
        surface_class = np.where(hit, self.mesh.tri_class[safe], NO_HIT_CLASS).astype(np.uint8)
        return Render(hit=hit, t_hit=t_hit, depth=depth, xyz=xyz, normal=normal, triangle_id=tri,
                      building=building, surface_class=surface_class, camera=camera,
                      T_world_cam=np.asarray(T_world_cam, float))
