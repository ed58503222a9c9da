"""The batch smoother on GTSAM's compiled factors (fusion/compiled.py) against the model it stands in for."""

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import V, X

from fusionloc.errors import ConfigError
from fusionloc.fusion import (
    FusionConfig,
    build_measurements,
    initial_states,
    run_estimator,
    solve_batch_compiled,
    solve_batch_sparse,
    timeline_for,
)
from fusionloc.fusion.compiled import _UP, upright_noise, wnoa_psd
from fusionloc.fusion.simulate import errors, simulate_drive
from fusionloc.measurements import ConstantVelocity, Upright
from fusionloc.measurements.config import MotionModelConfig

# our error-state order [rot, trans, vel, rate] -> the compiled one [rot, trans, rate, vel]
_TO_TWIST = np.r_[0:6, 9:12, 6:9]


@pytest.mark.parametrize("dt", [0.1, 0.5, 12.0])
def test_wnoa_motion_factor_is_our_constant_twist_model(dt):
    """The pose error is ours exactly and the covariance is ours (long gaps inflated alike); the twist
    error differs by Jr^-1 only, which vanishes when the twist is constant."""
    cfg = MotionModelConfig()
    ours = ConstantVelocity(dt, cfg)
    f = gtsam.WnoaMotionFactorPose3(gtsam.StateData(X(0), V(0), 0.0), gtsam.StateData(X(1), V(1), dt),
                                    wnoa_psd(dt, cfg))
    R = f.noiseModel().R()
    np.testing.assert_allclose(np.linalg.inv(R.T @ R), ours.Q[np.ix_(_TO_TWIST, _TO_TWIST)], rtol=1e-9, atol=1e-15)
    rng = np.random.default_rng(1)
    Ti = gtsam.Pose3.Expmap(rng.normal(size=6))
    vi, wi = np.r_[9.0, 0.2, 0.0], np.r_[0.01, 0.02, 0.2]  # under pi of turn over 12 s
    Tj = Ti.compose(gtsam.Pose3.Expmap(np.r_[wi, vi] * dt + 0.02 * rng.normal(size=6)))
    vj, wj = vi + 0.1 * rng.normal(size=3), wi + 0.05 * rng.normal(size=3)
    e, _, _ = ours.error(Ti, vi, wi, Tj, vj, wj)
    ew = f.evaluateError(Ti, np.r_[wi, vi], Tj, np.r_[wj, vj])
    np.testing.assert_allclose(ew[:6], e[:6], atol=1e-9)
    Tc = Ti.compose(gtsam.Pose3.Expmap(np.r_[wi, vi] * dt))  # constant twist: no error at all
    np.testing.assert_allclose(f.evaluateError(Ti, np.r_[wi, vi], Tc, np.r_[wi, vi]), 0.0, atol=1e-9)


@pytest.mark.parametrize("yaw_deg", [0.0, 37.0, 90.0, -150.0])
def test_upright_attitude_factor_costs_what_our_upright_costs(yaw_deg):
    """AttitudeFactorPose3 with the yaw-turned noise: the same cost as Upright for small roll and pitch,
    with roll and pitch weighted by their own sigmas whatever the heading."""
    from scipy.spatial.transform import Rotation

    m = Upright(0.0, np.deg2rad(3.0), np.deg2rad(10.0))
    f = gtsam.AttitudeFactorPose3(X(0), _UP, upright_noise(m.sigma, np.deg2rad(yaw_deg)), _UP)
    for roll, pitch in [(1.0, 0.0), (0.0, 2.0), (-1.5, 3.0)]:
        R = Rotation.from_euler("ZYX", np.deg2rad([yaw_deg, pitch, roll])).as_matrix()
        T = np.eye(4)
        T[:3, :3] = R
        r, _ = Upright.error(T)
        ours = 0.5 * float(r @ np.linalg.solve(m.R, r))
        v = gtsam.Values()
        v.insert(X(0), gtsam.Pose3(T))
        assert f.error(v) == pytest.approx(ours, rel=0.01)


def _timeline(d, cfg):
    return timeline_for(d.frame_times, build_measurements(d.gnss, d.map_fixes, d.T_body_cam, d.lever_arm, cfg), cfg)


def test_compiled_batch_agrees_with_the_sparse_solver():
    """Same drive, same measurements (GNSS white, outliers in both sensors, Cauchy kernels): the compiled
    graph's trajectory within centimetres of the sparse solver's, its covariances within 10 %, and as
    accurate against the truth."""
    d = simulate_drive(frames=80, seed=5, lod=2, gnss_outliers=0.1, fix_outliers=0.1)
    cfg = FusionConfig(lm={"relative_error_tol": 1e-9, "absolute_error_tol": 1e-9})
    tl = _timeline(d, cfg)
    init = initial_states(tl, cfg)
    ref, ref_cov, _ = solve_batch_sparse(tl, cfg, init=init)
    res = solve_batch_compiled(tl, cfg, init=init)
    dp = np.array([np.linalg.norm(a.T[:3, 3] - b.T[:3, 3]) for a, b in zip(ref, res.states)])
    assert np.median(dp) < 0.01 and dp.max() < 0.05, (np.median(dp), dp.max())
    rel = np.abs(ref_cov - res.cov).max(axis=(1, 2)) / np.abs(ref_cov).max(axis=(1, 2))
    assert np.median(rel) < 0.1, np.median(rel)
    truth = d.reference.poses[:, :3, 3]
    h_ref = np.median(np.linalg.norm((np.array([ref[i].T[:3, 3] for i in tl.frame_state]) - truth)[:, :2], axis=1))
    h_new = np.median(np.linalg.norm((np.array([res.states[i].T[:3, 3] for i in tl.frame_state]) - truth)[:, :2],
                                     axis=1))
    assert h_new < 1.1 * h_ref + 0.01, (h_new, h_ref)


def test_auto_takes_the_compiled_graph_above_gtsam_max_states():
    d = simulate_drive(frames=60, seed=2, lod=2)
    args = (d.frame_times, d.gnss, d.map_fixes, d.T_body_cam, d.lever_arm)
    auto = run_estimator("batch", *args, FusionConfig(lm={"gtsam_max_states": 50}))
    compiled = run_estimator("batch", *args, FusionConfig(lm={"solver": "compiled"}))
    np.testing.assert_allclose(auto.poses, compiled.poses, atol=1e-12)
    e = errors(compiled, d.reference)
    assert np.median(e["h"]) < 0.5 and 1.0 < np.mean(e["nees6"]) < 12.0


def test_compiled_batch_refuses_mount_calibration():
    d = simulate_drive(frames=20, seed=2, lod=2)
    with pytest.raises(ConfigError, match="compiled"):
        run_estimator("batch", d.frame_times, d.gnss, d.map_fixes, d.T_body_cam, d.lever_arm,
                      FusionConfig(lm={"solver": "compiled"}, self_calibrate_mount=True))


def test_compiled_batch_run_equals_the_sparse_cross_check():
    """What a user runs (run_estimator, default settings: the map-fix check, corroboration, warm start, the
    variance-components re-solve and its stopping tolerances) on the compiled graph lands where the numpy
    cross-check does: millimetres apart, the same median error to a few millimetres."""
    d = simulate_drive(frames=300, seed=4, lod=2, gnss_outliers=0.05, fix_outliers=0.05)
    args = (d.frame_times, d.gnss, d.map_fixes, d.T_body_cam, d.lever_arm)
    compiled = run_estimator("batch", *args, FusionConfig(lm={"solver": "compiled"}))
    sparse = run_estimator("batch", *args, FusionConfig(lm={"solver": "sparse"}))
    dp = np.linalg.norm(compiled.poses[:, :3, 3] - sparse.poses[:, :3, 3], axis=1)
    assert np.median(dp) < 0.01 and dp.max() < 0.1, (np.median(dp), dp.max())
    h_compiled, h_sparse = np.median(errors(compiled, d.reference)["h"]), np.median(errors(sparse, d.reference)["h"])
    assert abs(h_compiled - h_sparse) < 0.005, (h_compiled, h_sparse)


def test_variance_components_from_the_warm_start_land_where_two_solves_do():
    """run_estimator's compiled batch scales the noise from the Huber warm start's estimate and solves with
    Cauchy once; the two-solve path (Cauchy, scales from its estimate, Cauchy again) on a drive with outliers
    in both sensors lands millimetres away (under 2 cm at most: Levenberg-Marquardt's own
    stopping tolerance), as accurate and as consistent."""
    from fusionloc.fusion import lookahead_for, rescale_by_residuals
    from fusionloc.fusion.compiled import CompiledBatch

    d = simulate_drive(frames=400, seed=4, lod=2, gnss_outliers=0.05, fix_outliers=0.05)
    cfg = FusionConfig(lm={"solver": "compiled"}, smoothers_gate_gnss=False)
    args = (d.frame_times, d.gnss, d.map_fixes, d.T_body_cam, d.lever_arm)
    one = run_estimator("batch", *args, cfg)
    meas = build_measurements(d.gnss, [f for f in d.map_fixes if f.ok], d.T_body_cam, d.lever_arm, cfg,
                              lookahead_for("batch", cfg))
    tl = timeline_for(d.frame_times, meas, cfg)
    two = CompiledBatch(tl, cfg)
    first = two.solve(tl, covariance_of=tl.frame_state)
    scaled, scales = rescale_by_residuals(tl, first.states, first.cov, cfg.lm.gnss_correlation)
    assert max(scales.values()) > 1.05  # the re-solve runs
    res = two.solve(scaled, covariance_of=tl.frame_state)
    poses = np.array([res.states[i].T for i in tl.frame_state])
    dp = np.linalg.norm(one.poses[:, :3, 3] - poses[:, :3, 3], axis=1)
    assert np.median(dp) < 0.002 and dp.max() < 0.02, (np.median(dp), dp.max())
    e_one = errors(one, d.reference)
    e_two = errors(type(one)(d.frame_times, poses, res.cov[tl.frame_state], name="batch"), d.reference)
    assert abs(np.median(e_one["h"]) - np.median(e_two["h"])) < 0.001
    assert abs(np.mean(e_one["nees6"]) - np.mean(e_two["nees6"])) < 0.05 * np.mean(e_two["nees6"])
