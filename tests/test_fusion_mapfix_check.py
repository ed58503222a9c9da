"""Map fixes against GNSS and the robust filter update: the defences against over-confident map fixes."""

from __future__ import annotations

import numpy as np
import pytest
from _straight_drive import LEVER, map_fix, truth
from scipy.stats import chi2

from fusionloc.fusion import FusionConfig
from fusionloc.fusion.common import check_map_fix_against_gnss
from fusionloc.fusion.ekf import IteratedEKF
from fusionloc.measurements import GnssMeasurement, MapFixMeasurement, State
from fusionloc.types import GnssFix

CFG = FusionConfig()


def _gnss(sigma=2.0, until=5.0):
    return [GnssMeasurement(GnssFix(float(t), truth(t)[:3, 3], np.full(3, sigma)), LEVER, CFG.gnss)
            for t in np.arange(0.0, until + 1e-9, 0.2)]


def _fix(t: float, north_m: float, sigma_m=0.05) -> MapFixMeasurement:
    return map_fix(t, north_m, sigma_m, CFG)


def test_inconsistent_fix_is_inflated_until_it_agrees_with_gnss():
    g = _gnss()
    good, bad = _fix(3.0, 0.5), _fix(3.0, 15.0)
    R_good, R_bad = good.R.copy(), bad.R.copy()
    assert check_map_fix_against_gnss(good, g, CFG) == 1.0 and np.allclose(good.R, R_good)
    s = check_map_fix_against_gnss(bad, g, CFG)
    bad = bad.with_noise(s)  # how build_measurements applies the check
    assert s > 10 and np.allclose(bad.R, s * R_bad)
    # after the inflation the 15 m disagreement sits at the configured quantile
    gc = CFG.map_fix.gnss_check
    Sg = np.eye(2) * (2.0 ** 2 + gc.motion_sigma_m ** 2)
    d2 = 15.0 ** 2 / (Sg[1, 1] + bad.body_position_cov()[1, 1])
    assert abs(d2 - chi2.ppf(gc.probability, 2)) < 0.05


def test_check_is_causal_and_needs_recent_gnss():
    g = _gnss(until=5.0)
    future_only = [m for m in g if m.t > 3.0]
    assert check_map_fix_against_gnss(_fix(3.0, 15.0), future_only, CFG) == 1.0  # GNSS after t is not used
    assert check_map_fix_against_gnss(_fix(9.0, 15.0), g, CFG) == 1.0  # the latest GNSS is 4 s old
    off = CFG.model_copy(update={"map_fix": CFG.map_fix.model_copy(
        update={"gnss_check": CFG.map_fix.gnss_check.model_copy(update={"enabled": False})})})
    assert check_map_fix_against_gnss(_fix(3.0, 15.0), g, off) == 1.0


def test_check_survives_a_gnss_outlier_in_its_window():
    g = _gnss()
    k = next(i for i, m in enumerate(g) if abs(m.t - 2.8) < 1e-9)
    g[k].z = g[k].z + np.array([0.0, 40.0, 0.0])  # one multipath outlier 40 m north
    assert check_map_fix_against_gnss(_fix(3.0, 0.5), g, CFG) == 1.0


def test_robust_update_takes_a_far_fix_with_less_weight():
    """With ekf.robust the update uses the map fix's kernel: a small innovation moves the state as the
    plain update does, a large one much less."""
    def step(north, robust):
        cfg = FusionConfig.model_validate({"ekf": {"robust": robust, "gate_map_fix": False}})
        P = np.diag([1e-4] * 3 + [1.0] * 3 + [1.0] * 6)
        f = IteratedEKF(State(truth(1.0), np.array([10.0, 0, 0])), P, 1.0, cfg)
        m = _fix(1.0, north, sigma_m=0.5).with_noise(robust=cfg.map_fix.robust)
        f.update_iterated(m)
        return f.nominal.T[1, 3]

    assert abs(step(0.3, True) - step(0.3, False)) < 0.02
    plain, robust = step(8.0, False), step(8.0, True)
    assert plain > 6.0 and robust < 0.5 * plain, (plain, robust)


@pytest.mark.slow
def test_variance_components_make_understated_map_fix_covariances_honest():
    """Map fixes whose covariance claims 5x too small a sigma: the batch re-solve with the estimated
    noise scale brings its NEES within 2x the dof; without it the NEES is several times the dof."""
    import dataclasses

    from fusionloc.fusion import run_estimator
    from fusionloc.fusion.simulate import errors, simulate_drive

    d = simulate_drive(frames=100, seed=3, lod=3)
    me = {"3": {"position_m": 0.0, "rotation_deg": 0.0}}  # the model error would hide the understatement
    cfg_sim = FusionConfig.model_validate({"map_fix": {"model_error": me}})
    # the simulator drew each fix from its stated covariance plus the LoD's default model error: state it
    # whole, then claim 5x too small a sigma
    fixes = [dataclasses.replace(f, cov=(f.cov + np.diag(np.r_[np.full(3, np.deg2rad(0.2) ** 2),
                                                               np.full(3, 0.1 ** 2)])) / 25.0)
             for f in d.map_fixes]
    nees = {}
    for vc in (0, 1):
        cfg = cfg_sim.model_copy(update={"lm": cfg_sim.lm.model_copy(update={"variance_components": vc})})
        tr = run_estimator("batch", d.frame_times, d.gnss, fixes, d.T_body_cam, d.lever_arm, cfg)
        nees[vc] = float(errors(tr, d.reference)["nees6"].mean())
    assert nees[0] > 4 * 6 and 0.5 * 6 < nees[1] < 2 * 6, nees


def test_correlation_factor_of_white_and_correlated_residuals():
    """White residuals carry one fix's information each (factor ~1); an AR(1) with rho = 0.9 about
    (1 + rho) / (1 - rho) = 19 fixes per independent one."""
    from fusionloc.fusion import _correlation_factor

    rng = np.random.default_rng(0)
    white = rng.normal(size=(2000, 3))
    ar = np.zeros((2000, 3))
    for k in range(1, 2000):
        ar[k] = 0.9 * ar[k - 1] + rng.normal(size=3)
    assert _correlation_factor(white) < 1.3
    assert 12.0 < _correlation_factor(ar) < 25.0


def test_map_fix_noise_scaled_by_the_correlation_of_their_errors():
    """Map fixes whose along-track error persists over frames (a LoD2 fix behind in the street is behind
    in the next frames too) carry less information than their count says: the variance components scale
    their noise by the errors' integrated autocorrelation; fixes with white errors are left (nearly) as
    they are."""
    import dataclasses

    from fusionloc.fusion import build_measurements, rescale_by_residuals, timeline_for
    from fusionloc.fusion.simulate import simulate_drive
    from fusionloc.geometry import se3_exp
    from fusionloc.measurements import State

    d = simulate_drive(frames=160, seed=1, lod=2, gnss_time_offset=0, availability=1.0)
    rng = np.random.default_rng(3)
    b, biased = 0.0, []
    for f in d.map_fixes:
        b = 0.9 * b + np.sqrt(1 - 0.9 ** 2) * rng.normal(0, 1.0)  # AR(1): ~19 fixes per independent one
        cov = f.cov.copy()
        cov[5, 5] += 1.0  # stated honestly frame by frame (camera z = forward)
        biased.append(dataclasses.replace(f, T_world_cam=f.T_world_cam @ se3_exp(np.r_[0, 0, 0, 0, 0, b]), cov=cov))
    cfg = FusionConfig()
    scale = {}
    for name, fixes in (("white", d.map_fixes), ("correlated", biased)):
        tl = timeline_for(d.frame_times, build_measurements(d.gnss, fixes, d.T_body_cam, d.lever_arm, cfg), cfg)
        assert len(tl.times) == len(d.frame_times)
        truth = [State(T, np.zeros(3)) for T in d.reference.poses]  # residuals = the fixes' own errors
        _, sc = rescale_by_residuals(tl, truth, correlated_fixes=True)
        _, sc_off = rescale_by_residuals(tl, truth, correlated_fixes=False)
        scale[name] = sc["map_fix"] / sc_off.get("map_fix", 1.0)
    # one axis of three correlated (~19 fixes per independent one there, the factor is the mean over axes)
    assert scale["white"] < 1.3 and scale["correlated"] > 2.5, scale
