"""Iterated extended Kalman filter after Vogel et al. (2018), on FilterPy's ExtendedKalmanFilter.

State: the nominal ``State(T_world_body, v_body, w_body)`` (position, attitude, body velocity and the
angular rate of the constant-twist model) with a 12-dim error state [dtheta, dp, dv, dw] (right
perturbation, GTSAM's tangent), so attitude is handled as an error state.  FilterPy keeps the error
state ``x`` (reset to zero after each injection), its covariance ``P`` and the process matrices; the
nominal state lives beside it.  The process model and every measurement are the same plug-ins the
factor graph uses.  The update re-linearises (Gauss-Newton, iterated EKF) until the correction is below
the tolerance; an innovation whose NIS exceeds the chi-square quantile is rejected.
"""

from __future__ import annotations

import copy
import functools
import math

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from scipy.stats import chi2

from fusionloc.fusion.common import CausalInitializer, Timeline
from fusionloc.fusion.config import FusionConfig
from fusionloc.measurements import (
    GNSS,
    MAP_FIX,
    STATE_DIM,
    ConstantVelocity,
    Measurement,
    NonHolonomic,
    State,
    Upright,
)
from fusionloc.measurements.base import robust_weight
from fusionloc.measurements.linalg import solve as _solve

_I12 = np.eye(STATE_DIM)
_I3 = np.eye(3)


@functools.lru_cache(maxsize=64)
def _gate(probability: float, dof: int) -> float:
    """The chi-square innovation gate (scipy's ppf costs more than an update; the pairs are few)."""
    return float(chi2.ppf(probability, dof))


class IteratedEKF(ExtendedKalmanFilter):
    """FilterPy's EKF with a manifold nominal state, an iterated update and chi-square gating."""

    def __init__(self, state: State, P: np.ndarray, t: float, cfg: FusionConfig):
        super().__init__(dim_x=STATE_DIM, dim_z=3)
        self.cfg = cfg
        self.nominal = state
        self.P = np.array(P, float)
        self.t = float(t)
        self.n_updates = 0
        self.n_rejected = 0
        self.rejected_in_row = {GNSS: 0, MAP_FIX: 0}  # the kinds with a lock-out reset
        self.n_gate_resets = 0
        self.last_nis = float("nan")

    def predict_to(self, t: float) -> None:
        dt = float(t) - self.t
        if dt <= 0:
            return
        mm = ConstantVelocity(dt, self.cfg.motion)
        pred, F, Q = mm.predict(self.nominal)
        self.F, self.Q = F, Q
        self.x = np.zeros(STATE_DIM)
        self.predict()  # FilterPy: x = F x, P = F P F' + Q
        self.nominal = pred
        self.t = float(t)

    def _gated(self, m: Measurement) -> bool:
        e = self.cfg.ekf
        if self.n_updates < e.gate_warmup or not m.gate:
            return False
        return {GNSS: e.gate_gnss, MAP_FIX: e.gate_map_fix}.get(m.kind, True)

    def update_iterated(self, m: Measurement) -> bool:
        """Iterated update with one plug-in; False when the innovation gate rejected it.

        With ``ekf.robust`` the measurement's own M-estimator (the one its graph factor uses) reweights
        it inside the iteration (IRLS): the innovation is whitened by S, so a fix that disagrees with a
        well-informed state counts less instead of being taken at its claimed precision."""
        x_hat, P0 = self.nominal, self.P
        xi = x_hat
        K = H = R = None
        ekf = self.cfg.ekf
        rc = m.robust if ekf.robust else None
        if rc is not None and rc.kernel == "none":
            rc = None
        for it in range(ekf.max_iterations):
            r, H, R = m.linearize(xi)
            e = x_hat.local(xi)
            PHt = P0 @ H.T
            S = H @ PHt + R
            nu = H @ e - r  # the iterated innovation (= -r at the first iteration)
            if it == 0:
                self.last_nis = float(r @ _solve(S, r))
                kind = m.kind if m.kind in self.rejected_in_row else None
                if self._gated(m) and self.last_nis > _gate(ekf.gate_probability, len(r)):
                    if kind is None or (kind == MAP_FIX and not self.cfg.ekf.gate_reset_map_fix):
                        self.n_rejected += 1
                        return False
                    self.rejected_in_row[kind] += 1
                    if self.rejected_in_row[kind] < self.cfg.ekf.gate_reset_after:
                        self.n_rejected += 1
                        return False
                    # lock-out: the state has drifted away from this sensor with too small a covariance
                    # (GNSS after wrong map fixes; map fixes after GNSS whose correlated errors were
                    # taken as white noise): widen it to the innovation and take the measurement
                    P0 = P0.copy()
                    if kind == GNSS:
                        P0[3:6, 3:6] += float(r @ r) * _I3
                    else:
                        P0[:3, :3] += float(r[:3] @ r[:3]) * _I3
                        P0[3:6, 3:6] += float(r[3:] @ r[3:]) * _I3
                    self.n_gate_resets += 1
                    PHt = P0 @ H.T
                    S = H @ PHt + R
                if kind is not None:
                    self.rejected_in_row[kind] = 0
                if kind == MAP_FIX and self.cfg.ekf.map_fix_confirms:
                    # the state agrees with a map fix, decimetres precise: GNSS rejected meanwhile is an
                    # outlier run (NLOS), not a lock-out to be reset (not the other way round: a GNSS fix of
                    # metres that agrees says nothing about a state decimetres off)
                    self.rejected_in_row[GNSS] = 0
                self.y, self.S = -r, S
            if rc is not None:
                w = robust_weight(np.sqrt(max(float(nu @ _solve(S, nu)), 0.0)), rc)
                R = R / max(w, 1e-12)
                S = H @ PHt + R
            K = _solve(S.T, PHt.T).T
            dx = K @ nu
            x_new = x_hat.retract(dx)
            if m.linear:  # the next step would repeat this one
                xi = x_new
                break
            step = xi.local(x_new)
            xi = x_new
            if math.sqrt(step @ step) < ekf.tolerance:  # np.linalg.norm's own sum
                break
        I_KH = _I12 - K @ H
        self.P = I_KH @ P0 @ I_KH.T + K @ R @ K.T  # Joseph form
        self.P = 0.5 * (self.P + self.P.T)
        self.K = K
        self.nominal = xi
        self.x = np.zeros(STATE_DIM)
        self.n_updates += 1
        return True


class CausalEkf:
    """An iterated EKF that starts itself when the measurements allow (see CausalInitializer)."""

    def __init__(self, cfg: FusionConfig):
        self.cfg = cfg
        self.init = CausalInitializer(cfg)
        self.ekf: IteratedEKF | None = None
        self.rejected: list[Measurement] = []  # what the innovation gate refused, in time order

    def process(self, t: float, ms: list[Measurement]) -> None:
        # map fixes first: they fix the attitude the GNSS lever arm needs
        ms = sorted(ms, key=lambda m: m.kind != MAP_FIX)
        if self.cfg.motion.nonholonomic_sigma > 0 and not any(m.kind == NonHolonomic.kind for m in ms):
            ms.append(NonHolonomic(t, self.cfg.motion.nonholonomic_sigma))
        if self.cfg.motion.upright_sigma_deg[0] > 0 and not any(m.kind == Upright.kind for m in ms):
            ms.append(Upright(t, *np.deg2rad(self.cfg.motion.upright_sigma_deg)))
        if self.ekf is None:
            s0 = self.init.feed(t, ms)
            if s0 is None:
                return
            self.ekf = IteratedEKF(s0, self.init.prior_cov(), t, self.cfg)
        else:
            self.ekf.predict_to(t)
        for m in ms:
            if not self.ekf.update_iterated(m):
                self.rejected.append(m)

    def estimate(self, t: float) -> tuple[State, np.ndarray]:
        """(state, pose cov 6x6 [rot, trans]) predicted to t (no measurement after the last one is used)."""
        if self.ekf is None:
            return self.init.fallback(t)
        if t <= self.ekf.t:
            return self.ekf.nominal, self.ekf.P[:6, :6].copy()
        f = copy.deepcopy(self.ekf)
        f.predict_to(t)
        return f.nominal, f.P[:6, :6].copy()


def run_ekf(tl: Timeline, cfg: FusionConfig, rejected: list[Measurement] | None = None
            ) -> tuple[list[State], np.ndarray]:
    """The causal filter over a timeline: the estimate of each state right after its measurements;
    ``rejected``, when given, receives the measurements its innovation gate refused."""
    f = CausalEkf(cfg)
    states, cov = [], []
    for t, ms in zip(tl.times, tl.measurements):
        f.process(t, ms)
        s, c = f.estimate(t)
        states.append(s)
        cov.append(c)
    if rejected is not None:
        rejected.extend(f.rejected)
    return states, np.array(cov)
