"""Evaluation metrics against known answers, and against evo's APE on our own TUM files."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fusionloc.datasets.tum import read_tum, write_tum
from fusionloc.errors import InputError
from fusionloc.evaluation import evaluate, evaluate_fixes, per_frame_errors, recall_label, relative_errors
from fusionloc.geometry import body_pose_from_heading, inv_T, make_T, se3_exp, so3_exp
from fusionloc.types import Trajectory


def curved_reference(n: int = 80, speed: float = 5.0, rate: float = 2.0) -> Trajectory:
    """A drive along a gentle S-curve at ``speed`` m/s, heading following the path."""
    t = np.arange(n) / rate
    s = speed * t
    x, y = s, 15.0 * np.sin(s / 40.0)
    yaw = np.arctan2(np.gradient(y), np.gradient(x))
    poses = np.stack([body_pose_from_heading(np.array([x[k], y[k], 1.5 + 0.1 * np.sin(k / 7)]), yaw[k])
                      for k in range(n)])
    return Trajectory(t, poses, name="reference")


def straight_east(n: int = 30) -> Trajectory:
    t = np.arange(n) * 0.5
    poses = np.stack([body_pose_from_heading(np.array([2.0 * k, 0.0, 0.0]), 0.0) for k in range(n)])
    return Trajectory(t, poses, name="reference")


def shifted(ref: Trajectory, d_world=(0.0, 0.0, 0.0), yaw_deg: float = 0.0) -> Trajectory:
    poses = ref.poses.copy()
    poses[:, :3, 3] += d_world
    poses[:, :3, :3] = poses[:, :3, :3] @ so3_exp(np.array([0.0, 0.0, np.radians(yaw_deg)]))
    return Trajectory(ref.t.copy(), poses, name="est")


def test_known_offsets_split_into_along_cross_vertical_and_rotation():
    ref = straight_east()
    est = shifted(ref, d_world=(0.3, -0.4, 0.2), yaw_deg=0.75)  # east = along, north = left
    m = evaluate(est, ref, availability=0.8)
    assert m["h_median"] == pytest.approx(0.5)
    assert m["h_rmse"] == pytest.approx(0.5)
    assert m["v_median"] == pytest.approx(0.2)
    assert m["e3d_median"] == pytest.approx(np.sqrt(0.29))
    assert m["along_median"] == pytest.approx(0.3)
    assert m["cross_median"] == pytest.approx(0.4)
    assert m["rot_median_deg"] == pytest.approx(0.75)
    # 3D error 0.539 m, 0.75 deg: fails (0.25, 0.5) and (0.5, 1), passes (1, 2) and (5, 5)
    assert m["recall"] == {"0.25m_0.5deg": 0.0, "0.5m_1deg": 0.0, "1m_2deg": 1.0, "5m_5deg": 1.0,
                           "0.5m_2deg": 0.0, "2m_5deg": 1.0, "5m_10deg": 1.0}
    # a constant offset has no relative error; the heading error turns a 10 m segment by 0.75 deg
    assert m["rel_error_per_10m"] == pytest.approx(2 * 10.0 * np.sin(np.radians(0.75) / 2))
    m_offset = evaluate(shifted(ref, d_world=(3.0, 1.0, 0.0)), ref, 1.0)
    assert m_offset["rel_error_per_10m"] == pytest.approx(0.0, abs=1e-9)
    assert m["nees_mean"] is None and m["availability"] == 0.8 and m["frames"] == len(ref)
    json.dumps(m, allow_nan=False)  # strictly JSON-serialisable

    e = per_frame_errors(est, ref)
    assert np.allclose(e["cross"], -0.4)  # south of an eastward drive is to the right (negative)


def test_along_cross_follow_the_reference_direction_on_a_curve():
    ref = curved_reference()
    fwd = np.gradient(ref.positions[:, :2], axis=0)
    fwd /= np.linalg.norm(fwd, axis=1, keepdims=True)
    left = np.column_stack([-fwd[:, 1], fwd[:, 0]])
    poses = ref.poses.copy()
    poses[:, :2, 3] += 0.7 * fwd - 0.2 * left
    e = per_frame_errors(Trajectory(ref.t, poses), ref)
    assert np.allclose(e["along"], 0.7) and np.allclose(e["cross"], -0.2)
    assert np.allclose(e["h"], np.hypot(0.7, 0.2))


def test_recall_mixes_good_and_bad_frames_and_nonfinite_counts_as_miss():
    ref = straight_east(20)
    poses = ref.poses.copy()
    poses[:10, 0, 3] += 0.1   # 10 good frames
    poses[10:15, 0, 3] += 3.0  # 5 at 3 m
    poses[15:, :, :] = np.nan  # 5 lost
    m = evaluate(Trajectory(ref.t, poses), ref, 1.0)
    assert m["recall"]["0.25m_0.5deg"] == pytest.approx(0.5)
    assert m["recall"]["5m_5deg"] == pytest.approx(0.75)
    assert m["valid_frames"] == 15 and m["frames"] == 20
    assert m["h_median"] == pytest.approx(0.1)
    json.dumps(m, allow_nan=False)


def test_nees_is_about_the_dof_when_errors_follow_the_covariance_and_grows_when_overconfident():
    rng = np.random.default_rng(3)
    ref = curved_reference(400)
    A = rng.normal(size=(6, 6)) * 0.05
    cov = A @ A.T + np.diag([1e-4] * 3 + [0.04] * 3)
    L = np.linalg.cholesky(cov)
    # T_true = T_est Exp(xi)  =>  T_est = T_true Exp(-xi)
    est = np.stack([T @ se3_exp(-(L @ rng.normal(size=6))) for T in ref.poses])
    covs = np.repeat(cov[None], len(ref), axis=0)
    m = evaluate(Trajectory(ref.t, est, cov=covs), ref, 1.0)
    assert 5.0 < m["nees_mean"] < 7.0
    m4 = evaluate(Trajectory(ref.t, est, cov=covs / 4.0), ref, 1.0)
    assert m4["nees_mean"] == pytest.approx(4 * m["nees_mean"], rel=0.05)
    covs[::2] = np.nan  # frames without covariance are left out
    assert evaluate(Trajectory(ref.t, est, cov=covs), ref, 1.0)["nees_frames"] == len(ref) // 2


def test_nees_parts_judge_rotation_and_position_each_against_its_marginal():
    """A reference whose attitude is off (roll 0 from a track) shows in the rotation's NEES, not the position's."""
    rng = np.random.default_rng(4)
    ref = curved_reference(600)
    A = rng.normal(size=(6, 6)) * np.array([0.005] * 3 + [0.05] * 3)[:, None]  # rotation about 0.5 deg
    cov = A @ A.T + np.diag([1e-4] * 3 + [0.04] * 3)
    L = np.linalg.cholesky(cov)
    xis = (L @ rng.normal(size=(6, len(ref)))).T
    est = np.stack([T @ se3_exp(-x) for T, x in zip(ref.poses, xis)])
    covs = np.repeat(cov[None], len(ref), axis=0)
    e = per_frame_errors(Trajectory(ref.t, est, cov=covs), ref)
    # each part is exactly the Mahalanobis distance of its own slice of xi = Log(T_est^-1 T_ref)
    k = 17
    assert e["nees_pos"][k] == pytest.approx(xis[k, 3:] @ np.linalg.solve(cov[3:, 3:], xis[k, 3:]), rel=1e-6)
    assert e["nees_rot"][k] == pytest.approx(xis[k, :3] @ np.linalg.solve(cov[:3, :3], xis[k, :3]), rel=1e-6)
    m = evaluate(Trajectory(ref.t, est, cov=covs), ref, 1.0)
    assert 2.0 < m["nees_rot_median"] < 3.2 and 2.0 < m["nees_pos_median"] < 3.2  # chi2(3) median 2.37
    # the reference tilted by 3 deg (a roll it does not know): the rotation's NEES grows, the position's stays
    tilt = make_T(so3_exp(np.array([np.deg2rad(3.0), 0.0, 0.0])), np.zeros(3))
    tilted = Trajectory(ref.t, np.stack([T @ tilt for T in ref.poses]), name="reference")
    mt = evaluate(Trajectory(ref.t, est, cov=covs), tilted, 1.0)
    assert mt["nees_rot_median"] > 4 * m["nees_rot_median"]
    assert mt["nees_pos_median"] < 2 * m["nees_pos_median"]


def test_fixes_are_scored_as_body_poses_with_their_camera_frame_covariance():
    """A fix's NEES must not depend on the mount: the camera-frame covariance travels with the pose."""
    rng = np.random.default_rng(5)
    ref = curved_reference(300)
    T_body_cam = make_T(so3_exp(np.array([-np.pi / 2 + 0.05, 0.02, -np.pi / 2])), np.array([1.2, -0.4, 1.6]))
    cov = np.diag([1e-5, 2e-5, 1e-5, 0.01, 0.04, 0.09])
    L = np.linalg.cholesky(cov)
    keep = np.arange(0, len(ref), 2)  # a fix on every second frame
    # T_true_cam = T_fix_cam Exp(xi)  =>  T_fix_cam = T_true_cam Exp(-xi)
    T_cam = np.stack([ref.poses[k] @ T_body_cam @ se3_exp(-(L @ rng.normal(size=6))) for k in keep])
    m = evaluate_fixes(ref.t[keep], T_cam, np.repeat(cov[None], len(keep), axis=0), ref, T_body_cam, len(ref))
    assert 5.0 < m["nees_mean"] < 7.0 and 4.0 < m["nees_median"] < 6.5
    assert m["availability"] == pytest.approx(0.5)
    # recall counts the frames without a fix as misses: at most half the frames
    assert m["recall"]["5m_10deg"] == pytest.approx(0.5)
    # the position error is the body's: a fix exactly on the camera reference scores zero
    exact = np.stack([ref.poses[k] @ T_body_cam for k in keep])
    assert evaluate_fixes(ref.t[keep], exact, None, ref, T_body_cam, len(ref))["h_median"] == pytest.approx(0, abs=1e-9)
    assert np.allclose(exact @ inv_T(T_body_cam), ref.poses[keep])
    assert evaluate_fixes(np.zeros(0), np.zeros((0, 4, 4)), None, ref, T_body_cam, len(ref))["h_median"] is None
    assert recall_label("5m_10deg") == "5 m / 10°"


def test_relative_error_over_10m_measures_drift():
    ref = straight_east(60)  # 2 m per frame -> 10 m segments span 5 frames
    poses = ref.poses.copy()
    poses[:, 0, 3] *= 1.01  # 1 % scale drift: 0.1 m per 10 m
    rel = relative_errors(Trajectory(ref.t, poses), ref)
    assert len(rel) == 60 - 5
    assert np.allclose(rel, 0.1)


def test_timestamps_must_match_within_1ms():
    ref = straight_east(10)
    est = Trajectory(ref.t + 0.0005, ref.poses.copy())
    assert evaluate(est, ref, 1.0)["h_median"] == pytest.approx(0.0)
    with pytest.raises(InputError, match="within 1 ms"):
        evaluate(Trajectory(ref.t + 0.01, ref.poses.copy(), name="ekf"), ref, 1.0)


def test_evo_ape_on_our_tum_files_equals_our_errors(tmp_path):
    evo_metrics = pytest.importorskip("evo.core.metrics")
    from evo.core import sync
    from evo.tools import file_interface

    rng = np.random.default_rng(0)
    ref = curved_reference(120)
    est_poses = np.stack([T @ make_T(so3_exp(rng.normal(size=3) * 0.01), rng.normal(size=3) * 0.5)
                          for T in ref.poses])
    est = Trajectory(ref.t, est_poses, name="batch")
    write_tum(tmp_path / "reference.tum", ref)
    write_tum(tmp_path / "batch.tum", est)

    # ours, on exactly what the files hold (the files keep 9 decimals)
    ours = evaluate(read_tum(tmp_path / "batch.tum"), read_tum(tmp_path / "reference.tum"), 1.0)
    e = per_frame_errors(read_tum(tmp_path / "batch.tum"), read_tum(tmp_path / "reference.tum"))

    traj_ref = file_interface.read_tum_trajectory_file(str(tmp_path / "reference.tum"))
    traj_est = file_interface.read_tum_trajectory_file(str(tmp_path / "batch.tum"))
    traj_ref, traj_est = sync.associate_trajectories(traj_ref, traj_est, max_diff=1e-3)
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((traj_ref, traj_est))
    assert len(ape.error) == len(ref)
    assert ape.get_statistic(evo_metrics.StatisticsType.rmse) == pytest.approx(ours["e3d_rmse"], abs=1e-6)
    assert ape.get_statistic(evo_metrics.StatisticsType.median) == pytest.approx(ours["e3d_median"], abs=1e-6)
    assert np.allclose(ape.error, e["e3d"], atol=1e-6)

    ape_rot = evo_metrics.APE(evo_metrics.PoseRelation.rotation_angle_deg)
    ape_rot.process_data((traj_ref, traj_est))
    assert np.allclose(ape_rot.error, e["rot_deg"], atol=1e-6)
    assert ape_rot.get_statistic(evo_metrics.StatisticsType.median) == pytest.approx(ours["rot_median_deg"],
                                                                                     abs=1e-6)
