"""What every estimator shares: the timeline of states, the plug-ins built from the records, the
GNSS-only track and the initial guess."""

from __future__ import annotations

import functools
import logging
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import cast

import numpy as np
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from fusionloc.errors import InputError
from fusionloc.fusion.config import FusionConfig, RobustConfig
from fusionloc.geometry import make_T
from fusionloc.measurements import (
    GNSS,
    MAP_FIX,
    GnssMeasurement,
    MapFixMeasurement,
    Measurement,
    NonHolonomic,
    State,
    StatePrior,
    Upright,
)
from fusionloc.measurements.compass import COMPASS, CompassHeading
from fusionloc.types import CompassFix, GnssFix, MapFix

log = logging.getLogger("fusionloc.fusion")


def gnss_of(ms: Iterable[Measurement]) -> list[GnssMeasurement]:
    """The measurements of kind GNSS (they carry a position z and the lever arm)."""
    return [cast(GnssMeasurement, m) for m in ms if m.kind == GNSS]


def map_fixes_of(ms: Iterable[Measurement]) -> list[MapFixMeasurement]:
    """The measurements of kind MAP_FIX (they carry a body pose)."""
    return [cast(MapFixMeasurement, m) for m in ms if m.kind == MAP_FIX]


@dataclass
class Timeline:
    """States at the union of frame and measurement times (merged within ``tol``).

    times: (M,) sorted state times; frame_state: (N,) the state of each frame time;
    measurements[m]: the unary plug-ins attached to state m.
    """

    times: np.ndarray
    frame_state: np.ndarray
    measurements: list[list[Measurement]] = field(default_factory=list)


_HUBER = RobustConfig(kernel="huber", parameter=1.345)


def has_cauchy(tl: Timeline) -> bool:
    """Whether any measurement has the redescending Cauchy kernel (its solve wants a convex warm start)."""
    return any(m.robust is not None and m.robust.kernel == "cauchy" for ms in tl.measurements for m in ms)


def convex_kernels(tl: Timeline) -> Timeline:
    """The same timeline with every Cauchy kernel replaced by Huber (the convex warm start)."""
    per = [[m.with_noise(robust=_HUBER) if m.robust is not None and m.robust.kernel == "cauchy" else m
            for m in ms] for ms in tl.measurements]
    return Timeline(tl.times, tl.frame_state, per)


def gnss_track_at(t: float, gnss: list[GnssMeasurement], window_s: float, max_age_s: float,
                  times: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray] | None:
    """Causal GNSS antenna position at t: the robust track fit (``fusionloc.prior.fit_track``) of the fixes in
    [t - window_s, t], evaluated at t; with its per-axis sigma (the mean reported sigma of the fixes it kept:
    the multipath bias does not average out over a second).  None when there is no recent fix, or when the
    fit keeps under 3/4 of them (an outlier run as long as the clean track: which one is right, GNSS cannot
    say).  ``gnss`` sorted by time; ``times``: their times, when the caller has them (a drive's worth of
    fixes is too long to list for every map fix)."""
    from fusionloc.prior import fit_track

    ts = np.array([g.t for g in gnss]) if times is None else times
    hi = int(np.searchsorted(ts, t + 1e-9, side="right"))
    if hi == 0 or t - ts[hi - 1] > max_age_s:
        return None
    lo = int(np.searchsorted(ts, t - window_s, side="left"))
    near = [GnssFix(g.t, g.z, np.sqrt(np.diag(g.R))) for g in gnss[lo:hi]]
    fit = fit_track(near, t, t - window_s) if len(near) >= 3 else None
    if fit is None:
        return near[-1].position, near[-1].sigma
    if fit.inliers.mean() < 0.75:
        return None
    kept = [g for g, ok in zip(near, fit.inliers) if ok]
    return np.r_[fit.position, kept[-1].position[2]], np.mean([g.sigma for g in kept], axis=0)


@functools.lru_cache(maxsize=64)
def _chi2_quantile(probability: float, dof: int) -> float:
    """scipy's quantile costs a millisecond a call, and each map fix asks for the same one."""
    return float(chi2.ppf(probability, dof))


_UNSET: object = object()


def check_map_fix_against_gnss(m: MapFixMeasurement, gnss: list[GnssMeasurement], cfg: FusionConfig,
                               gnss_times: np.ndarray | None = None, track: object = _UNSET) -> float:
    """The noise scale (>= 1) that makes ``m``'s body position agree with the causal GNSS track at the
    configured chi-square probability (horizontal); 1: consistent or no recent GNSS.  Apply it with
    ``m.with_noise(scale)``.  ``track``: ``gnss_track_at`` at m.t with the check's window, when the caller has
    it."""
    gc = cfg.map_fix.gnss_check
    if not gc.enabled or not gnss:
        return 1.0
    at = gnss_track_at(m.t, gnss, gc.window_s, gc.max_age_s, gnss_times) if track is _UNSET else track
    if at is None:
        return 1.0
    z, sig = at
    T = m.body_pose()
    d = (T[:3, 3] + T[:3, :3] @ gnss[0].lever_arm - z)[:2]
    Sg = np.diag(sig[:2] ** 2 + gc.motion_sigma_m ** 2)
    Sf = m.body_position_cov()[:2, :2]
    q = _chi2_quantile(gc.probability, 2)

    def d2(s):
        return float(d @ np.linalg.solve(Sg + s * Sf, d))

    if d2(1.0) <= q:
        return 1.0
    lo, hi = 0.0, np.log(gc.max_scale)  # d2 falls with s: bisect log s
    if d2(gc.max_scale) > q:
        s = gc.max_scale
    else:
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if d2(np.exp(mid)) > q else (lo, mid)
        s = float(np.exp(hi))
    return s


def timeline_for(frame_times: np.ndarray, measurements: list[Measurement], cfg: FusionConfig) -> Timeline:
    """build_timeline with the configured pseudo-measurements."""
    return build_timeline(frame_times, measurements, cfg.time_tolerance, cfg.motion.nonholonomic_sigma,
                          tuple(np.deg2rad(cfg.motion.upright_sigma_deg)))


@dataclass
class Screened:
    """The usable records as plug-ins: GNSS sorted by time (and its times), the map fixes sorted by time after
    the GNSS check's scaling, with the causal GNSS track at each fix (None where there is no recent GNSS)."""

    gnss: list[GnssMeasurement]
    gnss_times: np.ndarray
    fixes: list[MapFixMeasurement]
    tracks: list
    skipped: int


def screen_records(gnss: list[GnssFix], map_fixes: list[MapFix], T_body_cam: np.ndarray, lever_arm: np.ndarray,
                   cfg: FusionConfig) -> Screened:
    """GNSS fixes and map fixes as plug-ins; a record with non-finite values or a covariance that is not
    positive definite (after the floors and model errors) is skipped, a map fix that disagrees with the GNSS
    track is inflated (``check_map_fix_against_gnss``)."""
    out: list[GnssMeasurement] = []
    skipped = 0
    for g in gnss:
        if np.all(np.isfinite(g.position)) and np.all(np.isfinite(g.sigma)):
            m = GnssMeasurement(g, lever_arm, cfg.gnss)
            if np.all(np.diag(m.R) > 0):
                out.append(m)
                continue
        skipped += 1
    g_sorted = sorted(out, key=lambda m: m.t)
    g_times = np.array([m.t for m in g_sorted])
    from fusionloc.fusion.corroboration import gnss_tracks_at, map_fix_noise_scales

    gc = cfg.map_fix.gnss_check
    usable = []
    for f in map_fixes:
        if f.ok and np.all(np.isfinite(f.T_world_cam)) and np.all(np.isfinite(f.cov)):
            m = MapFixMeasurement(f, T_body_cam, cfg.map_fix)
            try:
                np.linalg.cholesky(m.R)
            except np.linalg.LinAlgError:
                skipped += 1
                continue
            usable.append(m)
            continue
        skipped += 1
    # all fixes at once (check_map_fix_against_gnss's answer): one fit a fix costs more than the smoother
    tracks = gnss_tracks_at(np.array([m.t for m in usable]), g_sorted, gc.window_s, gc.max_age_s, g_times)
    scales = map_fix_noise_scales(usable, tracks, lever_arm, cfg) if g_sorted else np.ones(len(usable))
    pairs = [(m.with_noise(float(s)), tr) for m, s, tr in zip(usable, scales, tracks)]
    pairs.sort(key=lambda p: p[0].t)
    return Screened(g_sorted, g_times, [p[0] for p in pairs], [p[1] for p in pairs], skipped)


def build_measurements(gnss: list[GnssFix], map_fixes: list[MapFix], T_body_cam: np.ndarray,
                       lever_arm: np.ndarray, cfg: FusionConfig, lookahead_s: float = 0.0,
                       course_gnss: list[GnssFix] | None = None, course_lookahead_s: float | None = None,
                       compass: Sequence[CompassFix] = ()) -> list[Measurement]:
    """The plug-ins of the usable records (``screen_records``: skipped ones with a log line); a fix whose yaw
    contradicts the GNSS course is inflated (``course_noise_scales`` on ``course_gnss``, default ``gnss``, up
    to ``course_lookahead_s`` after it, default ``lookahead_s``); a map fix that too few neighbours confirm is
    left out (``unconfirmed_fixes``: earlier fixes, and those up to ``lookahead_s`` later); the photos'
    ``compass`` headings join as they are (with ``cfg.compass.enabled``)."""
    from fusionloc.fusion.corroboration import unconfirmed_fixes

    sc = screen_records(gnss, map_fixes, T_body_cam, lever_arm, cfg)
    if sc.skipped:
        log.warning("fusion: %d GNSS/map-fix records left out (non-finite or singular covariance)", sc.skipped)
    fixes, inflated = against_course(sc, course_gnss, lever_arm, cfg,
                                     lookahead_s if course_lookahead_s is None else course_lookahead_s)
    if inflated:
        log.debug("fusion: %d of %d map fixes inflated: their yaw contradicts the GNSS course", inflated, len(fixes))
    unconfirmed = unconfirmed_fixes(fixes, sc.gnss, cfg, lookahead_s, gnss_times=sc.gnss_times, tracks=sc.tracks)
    if unconfirmed.any():
        log.debug("fusion: %d of %d map fixes left out: too few neighbouring fixes confirm them",
                 int(unconfirmed.sum()), len(fixes))
    headings = [CompassHeading(c, T_body_cam, cfg.compass) for c in compass
                if cfg.compass.enabled and np.isfinite(c.heading_deg)]
    return [*sc.gnss, *(m for m, u in zip(fixes, unconfirmed) if not u), *headings]


def against_course(sc: Screened, course_gnss: list[GnssFix] | None, lever_arm: np.ndarray, cfg: FusionConfig,
                   lookahead_s: float) -> tuple[list[MapFixMeasurement], int]:
    """``sc``'s fixes with ``course_noise_scales`` applied (the course from ``course_gnss``, None: ``sc``'s
    GNSS), and how many it inflated."""
    from fusionloc.fusion.corroboration import course_noise_scales

    g, g_times = sc.gnss, sc.gnss_times
    if course_gnss is not None:
        g = sorted((GnssMeasurement(f, lever_arm, cfg.gnss) for f in course_gnss
                    if np.all(np.isfinite(f.position)) and np.all(np.isfinite(f.sigma))), key=lambda m: m.t)
        g_times = np.array([m.t for m in g])
    scales = course_noise_scales(sc.fixes, g, cfg, lookahead_s, g_times)
    return [m.with_noise(float(s)) if s > 1 else m for m, s in zip(sc.fixes, scales)], int((scales > 1).sum())


def build_timeline(frame_times: np.ndarray, measurements: list[Measurement], tol: float,
                   nonholonomic_sigma: float = 0.0, upright_sigma: tuple[float, float] | None = None
                   ) -> Timeline:
    """States at frame and measurement times; with ``nonholonomic_sigma`` > 0 (m/s) every state also gets
    the no-side-slip pseudo-measurement, with ``upright_sigma`` (roll, pitch in rad; roll > 0) the
    level-car one."""
    frame_times = np.asarray(frame_times, float)
    if frame_times.ndim != 1 or len(frame_times) == 0:
        raise InputError("frame_times", "need a non-empty 1-d array of frame times")
    cand = np.sort(np.concatenate([frame_times, [m.t for m in measurements]]))
    times = [cand[0]]
    for t in cand[1:]:
        if t - times[-1] > tol:
            times.append(t)
    times = np.array(times)

    def nearest(t: np.ndarray) -> np.ndarray:  # every t at once: a day-long drive has 10^5 of them
        if len(times) == 1:
            return np.zeros(len(t), int)
        i = np.clip(np.searchsorted(times, t), 1, len(times) - 1)
        return i - (np.abs(times[i - 1] - t) <= np.abs(times[i] - t))

    # measurements snap to the nearest state; prefer a frame's state when within tol of it
    frame_state = nearest(frame_times).astype(int)
    per = [[] for _ in times]
    in_order = sorted(measurements, key=lambda m: m.t)
    for m, i in zip(in_order, nearest(np.array([m.t for m in in_order], float)).tolist()):
        per[i].append(m)
    for t, ms in zip(times, per):
        if nonholonomic_sigma > 0:
            ms.append(NonHolonomic(t, nonholonomic_sigma))
        if upright_sigma is not None and upright_sigma[0] > 0:
            ms.append(Upright(t, *upright_sigma))
    return Timeline(times, frame_state, per)


def track_headings(t: np.ndarray, xy: np.ndarray, window_s: float = 6.0) -> np.ndarray:
    """Yaw (rad, from east counter-clockwise) of a noisy track: the slope of a line fitted over +-window
    (moving least squares from cumulative sums, O(N))."""
    t = np.asarray(t, float) - float(t[0])
    n = len(t)
    if n < 2:
        return np.zeros(n)
    lo = np.searchsorted(t, t - window_s, side="left")
    hi = np.searchsorted(t, t + window_s, side="right")
    few = hi - lo < 2  # widen to the two nearest fixes
    lo[few] = np.clip(np.arange(n)[few] - 1, 0, n - 2)
    hi[few] = lo[few] + 2

    def csum(a):
        return np.concatenate([np.zeros((1,) + a.shape[1:]), np.cumsum(a, axis=0)])

    St, Stt = csum(t), csum(t * t)
    Sx, Stx = csum(xy), csum(t[:, None] * xy)
    cnt = (hi - lo).astype(float)
    st, stt = St[hi] - St[lo], Stt[hi] - Stt[lo]
    sx, stx = Sx[hi] - Sx[lo], Stx[hi] - Stx[lo]
    den = cnt * stt - st * st
    vel = (cnt[:, None] * stx - st[:, None] * sx) / np.where(den > 1e-12, den, np.inf)[:, None]
    speed = np.hypot(vel[:, 0], vel[:, 1])
    yaw = np.arctan2(vel[:, 1], vel[:, 0])
    ok = speed > 1e-6
    if not ok.any():
        return np.zeros(n)
    yaw = np.interp(np.arange(n), np.flatnonzero(ok), np.unwrap(yaw[ok]))  # standing still: keep the last
    return yaw


def gnss_only_states(times: np.ndarray, gnss: list[GnssMeasurement], window_s: float = 6.0
                     ) -> tuple[list[State], np.ndarray]:
    """Body states from GNSS alone: antenna positions interpolated at ``times``, yaw from the track,
    the lever arm removed.  Returns (states, antenna sigma (M,3) interpolated)."""
    g = sorted(gnss, key=lambda m: m.t)
    if not g:
        raise InputError("gnss", "no GNSS fixes to build a trajectory from")
    gt = np.array([m.t for m in g])
    gz = np.array([m.z for m in g])
    gs = np.array([np.sqrt(np.diag(m.R)) for m in g])
    yaw_g = track_headings(gt, gz[:, :2], window_s)
    pos = np.column_stack([np.interp(times, gt, gz[:, k]) for k in range(3)])
    sig = np.column_stack([np.interp(times, gt, gs[:, k]) for k in range(3)])
    yaw = np.interp(times, gt, yaw_g)
    speed = np.hypot(*np.gradient(gz[:, :2], gt, axis=0).T) if len(g) > 1 else np.zeros(1)
    speed_t = np.interp(times, gt, speed) if len(g) > 1 else np.zeros(len(times))
    Rs = Rotation.from_euler("z", np.asarray(yaw, float)[:, None]).as_matrix().reshape(-1, 3, 3)
    body = pos - Rs @ g[0].lever_arm
    states = [State(make_T(Rs[k], body[k]), np.array([speed_t[k], 0.0, 0.0])) for k in range(len(times))]
    return states, sig


def initial_states(tl: Timeline, cfg: FusionConfig, outlier_gate_m: float = 3.0) -> list[State]:
    """Initial guess for the batch smoother: map-fix body poses (after a running-median outlier check)
    interpolated between fixes, GNSS where there are none; body velocity from the positions."""
    from fusionloc.geometry import interpolate_poses

    gnss = gnss_of(m for ms in tl.measurements for m in ms)
    fixes = [(i, m) for i, ms in enumerate(tl.measurements) for m in map_fixes_of(ms)]
    M = len(tl.times)
    if gnss:
        states, _ = gnss_only_states(tl.times, gnss)
        poses = np.array([s.T for s in states])
    else:
        poses = np.tile(np.eye(4), (M, 1, 1))
    if len(fixes) >= 1:
        idx = np.array([i for i, _ in fixes])
        P = np.array([m.body_pose() for _, m in fixes])
        keep = np.ones(len(P), bool)
        if len(P) >= 5:
            for j in range(len(P)):
                lo, hi = max(0, j - 3), min(len(P), j + 4)
                med = np.median(P[lo:hi, :3, 3], axis=0)
                keep[j] = np.linalg.norm(P[j, :3, 3] - med) < outlier_gate_m
        if keep.sum() >= 1:
            idx, P = idx[keep], P[keep]
            _, first = np.unique(idx, return_index=True)
            idx, P = idx[first], P[first]
            inside = (tl.times >= tl.times[idx[0]]) & (tl.times <= tl.times[idx[-1]])
            if not gnss:
                inside[:] = True  # nothing better outside the fixes: hold the end poses
            poses[inside] = interpolate_poses(tl.times[idx], P, tl.times[inside])
    pos = poses[:, :3, 3]
    vel_w = np.gradient(pos, tl.times, axis=0) if M > 1 else np.zeros((1, 3))
    yaw = np.unwrap(np.arctan2(poses[:, 1, 0], poses[:, 0, 0]))
    yaw_rate = np.gradient(yaw, tl.times) if M > 1 else np.zeros(1)
    return [State(poses[k], poses[k, :3, :3].T @ vel_w[k], np.array([0.0, 0.0, yaw_rate[k]]))
            for k in range(M)]


class CausalInitializer:
    """Decides, from the measurements seen so far, when a causal estimator can start and from what.

    A map fix gives the whole pose at once.  GNSS alone gives the heading only once the track is long
    enough (``min_span_m`` and 4 sigma), or with a photo's compass at once; until then ``fallback`` reports
    the latest GNSS position with an unknown heading (its covariance says so)."""

    def __init__(self, cfg: FusionConfig, min_span_m: float = 20.0):
        self.cfg = cfg
        self.min_span_m = min_span_m
        self.gnss: list[GnssMeasurement] = []
        self._prior_cov = None
        self._last_yaw = 0.0

    def feed(self, t: float, ms: list[Measurement]) -> State | None:
        self.gnss += gnss_of(ms)
        v_body = np.zeros(3)
        yaw, span, dt = self._track()
        if dt > 0:
            v_body[0] = span / dt
        mf = next(iter(map_fixes_of(ms)), None)
        if mf is not None:
            s = StatePrior.weak(t, State(np.eye(4), np.zeros(3)), self.cfg.motion).R
            self._prior_cov = s
            return State(mf.body_pose(), v_body)
        sig_h = float(np.sqrt(np.diag(self.gnss[-1].R)[:2].mean())) if self.gnss else 0.0
        if yaw is not None:
            sy = np.arctan2(2 * sig_h, span)
        else:
            compass = next((m for m in ms if m.kind == COMPASS), None)
            if compass is None or not self.gnss:
                return None
            yaw, sy = compass.body_yaw, compass.sigma
            v_body = np.zeros(3)  # a track too short for a heading says nothing of the speed either
        R = Rotation.from_euler("z", yaw).as_matrix()
        p = self.gnss[-1].body_position(R)
        mc = self.cfg.motion
        sd = np.r_[np.deg2rad(5.0), np.deg2rad(5.0), sy, 2 * np.sqrt(np.diag(self.gnss[-1].R)),
                   np.maximum(mc.first_velocity_sigma * np.asarray(mc.accel_axis_scale), 0.5),
                   np.deg2rad(mc.first_rate_sigma_deg) * np.asarray(mc.angular_axis_scale)]
        self._prior_cov = np.diag(sd ** 2)
        return State(make_T(R, p), v_body)

    def _track(self):
        """(yaw or None, span m, dt s) from the first to the latest GNSS fix."""
        if len(self.gnss) < 2:
            return None, 0.0, 0.0
        d = self.gnss[-1].z[:2] - self.gnss[0].z[:2]
        span = float(np.hypot(*d))
        dt = self.gnss[-1].t - self.gnss[0].t
        sig_h = float(np.sqrt(np.diag(self.gnss[-1].R)[:2].mean()))
        if span < max(self.min_span_m, 4 * sig_h):
            return None, span, dt
        self._last_yaw = float(np.arctan2(d[1], d[0]))
        return self._last_yaw, span, dt

    def prior_cov(self) -> np.ndarray:
        return self._prior_cov

    def fallback(self, t: float) -> tuple[State, np.ndarray]:
        """The best guess before the start: latest GNSS position, heading unknown."""
        cov = np.diag(np.r_[np.full(3, np.pi ** 2), np.full(3, 1e6)])
        if not self.gnss:
            return State(np.eye(4), np.zeros(3)), cov
        yaw = self._last_yaw
        if len(self.gnss) >= 2:  # a short track still beats a fixed guess once it exceeds the noise
            d = self.gnss[-1].z[:2] - self.gnss[0].z[:2]
            if np.hypot(*d) > 2 * np.sqrt(np.diag(self.gnss[-1].R)[:2].mean()):
                yaw = float(np.arctan2(d[1], d[0]))
        R = Rotation.from_euler("z", yaw).as_matrix()
        g = self.gnss[-1]
        lever = float(np.linalg.norm(g.lever_arm))
        cov[3:, 3:] = R.T @ (g.R + np.eye(3) * lever ** 2) @ R
        return State(make_T(R, g.body_position(R)), np.zeros(3)), cov
