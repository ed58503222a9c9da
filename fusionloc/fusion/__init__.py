"""Estimators that fuse GNSS and map fixes: GNSS only, iterated EKF (causal), iSAM2 (fixed-lag smoother),
batch smoother.

``run_estimator`` gives body poses T_world_body at the frame times with covariances (N,6,6)
[rot, trans] (right perturbation); ``CausalPredictor`` gives the pipeline each frame's prior from what
was measured before it.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from fusionloc.errors import ConfigError, InputError
from fusionloc.fusion.common import (
    CausalInitializer,
    Timeline,
    against_course,
    build_measurements,
    build_timeline,
    check_map_fix_against_gnss,
    gnss_of,
    gnss_only_states,
    initial_states,
    map_fixes_of,
    screen_records,
    timeline_for,
)
from fusionloc.fusion.compiled import CompiledBatch, solve_batch_compiled
from fusionloc.fusion.config import FusionConfig
from fusionloc.fusion.corroboration import unconfirmed_fixes
from fusionloc.fusion.ekf import CausalEkf, IteratedEKF, run_ekf
from fusionloc.fusion.graph import GraphResult, solve_batch, solve_isam2
from fusionloc.fusion.screening import gnss_accepted_by_filter, inputs_digest, remember_refusals
from fusionloc.fusion.sparse import solve_batch_sparse
from fusionloc.fusion.variance import _correlation_factor as _correlation_factor  # the tests' import
from fusionloc.fusion.variance import rescale_by_residuals
from fusionloc.measurements import GnssMeasurement, MapFixMeasurement, Measurement
from fusionloc.types import CompassFix, GnssFix, MapFix, Trajectory

ESTIMATORS = ("gnss", "ekf", "isam2", "batch")

__all__ = ["ESTIMATORS", "FusionConfig", "run_estimator", "CausalPredictor", "calibrate_mount", "IteratedEKF",
           "CausalEkf", "solve_batch", "solve_batch_compiled", "solve_batch_sparse", "solve_isam2", "run_ekf",
           "GraphResult", "Timeline", "build_timeline", "build_measurements", "initial_states", "CausalInitializer",
           "check_map_fix_against_gnss", "gnss_accepted_by_filter", "lookahead_for", "map_fixes_left_out",
           "rescale_by_residuals", "timeline_for"]


def _track_yaw_sigma(times: np.ndarray, g: list[GnssMeasurement], window_s: float) -> np.ndarray:
    """Standard deviation (rad) of the track heading at ``times``: the slope of the line fitted over the
    fixes within +-window_s has variance sigma^2 / sum (t - mean t)^2 per axis, over the speed squared.
    sigma = the larger of the reported one and the fit's own scatter (receivers under-report in canyons);
    an ends-of-drive window is shorter and so less certain, which the sum says by itself.  In a turn the
    fitted line is off by up to half the heading change within the window (the two half-windows' lines
    measure it)."""
    gt = np.array([m.t for m in g])
    gz = np.array([m.z[:2] for m in g])
    gs = np.array([np.sqrt(np.diag(m.R)[:2].mean()) for m in g])
    out = np.full(len(times), np.pi / 2)
    for k, t in enumerate(times):
        sel = np.flatnonzero(np.abs(gt - t) <= window_s)
        if len(sel) < 3:
            continue
        tt = gt[sel] - gt[sel].mean()
        stt = float(tt @ tt)
        if stt < 1e-9:
            continue
        A = np.column_stack([np.ones(len(sel)), tt])
        coef, *_ = np.linalg.lstsq(A, gz[sel], rcond=None)
        resid = gz[sel] - A @ coef
        scatter = np.sqrt(np.sum(resid ** 2) / max(2 * (len(sel) - 2), 1))
        sig = max(float(gs[sel].mean()), float(scatter))
        speed = float(np.hypot(*coef[1]))
        var = np.arctan2(sig / np.sqrt(stt), speed) ** 2
        # in a turn the line's heading is off by up to half the turn within the window
        halves = [tt <= 0, tt >= 0]
        if all(h.sum() >= 3 for h in halves):
            yaws = []
            for h in halves:
                c, *_ = np.linalg.lstsq(A[h], gz[sel][h], rcond=None)
                yaws.append(np.arctan2(c[1, 1], c[1, 0]))
            turn = float(np.angle(np.exp(1j * (yaws[1] - yaws[0]))))
            var += max(turn ** 2 - 16.0 * var, 0.0) / 4.0  # less the halves' own noise (each ~8x var)
        out[k] = np.sqrt(var)
    return np.maximum(out, np.deg2rad(0.5))


def _gnss_only(frame_times, meas, window_s: float = 6.0) -> Trajectory:
    g = sorted(gnss_of(meas), key=lambda m: m.t)
    states, sig = gnss_only_states(frame_times, g, window_s)
    yaw_sig = _track_yaw_sigma(np.asarray(frame_times, float), g, window_s)
    poses = np.array([s.T for s in states])
    cov = np.zeros((len(states), 6, 6))
    lever = float(np.linalg.norm(g[0].lever_arm))
    for k, s in enumerate(states):
        R = s.T[:3, :3]
        cov[k, :3, :3] = np.diag([np.deg2rad(5.0) ** 2, np.deg2rad(5.0) ** 2, yaw_sig[k] ** 2])
        cov[k, 3:, 3:] = R.T @ np.diag(sig[k] ** 2 + lever ** 2 * yaw_sig[k] ** 2) @ R
    return Trajectory(np.asarray(frame_times, float), poses, cov, name="gnss")


def run_estimator(name: str, frame_times: np.ndarray, gnss: list[GnssFix], map_fixes: list[MapFix],
                  T_body_cam: np.ndarray, lever_arm: np.ndarray, cfg: FusionConfig | None = None,
                  compass: Sequence[CompassFix] = ()) -> Trajectory:
    """Body poses at ``frame_times`` from one estimator ('gnss', 'ekf', 'isam2', 'batch'); ``compass``: the
    photos' headings (fusionloc.datasets.compass), a measurement of every estimator but 'gnss'."""
    cfg = cfg or FusionConfig()
    if name not in ESTIMATORS:
        raise ConfigError(f"run.estimators: unknown estimator '{name}' (allowed: {', '.join(ESTIMATORS)})")
    frame_times = np.asarray(frame_times, float)
    digest = None
    if name == "ekf":
        digest = inputs_digest(frame_times, gnss, map_fixes, T_body_cam, lever_arm, cfg, compass)
    course_gnss = gnss  # every fix: the course survives the NLOS shifts the smoothers' gate refuses
    if name in ("batch", "isam2") and cfg.smoothers_gate_gnss and cfg.ekf.gate_gnss and gnss:
        gnss = gnss_accepted_by_filter(frame_times, gnss, map_fixes, T_body_cam, lever_arm, cfg, compass)
    meas = build_measurements(gnss, [f for f in map_fixes if f.ok], T_body_cam, lever_arm, cfg,
                              lookahead_for(name, cfg), course_gnss, course_lookahead_for(name, cfg),
                              () if name == "gnss" else compass)
    if name == "gnss":
        if not gnss_of(meas):
            raise InputError("gnss", "the 'gnss' estimator needs GNSS fixes")
        return _gnss_only(frame_times, meas)
    if not meas:
        raise InputError("measurements", f"estimator '{name}' has neither GNSS fixes nor map fixes")
    tl = timeline_for(frame_times, meas, cfg)
    if name == "batch":
        solver = cfg.lm.solver
        if solver == "auto":
            solver = "gtsam" if cfg.self_calibrate_mount or len(tl.times) <= cfg.lm.gtsam_max_states else "compiled"
        if solver in ("sparse", "compiled") and cfg.self_calibrate_mount:
            raise ConfigError(f"fusion.lm.solver = '{solver}' cannot self-calibrate the mount; use 'gtsam'")
        # sparse and compiled have no GNSS bias states
        white_gnss = solver in ("sparse", "compiled") or "batch" not in cfg.gnss.bias.estimators

        compiled = None
        if solver == "compiled":  # the variance components may start from the warm start's estimate
            compiled = CompiledBatch(tl, cfg, warm_estimate=cfg.lm.variance_components > 0)

        def solve(tl):
            if compiled is not None:  # a re-solve starts from the previous estimate
                res = compiled.solve(tl, covariance_of=tl.frame_state)
                return res.states, res.cov
            if solver == "sparse":
                states, cov, _ = solve_batch_sparse(tl, cfg)
                return states, cov
            res = solve_batch(tl, T_body_cam, cfg, covariance_of=tl.frame_state)
            return res.states, res.cov

        states, cov = solve(tl)
        for _ in range(cfg.lm.variance_components):
            rescaled, scales = rescale_by_residuals(tl, states, cov, cfg.lm.gnss_correlation, gnss=white_gnss,
                                                    correlated_fixes=cfg.lm.map_fix_correlation)
            if max(scales.values(), default=1.0) <= 1.05:
                break
            tl = rescaled
            states, cov = solve(tl)
        if compiled is not None and not compiled.converged:  # its first estimate was the warm start's
            states, cov = solve(tl)
    elif name == "isam2":
        res = solve_isam2(tl, T_body_cam, cfg, CausalInitializer(cfg))
        states, cov = res.states, res.cov
    else:
        refused: list[Measurement] = []
        states, cov = run_ekf(tl, cfg, refused)
        remember_refusals(digest, refused)  # the smoothers leave out the GNSS it refused
    idx = tl.frame_state
    poses = np.array([states[i].T for i in idx])
    return Trajectory(frame_times, poses, None if cov is None else np.asarray(cov)[idx], name=name)


def lookahead_for(name: str, cfg: FusionConfig) -> float:
    """Seconds after a map fix in which an estimator has seen the fixes that may confirm it: the batch all of
    them, iSAM2 those within its lag (as the state leaves the window), the EKF those within its decision
    delay (``map_fix.corroboration.ekf_lookahead_s``)."""
    if name == "batch" or (name == "isam2" and (cfg.isam2.report == "final" or cfg.isam2.lag_s is None)):
        return float("inf")
    if name == "isam2" and cfg.isam2.report == "lagged":
        return float(cfg.isam2.lag_s)
    return float(cfg.map_fix.corroboration.ekf_lookahead_s)


def course_lookahead_for(name: str, cfg: FusionConfig) -> float:
    """Seconds of GNSS after a map fix that its course check may use: as ``lookahead_for``, but none for the
    lagged iSAM2, which takes a fix at its own time and whose estimate of a state must not see past the lag."""
    if name == "isam2" and cfg.isam2.report == "lagged" and cfg.isam2.lag_s is not None:
        return 0.0
    return lookahead_for(name, cfg)


def map_fixes_left_out(gnss: list[GnssFix], map_fixes: list[MapFix], T_body_cam: np.ndarray,
                       lever_arm: np.ndarray, cfg: FusionConfig | None = None,
                       estimators: tuple[str, ...] = ("ekf", "isam2", "batch")) -> dict[str, int]:
    """How many of the frontend's ok fixes the fusion leaves out, per reason and estimator (for the run's
    summary): those no neighbour confirms (``lookahead_for``: the estimators see different neighbours)."""
    cfg = cfg or FusionConfig()
    ok = [f for f in map_fixes if f.ok]
    sc = screen_records(gnss, ok, T_body_cam, lever_arm, cfg)
    out = {"non-finite or singular": len(ok) - len(sc.fixes)}
    for name in estimators:
        if name in ESTIMATORS and name != "gnss":
            fixes, inflated = against_course(sc, None, lever_arm, cfg, course_lookahead_for(name, cfg))
            out[f"unconfirmed ({name})"] = int(unconfirmed_fixes(
                fixes, sc.gnss, cfg, lookahead_for(name, cfg), sc.gnss_times, sc.tracks).sum())
            out[f"inflated: yaw against the GNSS course ({name})"] = inflated
    return out


def calibrate_mount(frame_times: np.ndarray, gnss: list[GnssFix], map_fixes: list[MapFix], T_body_cam: np.ndarray,
                    lever_arm: np.ndarray, cfg: FusionConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Self-calibrated T_body_cam (4,4) and its covariance (6,6, [rot, trans] in camera axes, right
    perturbation) from the batch smoother with one mount variable shared by every map fix.

    Yaw and pitch of the mount follow from the driven track (no side slip); roll and the mount's position
    are only as good as their priors (``mount_prior_sigma_*``) unless the lever arms make them visible:
    the covariance says which."""
    cfg = (cfg or FusionConfig()).model_copy(update={"self_calibrate_mount": True})
    meas = build_measurements(gnss, [f for f in map_fixes if f.ok], T_body_cam, lever_arm, cfg)
    if not map_fixes_of(meas):
        raise InputError("map_fixes", "mount calibration needs map fixes")
    tl = timeline_for(np.asarray(frame_times, float), meas, cfg)
    res = solve_batch(tl, T_body_cam, cfg, covariance_of=tl.frame_state[:1])
    return res.T_body_cam, res.T_body_cam_cov


class CausalPredictor:
    """Each frame's prior from the measurements before it: a light iterated EKF over the same plug-ins."""

    def __init__(self, T_body_cam: np.ndarray, lever_arm: np.ndarray, cfg: FusionConfig | None = None):
        self.cfg = cfg or FusionConfig()
        self.T_body_cam = np.asarray(T_body_cam, float)
        self.lever_arm = np.asarray(lever_arm, float)
        self._f = CausalEkf(self.cfg)
        self._gnss: list[GnssMeasurement] = []

    def add_gnss(self, fix: GnssFix) -> None:
        if np.all(np.isfinite(fix.position)):
            m = GnssMeasurement(fix, self.lever_arm, self.cfg.gnss)
            self._gnss.append(m)
            if len(self._gnss) > 1 and self._gnss[-2].t > m.t:
                self._gnss.sort(key=lambda g: g.t)
            self._f.process(fix.t, [m])

    def add_map_fix(self, fix: MapFix) -> None:
        if fix.ok and np.all(np.isfinite(fix.T_world_cam)) and np.all(np.isfinite(fix.cov)):
            m = MapFixMeasurement(fix, self.T_body_cam, self.cfg.map_fix)
            m = m.with_noise(check_map_fix_against_gnss(m, self._gnss, self.cfg))  # as run_estimator does
            # no corroboration here: a fix held back until two more confirm it leaves the next frames' priors
            # on the biased GNSS, and the frontend's gates already guard the search against a wrong prior
            self._f.process(fix.t, [m])

    def predict(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(T_world_body (4,4), cov (6,6) [rot, trans]) at time t."""
        s, cov = self._f.estimate(float(t))
        return s.T.copy(), cov
