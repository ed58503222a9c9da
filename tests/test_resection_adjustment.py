"""Gauss-Markov adjustment: analytic Jacobian, exact recovery, statistics against known answers."""

import numpy as np
import pytest

from fusionloc.geometry import inv_T, pose_error, se3_exp, se3_log
from fusionloc.resection.adjustment import adjust_with_snooping, gauss_markov, project
from fusionloc.resection.config import ResectionConfig
from fusionloc.resection.simulate import make_problem


def test_jacobian_matches_numerical_derivative():
    pb = make_problem(n=40, seed=3)
    T, xyz, cam = pb.T_world_cam, pb.corr.xyz, pb.camera
    _, _, A = project(T, xyz, cam, jacobian=True)
    h = 1e-6
    An = np.zeros_like(A)
    for k in range(6):
        d = np.zeros(6)
        d[k] = h
        An[:, :, k] = (project(T @ se3_exp(d), xyz, cam)[0] - project(T @ se3_exp(-d), xyz, cam)[0]) / (2 * h)
    assert np.max(np.abs(A - An)) < 1e-5 * np.max(np.abs(A))
    # the perturbation is on the right: a pure translation step v moves the camera by R v in the world
    v = np.array([0.0, 0.0, 1.0])
    T2 = T @ se3_exp(np.concatenate([np.zeros(3), v]))
    assert np.allclose(T2[:3, 3] - T[:3, 3], T[:3, :3] @ v)


def test_exact_correspondences_recover_pose():
    pb = make_problem(n=30, noise_px=0.0, seed=5, prior_m=3.0, prior_deg=5.0)
    adj = gauss_markov(pb.corr.uv, pb.corr.xyz, pb.camera, pb.T_prior, ResectionConfig())
    assert adj.ok and adj.converged, adj.reason
    dp, dr = pose_error(adj.T_world_cam, pb.T_world_cam)
    assert dp < 1e-6 and dr < 1e-6
    assert adj.rms_px < 1e-6
    # redundancy numbers sum to the redundancy 2n - 6, each within [0, 1]
    assert adj.redundancy.sum() == pytest.approx(2 * 30 - 6, abs=1e-6)
    assert np.all((adj.redundancy > 0) & (adj.redundancy < 1))


def test_sigma0_and_covariance_match_monte_carlo():
    """With sigma_px right, sigma0 ~ 1 and the scatter of the estimates matches sigma0^2 Qxx."""
    cfg = ResectionConfig(sigma_px=2.0, covariance_scale="apriori")
    pb = make_problem(n=25, noise_px=0.0, seed=7)
    rng = np.random.default_rng(1)
    errs, s0 = [], []
    for _ in range(300):
        uv = pb.corr.uv + rng.normal(0, 2.0, pb.corr.uv.shape)
        adj = gauss_markov(uv, pb.corr.xyz, pb.camera, pb.T_world_cam, cfg)
        errs.append(se3_log(inv_T(adj.T_world_cam) @ pb.T_world_cam))
        s0.append(adj.sigma0)
        Q = adj.Qxx
    errs = np.array(errs)
    assert np.mean(np.square(s0)) == pytest.approx(1.0, abs=0.1)
    emp = np.cov(errs.T)
    assert np.allclose(np.sqrt(np.diag(emp)), np.sqrt(np.diag(Q)), rtol=0.2)


def test_snooping_removes_gross_errors_and_keeps_good_points():
    pb = make_problem(n=60, noise_px=1.0, seed=11)
    uv = pb.corr.uv.copy()
    bad = [3, 17, 40]
    uv[bad] += np.array([[15.0, -12.0], [-9.0, 8.0], [0.0, 20.0]])
    res = adjust_with_snooping(uv, pb.corr.xyz, pb.camera, pb.T_prior, ResectionConfig())
    assert res.adjustment.ok
    assert sorted(res.removed) == bad
    dp, dr = pose_error(res.adjustment.T_world_cam, pb.T_world_cam)
    assert dp < 0.2 and dr < np.deg2rad(0.3)


def test_collinear_points_are_degenerate():
    pb = make_problem(n=20, noise_px=0.0, seed=2)
    T = pb.T_world_cam
    s = np.linspace(0, 1, 20)
    pc = np.array([0.5, -0.3, 10.0]) + np.outer(s, [2.0, 1.0, 20.0])  # a line in front of the camera
    xyz = pc @ T[:3, :3].T + T[:3, 3]
    uv, _ = project(T, xyz, pb.camera)
    adj = gauss_markov(uv, xyz, pb.camera, T, ResectionConfig())
    assert not adj.ok and adj.reason.startswith("degenerate geometry")
