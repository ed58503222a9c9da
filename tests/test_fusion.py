"""The estimators on simulated drives with a known answer: order, consistency, robustness, calibration."""

from __future__ import annotations

import numpy as np
import pytest

from fusionloc.errors import ConfigError, InputError
from fusionloc.fusion import (
    CausalPredictor,
    FusionConfig,
    build_measurements,
    build_timeline,
    run_estimator,
    solve_batch,
    timeline_for,
)
from fusionloc.fusion.simulate import errors, simulate_drive
from fusionloc.geometry import so3_log

FRAMES = 160
NONROBUST = {"gnss": {"robust": {"kernel": "none"}}, "map_fix": {"robust": {"kernel": "none"}}}


def _run_all(drive, cfg, names=("gnss", "ekf", "isam2", "batch")):
    out = {}
    for n in names:
        tr = run_estimator(n, drive.frame_times, drive.gnss, drive.map_fixes, drive.T_body_cam, drive.lever_arm, cfg)
        assert len(tr) == len(drive.frame_times) and tr.cov.shape == (len(tr), 6, 6)
        out[n] = errors(tr, drive.reference)
    return out


@pytest.fixture(scope="module")
def lod2():
    d = simulate_drive(frames=FRAMES, seed=0, lod=2)
    return d, _run_all(d, FusionConfig())


@pytest.fixture(scope="module")
def lod3():
    d = simulate_drive(frames=FRAMES, seed=0, lod=3)
    return d, _run_all(d, FusionConfig(), names=("ekf", "batch"))


def _hmed(res, name):
    return float(np.median(res[name]["h"]))


@pytest.mark.slow
def test_order_batch_isam2_ekf_gnss(lod2):
    _, res = lod2
    b, i, e, g = (_hmed(res, n) for n in ("batch", "isam2", "ekf", "gnss"))
    # the full smoother, the fixed-lag smoother (iSAM2, 5 s lag), the filter: each sees less of the future
    # (a 5 s lag already holds nearly all that the future tells a pose here: batch and iSAM2 tie, within 2 %
    # where the corroboration leaves a fix out of both)
    assert b <= 1.02 * i, (b, i)
    assert i < e, (i, e)
    assert e < 0.2 * g, (e, g)
    assert g > 3.0  # the urban GNSS is really bad


@pytest.mark.slow
def test_accuracy_lod3_beats_lod2(lod2, lod3):
    b2, b3 = _hmed(lod2[1], "batch"), _hmed(lod3[1], "batch")
    assert b2 < 0.4 and b3 < 0.2 and b3 < b2, (b2, b3)
    assert _hmed(lod3[1], "ekf") < _hmed(lod2[1], "ekf")


@pytest.mark.slow
def test_batch_nees_is_honest(lod2, lod3):
    for _, res in (lod2, lod3):
        n6, n3 = res["batch"]["nees6"].mean(), res["batch"]["nees3"].mean()
        assert 0.5 * 6 <= n6 <= 2 * 6, n6
        assert 0.5 * 3 <= n3 <= 2 * 3, n3


@pytest.mark.slow
def test_robust_graph_survives_outliers(lod2):
    clean = _hmed(lod2[1], "batch")
    dirty = simulate_drive(frames=FRAMES, seed=0, lod=2, gnss_outliers=0.1, fix_outliers=0.1)
    n_bad = sum(np.linalg.norm(f.T_world_cam[:3, 3] - (T @ dirty.T_body_cam)[:3, 3]) > 2.5
                for f, T in zip(dirty.map_fixes, dirty.reference.poses[[int(round(f.t * 2)) for f in dirty.map_fixes]]))
    assert n_bad >= 0.05 * len(dirty.map_fixes)  # the outliers are there
    robust = _run_all(dirty, FusionConfig(), names=("batch",))
    plain = _run_all(dirty, FusionConfig(**NONROBUST), names=("batch",))
    assert _hmed(robust, "batch") <= 1.5 * clean, (_hmed(robust, "batch"), clean)
    assert _hmed(plain, "batch") > 1.2 * _hmed(robust, "batch")  # without kernels the outliers do harm


@pytest.mark.parametrize("axis", [(0.0, 0.0, 1.0), (0.0, 1.0, 0.0)], ids=["yaw", "pitch"])
@pytest.mark.slow
def test_mount_self_calibration(axis):
    from fusionloc.fusion import calibrate_mount

    d = simulate_drive(frames=200, seed=2, lod=3, mount_error_deg=1.0, mount_axis_body=axis, gnss_time_offset=0)
    T_est, T_cov = calibrate_mount(d.frame_times, d.gnss, d.map_fixes, d.T_body_cam, d.lever_arm, FusionConfig())
    err0 = np.rad2deg(so3_log(d.T_body_cam[:3, :3] @ d.T_body_cam_true[:3, :3].T))
    err = np.rad2deg(so3_log(T_est[:3, :3] @ d.T_body_cam_true[:3, :3].T))  # body axes
    assert np.linalg.norm(err0) == pytest.approx(1.0)
    # yaw and pitch follow from the driven track (no side slip), roll from the car staying level (the
    # Upright pseudo-measurement: on a real road only as well as the road's mean camber is zero)
    assert np.all(np.abs(err) < 0.1), err
    # the mount's covariance is in camera axes (right perturbation); in body axes roll is x
    R_bc = T_est[:3, :3]
    sig = np.rad2deg(np.sqrt(np.diag(R_bc @ T_cov[:3, :3] @ R_bc.T)))
    assert np.all(sig < 0.3) and np.all(np.abs(err) < 3 * sig), (err, sig)  # and it says how well
    # without the level-car prior roll is only as good as its prior, and the covariance says so
    T_free, cov_free = calibrate_mount(d.frame_times, d.gnss, d.map_fixes, d.T_body_cam, d.lever_arm,
                                       FusionConfig(motion={"upright_sigma_deg": (0.0, 0.0)}))
    sig_free = np.rad2deg(np.sqrt(R_bc[0] @ cov_free[:3, :3] @ R_bc[0]))
    assert sig_free > 0.5, sig_free


def test_causal_predictor_uses_only_the_past():
    d = simulate_drive(frames=60, seed=3, lod=2, gnss_time_offset=0)
    p = CausalPredictor(d.T_body_cam, d.lever_arm, FusionConfig())
    T0, c0 = p.predict(0.0)
    assert c0[3, 3] > 1e4  # nothing measured yet: the prior says so
    fixes = {f.t: f for f in d.map_fixes}
    errs = []
    for k, t in enumerate(d.frame_times):
        if k > 5:
            T, cov = p.predict(t)
            errs.append(np.linalg.norm(T[:3, 3] - d.reference.poses[k, :3, 3]))
            assert cov.shape == (6, 6) and np.all(np.linalg.eigvalsh(cov) > 0)
        p.add_gnss(d.gnss[k])
        if t in fixes:
            p.add_map_fix(fixes[t])
    # a one-frame prediction (0.5 s at ~8 m/s) from map fixes is within a metre
    assert np.median(errs) < 1.0, np.median(errs)
    # predicting does not change the filter
    a, _ = p.predict(d.frame_times[-1] + 1.0)
    b, _ = p.predict(d.frame_times[-1] + 1.0)
    np.testing.assert_array_equal(a, b)


def test_gnss_only_heading_from_track():
    d = simulate_drive(frames=80, seed=4, lod=2, gnss_time_offset=0)
    tr = run_estimator("gnss", d.frame_times, d.gnss, [], d.T_body_cam, d.lever_arm, FusionConfig())
    e = errors(tr, d.reference)
    assert 1.0 < np.median(e["h"]) < 15.0
    assert np.median(e["rot_deg"]) < 30.0  # heading from a 5 m noisy track over +-6 s


def test_gnss_only_heading_covariance_is_honest():
    """The GNSS-only yaw sigma follows from the track fit (window, scatter, turns): its NEES is near its
    dof on a drive with turns, not hundreds (as a fixed +-window span claimed)."""
    from fusionloc.geometry import se3_log

    d = simulate_drive(frames=160, seed=0, lod=2, gnss_time_offset=0)
    tr = run_estimator("gnss", d.frame_times, d.gnss, [], d.T_body_cam, d.lever_arm, FusionConfig())
    xi = np.array([se3_log(np.linalg.inv(T) @ R) for T, R in zip(tr.poses, d.reference.poses)])
    nees_yaw = xi[:, 2] ** 2 / tr.cov[:, 2, 2]
    assert 0.2 < nees_yaw.mean() < 3.0, nees_yaw.mean()


def test_bad_estimator_name_and_no_measurements():
    with pytest.raises(ConfigError, match="unknown estimator"):
        run_estimator("kalman", np.arange(3.0), [], [], np.eye(4), np.zeros(3), FusionConfig())
    with pytest.raises(InputError):
        run_estimator("batch", np.arange(3.0), [], [], np.eye(4), np.zeros(3), FusionConfig())


def test_sparse_batch_solver_equals_gtsam():
    """The O(N) path used for long drives solves the same problem as GTSAM's LM (robust kernels on);
    it has no GNSS bias states, so the graph is built without them here."""
    from fusionloc.fusion import initial_states, solve_batch_sparse

    d = simulate_drive(frames=80, seed=5, lod=2, gnss_outliers=0.1, fix_outliers=0.1)
    cfg = FusionConfig(lm={"relative_error_tol": 1e-9, "absolute_error_tol": 1e-9},
                       gnss={"bias": {"estimators": ["isam2"]}})
    tl = timeline_for(d.frame_times, build_measurements(d.gnss, d.map_fixes, d.T_body_cam, d.lever_arm, cfg), cfg)
    assert any(type(m).__name__ == "Upright" for m in tl.measurements[0])  # every plug-in type is compared
    init = initial_states(tl, cfg)
    ref = solve_batch(tl, d.T_body_cam, cfg, init=init)
    states, cov, _ = solve_batch_sparse(tl, cfg, init=init)
    dp = max(np.linalg.norm(a.T[:3, 3] - b.T[:3, 3]) for a, b in zip(ref.states, states))
    assert dp < 1e-3, dp
    rel = np.abs(ref.cov - cov).max(axis=(1, 2)) / np.abs(ref.cov).max(axis=(1, 2))
    assert rel.max() < 1e-2, rel.max()


@pytest.mark.parametrize("name", ["isam2", "ekf"])
def test_causal_estimators_do_not_see_the_future(name):
    """The EKF (and iSAM2 with report = 'causal') report each frame's estimate right after its own
    measurements (unlike the batch smoother): changing everything after frame k leaves frames 0..k
    untouched."""
    import dataclasses

    d = simulate_drive(frames=40, seed=6, lod=2, gnss_time_offset=0)
    k = 25
    t_cut = d.frame_times[k] + 1e-6
    shifted = dataclasses.replace(
        d, gnss=[g if g.t <= t_cut else dataclasses.replace(g, position=g.position + 30.0) for g in d.gnss],
        map_fixes=[f for f in d.map_fixes if f.t <= t_cut])
    cfg = FusionConfig(isam2={"report": "causal"})
    a = run_estimator(name, d.frame_times, d.gnss, d.map_fixes, d.T_body_cam, d.lever_arm, cfg)
    b = run_estimator(name, d.frame_times, shifted.gnss, shifted.map_fixes, d.T_body_cam, d.lever_arm, cfg)
    np.testing.assert_allclose(a.poses[:k + 1], b.poses[:k + 1], atol=1e-9)
    assert np.abs(a.poses[k + 2:, :3, 3] - b.poses[k + 2:, :3, 3]).max() > 0.1  # the future did change
    batch_a = run_estimator("batch", d.frame_times, d.gnss, d.map_fixes, d.T_body_cam, d.lever_arm, cfg)
    batch_b = run_estimator("batch", d.frame_times, shifted.gnss, shifted.map_fixes, d.T_body_cam, d.lever_arm, cfg)
    assert np.abs(batch_a.poses[k, :3, 3] - batch_b.poses[k, :3, 3]).max() > 1e-4  # the smoother does look ahead


def test_gnss_estimator_needs_gnss():
    d = simulate_drive(frames=10, seed=0)
    with pytest.raises(InputError, match="GNSS"):
        run_estimator("gnss", d.frame_times, [], d.map_fixes, d.T_body_cam, d.lever_arm, FusionConfig())


def test_ekf_gate_rejects_outliers_and_bad_records_are_skipped():
    import dataclasses

    from fusionloc.fusion import CausalEkf
    from fusionloc.types import MapFix

    d = simulate_drive(frames=120, seed=7, lod=2, gnss_outliers=0.1, fix_outliers=0.1, gnss_time_offset=0)
    cfg = FusionConfig()
    tl = build_timeline(d.frame_times, build_measurements(d.gnss, d.map_fixes, d.T_body_cam, d.lever_arm, cfg),
                        cfg.time_tolerance, cfg.motion.nonholonomic_sigma)
    f = CausalEkf(cfg)
    for t, ms in zip(tl.times, tl.measurements):
        f.process(t, ms)
    n_outliers = 0.1 * (len(d.gnss) + len(d.map_fixes))
    assert 0.5 * n_outliers < f.ekf.n_rejected < 3 * n_outliers, (f.ekf.n_rejected, n_outliers)
    # a NaN fix and a singular covariance are left out instead of breaking the solve
    bad = [dataclasses.replace(d.map_fixes[0], cov=np.full((6, 6), np.nan)),
           MapFix.failed(1.0, "no edges")]
    cfg0 = FusionConfig(map_fix={"model_error": {"2": {"position_m": 0.0, "rotation_deg": 0.0}}})
    bad.append(dataclasses.replace(d.map_fixes[1], cov=np.zeros((6, 6))))
    assert build_measurements([], bad, d.T_body_cam, d.lever_arm, cfg0) == []


def test_isam2_lagged_estimate_sees_the_lag_and_no_further():
    """The fixed-lag smoother's estimate of a frame uses the measurements up to lag_s after it: a change
    after frame k moves frames within the lag before k, leaves older frames as they were, and the
    lagged estimate is more accurate than the causal one."""
    import dataclasses

    d = simulate_drive(frames=40, seed=6, lod=2, gnss_time_offset=0)
    k, lag = 30, 3.0
    t_cut = d.frame_times[k] + 1e-6
    shifted = dataclasses.replace(
        d, gnss=[g if g.t <= t_cut else dataclasses.replace(g, position=g.position + 30.0) for g in d.gnss],
        map_fixes=[f for f in d.map_fixes if f.t <= t_cut])
    cfg = FusionConfig(isam2={"lag_s": lag})
    a = run_estimator("isam2", d.frame_times, d.gnss, d.map_fixes, d.T_body_cam, d.lever_arm, cfg)
    b = run_estimator("isam2", shifted.frame_times, shifted.gnss, shifted.map_fixes, d.T_body_cam, d.lever_arm,
                      cfg)
    old = d.frame_times < d.frame_times[k] - lag
    np.testing.assert_allclose(a.poses[old], b.poses[old], atol=1e-9)
    assert np.abs(a.poses[k - 1, :3, 3] - b.poses[k - 1, :3, 3]).max() > 1e-4  # within the lag: it looks ahead
    causal = run_estimator("isam2", d.frame_times, d.gnss, d.map_fixes, d.T_body_cam, d.lever_arm,
                           FusionConfig(isam2={"report": "causal"}))
    assert np.median(errors(a, d.reference)["h"]) < np.median(errors(causal, d.reference)["h"])


@pytest.mark.slow
def test_gnss_bias_state_carries_over_a_stretch_without_map_fixes():
    """Map fixes in the first half only: with GNSS bias states the graph learns the multipath bias while
    the fixes last and keeps correcting the GNSS after them (three seeds, mean of the medians over the
    second half); its covariance there is also more honest than with GNSS taken as white noise."""
    import dataclasses

    h, nees = {False: [], True: []}, {False: [], True: []}
    for seed in (0, 1, 2):
        d = simulate_drive(frames=120, seed=seed, lod=3)
        t_half = d.frame_times[-1] / 2
        d = dataclasses.replace(d, map_fixes=[f for f in d.map_fixes if f.t < t_half])
        late = d.frame_times >= t_half
        for on in (False, True):
            cfg = FusionConfig(gnss={"bias": {"estimators": ["isam2"] if on else [], "fraction": 0.6,
                                              "tau_s": 60.0}})
            e = errors(run_estimator("isam2", d.frame_times, d.gnss, d.map_fixes, d.T_body_cam, d.lever_arm, cfg),
                       d.reference)
            h[on].append(np.median(e["h"][late]))
            nees[on].append(np.mean(e["nees6"][late]))
    assert np.mean(h[True]) < 0.9 * np.mean(h[False]), h
    assert np.mean(nees[True]) < np.mean(nees[False]), nees


def test_isam2_final_is_the_batch_smoother():
    """iSAM2 reporting every state at the end of the drive solves the batch smoother's graph (same GNSS
    bias states in both): the same trajectory to within millimetres, also when a lag is configured (it
    must not marginalise what 'final' reports).  iSAM2 starts a few frames in, from its causal
    initialiser's prior rather than the batch's weak anchor, so the first frames are left out."""
    d = simulate_drive(frames=40, seed=3, lod=2)
    cfg = FusionConfig(gnss={"bias": {"estimators": ["isam2", "batch"]}}, lm={"variance_components": 0},
                       isam2={"report": "final", "lag_s": 2.0})
    b = run_estimator("batch", d.frame_times, d.gnss, d.map_fixes, d.T_body_cam, d.lever_arm, cfg)
    i = run_estimator("isam2", d.frame_times, d.gnss, d.map_fixes, d.T_body_cam, d.lever_arm, cfg)
    late = slice(10, None)
    assert np.abs(b.poses[late, :3, 3] - i.poses[late, :3, 3]).max() < 0.005
    np.testing.assert_allclose(np.sqrt(i.cov[late, 3, 3]), np.sqrt(b.cov[late, 3, 3]), rtol=0.05)


def test_batch_preset_uses_the_default_kernels():
    """configs/estimators/batch.toml spells out the kernels: they must be the defaults (a kernel given
    without its parameter would silently fall back to Huber's 1.345)."""
    from pathlib import Path

    from fusionloc.config import load_config

    preset = load_config(Path(__file__).parents[1] / "configs" / "estimators" / "batch.toml").fusion
    default = FusionConfig()
    assert preset.gnss.robust == default.gnss.robust and preset.map_fix.robust == default.map_fix.robust


def _constant_multipath(d, bias=(4.0, -3.0, -6.0), seed=0):
    """The drive's GNSS replaced by truth + one constant multipath bias + 0.3 m white noise, reported
    as 3 m (a receiver's sigma covers the bias but cannot say it is the same in every fix)."""
    import dataclasses

    from fusionloc.geometry import interpolate_poses

    rng = np.random.default_rng(seed)
    P = interpolate_poses(d.reference.t, d.reference.poses, np.array([g.t for g in d.gnss]))
    ant = P[:, :3, :3] @ d.lever_arm + P[:, :3, 3]
    gnss = [dataclasses.replace(g, position=a + np.asarray(bias) + rng.normal(0.0, 0.3, 3), sigma=np.full(3, 3.0))
            for g, a in zip(d.gnss, ant)]
    return dataclasses.replace(d, gnss=gnss)


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.slow
def test_batch_is_not_outvoted_by_a_multipath_bias(seed):
    """Weak map fixes (LoD1, every 4th frame) and GNSS 5 m off horizontally for the whole drive: the batch
    with GNSS bias states (the default, iSAM2's model) stays with the fixes; taking the GNSS as white
    noise (variance components on) follows the GNSS most of the way."""
    import dataclasses

    d = simulate_drive(frames=60, seed=seed, lod=1)
    d = _constant_multipath(dataclasses.replace(d, map_fixes=d.map_fixes[::4]), seed=seed)

    def h(cfg):
        tr = run_estimator("batch", d.frame_times, d.gnss, d.map_fixes, d.T_body_cam, d.lever_arm, cfg)
        return float(np.median(errors(tr, d.reference)["h"]))

    with_bias, white = h(FusionConfig()), h(FusionConfig(gnss={"bias": {"estimators": ["isam2"]}}))
    assert with_bias < 1.0, with_bias
    assert white > 2.5, white  # the control: the failure the bias states remove


def test_gnss_floor_is_white_noise():
    """The bias share (gnss.bias.fraction) applies to the sigma as stated; what the floor adds is white: a
    receiver stating 5 cm gets a 1 m white floor and a 4.5 cm bias, one stating 3 m the 80/20 split."""
    from fusionloc.measurements import GnssMeasurement
    from fusionloc.types import GnssFix

    cfg = FusionConfig().gnss  # floor 1 m, fraction 0.8
    good = GnssMeasurement(GnssFix(0.0, np.zeros(3), np.full(3, 0.05)), np.zeros(3), cfg)
    np.testing.assert_allclose(np.diag(good.R), 1.0)
    np.testing.assert_allclose(good.bias_sigma(), np.sqrt(0.8) * 0.05)
    urban = GnssMeasurement(GnssFix(0.0, np.zeros(3), np.full(3, 3.0)), np.zeros(3), cfg)
    np.testing.assert_allclose(urban.bias_sigma() ** 2, 0.8 * 9.0)
    np.testing.assert_allclose(np.diag(urban.R) - urban.bias_sigma() ** 2, 0.2 * 9.0)


@pytest.mark.slow
def test_good_gnss_holds_the_batch_against_biased_fixes():
    """GNSS as good as it says (5 cm, floored to 1 m) and map fixes 3 m ahead along the track with a
    decimetre covariance (Route 3's fixes), one frame in four: the floored GNSS is white, so its 150 fixes
    hold the batch within a metre (measured 0.22 m); stated as 1 m by the receiver (80 % bias: about one
    fix's worth of absolute position) the over-confident map fixes pull the track most of the 3 m."""
    import dataclasses

    from fusionloc.geometry import se3_exp

    d = simulate_drive(frames=60, seed=0, lod=2)
    d = _constant_multipath(d, bias=(0.0, 0.0, 0.0))
    d = dataclasses.replace(
        d, gnss=[dataclasses.replace(g, sigma=np.full(3, 0.05)) for g in d.gnss],
        map_fixes=[dataclasses.replace(f, T_world_cam=f.T_world_cam @ se3_exp(np.r_[0, 0, 0, 0, 0, 3.0]),
                                       cov=np.diag(np.r_[np.full(3, 1e-4), np.full(3, 0.01)]))
                   for f in d.map_fixes[::4]])  # camera z = forward; one fix in four, as Route 3 has them

    def h(cfg):
        tr = run_estimator("batch", d.frame_times, d.gnss, d.map_fixes, d.T_body_cam, d.lever_arm, cfg)
        return float(np.median(errors(tr, d.reference)["h"]))

    floored, stated = h(FusionConfig()), h(FusionConfig(gnss={"sigma_override_m": (1.0, 1.0, 1.0)}))
    assert floored < 1.0, floored
    assert stated > 1.5, stated
