"""The frozen records that flow between the pipeline's stages.

Conventions (see README "Conventions"):
- ``T_a_b`` is a 4x4 homogeneous transform mapping points from frame b to frame a.
- World: a local frame = project CRS coordinates (e.g. UTM 32N, east-north-up) minus a float64 origin.
- Body: x forward, y left, z up.  Camera: OpenCV, x right, y down, z forward.
- Metres, radians, seconds.
- Pose covariances are 6x6 in GTSAM's tangent order [rotation (3), translation (3)], both expressed
  in the pose's own frame: T_true = T_est * Exp(xi), xi ~ N(0, cov).  Use
  :func:`fusionloc.geometry.position_cov_world` for the position covariance in world axes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from enum import Enum, IntEnum
from typing import Any

import numpy as np


class SurfaceClass(IntEnum):
    """Semantic class of a triangle.  0-9 are CityGML building surfaces; 10+ exist only in the
    synthetic "true world" (things no city model holds)."""

    OTHER = 0
    WALL = 1
    ROOF = 2
    GROUND = 3
    CLOSURE = 4
    OUTER_CEILING = 5
    OUTER_FLOOR = 6
    WINDOW = 7
    DOOR = 8
    INSTALLATION = 9
    # true-world only
    ROAD = 10
    SIDEWALK = 11
    VEHICLE = 12
    VEGETATION = 13
    POLE = 14
    FURNITURE = 15
    WINDOW_FRAME = 16
    TERRAIN = 17

    @property
    def citygml_name(self) -> str:
        return _CITYGML_NAMES.get(self, "Other")

    @classmethod
    def from_citygml(cls, name: str) -> SurfaceClass:
        """Map a CityGML element local name (e.g. 'WallSurface', 'Window') to a class."""
        return _FROM_CITYGML.get(name, cls.OTHER)


_CITYGML_NAMES = {
    SurfaceClass.WALL: "WallSurface",
    SurfaceClass.ROOF: "RoofSurface",
    SurfaceClass.GROUND: "GroundSurface",
    SurfaceClass.CLOSURE: "ClosureSurface",
    SurfaceClass.OUTER_CEILING: "OuterCeilingSurface",
    SurfaceClass.OUTER_FLOOR: "OuterFloorSurface",
    SurfaceClass.WINDOW: "Window",
    SurfaceClass.DOOR: "Door",
    SurfaceClass.INSTALLATION: "BuildingInstallation",
}
_FROM_CITYGML = {v: k for k, v in _CITYGML_NAMES.items()}
_FROM_CITYGML.update({"OuterBuildingInstallation": SurfaceClass.INSTALLATION,
                      "BuildingConstructiveElement": SurfaceClass.INSTALLATION})

#: value of ``Render.surface_class`` where a ray hit nothing
NO_HIT_CLASS = 255


@dataclass(frozen=True)
class SemanticMesh:
    """A triangle mesh with per-triangle semantics, in the local world frame.

    vertices:   (V,3) float64, local frame (metres, relative to ``origin`` in ``crs``)
    triangles:  (T,3) int32 vertex indices, counter-clockwise seen from outside where known
    tri_class:  (T,) uint8 SurfaceClass
    tri_building: (T,) int32 index into ``building_ids`` (-1 = none)
    tri_surface:  (T,) int32 index into ``surface_ids`` (-1 = none)
    tri_lod:    (T,) uint8 the LoD the triangle's geometry came from (0-3)
    building_ids: building identifiers (gml:id or CityJSON key)
    surface_ids: surface identifiers (gml:id of the polygon or surface; generated where absent)
    crs:        the project CRS (e.g. "EPSG:25832"), None if unknown
    origin:     (3,) float64 position of the local frame's origin in ``crs``
    """

    vertices: np.ndarray
    triangles: np.ndarray
    tri_class: np.ndarray
    tri_building: np.ndarray
    tri_surface: np.ndarray
    tri_lod: np.ndarray
    building_ids: tuple[str, ...] = ()
    surface_ids: tuple[str, ...] = ()
    crs: str | None = None
    origin: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @property
    def n_triangles(self) -> int:
        return int(len(self.triangles))

    def triangle_vertices(self) -> np.ndarray:
        """(T,3,3) float64 corner coordinates of every triangle."""
        return self.vertices[self.triangles]

    def triangle_areas(self) -> np.ndarray:
        tv = self.triangle_vertices()
        return 0.5 * np.linalg.norm(np.cross(tv[:, 1] - tv[:, 0], tv[:, 2] - tv[:, 0]), axis=1)

    def select(self, tri_mask: np.ndarray) -> SemanticMesh:
        """A mesh with only the triangles where ``tri_mask`` is true (vertices compacted)."""
        tri_mask = np.asarray(tri_mask, bool)
        tris = self.triangles[tri_mask]
        used, inverse = np.unique(tris.ravel(), return_inverse=True)
        return SemanticMesh(
            vertices=self.vertices[used],
            triangles=inverse.reshape(-1, 3).astype(np.int32),
            tri_class=self.tri_class[tri_mask],
            tri_building=self.tri_building[tri_mask],
            tri_surface=self.tri_surface[tri_mask],
            tri_lod=self.tri_lod[tri_mask],
            building_ids=self.building_ids,
            surface_ids=self.surface_ids,
            crs=self.crs,
            origin=self.origin,
        )

    @staticmethod
    def concatenate(meshes: list[SemanticMesh]) -> SemanticMesh:
        """Join meshes that share one crs and origin; ids are re-indexed."""
        meshes = [m for m in meshes if m.n_triangles]
        if not meshes:
            return SemanticMesh.empty()
        origin = meshes[0].origin
        verts, tris, cls, bld, srf, lod = [], [], [], [], [], []
        bids: list[str] = []
        sids: list[str] = []
        voff = 0
        for m in meshes:
            if not np.allclose(m.origin, origin):
                raise ValueError("SemanticMesh.concatenate: meshes have different origins")
            verts.append(m.vertices)
            tris.append(m.triangles + voff)
            voff += len(m.vertices)
            cls.append(m.tri_class)
            lod.append(m.tri_lod)
            bld.append(np.where(m.tri_building >= 0, m.tri_building + len(bids), -1))
            srf.append(np.where(m.tri_surface >= 0, m.tri_surface + len(sids), -1))
            bids.extend(m.building_ids)
            sids.extend(m.surface_ids)
        return SemanticMesh(
            vertices=np.concatenate(verts),
            triangles=np.concatenate(tris).astype(np.int32),
            tri_class=np.concatenate(cls).astype(np.uint8),
            tri_building=np.concatenate(bld).astype(np.int32),
            tri_surface=np.concatenate(srf).astype(np.int32),
            tri_lod=np.concatenate(lod).astype(np.uint8),
            building_ids=tuple(bids),
            surface_ids=tuple(sids),
            crs=meshes[0].crs,
            origin=origin,
        )

    @staticmethod
    def empty(crs: str | None = None, origin: np.ndarray | None = None) -> SemanticMesh:
        return SemanticMesh(
            vertices=np.zeros((0, 3)),
            triangles=np.zeros((0, 3), np.int32),
            tri_class=np.zeros(0, np.uint8),
            tri_building=np.zeros(0, np.int32),
            tri_surface=np.zeros(0, np.int32),
            tri_lod=np.zeros(0, np.uint8),
            crs=crs,
            origin=np.zeros(3) if origin is None else np.asarray(origin, float),
        )


@dataclass(frozen=True)
class CameraModel:
    """Pinhole camera with OpenCV distortion (k1, k2, p1, p2, k3).

    Pixel coordinates: origin at the centre of the top-left pixel, u to the right, v down
    (OpenCV).  ``dist`` all zero means an ideal pinhole.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist_array(self) -> np.ndarray:
        return np.asarray(self.dist, dtype=float)

    def scaled(self, factor: float) -> CameraModel:
        """The same camera at ``factor`` times the resolution (pixel-centre convention kept)."""
        w, h = int(round(self.width * factor)), int(round(self.height * factor))
        sx, sy = w / self.width, h / self.height
        return CameraModel(w, h, self.fx * sx, self.fy * sy,
                           (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5, self.dist)


@dataclass(frozen=True)
class Correspondences:
    """2D-3D correspondences produced by a matcher.

    uv:   (N,2) float64 pixel coordinates in the *real* image (the observations)
    xyz:  (N,3) float64 world points (local frame) lifted through the virtual render
    surface_class: (N,) uint8 SurfaceClass of the model surface each point lies on
    method: matcher name
    n_features: keypoints/edge pixels found before matching (for the paper's tables)
    n_matched:  2D-2D matches before lifting
    n_off_model: matches dropped because the virtual pixel hit no model surface
    uv_virtual: (N,2) the matched pixel in the virtual image (for drawing), may be empty
    """

    uv: np.ndarray
    xyz: np.ndarray
    surface_class: np.ndarray
    method: str = ""
    n_features: int = 0
    n_matched: int = 0
    n_off_model: int = 0
    uv_virtual: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))

    def __len__(self) -> int:
        return int(len(self.uv))


@dataclass(frozen=True)
class MapFix:
    """The camera pose from one image against the city model (spatial resection or alignment).

    T_world_cam: (4,4); cov: (6,6) in [rotation, translation] tangent order of T_world_cam (see module doc).
    ok False means no usable fix; ``reason`` says why (the other fields may then be NaN).
    """

    t: float
    T_world_cam: np.ndarray
    cov: np.ndarray
    ok: bool = True
    reason: str = ""
    method: str = ""
    lod: int = 0
    n_correspondences: int = 0
    n_inliers: int = 0
    residual_rms_px: float = float("nan")
    sigma0: float = float("nan")
    iterations: int = 0

    @staticmethod
    def failed(t: float, reason: str, method: str = "", lod: int = 0, n_correspondences: int = 0) -> MapFix:
        return MapFix(t=t, T_world_cam=np.full((4, 4), np.nan), cov=np.full((6, 6), np.nan), ok=False,
                      reason=reason, method=method, lod=lod, n_correspondences=n_correspondences)


@dataclass(frozen=True)
class GnssFix:
    """One GNSS position of the antenna in the local world frame.

    position: (3,) metres; sigma: (3,) the receiver's reported standard deviations (E, N, U)
    """

    t: float
    position: np.ndarray
    sigma: np.ndarray


@dataclass(frozen=True)
class CompassFix:
    """Where a photo's camera looked: ``heading_deg`` clockwise from the local frame's grid north (its y axis)."""

    t: float
    heading_deg: float


@dataclass(frozen=True)
class Trajectory:
    """Timed poses T_world_body.

    t: (N,) seconds; poses: (N,4,4); cov: optional (N,6,6) pose covariances (see module doc).
    """

    t: np.ndarray
    poses: np.ndarray
    cov: np.ndarray | None = None
    name: str = ""

    def __len__(self) -> int:
        return int(len(self.t))

    @property
    def positions(self) -> np.ndarray:
        return self.poses[:, :3, 3]


class Reason(str, Enum):
    """Why a frame gave no map fix (``OK`` when it did): the fixed set a run reports and the README explains."""

    OK = "ok"
    BAD_IMAGE = "bad_image"            # unreadable, wrong size or channels, a mask that does not fit
    BAD_PRIOR = "bad_prior"            # the prior pose is not a finite transform
    SEGMENTATION_FAILED = "segmentation_failed"
    RENDER_FAILED = "render_failed"
    NOT_IN_VIEW = "not_in_view"        # the model is not in view at the prior
    MATCHER_ERROR = "matcher_error"    # the matcher raised
    MATCHER_FAILED = "matcher_failed"  # the matcher found no pose (model_edges: too few edge inliers, ...)
    NO_CORRESPONDENCES = "no_correspondences"
    RESECTION_FAILED = "resection_failed"


def finite_or_none(x: object) -> float | None:
    """A finite float, else None (JSON has no NaN)."""
    try:
        v = float(x)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def _plain(x: object) -> object:
    """Strict-JSON values: numpy scalars and arrays to Python, NaN/inf to None."""
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple, np.ndarray)):
        return [_plain(v) for v in x]
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return finite_or_none(x)
    return x


def to_jsonable(x: Any) -> Any:
    """Any nest of dicts, lists, numpy arrays and scalars as strict-JSON values (NaN/inf -> null): the one
    cleaner every JSON writer of the package uses."""
    return _plain(x)


def _array(x: object, shape: tuple[int, ...]) -> np.ndarray | None:
    if x is None:
        return None
    a = np.array(x, dtype=float)  # null entries become NaN
    return a.reshape(shape)


@dataclass(frozen=True)
class FrameRecord:
    """What happened to one image: counts, the fix (pose, covariance, sigmas), errors where a reference
    exists, seconds per stage and why it failed.

    T_world_cam: (4,4) the fix (None without one); cov: (6,6) [rotation, translation] of T_world_cam;
    sigma_pos: (3,) m world axes; sigma_rot_deg: (3,) about the camera axes; pos_error / rot_error_deg: the
    fix against the reference camera; h_error / along_error / cross_error: its horizontal error and the split
    along the reference body's heading and across it (left positive); prior_*: the prior against the reference;
    T_prior_cam: (4,4) the camera pose the frame was matched from;
    seconds: stage -> s (render, match, resect, total); match_info: the matcher's own extras.
    """

    t: float
    lod: int
    method: str
    ok: bool = False
    reason: str = ""
    reason_code: Reason = Reason.OK
    frame: int = -1
    n_features: int = 0
    n_matched: int = 0
    n_off_model: int = 0
    n_correspondences: int = 0
    n_inliers: int = 0
    residual_rms_px: float | None = None
    sigma0: float | None = None
    iterations: int = 0
    rounds: int = 0
    T_world_cam: np.ndarray | None = None
    cov: np.ndarray | None = None
    sigma_pos: tuple[float | None, ...] | None = None
    sigma_rot_deg: tuple[float | None, ...] | None = None
    pos_error: float | None = None
    rot_error_deg: float | None = None
    h_error: float | None = None
    along_error: float | None = None
    cross_error: float | None = None
    prior_pos_error: float | None = None
    prior_rot_error_deg: float | None = None
    T_prior_cam: np.ndarray | None = None
    seconds: dict[str, float] = field(default_factory=dict)
    render_cached: bool = False
    prior_render_cast: bool | None = None
    match_info: dict = field(default_factory=dict)

    def fix(self) -> MapFix:
        """The map fix this record holds (``MapFix.failed`` with the reason when it holds none)."""
        if not self.ok or self.T_world_cam is None:
            return MapFix.failed(self.t, self.reason, self.method, self.lod, self.n_correspondences)
        cov = self.cov if self.cov is not None else np.full((6, 6), np.nan)
        return MapFix(t=self.t, T_world_cam=self.T_world_cam, cov=cov, ok=True, method=self.method, lod=self.lod,
                      n_correspondences=self.n_correspondences, n_inliers=self.n_inliers,
                      residual_rms_px=float("nan") if self.residual_rms_px is None else self.residual_rms_px,
                      sigma0=float("nan") if self.sigma0 is None else self.sigma0, iterations=self.iterations)

    def to_json(self) -> dict:
        """A strict-JSON dict (NaN -> null); ``from_json`` reads it back."""
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d["reason_code"] = self.reason_code.value
        return _plain(d)  # type: ignore[return-value]

    @staticmethod
    def from_json(d: dict) -> FrameRecord:
        names = {f.name for f in fields(FrameRecord)}
        kw = {k: v for k, v in d.items() if k in names}
        kw["reason_code"] = Reason(kw.get("reason_code") or Reason.OK.value)
        kw["T_world_cam"] = _array(kw.get("T_world_cam"), (4, 4))
        kw["cov"] = _array(kw.get("cov"), (6, 6))
        kw["T_prior_cam"] = _array(kw.get("T_prior_cam"), (4, 4))
        for k in ("sigma_pos", "sigma_rot_deg"):
            if kw.get(k) is not None:
                kw[k] = tuple(kw[k])
        return FrameRecord(**kw)
