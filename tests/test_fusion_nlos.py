"""A long NLOS run of GNSS (tens of metres off, each fix claiming its usual sigma) must not carry the smoothers
away: they leave out the fixes the causal filter's innovation gate refuses (fusion.smoothers_gate_gnss)."""

from __future__ import annotations

import numpy as np
import pytest

from fusionloc.fusion import FusionConfig, gnss_accepted_by_filter, run_estimator
from fusionloc.fusion.simulate import errors, simulate_drive, simulate_gnss, simulate_map_fixes, simulate_trajectory
from fusionloc.geometry import R_BODY_CAM_FORWARD, make_T
from fusionloc.types import GnssFix

T_BODY_CAM = make_T(R_BODY_CAM_FORWARD, np.array([1.6, 0.0, 1.4]))
LEVER = np.array([0.4, 0.0, 1.7])


@pytest.fixture(scope="module")
def nlos_drive():
    """15 s at 2 Hz, GNSS of 1.5 m sigma whose second half sits 40 m south, LoD2 fixes on half the frames."""
    ref = simulate_trajectory(30, rate_hz=2.0, seed=1)
    gnss = simulate_gnss(ref, LEVER, seed=1, sigma_h=1.5, sigma_v=2.4)
    mid = ref.t[len(ref.t) // 2]
    gnss = [GnssFix(g.t, g.position - np.array([0.0, 40.0, 0.0]) if g.t > mid else g.position, g.sigma)
            for g in gnss]
    fixes = simulate_map_fixes(ref, T_BODY_CAM, lod=2, seed=1, availability=0.5)
    return ref, gnss, fixes, mid


def _worst(name: str, drive, cfg: FusionConfig) -> float:
    """The largest horizontal error over the NLOS run (m)."""
    ref, gnss, fixes, mid = drive
    h = errors(run_estimator(name, ref.t, gnss, fixes, T_BODY_CAM, LEVER, cfg), ref)["h"]
    return float(h[ref.t > mid].max())


def test_the_filter_refuses_exactly_the_nlos_run(nlos_drive):
    ref, gnss, fixes, mid = nlos_drive
    kept = {id(g) for g in gnss_accepted_by_filter(ref.t, gnss, fixes, T_BODY_CAM, LEVER, FusionConfig())}
    assert all(id(g) in kept for g in gnss if g.t <= mid)  # the clean half stays
    assert sum(id(g) in kept for g in gnss if g.t > mid) <= 3  # the run goes, but for a lock-out reset or so


@pytest.mark.parametrize("name", ["batch", "isam2"])
def test_smoothers_do_not_follow_an_nlos_run(nlos_drive, name):
    assert _worst(name, nlos_drive, FusionConfig()) < 2.0


def test_without_the_gate_the_batch_follows_the_run(nlos_drive):
    """The control: the same drive with every GNSS fix in the graph ends tens of metres off."""
    assert _worst("batch", nlos_drive, FusionConfig(smoothers_gate_gnss=False)) > 20.0


def test_a_drive_without_nlos_keeps_every_gnss_fix():
    d = simulate_drive(frames=60, seed=2, lod=2)
    kept = gnss_accepted_by_filter(d.frame_times, d.gnss, d.map_fixes, d.T_body_cam, d.lever_arm, FusionConfig())
    assert len(kept) == len(d.gnss)


def test_isam2_takes_gnss_again_after_a_refused_run_longer_than_its_lag():
    """The filter refuses 10 s of a 40 m run and then, reset, takes the rest: iSAM2's bias chain restarts where
    its last bias has left the window (it used to ask for a marginalised bias and fail)."""
    d = simulate_drive(frames=120, seed=0, lod=2)
    mid = d.frame_times[60]
    gnss = [GnssFix(g.t, g.position - np.array([0.0, 40.0, 0.0]) if g.t > mid else g.position, g.sigma)
            for g in d.gnss]
    h = errors(run_estimator("isam2", d.frame_times, gnss, d.map_fixes, d.T_body_cam, d.lever_arm), d.reference)["h"]
    assert np.median(h) < 1.0
