"""resect(): exact recovery, robustness to outliers, covariance consistency (NEES), failure reasons."""

import numpy as np
import pytest
from scipy import stats

from fusionloc.geometry import inv_T, pose_error, se3_exp, se3_log
from fusionloc.resection import ResectionConfig, resect, resect_detailed
from fusionloc.resection.adjustment import project
from fusionloc.resection.simulate import make_problem
from fusionloc.types import Correspondences, MapFix


def _corr(uv, xyz):
    return Correspondences(uv=np.asarray(uv, float), xyz=np.asarray(xyz, float),
                           surface_class=np.zeros(len(uv), np.uint8))


@pytest.mark.parametrize("init", ["ransac", "prior", "dlt"])
def test_exact_correspondences_recover_pose(init):
    pb = make_problem(n=80, noise_px=0.0, seed=21, prior_m=5.0, prior_deg=5.0)
    fix = resect(pb.corr, pb.camera, pb.T_prior, ResectionConfig(init=init), t=3.5, method="m", lod=3)
    assert fix.ok, fix.reason
    dp, dr = pose_error(fix.T_world_cam, pb.T_world_cam)
    assert dp < 1e-6 and dr < 1e-6
    assert (fix.t, fix.method, fix.lod) == (3.5, "m", 3)
    assert fix.n_correspondences == 80 and fix.n_inliers == 80
    assert fix.residual_rms_px < 1e-6 and fix.iterations >= 1


def test_few_points_skip_ransac_and_still_recover():
    """Below ransac_min_points the start is the best of SQPnP, EPnP and the prior."""
    pb = make_problem(n=7, noise_px=0.0, seed=22, prior_m=5.0, prior_deg=5.0)
    res = resect_detailed(pb.corr, pb.camera, pb.T_prior)
    assert res.fix.ok and res.init == "pnp" and res.ransac_iterations == 0
    dp, dr = pose_error(res.fix.T_world_cam, pb.T_world_cam)
    assert dp < 1e-6 and dr < 1e-6


def test_noise_and_outliers_keep_true_inliers():
    """1 px noise, 30 % gross outliers: >= 95 % of the true inliers kept, (almost) no outlier accepted."""
    kept, total, false_inl = 0, 0, 0
    for seed in range(8):
        pb = make_problem(n=150, noise_px=1.0, outlier_fraction=0.3, seed=100 + seed, prior_m=5.0, prior_deg=5.0)
        res = resect_detailed(pb.corr, pb.camera, pb.T_prior)
        fix = res.fix
        assert fix.ok, fix.reason
        k = int(np.sum(res.inliers & pb.is_inlier))
        assert k >= 0.95 * pb.is_inlier.sum()
        kept, total = kept + k, total + int(pb.is_inlier.sum())
        false_inl += int(np.sum(res.inliers & ~pb.is_inlier))
        dp, dr = pose_error(fix.T_world_cam, pb.T_world_cam)
        assert dp < 0.1 and dr < np.deg2rad(0.2)
        assert fix.n_inliers == res.inliers.sum() and fix.n_correspondences == 150
        assert res.ransac_iterations <= 40    # adaptive: 70 % inliers need ~17 P3P samples at 0.999
        assert 0.8 < fix.sigma0 < 1.2
        assert 1.0 < fix.residual_rms_px < 1.7   # sqrt(2) px expected for a 2-D residual of 1 px/axis
        # diagnostics line up with the inlier mask
        assert np.all(np.isfinite(res.redundancy[res.inliers])) and np.all(np.isnan(res.w[~res.inliers]))
        assert np.sum(res.redundancy[res.inliers]) == pytest.approx(2 * fix.n_inliers - 6, abs=1e-6)
    assert kept / total >= 0.98
    assert false_inl <= 2


@pytest.mark.slow
def test_covariance_is_consistent_nees():
    """1000 trials, 1 px noise, 30 % outliers, full pipeline: mean NEES of the 6-DoF pose error within the
    95 % band of the mean of 1000 chi2(6) draws, and the share below chi2_0.95(6) within its binomial band."""
    trials = 1000
    nees = np.empty(trials)
    for k in range(trials):
        pb = make_problem(n=20, noise_px=1.0, outlier_fraction=0.3, seed=10_000 + k, prior_m=2.0, prior_deg=3.0)
        fix = resect(pb.corr, pb.camera, pb.T_prior)
        assert fix.ok, fix.reason
        e = se3_log(inv_T(fix.T_world_cam) @ pb.T_world_cam)   # T_true = T_est Exp(e): the MapFix convention
        nees[k] = e @ np.linalg.solve(fix.cov, e)
    half = 1.96 * np.sqrt(2 * 6 / trials)
    assert 6 - half < nees.mean() < 6 + half, nees.mean()
    share = np.mean(nees < stats.chi2.ppf(0.95, 6))
    assert abs(share - 0.95) < 1.96 * np.sqrt(0.95 * 0.05 / trials) + 1e-9, share


def test_collinear_points_fail_degenerate():
    pb = make_problem(n=10, seed=2)
    T = pb.T_world_cam
    pc = np.array([0.5, -0.3, 10.0]) + np.outer(np.linspace(0, 1, 30), [2.0, 1.0, 20.0])
    xyz = pc @ T[:3, :3].T + T[:3, 3]
    uv, _ = project(T, xyz, pb.camera)
    for init in ("ransac", "prior", "dlt"):
        fix = resect(_corr(uv, xyz), pb.camera, T, ResectionConfig(init=init))
        assert not fix.ok and fix.reason.startswith("degenerate geometry"), fix.reason
        assert np.all(np.isnan(fix.T_world_cam))


def test_coincident_points_fail_degenerate():
    pb = make_problem(n=10, seed=2)
    xyz = np.repeat(pb.corr.xyz[:1], 10, axis=0)
    fix = resect(_corr(pb.corr.uv, xyz), pb.camera, pb.T_prior)
    assert not fix.ok and fix.reason.startswith("degenerate geometry")


def test_few_coplanar_points_fail_with_reason():
    """Five coplanar points: too little redundancy for an outlier test (min_inliers = 6)."""
    pb = make_problem(n=10, seed=4)
    T = pb.T_world_cam
    pc = np.array([[-5, -2, 20], [0, 1, 20], [5, -1, 20], [0, 3, 20], [2, 2, 20.0]])
    xyz = pc @ T[:3, :3].T + T[:3, 3]
    uv, _ = project(T, xyz, pb.camera)
    fix = resect(_corr(uv, xyz), pb.camera, pb.T_prior)
    assert not fix.ok and fix.reason.startswith("too few points")


@pytest.mark.parametrize("n", [0, 1, 3])
def test_too_few_points_fail(n):
    pb = make_problem(n=10, seed=1)
    fix = resect(_corr(pb.corr.uv[:n].reshape(-1, 2), pb.corr.xyz[:n].reshape(-1, 3)), pb.camera, pb.T_prior)
    assert not fix.ok and fix.reason.startswith("too few points") and fix.n_correspondences == n


def test_non_finite_rows_are_dropped_and_counted():
    pb = make_problem(n=40, noise_px=0.0, seed=8)
    uv, xyz = pb.corr.uv.copy(), pb.corr.xyz.copy()
    uv[0] = np.nan
    xyz[1, 2] = np.inf
    res = resect_detailed(_corr(uv, xyz), pb.camera, pb.T_prior)
    assert res.fix.ok and res.fix.n_correspondences == 38
    assert not res.inliers[0] and not res.inliers[1] and res.inliers[2:].all()
    # with only 3 finite rows left it fails rather than raising
    uv[3:] = np.nan
    assert resect(_corr(uv, xyz), pb.camera, pb.T_prior).reason.startswith("too few points")


def test_bad_inputs_never_raise():
    pb = make_problem(n=30, noise_px=1.0, seed=9)
    cases = [
        (_corr(pb.corr.uv, pb.corr.xyz[:-1]), pb.T_prior, ResectionConfig()),          # shapes disagree
        (pb.corr, np.full((4, 4), np.nan), ResectionConfig()),                          # NaN prior
        (pb.corr, None, ResectionConfig(init="prior")),                                 # prior required
        (_corr(np.random.default_rng(0).uniform(0, 600, (30, 2)), pb.corr.xyz), pb.T_prior, ResectionConfig()),
    ]
    for corr, prior, cfg in cases:
        fix = resect(corr, pb.camera, prior, cfg)
        assert isinstance(fix, MapFix)
        assert fix.ok or fix.reason
    assert resect(cases[0][0], pb.camera, pb.T_prior).reason.startswith("bad input")
    assert resect(cases[2][0], pb.camera, None, cases[2][2]).reason.startswith("bad input")
    # a NaN prior is simply no prior: RANSAC still finds the pose
    assert resect(pb.corr, pb.camera, np.full((4, 4), np.nan)).ok


def test_far_from_prior_fails():
    pb = make_problem(n=60, noise_px=0.5, seed=12)
    far = pb.T_world_cam @ se3_exp(np.array([0, 0, 0, 40.0, 0, 0]))
    fix = resect(pb.corr, pb.camera, far, ResectionConfig(prior_gate_m=30.0))
    assert not fix.ok and fix.reason.startswith("far from prior")
    turned = pb.T_world_cam @ se3_exp(np.array([0, np.deg2rad(40), 0, 0, 0, 0]))
    fix = resect(pb.corr, pb.camera, turned, ResectionConfig(prior_gate_m=None, prior_gate_deg=30.0))
    assert not fix.ok and fix.reason.startswith("far from prior")
    assert resect(pb.corr, pb.camera, far, ResectionConfig(prior_gate_m=None, prior_gate_deg=None)).ok


def test_prior_is_a_ransac_hypothesis():
    """90 % outliers: 1000 P3P samples rarely find the 10 inliers, the prior (a hypothesis, refined) does."""
    pb = make_problem(n=100, noise_px=1.0, outlier_fraction=0.9, seed=14, prior_m=0.1, prior_deg=0.2)
    res = resect_detailed(pb.corr, pb.camera, pb.T_prior, ResectionConfig(ransac_max_iterations=50))
    assert res.fix.ok, res.fix.reason
    assert res.init == "prior"
    assert np.sum(res.inliers & pb.is_inlier) >= 9 and np.sum(res.inliers & ~pb.is_inlier) == 0
    assert pose_error(res.fix.T_world_cam, pb.T_world_cam)[0] < 0.3
    # without the prior the same budget finds no consensus
    assert resect(pb.corr, pb.camera, None, ResectionConfig(ransac_max_iterations=50)).ok is False


def test_seeded_ransac_is_reproducible():
    pb = make_problem(n=100, noise_px=1.0, outlier_fraction=0.5, seed=13)
    a = resect_detailed(pb.corr, pb.camera, None, ResectionConfig(seed=3))
    b = resect_detailed(pb.corr, pb.camera, None, ResectionConfig(seed=3))
    assert a.fix.ok and np.array_equal(a.fix.T_world_cam, b.fix.T_world_cam)
    assert np.array_equal(a.inliers, b.inliers)


@pytest.mark.slow
def test_underestimated_sigma_is_rescaled():
    """Real noise 2.5 px, sigma_px = 1: the global test rejects, the covariance is scaled by sigma0^2 and
    Pope's test (a-posteriori sigma) replaces Baarda's, so inliers are kept and the NEES stays consistent."""
    trials, nees, kept, total = 200, [], 0, 0
    for k in range(trials):
        pb = make_problem(n=100, noise_px=2.5, outlier_fraction=0.3, seed=k, prior_m=3.0, prior_deg=3.0)
        res = resect_detailed(pb.corr, pb.camera, pb.T_prior, ResectionConfig(sigma_px=1.0, ransac_threshold_px=10))
        assert res.fix.ok and 2.0 < res.fix.sigma0 < 3.0
        e = se3_log(inv_T(res.fix.T_world_cam) @ pb.T_world_cam)
        nees.append(e @ np.linalg.solve(res.fix.cov, e))
        kept, total = kept + np.sum(res.inliers & pb.is_inlier), total + pb.is_inlier.sum()
    assert abs(np.mean(nees) - 6) < 1.96 * np.sqrt(12 / trials)
    assert kept / total > 0.99
    # with the a-priori scale the same estimates look far too good
    pb = make_problem(n=100, noise_px=2.5, outlier_fraction=0.3, seed=0, prior_m=3.0, prior_deg=3.0)
    a = resect(pb.corr, pb.camera, pb.T_prior, ResectionConfig(sigma_px=1.0, ransac_threshold_px=10))
    b = resect(pb.corr, pb.camera, pb.T_prior, ResectionConfig(sigma_px=1.0, ransac_threshold_px=10,
                                                                covariance_scale="apriori", snooping="baarda"))
    assert np.trace(a.cov) > 4 * np.trace(b.cov)
