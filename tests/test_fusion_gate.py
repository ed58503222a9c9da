"""The causal filter must not lock out GNSS after wrong, over-confident map fixes (the demo's LoD2 failure)."""

from __future__ import annotations

import numpy as np

from fusionloc.fusion import CausalPredictor
from fusionloc.fusion.config import FusionConfig
from fusionloc.geometry import R_BODY_CAM_FORWARD, body_pose_from_heading, make_T
from fusionloc.types import GnssFix, MapFix

T_BODY_CAM = make_T(R_BODY_CAM_FORWARD, np.zeros(3))
LEVER = np.zeros(3)


def _truth(t: float) -> np.ndarray:
    return body_pose_from_heading(np.array([10.0 * t, 0.0, 0.0]), 0.0)  # 10 m/s east


def _drive(reset_after: int, gnss_check: bool = False) -> float:
    # the reset alone: the map-fix check against GNSS and the robust update (which also stop the
    # lock-out) are off here, see the last test
    cfg = FusionConfig.model_validate({"ekf": {"gate_reset_after": reset_after, "gate_map_fix": False,
                                               "robust": gnss_check},
                                       "map_fix": {"gnss_check": {"enabled": gnss_check}}})
    p = CausalPredictor(T_BODY_CAM, LEVER, cfg)
    for t in np.arange(0.0, 10.0, 0.5):  # settle on GNSS (1 m sigma)
        p.add_gnss(GnssFix(float(t), _truth(t)[:3, 3], np.ones(3)))
    for t in np.arange(10.0, 15.0, 0.5):  # 5 s of map fixes 15 m north of the truth, claiming 1 cm
        T = _truth(t).copy()
        T[1, 3] += 15.0
        p.add_map_fix(MapFix(float(t), T @ T_BODY_CAM, np.diag([1e-6] * 3 + [1e-4] * 3)))
        p.add_gnss(GnssFix(float(t) + 0.25, _truth(t + 0.25)[:3, 3], np.ones(3)))
    for t in np.arange(15.0, 18.0, 0.5):  # then GNSS alone for 3 s
        p.add_gnss(GnssFix(float(t), _truth(t)[:3, 3], np.ones(3)))
    T_pred, _ = p.predict(18.0)
    return float(np.linalg.norm(T_pred[:3, 3] - _truth(18.0)[:3, 3]))


def test_gnss_recovers_a_filter_misled_by_confident_map_fixes():
    assert _drive(reset_after=4) < 2.0


def test_without_the_reset_the_filter_stays_locked_out():
    """The control: the same inputs with the reset effectively off leave the filter metres away."""
    assert _drive(reset_after=1000) > 5.0


def test_map_fixes_checked_against_gnss_do_not_mislead_the_filter():
    """15 m off while claiming 1 cm: the GNSS check inflates such fixes, so the filter is never misled."""
    assert _drive(reset_after=1000, gnss_check=True) < 2.0


def _biased_gnss_then_fixes(reset_map_fix: bool) -> float:
    """GNSS 10 m off (a multipath bias the filter takes as white noise), then exact map fixes as well:
    the over-confident state must not reject every fix (which of two confident sensors is right the
    filter cannot tell; the check against GNSS and the smoother's residuals deal with that)."""
    cfg = FusionConfig.model_validate({"ekf": {"gate_reset_map_fix": reset_map_fix},
                                       "map_fix": {"gnss_check": {"enabled": False}}})
    p = CausalPredictor(T_BODY_CAM, LEVER, cfg)
    bias = np.array([0.0, 10.0, 0.0])
    for t in np.arange(0.0, 10.0, 0.2):
        p.add_gnss(GnssFix(float(t), _truth(t)[:3, 3] + bias, np.full(3, 0.5)))
    best = np.inf
    for t in np.arange(10.0, 15.0, 0.5):  # the bias goes on
        p.add_map_fix(MapFix(float(t), _truth(t) @ T_BODY_CAM, np.diag([1e-6] * 3 + [1e-2] * 3)))
        T_pred, _ = p.predict(float(t))
        best = min(best, float(np.linalg.norm(T_pred[:3, 3] - _truth(t)[:3, 3])))
        for dt in (0.1, 0.3):
            p.add_gnss(GnssFix(float(t + dt), _truth(t + dt)[:3, 3] + bias, np.full(3, 0.5)))
    return best  # the closest the filter came to the truth right after a fix


def test_map_fixes_recover_a_filter_misled_by_biased_gnss():
    assert _biased_gnss_then_fixes(True) < 1.0
    assert _biased_gnss_then_fixes(False) > 5.0  # the control: without the reset every fix is gated


def test_predictor_yaw_sigma_is_large_until_the_track_gives_the_heading():
    """Before the GNSS track is long enough the prior's yaw sigma says 'unknown' (the pipeline then aligns
    the heading from the track); once it is, the sigma is small and the heading right within it."""
    heading = np.deg2rad(60.0)
    R = np.array([[np.cos(heading), -np.sin(heading)], [np.sin(heading), np.cos(heading)]])

    def truth(t):
        return body_pose_from_heading(np.r_[R @ np.array([8.0 * t, 0.0]), 0.0], heading)

    p = CausalPredictor(T_BODY_CAM, LEVER, FusionConfig())
    rng = np.random.default_rng(0)
    sig = []
    for t in np.arange(0.0, 8.0, 0.2):
        p.add_gnss(GnssFix(float(t), truth(t)[:3, 3] + rng.normal(0, 1.0, 3), np.full(3, 1.5)))
        T, cov = p.predict(float(t) + 0.1)
        yaw = np.arctan2(T[1, 0], T[0, 0])
        sig.append((t, np.sqrt(cov[2, 2]), abs(np.angle(np.exp(1j * (yaw - heading))))))
    early = [s for t, s, _ in sig if t < 1.0]  # < 8 m of track
    assert min(early) > np.deg2rad(15.0)
    t, s, err = sig[-1]
    assert s < np.deg2rad(15.0) and err < 3 * s, (np.rad2deg(s), np.rad2deg(err))


def _nlos_episode(confirms: bool) -> float:
    """GNSS at 5 Hz and good map fixes at 2 Hz; then 1.2 s of GNSS 30 m off claiming 1 m (an NLOS episode):
    the worst distance of the filter from the truth during and after it."""
    cfg = FusionConfig.model_validate({"ekf": {"map_fix_confirms": confirms},
                                       "map_fix": {"gnss_check": {"enabled": False}}})
    p = CausalPredictor(T_BODY_CAM, LEVER, cfg)
    rng = np.random.default_rng(1)
    worst = 0.0
    for k in range(100):  # 20 s
        t = 0.2 * k
        if k % 5 in (0, 3) and t >= 4.0:  # about 2 Hz
            p.add_map_fix(MapFix(t, _truth(t) @ T_BODY_CAM, np.diag([1e-6] * 3 + [1e-2] * 3)))
        offset = np.array([-20.0, -22.0, -13.0]) if 12.0 <= t < 13.2 else rng.normal(0, 1.0, 3)
        p.add_gnss(GnssFix(t + 0.01, _truth(t + 0.01)[:3, 3] + offset, np.ones(3)))
        if t >= 12.0:
            T_pred, _ = p.predict(t + 0.1)
            worst = max(worst, float(np.linalg.norm(T_pred[:3, 3] - _truth(t + 0.1)[:3, 3])))
    return worst


def test_an_nlos_episode_between_map_fixes_is_not_taken_for_a_lock_out():
    """Map fixes accepted during the episode confirm the state, so the GNSS rejections are outliers; the
    control (map_fix_confirms off) takes the episode after four rejections and is pulled metres away."""
    assert _nlos_episode(True) < 1.5  # the normal GNSS noise between map fixes alone reaches 0.7 m here
    assert _nlos_episode(False) > 5.0
