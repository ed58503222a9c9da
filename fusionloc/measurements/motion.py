"""Constant body twist (velocity and angular rate in the body frame), and the prior on the first state.

Between states i and j (dt apart):
    e = [ Log(T_i^-1 T_j) - [w_i dt, v_i dt] ;  v_j - v_i ;  w_j - w_i ]     (12: rot, trans, vel, rate)
A constant body twist gives e = 0 exactly, also through a turn.  The noise is white linear and angular
acceleration (per body axis, spectral densities q) integrated over dt, which correlates each
pose error with its rate error: Q_axis = q [[dt^3/3, dt^2/2], [dt^2/2, dt]].
"""

from __future__ import annotations

import functools

import gtsam
import numpy as np

from fusionloc.geometry import skew
from fusionloc.measurements.base import (
    STATE_DIM,
    Linearization,
    Measurement,
    State,
    StateKeys,
    custom_factor,
    noise_model,
)
from fusionloc.measurements.config import MotionModelConfig
from fusionloc.measurements.linalg import inv

_MIN_DT = 1e-3
_I3 = np.eye(3)
_I6 = np.eye(6)


def motion_covariance(dt: float, cfg: MotionModelConfig) -> np.ndarray:
    """12x12 [rot, trans, vel, rate] covariance of the constant-twist error over dt."""
    return _motion_covariance(float(dt), cfg.max_dt, cfg.accel_sigma, tuple(cfg.accel_axis_scale),
                              cfg.angular_accel_sigma_deg, tuple(cfg.angular_axis_scale)).copy()


@functools.lru_cache(maxsize=256)  # a drive has few distinct intervals; the filter asks at every state
def _motion_covariance(dt: float, max_dt: float, accel_sigma: float, accel_axis_scale: tuple,
                       angular_accel_sigma_deg: float, angular_axis_scale: tuple) -> np.ndarray:
    dt_eff = max(dt, _MIN_DT)
    inflate = max(1.0, dt_eff / max_dt)
    Q = np.zeros((12, 12))
    qa = (accel_sigma * np.asarray(accel_axis_scale)) ** 2
    qw = (np.deg2rad(angular_accel_sigma_deg) * np.asarray(angular_axis_scale)) ** 2
    for q, pose_row, rate_row in ((qw, 0, 9), (qa, 3, 6)):
        for i in range(3):
            a, b = pose_row + i, rate_row + i
            Q[a, a] = q[i] * dt_eff ** 3 / 3
            Q[a, b] = Q[b, a] = q[i] * dt_eff ** 2 / 2
            Q[b, b] = q[i] * dt_eff
    return Q * inflate


class ConstantVelocity:
    """The process model between two consecutive states (binary in time)."""

    dim = 12

    def __init__(self, dt: float, cfg: MotionModelConfig | None = None):
        self.dt = float(dt)
        self.Q = motion_covariance(self.dt, cfg or MotionModelConfig())

    def error(self, Ti: gtsam.Pose3, vi: np.ndarray, wi: np.ndarray, Tj: gtsam.Pose3, vj: np.ndarray,
              wj: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """e (12,) and Jacobians A = de/d(x_i), B = de/d(x_j) (each 12x12, error-state order)."""
        Hi, Hj, Hl = (np.zeros((6, 6), order="F") for _ in range(3))
        d = Ti.between(Tj, Hi, Hj)
        xi = gtsam.Pose3.Logmap(d, Hl)
        e = np.concatenate((xi - np.concatenate((wi, vi)) * self.dt, vj - vi, wj - wi))
        A = np.zeros((12, 12))
        B = np.zeros((12, 12))
        A[:6, :6] = Hl @ Hi
        A[0:3, 9:12] = -self.dt * _I3
        A[3:6, 6:9] = -self.dt * _I3
        A[6:12, 6:12] = -_I6
        B[:6, :6] = Hl @ Hj
        B[6:12, 6:12] = _I6
        return e, A, B

    def factors(self, ki: StateKeys, kj: StateKeys, robust: bool = True) -> list[gtsam.NonlinearFactor]:
        def fn(values: gtsam.Values) -> tuple[np.ndarray, list[np.ndarray]]:
            e, A, B = self.error(values.atPose3(ki.pose), values.atVector(ki.vel), values.atVector(ki.rate),
                                 values.atPose3(kj.pose), values.atVector(kj.vel), values.atVector(kj.rate))
            return e, [A[:, :6], A[:, 6:9], A[:, 9:], B[:, :6], B[:, 6:9], B[:, 9:]]

        keys = [ki.pose, ki.vel, ki.rate, kj.pose, kj.vel, kj.rate]
        return [custom_factor(noise_model(self.Q), keys, fn)]

    def predict(self, state: State) -> tuple[State, np.ndarray, np.ndarray]:
        """(predicted state, F, Q) with d_j = F d_i + w, w ~ N(0, Q), from this model's own Jacobians."""
        pose = state.pose.compose(gtsam.Pose3.Expmap(np.concatenate((state.w, state.v)) * self.dt))
        pred = State(pose.matrix(), state.v.copy(), state.w.copy())
        pred.__dict__["pose"] = pose  # the cached property, without building it again from the matrix
        _, A, B = self.error(state.pose, state.v, state.w, pose, pred.v, pred.w)
        Binv = inv(B)
        return pred, -Binv @ A, Binv @ self.Q @ Binv.T


class StatePrior(Measurement):
    """A Gaussian prior on one state (pose, body velocity and rate), e.g. the anchor of the first state."""

    dim = 12
    kind = "state_prior"
    gate = False

    def __init__(self, t: float, state: State, cov: np.ndarray):
        self.t = float(t)
        self.state = state
        self.R = np.asarray(cov, float)

    @staticmethod
    def weak(t: float, state: State, cfg: MotionModelConfig) -> StatePrior:
        s = np.r_[np.full(3, np.deg2rad(cfg.first_pose_sigma_deg)), np.full(3, cfg.first_pose_sigma_m),
                  cfg.first_velocity_sigma * np.asarray(cfg.accel_axis_scale),
                  np.deg2rad(cfg.first_rate_sigma_deg) * np.asarray(cfg.angular_axis_scale)]
        return StatePrior(t, state, np.diag(s ** 2))

    def factors(self, keys: StateKeys, calib_key: int | None = None, robust: bool = True
                ) -> list[gtsam.NonlinearFactor]:
        return [gtsam.PriorFactorPose3(keys.pose, self.state.pose, noise_model(self.R[:6, :6])),
                gtsam.PriorFactorVector(keys.vel, self.state.v, noise_model(self.R[6:9, 6:9])),
                gtsam.PriorFactorVector(keys.rate, self.state.w, noise_model(self.R[9:, 9:]))]

    def linearize(self, state: State) -> Linearization:
        r = self.state.local(state)
        H = np.zeros((STATE_DIM, STATE_DIM))
        Hl = np.zeros((6, 6), order="F")
        d = self.state.pose.between(state.pose)
        gtsam.Pose3.Logmap(d, Hl)
        H[:6, :6] = Hl
        H[6:, 6:] = np.eye(6)
        return Linearization(r, H, self.R)


class NonHolonomic(Measurement):
    """A car does not slip sideways or jump: pseudo-measurement v_body[y, z] = 0 (sigma in m/s).

    This is what ties the body's yaw and pitch to the driven track (and so makes the camera mount's yaw
    and pitch observable); without it a constant lateral velocity would cost nothing."""

    dim = 2
    kind = "nonholonomic"
    gate = False
    linear = True

    def __init__(self, t: float, sigma: float):
        self.t = float(t)
        self.sigma = float(sigma)
        self.R = np.eye(2) * self.sigma ** 2

    def factors(self, keys: StateKeys, calib_key: int | None = None, robust: bool = True
                ) -> list[gtsam.NonlinearFactor]:
        # a built-in factor (fast); the forward axis is left free by a huge sigma
        noise = gtsam.noiseModel.Diagonal.Sigmas(np.r_[1e4, self.sigma, self.sigma])
        return [gtsam.PriorFactorVector(keys.vel, np.zeros(3), noise)]

    def linearize(self, state: State) -> Linearization:
        H = np.zeros((2, STATE_DIM))
        H[0, 7] = H[1, 8] = 1.0
        return Linearization(np.asarray(state.v[1:3], float), H, self.R)


_EZ = np.array([0.0, 0.0, 1.0])


class Upright(Measurement):
    """A car stays level within a few degrees: pseudo-measurement world up seen in the body = body up.

    Why: without an IMU nothing else holds roll; the GNSS lever arm then lets a biased GNSS fix be
    explained by a roll of tens of degrees (the antenna swings sideways), or, with a vertical bias, by a
    car upside down, which happened on the canyon drives.  Residual r = R_world_body' e_z - e_z (body
    axes: about (-pitch, roll, -tilt^2 / 2)), noise sigma (pitch, roll, roll): roads climb more than cars
    roll, and the third axis makes upside down the worst attitude (|r| = 2), not a false minimum as in
    GTSAM's AttitudeFactor (a Unit3 tangent error)."""

    dim = 3
    kind = "upright"
    gate = False

    def __init__(self, t: float, sigma_roll: float, sigma_pitch: float | None = None):
        self.t = float(t)
        self.sigma = np.array([sigma_roll if sigma_pitch is None else sigma_pitch, sigma_roll, sigma_roll],
                              float)
        self.R = np.diag(self.sigma ** 2)

    @staticmethod
    def error(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """r (3,) and dr/dtheta (3,3): u = R' e_z moves as u + skew(u) dtheta under T Exp(dtheta)."""
        u = T[:3, :3].T @ _EZ
        return u - _EZ, skew(u)

    def factors(self, keys: StateKeys, calib_key: int | None = None, robust: bool = True
                ) -> list[gtsam.NonlinearFactor]:
        def fn(values: gtsam.Values) -> tuple[np.ndarray, list[np.ndarray]]:
            r, Hr = self.error(values.atPose3(keys.pose).matrix())
            H = np.zeros((3, 6))
            H[:, :3] = Hr
            return r, [H]

        return [custom_factor(gtsam.noiseModel.Diagonal.Sigmas(self.sigma), [keys.pose], fn)]

    def linearize(self, state: State) -> Linearization:
        r, Hr = self.error(state.T)
        H = np.zeros((3, STATE_DIM))
        H[:, :3] = Hr
        return Linearization(r, H, self.R)
