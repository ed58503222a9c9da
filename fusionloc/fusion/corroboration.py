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
                      tracks: list | None = None, chunk: int = 8192) -> np.ndarray:
    """(N,) bool: the fixes that no neighbour confirms.  ``fixes`` sorted by time, as they enter (after the
    GNSS check's scaling); ``gnss`` sorted by time.  Causal by default: a fix is confirmed only by an earlier
    one; with ``lookahead_s`` also by those up to that many seconds later (a smoother's lag; inf offline).
    A fix without recent GNSS cannot be tested and is kept.  ``gnss_times``, ``tracks`` (``gnss_track_at`` at
    each fix with the GNSS check's window): when the caller has them."""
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
        tracks = gnss_tracks_at(t, gnss, gc.window_s, gc.max_age_s, gnss_times)
    q = float(chi2.ppf(cc.probability, 2))
    have = np.array([tr is not None for tr in tracks])
    z = np.array([tr[0][:2] if tr is not None else np.zeros(2) for tr in tracks], float)
    var = np.array([tr[1][:2] ** 2 if tr is not None else np.zeros(2) for tr in tracks], float)
    antenna, cov = np.array(antenna), np.array(cov)
    lo = np.searchsorted(t, t - cc.window_s, side="left")
    hi = np.searchsorted(t, t + min(cc.window_s, lookahead_s), side="right")
    confirmations = np.zeros(n, int)
    for first in range(0, n, chunk):  # every (fix, neighbour) pair at once, a chunk of fixes at a time
        rows = np.arange(first, min(first + chunk, n))
        counts = hi[rows] - lo[rows]
        i = np.repeat(rows, counts)
        j = lo[i] + np.arange(len(i)) - np.repeat(np.cumsum(counts) - counts, counts)
        pair = (i != j) & have[i] & have[j]
        i, j = i[pair], j[pair]
        decorrelated = 1.0 - np.exp(-np.abs(t[i] - t[j]) / bias.tau_s)
        white = (1 - bias.fraction) + bias.fraction * decorrelated  # the share that does not cancel
        var_rel = white[:, None] * (var[i] + var[j]) + 2 * gc.motion_sigma_m ** 2
        e = (antenna[i] - antenna[j]) - (z[i] - z[j])
        S = cov[i] + cov[j]
        a, b, c = S[:, 0, 0] + var_rel[:, 0], S[:, 0, 1], S[:, 1, 1] + var_rel[:, 1]
        d2 = (c * e[:, 0] ** 2 - 2 * b * e[:, 0] * e[:, 1] + a * e[:, 1] ** 2) / (a * c - b * b)  # 2x2 inverse
        confirmations += np.bincount(i[d2 <= q], minlength=n)
    out[:] = have & (confirmations < cc.min_confirmations)
    return out


_PAIRS_MAX = 400  # fit_track samples a subset above this many candidate pairs: those fixes take its own path


def gnss_tracks_at(times: np.ndarray, gnss: list[GnssMeasurement], window_s: float, max_age_s: float,
                   gnss_times: np.ndarray | None = None, chunk: int = 4096) -> list:
    """``gnss_track_at`` at each of ``times``, the robust line fits of all of them at once: the same MSAC
    start among the pairs of fixes, then the same Cauchy loss (each axis on its own, as scipy's least_squares
    sums it) minimised by reweighted least squares to its stationary point.  Why: one scipy fit a map fix
    costs milliseconds, which on a day-long drive outweighs the smoother itself."""
    from fusionloc.fusion.common import gnss_track_at
    from fusionloc.prior import INLIER_SIGMAS

    times = np.asarray(times, float)
    out: list = [None] * len(times)
    if not gnss or len(times) == 0:
        return out
    ts = np.array([g.t for g in gnss]) if gnss_times is None else np.asarray(gnss_times, float)
    z_all = np.array([g.z for g in gnss], float)
    sigma_all = np.sqrt(np.array([np.diag(g.R) for g in gnss], float))
    sig_h = np.maximum(np.sqrt(np.mean(sigma_all[:, :2] ** 2, axis=1)), 0.05)  # prior._horizontal_sigma, floored
    hi = np.searchsorted(ts, times + 1e-9, side="right")
    lo = np.searchsorted(ts, times - window_s, side="left")
    recent = (hi > 0) & (times - ts[np.maximum(hi - 1, 0)] <= max_age_s)
    count = np.where(recent, hi - lo, 0)
    for i in np.flatnonzero(recent & (count < 3)):
        out[i] = (z_all[hi[i] - 1], sigma_all[hi[i] - 1])
    for i in np.flatnonzero(recent & (count * (count - 1) // 2 > _PAIRS_MAX)):
        out[i] = gnss_track_at(float(times[i]), gnss, window_s, max_age_s, ts)
    for n in np.unique(count[recent & (count >= 3) & (count * (count - 1) // 2 <= _PAIRS_MAX)]):
        group = np.flatnonzero(recent & (count == n))
        for start in range(0, len(group), chunk):
            rows = group[start:start + chunk]
            idx = lo[rows, None] + np.arange(n)
            _fit_lines(out, rows, times[rows], ts[idx], z_all[idx], sigma_all[idx], sig_h[idx], INLIER_SIGMAS)
    return out


def _fit_lines(out: list, rows: np.ndarray, t: np.ndarray, tg: np.ndarray, z3: np.ndarray, sigma: np.ndarray,
               sig: np.ndarray, inlier_sigmas: float) -> None:
    """``fit_track`` (a line) of B windows of n fixes each: tg (B, n) times, z3 (B, n, 3), sigma (B, n, 3) the
    fixes' sigmas, sig (B, n) their floored horizontal sigma; writes ``gnss_track_at``'s answer to out[rows]."""
    coef_a, _, res, no_pair = _robust_lines(t, tg, z3[..., :2], sig, inlier_sigmas)
    inl = res / sig < inlier_sigmas
    for b, row in enumerate(rows):
        if no_pair[b] or inl[b].sum() < 2:  # fit_track has no fit: the latest fix
            out[row] = (z3[b, -1], sigma[b, -1])
        elif inl[b].mean() >= 0.75:
            kept = np.flatnonzero(inl[b])
            out[row] = (np.r_[coef_a[b], z3[b, kept[-1], 2]], sigma[b, kept].mean(axis=0))


def _robust_lines(t: np.ndarray, tg: np.ndarray, z: np.ndarray, sig: np.ndarray, inlier_sigmas: float,
                  max_iterations: int = 500) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The robust line (MSAC start, Cauchy IRLS) through each of B windows of n fixes: tg (B, n), z (B, n, 2),
    sig (B, n).  Returns the position at t (B, 2), the velocity (B, 2), the residual norms (B, n) and (B,)
    whether a window lacks two distinct times (no fit)."""
    tau = tg - t[:, None]
    n = tau.shape[1]
    pi, pj = np.triu_indices(n, 1)
    dt = tau[:, pj] - tau[:, pi]
    usable = np.abs(dt) > 1e-6
    v = (z[:, pj] - z[:, pi]) / np.where(usable, dt, 1.0)[..., None]  # (B, P, 2)
    a = z[:, pi] - v * tau[:, pi, None]
    r = np.linalg.norm(z[:, None] - a[:, :, None] - v[:, :, None] * tau[:, None, :, None], axis=3) / sig[:, None]
    cost = np.where(usable, (np.minimum(r, inlier_sigmas) ** 2).sum(axis=2), np.inf)
    best = np.argmin(cost, axis=1)
    B = np.arange(len(t))
    coef_a, coef_v = a[B, best], v[B, best]  # (B, 2): position at t and velocity, per axis
    w0 = 1.0 / sig ** 2
    for _ in range(max_iterations):  # each step lowers the Cauchy cost; its fixed point is the loss's minimum
        e = (z - coef_a[:, None] - coef_v[:, None] * tau[..., None]) / sig[..., None]
        w = w0[..., None] / (1.0 + e ** 2)  # (B, n, 2)
        s0, s1, s2 = w.sum(1), (w * tau[..., None]).sum(1), (w * tau[..., None] ** 2).sum(1)
        b0, b1 = (w * z).sum(1), (w * z * tau[..., None]).sum(1)
        det = s0 * s2 - s1 ** 2
        det = np.where(det > 0, det, 1.0)  # a window without two distinct times has no fit (no_pair below)
        new_a, new_v = (s2 * b0 - s1 * b1) / det, (s0 * b1 - s1 * b0) / det
        step = max(float(np.max(np.abs(new_a - coef_a))), float(np.max(np.abs(new_v - coef_v))))
        coef_a, coef_v = new_a, new_v
        if step < 1e-10:
            break
    res = np.linalg.norm(z - coef_a[:, None] - coef_v[:, None] * tau[..., None], axis=2)
    return coef_a, coef_v, res, ~usable.any(axis=1)


def map_fix_noise_scales(fixes: list[MapFixMeasurement], tracks: list, lever_arm: np.ndarray,
                         cfg: FusionConfig) -> np.ndarray:
    """``check_map_fix_against_gnss`` of every fix at once (the same bisection of log s, each step for all
    fixes), given ``tracks`` (``gnss_track_at`` at each fix, None: no recent GNSS, scale 1)."""
    gc = cfg.map_fix.gnss_check
    scales = np.ones(len(fixes))
    have = [i for i, tr in enumerate(tracks) if tr is not None]
    if not gc.enabled or not have:
        return scales
    poses = np.array([fixes[i].body_pose() for i in have])
    d = (poses[:, :3, 3] + poses[:, :3, :3] @ np.asarray(lever_arm, float) - np.array([tracks[i][0] for i in have]))
    d = d[:, :2]
    Sg = np.array([np.diag(tracks[i][1][:2] ** 2 + gc.motion_sigma_m ** 2) for i in have])
    Sf = np.array([fixes[i].body_position_cov()[:2, :2] for i in have])
    q = float(chi2.ppf(gc.probability, 2))

    def d2(s):  # d' (Sg + s Sf)^-1 d for each fix, s (H,)
        A = Sg + s[:, None, None] * Sf
        return (np.linalg.solve(A, d[..., None])[..., 0] * d).sum(axis=1)

    one = np.ones(len(have))
    out = np.ones(len(have))
    bad = d2(one) > q
    if bad.any():
        top = d2(np.full(len(have), gc.max_scale)) > q
        lo, hi = np.zeros(len(have)), np.full(len(have), np.log(gc.max_scale))
        for _ in range(40):  # d2 falls with s
            mid = 0.5 * (lo + hi)
            above = d2(np.exp(mid)) > q
            lo, hi = np.where(above, mid, lo), np.where(above, hi, mid)
        out = np.where(bad, np.where(top, gc.max_scale, np.exp(hi)), 1.0)
    scales[have] = out
    return scales


_COURSE_FIXES = 24  # a course window's fixes are thinned to this many, evenly: the candidate pairs grow as n^2


def gnss_courses_at(times: np.ndarray, gnss: list[GnssMeasurement], before_s: float, after_s: float,
                    gnss_times: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The course over ground (rad, from east counter-clockwise) at each of ``times`` and its variance (rad^2;
    inf where the GNSS cannot say): the robust line through the fixes in [t - before_s, t + after_s] points
    along the track at the fixes' mean time; the turn rate between the window's two halves carries it to t
    (a window cut short at one side lags in a turn).  Its variance: the line's direction's (the fixes'
    scatter over their time spread and the speed, as ``fit_track``'s), the rate's carried to t, and a
    quarter of what the squared turn exceeds the halves' noise (an unsteady turn bends the line).  ``gnss``
    sorted by time."""
    times = np.asarray(times, float)
    if not gnss or len(times) == 0:
        return np.zeros(len(times)), np.full(len(times), np.inf)
    ts = np.array([g.t for g in gnss]) if gnss_times is None else np.asarray(gnss_times, float)
    z = np.array([g.z[:2] for g in gnss], float)
    sig = np.maximum(np.sqrt(np.array([np.diag(g.R)[:2].mean() for g in gnss])), 0.05)
    lo = np.searchsorted(ts, times - before_s, side="left")
    hi = np.searchsorted(ts, times + after_s + 1e-9, side="right")
    mid = (lo + hi + 1) // 2  # halves of equal count, where the drive's ends cut the window short
    yaw, var, t_mean = _line_courses(times, ts, z, sig, lo, hi)
    yaw1, var1, t1 = _line_courses(times, ts, z, sig, lo, mid)
    yaw2, var2, t2 = _line_courses(times, ts, z, sig, mid, hi)
    turn = np.angle(np.exp(1j * (yaw2 - yaw1)))
    known = np.isfinite(var1 + var2) & (t2 > t1)  # halves too short to see a turn: no course
    lever = np.where(known, (times - t_mean) / np.where(known, t2 - t1, 1.0), 0.0)  # t from the mean, in spans
    yaw = yaw + turn * lever
    halves = np.where(known, var1 + var2, 0.0)
    var = np.where(known, var + halves * lever ** 2 + np.maximum(turn ** 2 - halves, 0.0) / 4.0, np.inf)
    return yaw, var


def _line_courses(times: np.ndarray, ts: np.ndarray, z: np.ndarray, sig: np.ndarray, lo: np.ndarray,
                  hi: np.ndarray, chunk: int = 256) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Direction (rad), its variance (inf: fewer than 3 fixes) and the fixes' mean time of the robust line
    through fixes lo:hi."""
    from fusionloc.prior import INLIER_SIGMAS

    yaw, var, t_mean = np.zeros(len(times)), np.full(len(times), np.inf), np.asarray(times, float).copy()
    count = hi - lo
    m_of = np.minimum(count, _COURSE_FIXES)
    for m in np.unique(m_of[count >= 3]):
        group = np.flatnonzero((count >= 3) & (m_of == m))
        for start in range(0, len(group), chunk):
            rows = group[start:start + chunk]
            idx = lo[rows, None] + np.rint(np.linspace(0.0, 1.0, m) * (count[rows, None] - 1)).astype(int)
            _, vel, res, no_pair = _robust_lines(times[rows], ts[idx], z[idx], sig[idx], INLIER_SIGMAS)
            # the scatter from the median residual (a 2-d normal's norm has median 1.1774 sigma), less the
            # line's 2 parameters an axis: robust to a few outliers, and honest where a run is incoherent
            scatter = np.median(res, axis=1) / 1.1774 * np.sqrt(m / max(m - 2, 1))
            s_eff = np.maximum(np.median(sig[idx], axis=1), scatter)
            t_mean[rows] = ts[idx].mean(axis=1)
            stt = np.maximum(((ts[idx] - t_mean[rows, None]) ** 2).sum(axis=1), 1e-12)
            speed, speed_sigma = np.hypot(vel[:, 0], vel[:, 1]), s_eff / np.sqrt(stt)
            yaw[rows] = np.arctan2(vel[:, 1], vel[:, 0])
            # slower than 3 sigma of its own speed the car may stand: a direction drawn from the noise
            known = ~no_pair & (speed > 3.0 * speed_sigma)
            var[rows] = np.where(known, np.arctan2(speed_sigma, speed) ** 2, np.inf)
    return yaw, var, t_mean


def course_noise_scales(fixes: list[MapFixMeasurement], gnss: list[GnssMeasurement], cfg: FusionConfig,
                        lookahead_s: float = 0.0, gnss_times: np.ndarray | None = None) -> np.ndarray:
    """(N,) the noise scale (>= 1) of each fix against the GNSS course around it (``gnss_courses_at`` over
    the check's window before the fix and up to ``lookahead_s`` after it): 1 where the yaw agrees at the
    configured chi-square probability or the course is unknown; else the scale that makes the fix's yaw
    variance cover its disagreement d (d^2 = course variance + scaled yaw variance).  Why not just to the
    gate: a fix in a wrong basin is not a noisy measurement of the truth, and inflated only to the quantile
    it still pulls a stretch where nothing else observes the heading.  A car reversing points against its
    course: the nearer of the two directions counts."""
    cc = cfg.map_fix.course_check
    scales = np.ones(len(fixes))
    if not cc.enabled or not gnss or not fixes:
        return scales
    t = np.array([m.t for m in fixes])
    course, var_c = gnss_courses_at(t, gnss, cc.window_s, min(cc.window_s, lookahead_s), gnss_times)
    var_c = var_c + np.deg2rad(cc.sigma_deg) ** 2
    psi, var_f = np.zeros(len(fixes)), np.zeros(len(fixes))
    for k, m in enumerate(fixes):
        R = m.body_pose()[:3, :3]
        Ad = m.C.AdjointMap()
        rot = R @ (Ad @ m.R @ Ad.T)[:3, :3] @ R.T  # the body rotation's covariance in world axes
        psi[k], var_f[k] = np.arctan2(R[1, 0], R[0, 0]), rot[2, 2]
    d = np.abs(np.angle(np.exp(1j * (psi - course))))
    d = np.minimum(d, np.pi - d)
    bad = np.isfinite(var_c) & (d ** 2 > float(chi2.ppf(cc.probability, 1)) * (var_c + var_f))
    scales[bad] = np.clip((d[bad] ** 2 - var_c[bad]) / var_f[bad], 1.0, cc.max_scale)
    return scales
