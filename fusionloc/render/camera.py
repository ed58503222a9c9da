"""The virtual camera: ray cast a SemanticMesh with open3d's RaycastingScene.

The scene is built once per mesh and reused for every frame.  Vertices go to open3d as float32 in the
local frame (never absolute CRS coordinates: 0.5 m steps in UTM northing at float32).
"""

from __future__ import annotations

import os
import threading
from dataclasses import dataclass, field
from functools import cached_property

import cv2
import numpy as np
import open3d as o3d

from fusionloc.types import NO_HIT_CLASS, CameraModel, SemanticMesh


@dataclass(frozen=True)
class Render:
    """Per-pixel ray-cast results of one virtual image (H x W).

    hit:           (H,W) bool, the ray hit a triangle
    t_hit:         (H,W) float32 distance along the unit ray (inf where no hit)
    normal:        (H,W,3) float32 unit triangle normal in world axes (0 where no hit)
    triangle_id:   (H,W) int32 triangle index into the mesh (-1 where no hit)
    camera, T_world_cam: what was rendered
    rays_cam:      (H*W,3) float32 unit rays in the camera frame (the virtual camera's cached rays)
    lut_building, lut_class: per-triangle lookup tables with a sentinel at the end for a miss

    Derived on first read (most consumers read a few of them, and the ray cast should not wait for the rest):
    depth:         (H,W) float32 z in the camera frame (inf where no hit)
    xyz:           (H,W,3) float64 world point (local frame), origin + t_hit * ray (NaN where no hit); within
                   1 mm of the exact ray/triangle intersection and of ``VirtualCamera.lift`` (away from grazing rays)
    building:      (H,W) int32 index into mesh.building_ids (-1 where no hit)
    surface_class: (H,W) uint8 SurfaceClass (NO_HIT_CLASS = 255 where no hit)
    """

    hit: np.ndarray
    t_hit: np.ndarray
    normal: np.ndarray
    triangle_id: np.ndarray
    camera: CameraModel
    T_world_cam: np.ndarray
    rays_cam: np.ndarray = field(repr=False)
    lut_building: np.ndarray = field(repr=False)
    lut_class: np.ndarray = field(repr=False)

    @cached_property
    def depth(self) -> np.ndarray:
        return self.t_hit * self.rays_cam[:, 2].reshape(self.t_hit.shape)

    @cached_property
    def xyz(self) -> np.ndarray:
        n = self.t_hit.size
        t = self.T_world_cam[:3, 3]
        R = self.T_world_cam[:3, :3].astype(np.float32)
        t_nan = np.where(self.hit, self.t_hit, np.float32(np.nan)).reshape(n)  # NaN on a miss: every component NaN
        x, y, z = self.rays_cam[:, 0], self.rays_cam[:, 1], self.rays_cam[:, 2]
        xyz = np.empty((n, 3), np.float64)
        d = np.empty(n, np.float32)
        for k in range(3):  # column by column: several times faster than broadcasting over (n,3)
            np.multiply(x, R[k, 0], out=d)
            d += y * R[k, 1]
            d += z * R[k, 2]
            np.multiply(d, t_nan, out=xyz[:, k])
            xyz[:, k] += t[k]
        return xyz.reshape(*self.t_hit.shape, 3)

    def xyz_at(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """(n,3) ``xyz[rows, cols]`` (NaN on a miss) without lifting the whole image: the same operations on
        the chosen pixels alone (edge samplers read a few thousand of the render's pixels)."""
        if "xyz" in self.__dict__:
            return self.xyz[rows, cols]
        idx = np.ravel_multi_index((np.asarray(rows), np.asarray(cols)), self.t_hit.shape)
        t = self.T_world_cam[:3, 3]
        R = self.T_world_cam[:3, :3].astype(np.float32)
        t_nan = np.where(self.hit.reshape(-1)[idx], self.t_hit.reshape(-1)[idx], np.float32(np.nan))
        rays = self.rays_cam[idx]
        x, y, z = rays[:, 0], rays[:, 1], rays[:, 2]
        xyz = np.empty(idx.shape + (3,), np.float64)
        d = np.empty(idx.shape, np.float32)
        for k in range(3):
            np.multiply(x, R[k, 0], out=d)
            d += y * R[k, 1]
            d += z * R[k, 2]
            np.multiply(d, t_nan, out=xyz[..., k])
            xyz[..., k] += t[k]
        return xyz

    @cached_property
    def building(self) -> np.ndarray:
        return self.lut_building[self.triangle_id]  # a miss (-1) picks the sentinel at the end

    @cached_property
    def surface_class(self) -> np.ndarray:
        return self.lut_class[self.triangle_id]


class DeferredRender:
    """The render of ``vc`` at (camera, T_world_cam), cast when one of its images is first read.

    Why: a matcher that searches the pose itself (model_edges with a region search) mostly works from views
    it renders at its own poses, and the view from the prior is then never looked at.  ``camera`` and
    ``T_world_cam`` are there without a cast; every other Render field casts once and is read from the result."""

    def __init__(self, vc, camera: CameraModel, T_world_cam: np.ndarray):
        self.camera = camera
        self.T_world_cam = np.asarray(T_world_cam, float)
        self._vc = vc
        self._render: Render | None = None

    @property
    def was_cast(self) -> bool:
        return self._render is not None

    def __getattr__(self, name: str):  # only for names not set above: the Render's images
        if name.startswith("_"):
            raise AttributeError(name)
        if self._render is None:
            self._render = self._vc.render(self.camera, self.T_world_cam)
        return getattr(self._render, name)


def pixel_rays_cam(camera: CameraModel) -> np.ndarray:
    """(H,W,3) unit ray directions in the camera frame through every pixel centre, distortion removed."""
    u, v = np.meshgrid(np.arange(camera.width, dtype=np.float64), np.arange(camera.height, dtype=np.float64))
    uv = np.stack([u.ravel(), v.ravel()], axis=1)
    if np.any(camera.dist_array != 0):
        # iterate to convergence (OpenCV's default is a fixed 5 iterations, off in the corners)
        xy = cv2.undistortPoints(uv.reshape(-1, 1, 2), camera.K, camera.dist_array, None, None,
                                 criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-9)).reshape(-1, 2)
    else:
        xy = np.column_stack([(uv[:, 0] - camera.cx) / camera.fx, (uv[:, 1] - camera.cy) / camera.fy])
    d = np.column_stack([xy, np.ones(len(xy))])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return d.reshape(camera.height, camera.width, 3)


def ray_threads() -> int:
    """Threads one ray cast may use: OMP_NUM_THREADS where it is set, since open3d's own thread pool ignores
    it and Dask sets it to 1 in workers that each localise their own frames; else 0 (open3d: every core)."""
    try:
        return max(int(os.environ.get("OMP_NUM_THREADS", "0")), 0)
    except ValueError:
        return 0


class VirtualCamera:
    """Ray caster over one SemanticMesh.  ``render`` is a pure function of (camera, pose).

    Speed: the camera-frame rays are cached per CameraModel (float32), the rays go to open3d in one float32
    buffer, and every per-pixel output is computed with whole-array numpy operations (lookup tables with a
    sentinel for misses, xyz = origin + t * direction).
    """

    _MAX_CACHED_CAMERAS = 4

    def __init__(self, mesh: SemanticMesh):
        if mesh.n_triangles == 0:
            from fusionloc.errors import FusionlocError

            raise FusionlocError("cannot render an empty city model (0 triangles)")
        self.mesh = mesh
        self.nthreads = ray_threads()
        self.scene = o3d.t.geometry.RaycastingScene(nthreads=self.nthreads)
        self.scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(mesh.vertices, dtype=np.float32)),
                                 o3d.core.Tensor(np.ascontiguousarray(mesh.triangles, dtype=np.uint32)))
        self._ray_cache: dict[CameraModel, np.ndarray] = {}
        # the (N,6) float32 ray buffer of the last camera, reused so that its pages are not faulted in per frame;
        # the lock keeps concurrent renders from sharing it (a second one allocates its own)
        self._buf: np.ndarray | None = None
        self._buf_lock = threading.Lock()
        # per-triangle lookup tables with one extra entry at the end, picked by triangle id -1 (a miss)
        self._lut_building = np.append(mesh.tri_building.astype(np.int32), np.int32(-1))
        self._lut_class = np.append(mesh.tri_class.astype(np.uint8), np.uint8(NO_HIT_CLASS))

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> dict[str, np.ndarray]:
        """Cast (N,3) rays (local frame).  Returns t_hit (inf = miss), triangle_id (-1 = miss), uv, normal."""
        rays = np.concatenate([origins, directions], axis=-1).astype(np.float32)
        out = self.scene.cast_rays(o3d.core.Tensor.from_numpy(rays), nthreads=self.nthreads)
        return {
            "t_hit": out["t_hit"].numpy(),
            # INVALID_ID is 2**32 - 1, which reads as -1 in int32
            "triangle_id": out["primitive_ids"].numpy().view(np.int32),
            "uv": out["primitive_uvs"].numpy(),
            "normal": out["primitive_normals"].numpy(),
        }

    def occluded(self, origins: np.ndarray, directions: np.ndarray, tfar: float = np.inf) -> np.ndarray:
        """(N,) bool: a ray from origin along direction hits something before ``tfar``."""
        rays = np.concatenate([origins, directions], axis=-1).astype(np.float32)
        return self.scene.test_occlusions(o3d.core.Tensor(rays), tnear=0.0, tfar=float(tfar),
                                          nthreads=self.nthreads).numpy().astype(bool)

    def lift(self, triangle_id: np.ndarray, uv: np.ndarray) -> np.ndarray:
        """World points from open3d's barycentric (u, v): (1-u-v)*v0 + u*v1 + v*v2, in float64."""
        tri = self.mesh.triangles[np.clip(triangle_id, 0, None)]
        v0, v1, v2 = (self.mesh.vertices[tri[..., k]] for k in range(3))
        u, v = uv[..., 0:1].astype(np.float64), uv[..., 1:2].astype(np.float64)
        xyz = (1.0 - u - v) * v0 + u * v1 + v * v2
        xyz[triangle_id < 0] = np.nan
        return xyz

    def camera_rays(self, camera: CameraModel) -> np.ndarray:
        """(H*W,3) float32 unit rays in the camera frame, cached for the last few cameras."""
        rays = self._ray_cache.get(camera)
        if rays is None:
            rays = np.ascontiguousarray(pixel_rays_cam(camera).reshape(-1, 3), dtype=np.float32)
            if len(self._ray_cache) >= self._MAX_CACHED_CAMERAS:
                self._ray_cache.pop(next(iter(self._ray_cache)))
            self._ray_cache[camera] = rays
        return rays

    def render(self, camera: CameraModel, T_world_cam: np.ndarray) -> Render:
        T_world_cam = np.asarray(T_world_cam, float)
        rays_cam = self.camera_rays(camera)
        n = camera.height * camera.width
        own = self._buf_lock.acquire(blocking=False)
        try:
            reuse = own and self._buf is not None and len(self._buf) == n
            buf = self._buf if reuse else np.empty((n, 6), np.float32)
            if own:
                self._buf = buf
            return self._render(camera, T_world_cam, rays_cam, buf)
        finally:
            if own:
                self._buf_lock.release()

    def _render(self, camera: CameraModel, T_world_cam: np.ndarray, rays_cam: np.ndarray, buf: np.ndarray) -> Render:
        H, W = camera.height, camera.width
        t = T_world_cam[:3, 3]
        # world directions written column by column into the ray buffer, not np.matmul: BLAS threads for a
        # (n,3)x(3,3) product keep spinning after it and slow the ray cast that follows (docs/benchmarks.md)
        R = T_world_cam[:3, :3].astype(np.float32)
        x, y, z = rays_cam[:, 0], rays_cam[:, 1], rays_cam[:, 2]
        for k in range(3):
            d = buf[:, 3 + k]
            np.multiply(x, R[k, 0], out=d)
            d += y * R[k, 1]
            d += z * R[k, 2]
        for k in range(3):  # column by column: twice as fast as a broadcast fill of (n,3)
            buf[:, k] = t[k]
        out = self.scene.cast_rays(o3d.core.Tensor.from_numpy(buf), nthreads=self.nthreads)
        tri = out["primitive_ids"].numpy().view(np.int32).reshape(H, W)  # INVALID_ID (2**32-1) reads as -1
        return Render(hit=tri >= 0, t_hit=out["t_hit"].numpy().reshape(H, W),  # t_hit is inf where nothing was hit
                      normal=out["primitive_normals"].numpy().reshape(H, W, 3),  # open3d gives 0 on a miss
                      triangle_id=tri, camera=camera, T_world_cam=T_world_cam, rays_cam=rays_cam,
                      lut_building=self._lut_building, lut_class=self._lut_class)
