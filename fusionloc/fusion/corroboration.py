"""Map fixes are used only where neighbouring fixes confirm them.

A confident wrong fix, taken alone, moves a whole stretch of the drive: the GNSS bias states absorb its error,
and the GNSS cannot refuse it where its own sigma is metres.  Two fixes a few seconds apart, though, must agree
on the motion between them as the GNSS track measures it (the multipath bias cancels in the difference over
seconds; the white noise and the bias's decorrelation do not); two fixes in wrong basins rarely agree, three
more rarely still.  A fix that fewer than ``min_confirmations`` neighbours within the window confirm is left
out: where no fix is confirmed the drive ends at GNSS alone.
"""

from __future__ import annotations

import numpy as np
from scipy.stats import chi2

from fusionloc.fusion.config import FusionConfig
from fusionloc.measurements import GnssMeasurement, MapFixMeasurement


def unconfirmed_fixes(fixes: list[MapFixMeasurement], gnss: list[GnssMeasurement], cfg: FusionConfig,
                      lookahead_s: float = 0.0, gnss_times: np.ndarray | None = None,
                      tracks: list | None = None) -> np.ndarray:
    """(N,) bool: the fixes that no neighbour confirms.  ``fixes`` sorted by time, as they enter (after the
    GNSS check's scaling); ``gnss`` sorted by time.  Causal by default: a fix is confirmed only by an earlier
    one; with ``lookahead_s`` also by those up to that many seconds later (a smoother's lag; inf offline).
    A fix without recent GNSS cannot be tested and is kept.  ``gnss_times``, ``tracks`` (``gnss_track_at`` at
    each fix with the GNSS check's window): when the caller has them."""
    from fusionloc.fusion.common import gnss_track_at

    cc, gc, bias = cfg.map_fix.corroboration, cfg.map_fix.gnss_check, cfg.gnss.bias
    n = len(fixes)
    out = np.zeros(n, bool)
    if not cc.enabled or not gnss or n == 0:
        return out
    lever = gnss[0].lever_arm
    t = np.array([m.t for m in fixes])
    antenna, cov = [], []
    for m in fixes:
        T = m.body_pose()
        antenna.append((T[:3, 3] + T[:3, :3] @ lever)[:2])
        cov.append(m.body_position_cov()[:2, :2])
    if tracks is None:
        if gnss_times is None:
            gnss_times = np.array([g.t for g in gnss])
        tracks = [gnss_track_at(ti, gnss, gc.window_s, gc.max_age_s, gnss_times) for ti in t]
    q = float(chi2.ppf(cc.probability, 2))
    for i in range(n):
        if tracks[i] is None:
            continue
        zi, si = tracks[i]
        lo = int(np.searchsorted(t, t[i] - cc.window_s, side="left"))
        hi = int(np.searchsorted(t, t[i] + min(cc.window_s, lookahead_s), side="right"))
        confirmations = 0
        for j in range(lo, hi):
            if j == i or tracks[j] is None:
                continue
            zj, sj = tracks[j]
            decorrelated = 1.0 - np.exp(-abs(t[i] - t[j]) / bias.tau_s)
            white = (1 - bias.fraction) + bias.fraction * decorrelated  # the share that does not cancel
            var_rel = white * (si[:2] ** 2 + sj[:2] ** 2) + 2 * gc.motion_sigma_m ** 2
            e = (antenna[i] - antenna[j]) - (zi[:2] - zj[:2])
            if float(e @ np.linalg.solve(cov[i] + cov[j] + np.diag(var_rel), e)) <= q:
                confirmations += 1
                if confirmations >= cc.min_confirmations:
                    break
        out[i] = confirmations < cc.min_confirmations
    return out
