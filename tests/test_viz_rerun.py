"""The rerun recording: write a small .rrd and read it back with rerun's own reader."""

from __future__ import annotations

import numpy as np
import pytest

from fusionloc.geometry import look_at
from fusionloc.types import CameraModel, SemanticMesh, SurfaceClass, Trajectory

rr = pytest.importorskip("rerun")


def _box_mesh() -> SemanticMesh:
    """One 10 m wall (2 triangles) and a roof (2 triangles)."""
    v = np.array([[0, 0, 0], [10, 0, 0], [10, 0, 10], [0, 0, 10], [10, 8, 10], [0, 8, 10]], float)
    tris = np.array([[0, 1, 2], [0, 2, 3], [3, 2, 4], [3, 4, 5]], np.int32)
    cls = np.array([SurfaceClass.WALL] * 2 + [SurfaceClass.ROOF] * 2, np.uint8)
    z = np.zeros(4, np.int32)
    return SemanticMesh(v, tris, cls, z, z, z.astype(np.uint8), building_ids=("b",), surface_ids=("s",))


def _chunks(path):
    """{entity_path: [record batches]} of the recording (not the blueprint) in the .rrd."""
    out: dict[str, list] = {}
    for ch in rr.chunk.RrdReader(path).store().stream():
        out.setdefault(ch.entity_path, []).append((ch.is_static, ch.to_record_batch()))
    return out


def _column(chunks, entity, name):
    vals = []
    for _static, rb in chunks[entity]:
        if name in rb.schema.names:
            vals.extend(rb.column(name).to_pylist())
    return vals


def test_recording_holds_model_trajectories_cameras_errors_and_covariances(tmp_path):
    from fusionloc.viz.plots import CLASS_COLORS
    from fusionloc.viz.rerun_log import RerunLogger

    n = 4
    poses = np.stack([look_at(np.array([2.0 * k, -10, 1.5]), np.array([2.0 * k, 0, 1.5])) for k in range(n)])
    traj = Trajectory(np.arange(n) * 0.5, poses, name="batch")
    cam = CameraModel(64, 48, 50.0, 50.0, 31.5, 23.5)
    path = tmp_path / "run.rrd"
    with RerunLogger(save=path) as logger:
        logger.log_model(_box_mesh())
        logger.log_trajectory("reference", traj)
        logger.log_trajectory("lod2/batch", traj)
        for k in range(n):
            img = np.full((48, 64, 3), 40 * k, np.uint8)
            logger.log_frame(k, traj.t[k], cam, poses[k], img, virtual_image=np.zeros((48, 64, 3), np.uint8),
                             edges_uv=np.array([[1.0, 2.0], [3.0, 4.0]]), name="lod2/camera")
            logger.log_errors("lod2/batch", traj.t[k], 0.1 * k, 0.5)
            logger.log_covariance("lod2/batch", traj.t[k], poses[k][:3, 3], np.diag([4.0, 1.0, 0.25]))
    assert path.stat().st_size > 0

    store = rr.chunk.RrdReader(path).store()
    entities = set(store.schema().entity_paths())
    for e in ["/world/model", "/world/trajectories/reference", "/world/trajectories/lod2/batch",
              "/world/trajectories/lod2/batch/pose", "/world/lod2/camera", "/world/lod2/camera/image",
              "/world/lod2/camera/image/virtual", "/world/lod2/camera/image/edges",
              "/errors/lod2/batch/h", "/errors/lod2/batch/rot_deg", "/world/covariance/lod2/batch"]:
        assert e in entities, e
    assert rr.chunk.RrdReader(path).blueprints(), "a default blueprint is stored"

    ch = _chunks(path)
    # the model: static, one colour per class, triangles un-indexed (3 vertices each)
    assert all(static for static, _ in ch["/world/model"])
    cols = _column(ch, "/world/model", "Mesh3D:vertex_colors")[0]
    assert len(cols) == 12
    wall = CLASS_COLORS[SurfaceClass.WALL]
    assert (cols[0] >> 8) == (wall[0] << 16 | wall[1] << 8 | wall[2])  # RGBA packed as 0xRRGGBBAA
    # the camera pose: T_world_cam (rerun stores 3x3 matrices column-major)
    tr = _column(ch, "/world/lod2/camera", "Transform3D:translation")
    assert np.allclose(np.array(tr).reshape(n, 3), poses[:, :3, 3])
    R2 = np.array(_column(ch, "/world/lod2/camera", "Transform3D:mat3x3")[2]).reshape(3, 3).T
    assert np.allclose(R2, poses[2][:3, :3])
    frames = _column(ch, "/world/lod2/camera", "frame")
    assert frames == list(range(n))
    # errors over time, on the "time" timeline only (a frame index must not stick to them)
    h = [v[0] for v in _column(ch, "/errors/lod2/batch/h", "Scalars:scalars")]
    assert np.allclose(h, 0.1 * np.arange(n))
    assert _column(ch, "/errors/lod2/batch/h", "frame") == []
    # 3-sigma ellipsoid of diag(4, 1, 0.25): half sizes 6, 3, 1.5 in some order
    hs = np.array(_column(ch, "/world/covariance/lod2/batch", "Ellipsoids3D:half_sizes")[0][0])
    assert np.allclose(sorted(hs), [1.5, 3.0, 6.0])


def test_logger_without_sinks_is_a_noop(tmp_path):
    from fusionloc.viz.rerun_log import RerunLogger

    logger = RerunLogger()
    logger.log_model(_box_mesh())
    logger.log_errors("x", 0.0, 1.0, 1.0)
    logger.close()
    assert not list(tmp_path.iterdir())


def test_columnar_series_match_the_per_frame_calls(tmp_path):
    from fusionloc.viz.rerun_log import RerunLogger

    rng = np.random.default_rng(0)
    n = 50
    t = np.arange(n) * 0.5
    h, rot = rng.random(n), rng.random(n)
    pos = rng.normal(size=(n, 3))
    A = rng.normal(size=(n, 3, 3))
    cov = A @ np.transpose(A, (0, 2, 1)) + 0.1 * np.eye(3)
    cov[7] = np.nan  # skipped
    with RerunLogger(save=tmp_path / "cols.rrd") as lg:
        lg.log_error_series("col", t, h, rot)
        lg.log_covariances("col", t, pos, cov)
        for k in range(n):
            lg.log_errors("row", t[k], h[k], rot[k])
            lg.log_covariance("row", t[k], pos[k], cov[k])
    ch = _chunks(tmp_path / "cols.rrd")
    for comp in ("h", "rot_deg"):
        a = _column(ch, f"/errors/col/{comp}", "Scalars:scalars")
        b = _column(ch, f"/errors/row/{comp}", "Scalars:scalars")
        assert len(a) == n and np.allclose(np.ravel(a), np.ravel(b))
    hs_c = np.array(_column(ch, "/world/covariance/col", "Ellipsoids3D:half_sizes")).reshape(-1, 3)
    hs_r = np.array(_column(ch, "/world/covariance/row", "Ellipsoids3D:half_sizes")).reshape(-1, 3)
    assert len(hs_c) == n - 1 and np.allclose(hs_c, hs_r)
    # the ellipsoid's axes reproduce the covariance: R diag((hs/3)^2) R^T
    from scipy.spatial.transform import Rotation

    q = np.array(_column(ch, "/world/covariance/col", "Ellipsoids3D:quaternions")).reshape(-1, 4)
    R = Rotation.from_quat(q).as_matrix()
    rebuilt = R @ np.apply_along_axis(np.diag, 1, (hs_c / 3.0) ** 2) @ np.transpose(R, (0, 2, 1))
    assert np.allclose(rebuilt, np.delete(cov, 7, axis=0), atol=1e-4)
