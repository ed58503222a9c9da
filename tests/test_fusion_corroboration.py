"""Map fixes are used only where a neighbouring fix confirms them (fusionloc.fusion.corroboration)."""

from __future__ import annotations

import dataclasses

import numpy as np
from _straight_drive import LEVER, T_BODY_CAM, map_fix, truth

from fusionloc.fusion import FusionConfig, run_estimator
from fusionloc.fusion.corroboration import unconfirmed_fixes
from fusionloc.measurements import GnssMeasurement, MapFixMeasurement
from fusionloc.types import GnssFix, MapFix

CFG = FusionConfig()


def _gnss(sigma=3.0, bias=(0.0, 2.0), until=12.0):
    """GNSS with a common multipath bias (it cancels between two fixes a few seconds apart)."""
    return [GnssMeasurement(GnssFix(float(t), truth(t)[:3, 3] + np.r_[bias, 0.0], np.full(3, sigma)), LEVER,
                            CFG.gnss) for t in np.arange(0.0, until + 1e-9, 0.2)]


def _fix(t: float, north_m: float, sigma_m=0.2) -> MapFixMeasurement:
    return map_fix(t, north_m, sigma_m, CFG)


def test_agreeing_neighbours_confirm_each_other():
    fixes = [_fix(t, 0.1 * (-1) ** k) for k, t in enumerate(np.arange(2.0, 8.0, 0.5))]
    assert not unconfirmed_fixes(fixes, _gnss(), CFG, lookahead_s=np.inf).any()
    causal = unconfirmed_fixes(fixes, _gnss(), CFG)
    assert causal[:2].all() and not causal[2:].any()  # the first two have too few earlier witnesses


def test_a_lone_contradicted_or_barely_confirmed_fix_is_left_out():
    g = _gnss(sigma=3.0)
    assert unconfirmed_fixes([_fix(5.0, 8.0)], g, CFG, lookahead_s=np.inf).all()
    # three fixes a second apart, one 8 m off where the others agree: it is confirmed by neither, though it
    # is within 3 sigma of the GNSS; the two that agree have only each other
    three = [_fix(5.0, 0.0), _fix(6.0, 8.0), _fix(7.0, 0.3)]
    assert unconfirmed_fixes(three, g, CFG, lookahead_s=np.inf).all()
    # with a fourth that agrees, the three agreeing ones are used; the check is relative: a shared 2 m error
    # passes it (the GNSS check and the robust kernels are the defences there)
    four = three + [_fix(8.0, -0.2)]
    assert list(unconfirmed_fixes(four, g, CFG, lookahead_s=np.inf)) == [False, True, False, False]
    shared = [_fix(t, 2.0) for t in (5.0, 6.0, 7.0)]
    assert not unconfirmed_fixes(shared, g, CFG, lookahead_s=np.inf).any()
    one = CFG.model_copy(update={"map_fix": CFG.map_fix.model_copy(
        update={"corroboration": CFG.map_fix.corroboration.model_copy(update={"min_confirmations": 1})})})
    assert not unconfirmed_fixes([_fix(5.0, 0.0), _fix(6.0, 0.5)], g, one, lookahead_s=np.inf).any()
    off = CFG.model_copy(update={"map_fix": CFG.map_fix.model_copy(
        update={"corroboration": CFG.map_fix.corroboration.model_copy(update={"enabled": False})})})
    assert not unconfirmed_fixes([_fix(5.0, 8.0)], g, off).any()
    assert not unconfirmed_fixes([_fix(5.0, 8.0)], [], CFG).any()  # no GNSS: nothing to test it against


def test_one_confident_wrong_fix_does_not_drag_the_drive_beyond_gnss():
    """The held-out failure: 15 of 16 frames fail in the frontend and the one fix that passes is 8 m off with
    a 0.2 m sigma.  Through the GNSS bias states it moved every pose of the batch; unconfirmed, it is left
    out, and every estimator ends at the GNSS's accuracy."""
    times = np.arange(0.0, 8.0, 0.5)
    gnss_fixes = [GnssFix(m.t, m.z, np.sqrt(np.diag(m.R))) for m in _gnss(until=8.0)]
    wrong = _fix(0.0, 8.0)
    fix = MapFix(0.0, wrong.Z.matrix(), np.diag([1e-6] * 3 + [0.2 ** 2] * 3), lod=2)

    def median_north_error(cfg, fixes):
        out = {}
        for name in ("gnss", "ekf", "batch"):
            tr = run_estimator(name, times, gnss_fixes, fixes, T_BODY_CAM, LEVER, cfg)
            out[name] = float(np.median(np.abs(tr.poses[:, 1, 3])))
        return out

    off = CFG.model_copy(update={"map_fix": CFG.map_fix.model_copy(
        update={"corroboration": CFG.map_fix.corroboration.model_copy(update={"enabled": False})})})
    unguarded = median_north_error(off, [fix])
    guarded = median_north_error(CFG, [fix])
    assert unguarded["batch"] > unguarded["gnss"] + 1.0, unguarded  # the failure this guards against
    for name in ("ekf", "batch"):
        assert guarded[name] <= guarded["gnss"] + 0.1, guarded
    # three good fixes that confirm each other still pull the drive off the biased GNSS
    good = [dataclasses.replace(fix, t=t, T_world_cam=_fix(t, 0.0).Z.matrix()) for t in (3.0, 3.5, 4.0)]
    helped = median_north_error(CFG, good)
    assert helped["batch"] < helped["gnss"] - 0.5, helped


def test_handheld_photos_minutes_apart_may_confirm_each_other():
    from fusionloc.config import load_config

    cfg = load_config(overrides={"run": {"platform": "handheld"}}).fusion
    assert cfg.map_fix.corroboration.window_s >= 300
    g = [GnssMeasurement(GnssFix(float(t), truth(t)[:3, 3], np.full(3, 3.0)), LEVER, cfg.gnss)
         for t in (0.0, 0.5, 120.0, 120.5, 240.0, 240.5)]
    far = [_fix(0.0, 1.0), _fix(120.0, -1.0), _fix(240.0, 0.5)]  # minutes apart, each within its GNSS sigma
    assert not unconfirmed_fixes(far, g, cfg, lookahead_s=np.inf).any()
    assert unconfirmed_fixes(far, g, CFG, lookahead_s=np.inf).all()  # a vehicle's 10 s window: none near


def _noisy_gnss(times, rng, sigma=1.5, outliers=0.15):
    """GNSS along the straight drive with white noise and a share of fixes metres off (multipath)."""
    out = []
    for t in times:
        err = rng.normal(0.0, sigma, 3) + (rng.normal(0.0, 12.0, 3) if rng.random() < outliers else 0.0)
        out.append(GnssMeasurement(GnssFix(float(t), truth(t)[:3, 3] + err, np.full(3, sigma)), LEVER, CFG.gnss))
    return out


def test_all_tracks_at_once_are_the_fit_of_each_fix():
    """gnss_tracks_at (all fixes in one go) gives gnss_track_at's answer at every fix: with outliers, a
    stretch with no GNSS, repeated times, and a window dense enough for fit_track's sampled path; the GNSS
    check's noise scales are check_map_fix_against_gnss's."""
    from fusionloc.fusion.common import check_map_fix_against_gnss, gnss_track_at
    from fusionloc.fusion.corroboration import gnss_tracks_at, map_fix_noise_scales

    rng = np.random.default_rng(3)
    times = np.r_[np.arange(0.0, 20.0, 0.5), np.arange(30.0, 40.0, 0.05), 41.0, 41.0, 41.0, 41.5, 41.5]
    gnss = _noisy_gnss(times, rng)
    gt = np.array([g.t for g in gnss])
    gc = CFG.map_fix.gnss_check
    fixes = [_fix(float(t), rng.normal(0.0, 3.0)) for t in np.arange(0.3, 42.0, 0.37)]
    ft = np.array([m.t for m in fixes])
    one = [gnss_track_at(t, gnss, gc.window_s, gc.max_age_s, gt) for t in ft]
    many = gnss_tracks_at(ft, gnss, gc.window_s, gc.max_age_s, gt)
    assert [a is None for a in one] == [b is None for b in many]
    assert sum(a is None for a in one) > 5 and sum(a is not None for a in one) > 50
    for a, b in zip(one, many):
        if a is not None:
            np.testing.assert_allclose(b[0], a[0], atol=1e-3)  # scipy stops at its tolerance
            np.testing.assert_allclose(b[1], a[1], rtol=1e-12)
    scales = map_fix_noise_scales(fixes, one, LEVER, CFG)
    expected = [check_map_fix_against_gnss(m, gnss, CFG, gt, tr) for m, tr in zip(fixes, one)]
    assert sum(s > 1.0 for s in expected) > 5
    np.testing.assert_allclose(scales, expected, rtol=1e-9)
