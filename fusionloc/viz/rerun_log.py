"""The rerun recording of a run: the city model, every trajectory, per-frame cameras with images, errors and
covariances, in the local ENU world frame (z up).

Entity layout (kept stable so tests and blueprints can rely on it):
    world                          ViewCoordinates RIGHT_HAND_Z_UP (static)
    world/model                    Mesh3D coloured by semantic class (static)
    world/trajectories/<name>      LineStrips3D of the whole trajectory (static)
    world/trajectories/<name>/pose Points3D, the current pose (timeline "time")
    world/<name>                   Transform3D T_world_cam ("time" and "frame")
    world/<name>/image             Pinhole + Image (the real image)
    world/<name>/image/virtual     Image, the virtual render at the same pose
    world/<name>/image/edges       Points2D, model edges drawn over the image
    world/<name>/image/segmentation         SegmentationImage of the frame (classes: AnnotationContext on world)
    world/<name>/image/silhouette/prior     LineStrips2D, the model's outline at the prior pose
    world/<name>/image/silhouette/fix       LineStrips2D, the model's outline at the map fix (absent: no fix)
    world/covariance/<name>        Ellipsoids3D, 3-sigma position covariance ("time")
    errors/<name>/h, errors/<name>/rot_deg   Scalars ("time")

Names may contain "/" (e.g. "lod2/batch"): they become deeper entity paths.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from fusionloc.types import CameraModel, SemanticMesh, Trajectory
from fusionloc.viz.plots import class_colors, estimator_color

log = logging.getLogger(__name__)

#: timeline names
TIME = "time"
FRAME = "frame"

#: ellipsoids are drawn at this many standard deviations
COV_SIGMAS = 3.0


def _clean(name: str) -> str:
    return "/".join(p for p in str(name).replace(" ", "_").split("/") if p)


def _grpc_url(addr: str) -> str:
    """'host:port' or a full rerun URL -> the URL connect_grpc expects."""
    if "://" in addr:
        return addr
    return f"rerun+http://{addr}/proxy"


class RerunLogger:
    """Writes one rerun recording to a file (``save``), a spawned viewer (``spawn``) and/or a running viewer
    (``connect``, 'host:port' or a rerun URL).  With none of them it logs nothing (cheap no-op)."""

    def __init__(self, save: str | Path | None = None, spawn: bool = False, connect: str | None = None,
                 application_id: str = "fusionloc"):
        import rerun as rr

        self._rr = rr
        self.enabled = bool(save or spawn or connect)
        self.cameras: list[str] = []
        self.error_series: list[str] = []
        self._classes_logged = False
        self.save_path = Path(save) if save else None
        self.rec = None
        if not self.enabled:
            return
        self.rec = rr.RecordingStream(application_id)
        bp = self.blueprint()
        if self.save_path is not None:
            self.save_path.parent.mkdir(parents=True, exist_ok=True)
            self.rec.save(self.save_path, default_blueprint=bp)
        if spawn:
            self.rec.spawn(default_blueprint=bp)
        if connect:
            self.rec.connect_grpc(_grpc_url(connect), default_blueprint=bp)
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)

    # ------------------------------------------------------------------------------------------ helpers
    def _time(self, t: float, index: int | None = None) -> None:
        self.rec.reset_time()  # a frame index from an earlier call must not stick to timeless data
        self.rec.set_time(TIME, duration=float(t))
        if index is not None:
            self.rec.set_time(FRAME, sequence=int(index))

    # ---------------------------------------------------------------------------------------------- API
    def log_model(self, mesh: SemanticMesh, entity: str = "world/model") -> None:
        """The city model, one colour per semantic class (triangles un-indexed so colours stay per face)."""
        if not self.enabled or mesh.n_triangles == 0:
            return
        rr = self._rr
        tv = mesh.triangle_vertices().astype(np.float32)  # (T,3,3)
        n = np.cross(tv[:, 1] - tv[:, 0], tv[:, 2] - tv[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        colors = np.repeat(class_colors(mesh.tri_class), 3, axis=0)
        self.rec.log(entity, rr.Mesh3D(
            vertex_positions=tv.reshape(-1, 3),
            triangle_indices=np.arange(3 * len(tv), dtype=np.uint32).reshape(-1, 3),
            vertex_normals=np.repeat(n, 3, axis=0),
            vertex_colors=colors,
        ), static=True)

    def log_trajectory(self, name: str, traj: Trajectory) -> None:
        """The whole path as a static line, plus the current pose as a point on the time line."""
        if not self.enabled or len(traj) == 0:
            return
        rr = self._rr
        name = _clean(name)
        color = estimator_color(name.split("/")[-1])
        p = np.asarray(traj.positions, float)
        ok = np.isfinite(p).all(axis=1)
        self.rec.log(f"world/trajectories/{name}",
                     rr.LineStrips3D([p[ok]], colors=[color], radii=[0.08], labels=[name]), static=True)
        ent = f"world/trajectories/{name}/pose"
        self.rec.log(ent, rr.Points3D.from_fields(colors=[color], radii=[0.4]), static=True)
        self.rec.send_columns(ent, indexes=[rr.TimeColumn(TIME, duration=np.asarray(traj.t, float)[ok])],
                              columns=rr.Points3D.columns(positions=p[ok]))

    def log_frame(self, index: int, t: float, camera: CameraModel, T_world_cam: np.ndarray, image: np.ndarray,
                  virtual_image: np.ndarray | None = None, edges_uv: np.ndarray | None = None,
                  name: str = "camera") -> None:
        """The camera pose and intrinsics with its real image; the virtual image and model edges over it.

        ``camera`` must describe ``image`` (pass the scaled camera with a downscaled image)."""
        if not self.enabled:
            return
        rr = self._rr
        name = _clean(name)
        if name not in self.cameras:
            self.cameras.append(name)
        self._time(t, index)
        T = np.asarray(T_world_cam, float)
        if np.isfinite(T).all():
            self.rec.log(f"world/{name}", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
        self.rec.log(f"world/{name}/image", rr.Pinhole(
            image_from_camera=camera.K, resolution=[camera.width, camera.height],
            camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=2.0))
        self.rec.log(f"world/{name}/image", rr.Image(np.ascontiguousarray(image)).compress(jpeg_quality=85)
                     if np.asarray(image).ndim == 3 else rr.Image(np.ascontiguousarray(image)))
        if virtual_image is not None:
            self.rec.log(f"world/{name}/image/virtual", rr.Image(np.ascontiguousarray(virtual_image),
                                                                 opacity=0.5, draw_order=-5.0))
        if edges_uv is not None and len(edges_uv):
            uv = np.asarray(edges_uv, float).reshape(-1, 2)
            self.rec.log(f"world/{name}/image/edges", rr.Points2D(uv, colors=[(0, 255, 255)], radii=[0.6]))

    def _annotation_context(self) -> None:
        if self._classes_logged:
            return
        rr = self._rr
        from fusionloc.segmentation import CLASSES, PALETTE

        self._classes_logged = True
        self.rec.log("world", rr.AnnotationContext(
            [rr.AnnotationInfo(id=i, label=c, color=tuple(int(v) for v in PALETTE[i])) for i, c in enumerate(CLASSES)]),
            static=True)

    def log_overlays(self, name: str, labels: np.ndarray | None, prior_strips: list[np.ndarray],
                     fix_strips: list[np.ndarray]) -> None:
        """The frame's segmentation and the model outline at the prior and at the fix over the image of the
        last :meth:`log_frame` of camera ``name`` (same time); outlines in that image's pixels."""
        if not self.enabled:
            return
        from fusionloc.viz.overlays import FIX_COLOUR, PRIOR_COLOUR

        rr = self._rr
        base = f"world/{_clean(name)}/image"
        if labels is not None:
            self._annotation_context()
            self.rec.log(f"{base}/segmentation", rr.SegmentationImage(np.ascontiguousarray(labels, np.uint8),
                                                                      opacity=0.4, draw_order=1.0))
        else:
            self.rec.log(f"{base}/segmentation", rr.Clear(recursive=False))
        for what, strips, colour in (("prior", prior_strips, PRIOR_COLOUR), ("fix", fix_strips, FIX_COLOUR)):
            if strips:
                self.rec.log(f"{base}/silhouette/{what}", rr.LineStrips2D(
                    strips, colors=[colour], radii=[0.8], labels=[f"model outline at the {what}"],
                    show_labels=False, draw_order=3.0 if what == "fix" else 2.0))
            else:  # the previous frame's outline must not stay on this one
                self.rec.log(f"{base}/silhouette/{what}", rr.Clear(recursive=False))

    def _series_style(self, name: str) -> None:
        if name in self.error_series:
            return
        rr = self._rr
        self.error_series.append(name)
        color = estimator_color(name.split("/")[-1])
        self.rec.log(f"errors/{name}/h", rr.SeriesLines(colors=[color], names=[f"{name} horizontal [m]"]),
                     static=True)
        self.rec.log(f"errors/{name}/rot_deg", rr.SeriesLines(colors=[color], names=[f"{name} rotation [deg]"]),
                     static=True)

    def log_errors(self, name: str, t: float, h_err_m: float, rot_err_deg: float) -> None:
        """Horizontal (m) and rotation (deg) error of one estimate at time t."""
        if not self.enabled:
            return
        rr = self._rr
        name = _clean(name)
        self._series_style(name)
        self._time(t)
        self.rec.log(f"errors/{name}/h", rr.Scalars([float(h_err_m)]))
        self.rec.log(f"errors/{name}/rot_deg", rr.Scalars([float(rot_err_deg)]))

    def log_error_series(self, name: str, t: np.ndarray, h_err_m: np.ndarray, rot_err_deg: np.ndarray) -> None:
        """:meth:`log_errors` for a whole trajectory at once (columnar: fast for long drives)."""
        if not self.enabled:
            return
        rr = self._rr
        name = _clean(name)
        self._series_style(name)
        t = np.asarray(t, float)
        for comp, v in (("h", h_err_m), ("rot_deg", rot_err_deg)):
            v = np.asarray(v, float)
            ok = np.isfinite(v)
            self.rec.send_columns(f"errors/{name}/{comp}", indexes=[rr.TimeColumn(TIME, duration=t[ok])],
                                  columns=rr.Scalars.columns(scalars=v[ok]))

    def log_covariances(self, name: str, t: np.ndarray, positions: np.ndarray, cov3: np.ndarray) -> None:
        """:meth:`log_covariance` for a whole trajectory at once; frames with a non-finite cov are skipped."""
        if not self.enabled:
            return
        rr = self._rr
        from scipy.spatial.transform import Rotation

        cov3 = np.asarray(cov3, float)
        positions = np.asarray(positions, float)
        ok = np.isfinite(cov3).all(axis=(1, 2)) & np.isfinite(positions).all(axis=1)
        if not ok.any():
            return
        w, V = np.linalg.eigh(0.5 * (cov3[ok] + np.transpose(cov3[ok], (0, 2, 1))))
        V[np.linalg.det(V) < 0, :, 0] *= -1
        name = _clean(name)
        ent = f"world/covariance/{name}"
        self.rec.log(ent, rr.Ellipsoids3D.from_fields(colors=[estimator_color(name.split("/")[-1])],
                                                      fill_mode=rr.components.FillMode.MajorWireframe), static=True)
        self.rec.send_columns(ent, indexes=[rr.TimeColumn(TIME, duration=np.asarray(t, float)[ok])],
                              columns=rr.Ellipsoids3D.columns(
                                  centers=positions[ok], half_sizes=COV_SIGMAS * np.sqrt(np.maximum(w, 0.0)),
                                  quaternions=Rotation.from_matrix(V).as_quat()))

    def log_covariance(self, name: str, t: float, position: np.ndarray, cov3: np.ndarray) -> None:
        """The position covariance (world axes, m^2) as a 3-sigma ellipsoid around ``position``."""
        if not self.enabled:
            return
        cov3 = np.asarray(cov3, float)
        if not np.isfinite(cov3).all() or not np.isfinite(position).all():
            return
        rr = self._rr
        w, V = np.linalg.eigh(0.5 * (cov3 + cov3.T))
        if np.linalg.det(V) < 0:
            V[:, 0] *= -1
        from fusionloc.geometry import quat_xyzw_from_R

        name = _clean(name)
        self._time(t)
        self.rec.log(f"world/covariance/{name}", rr.Ellipsoids3D(
            centers=[np.asarray(position, float)], half_sizes=[COV_SIGMAS * np.sqrt(np.maximum(w, 0.0))],
            quaternions=[rr.Quaternion(xyzw=quat_xyzw_from_R(V))],
            colors=[estimator_color(name.split("/")[-1])], fill_mode=rr.components.FillMode.MajorWireframe))

    def blueprint(self):
        """3D view of the world (left), the cameras' images and the error plots (right)."""
        import rerun.blueprint as rrb

        images = [rrb.Spatial2DView(origin=f"world/{c}/image", name=c) for c in self.cameras] or \
            [rrb.Spatial2DView(origin="world/camera/image", name="camera")]
        series = [rrb.TimeSeriesView(origin="errors", contents=["$origin/**/h"], name="horizontal error [m]"),
                  rrb.TimeSeriesView(origin="errors", contents=["$origin/**/rot_deg"], name="rotation error [deg]")]
        return rrb.Blueprint(
            rrb.Horizontal(
                rrb.Spatial3DView(origin="world", name="world"),
                rrb.Vertical(rrb.Tabs(*images) if len(images) > 1 else images[0], *series),
                column_shares=[3, 2],
            ),
            collapse_panels=False,
        )

    def close(self) -> None:
        """Send the final blueprint (it now knows every camera), flush and close the sinks."""
        if not self.enabled or self.rec is None:
            return
        try:
            self.rec.send_blueprint(self.blueprint())
        except Exception as e:  # a blueprint problem must not lose the recording
            log.debug("rerun blueprint: %s", e)
        self.rec.flush()
        self.rec.disconnect()
        self.rec = None
        self.enabled = False

    def __enter__(self) -> RerunLogger:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
