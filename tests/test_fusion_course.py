"""Map fixes against the course over ground: a car moves where it points, so a fix whose yaw contradicts the
GNSS track's direction sits in a wrong basin, however small the sigma it states."""

from __future__ import annotations

import numpy as np
import pytest
from _straight_drive import LEVER, T_BODY_CAM, truth

from fusionloc.fusion import FusionConfig, map_fixes_left_out, run_estimator
from fusionloc.fusion.corroboration import course_noise_scales, gnss_courses_at
from fusionloc.fusion.simulate import simulate_drive, simulate_gnss
from fusionloc.geometry import make_T
from fusionloc.measurements import GnssMeasurement, MapFixMeasurement
from fusionloc.types import GnssFix, MapFix

CFG = FusionConfig()
OFF = FusionConfig.model_validate({"map_fix": {"course_check": {"enabled": False}}})


def _rz(deg: float) -> np.ndarray:
    a = np.deg2rad(deg)
    return np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])


def _gnss(speed=10.0, sigma=1.0, seed=0):
    """Fixes at 5 Hz along the straight drive (``speed`` m/s east), white noise of ``sigma``."""
    rng = np.random.default_rng(seed)
    out = []
    for t in np.arange(0.0, 10.0 + 1e-9, 0.2):
        p = np.array([speed * t, 0.0, 0.0]) + np.r_[rng.normal(0, sigma, 2), 0.0]
        out.append(GnssMeasurement(GnssFix(float(t), p, np.full(3, sigma)), LEVER, CFG.gnss))
    return out


def _fix(t: float, yaw_deg: float, sigma_deg=0.5) -> MapFixMeasurement:
    T = truth(t).copy()
    T[:3, :3] = _rz(yaw_deg) @ T[:3, :3]
    cov = np.diag([np.deg2rad(sigma_deg) ** 2] * 3 + [0.2 ** 2] * 3)
    return MapFixMeasurement(MapFix(t, T @ T_BODY_CAM, cov, lod=3), T_BODY_CAM, CFG.map_fix)


def test_course_of_a_straight_drive_and_its_sigma():
    g = _gnss()
    course, var = gnss_courses_at(np.array([5.0]), g, 3.0, 3.0)
    sd = float(np.sqrt(var[0]))
    # 31 fixes of 1 m over 6 s at 10 m/s: the slope's sigma 1 / sqrt(sum (t - mean t)^2) over the speed
    expected = np.arctan2(1.0 / np.sqrt(31 * (6.0 ** 2 + 0.4) / 12), 10.0)
    # at least the line's; the halves' turn term adds what of their difference exceeds their own noise
    assert abs(course[0]) < 3 * sd and 0.8 * expected < sd < 3 * expected
    _, var_still = gnss_courses_at(np.array([5.0]), _gnss(speed=0.0), 3.0, 3.0)
    assert not np.isfinite(var_still[0])  # standing still: no course to speak of


def test_fix_against_the_course_is_inflated_to_its_disagreement():
    g = _gnss()
    fixes = [_fix(5.0, 0.3), _fix(5.0, 30.0), _fix(5.0, 180.5)]
    s = course_noise_scales(fixes, g, CFG, lookahead_s=np.inf)
    assert s[0] == 1.0 and s[2] == 1.0  # agrees; a car reversing points against its course
    course, var = gnss_courses_at(np.array([5.0]), g, 3.0, 3.0)
    var_c = var[0] + np.deg2rad(CFG.map_fix.course_check.sigma_deg) ** 2
    d = np.deg2rad(30.0) - course[0]
    var_f = np.deg2rad(0.5) ** 2 + np.deg2rad(CFG.map_fix.error_for(3).rotation_deg) ** 2  # stated + LoD3's
    assert s[1] == pytest.approx((d ** 2 - var_c) / var_f, rel=1e-3)  # its yaw sigma now covers d
    still = _gnss(speed=0.0)
    assert course_noise_scales([_fix(5.0, 30.0)], still, CFG, lookahead_s=np.inf)[0] == 1.0
    assert course_noise_scales([_fix(5.0, 30.0)], g, OFF, lookahead_s=np.inf)[0] == 1.0


def _drive_with_wrong_basin(yaw_deg=35.0):
    """A simulated drive of 30 s (1.5 m GNSS) whose last 7 s hold only three fixes (26-28 s), each 35 deg off
    in yaw (and 2 m off sideways, as a wrong basin moves the position) while stating 0.5 deg and 0.3 m."""
    d = simulate_drive(frames=60, seed=0, lod=2)
    d.gnss = simulate_gnss(d.reference, d.lever_arm, seed=0, sigma_h=1.5, sigma_v=3.0)
    wrong = [52, 54, 56]
    fixes = [f for f in d.map_fixes if f.t < d.frame_times[46]]
    cov = np.diag([np.deg2rad(0.5) ** 2] * 3 + [0.3 ** 2] * 3)
    for k in wrong:
        T = d.reference.poses[k] @ make_T(_rz(yaw_deg), np.array([0.0, 2.0, 0.0]))
        fixes.append(MapFix(t=float(d.frame_times[k]), T_world_cam=T @ d.T_body_cam, cov=cov, lod=2, method="sim"))
    return d, fixes, wrong


def _yaw_errors_deg(poses, ref):
    return np.rad2deg(np.abs(np.angle(np.exp(1j * (np.arctan2(poses[:, 1, 0], poses[:, 0, 0])
                                                    - np.arctan2(ref[:, 1, 0], ref[:, 0, 0]))))))


@pytest.mark.slow
def test_batch_does_not_follow_fixes_in_a_wrong_yaw_basin():
    d, fixes, wrong = _drive_with_wrong_basin()
    err = {}
    for tag, cfg in (("off", OFF), ("on", CFG)):
        tr = run_estimator("batch", d.frame_times, d.gnss, fixes, d.T_body_cam, d.lever_arm, cfg)
        err[tag] = _yaw_errors_deg(tr.poses[wrong], d.reference.poses[wrong])
    assert err["off"].max() > 25.0, err  # without the check the smoother takes the stated 0.5 deg at its word
    assert err["on"].max() < 8.0, err
    left = map_fixes_left_out(d.gnss, fixes, d.T_body_cam, d.lever_arm, CFG, ("batch",))
    assert left["inflated: yaw against the GNSS course (batch)"] == 3
