"""Constant velocity in the body frame, and the weak prior that anchors the first state.

Between states i and j (dt apart):
    e = [ Log(T_i^-1 T_j) - [0, v_i dt] ;  v_j - v_i ]     (9: rot, trans, vel)
A constant body twist gives e = 0 exactly (also while turning, when the yaw changes within the rotation
random walk).  The noise is white acceleration (per body axis, spectral density accel^2) integrated over
dt, which correlates the translation and velocity errors: Q_axis = q [[dt^3/3, dt^2/2], [dt^2/2, dt]],
and an attitude random walk (gyro^2 dt per axis).
"""

from __future__ import annotations

import gtsam
import numpy as np

from fusionloc.fusion.config import MotionModelConfig
from fusionloc.measurements.base import (Linearization, Measurement, State, StateKeys, custom_factor,
                                         noise_model)

_MIN_DT = 1e-3


def motion_covariance(dt: float, cfg: MotionModelConfig) -> np.ndarray:
    dt_eff = max(float(dt), _MIN_DT)
    inflate = max(1.0, dt_eff / cfg.max_dt)
    Q = np.zeros((9, 9))
    qg = (np.deg2rad(cfg.gyro_sigma_deg) * np.asarray(cfg.gyro_axis_scale)) ** 2
    Q[:3, :3] = np.diag(qg * dt_eff)
    qa = (cfg.accel_sigma * np.asarray(cfg.accel_axis_scale)) ** 2
    for i in range(3):
        Q[3 + i, 3 + i] = qa[i] * dt_eff ** 3 / 3
        Q[3 + i, 6 + i] = Q[6 + i, 3 + i] = qa[i] * dt_eff ** 2 / 2
        Q[6 + i, 6 + i] = qa[i] * dt_eff
    return Q * inflate


class ConstantVelocity:
    """The process model between two consecutive states (binary in time)."""

    dim = 9

    def __init__(self, dt: float, cfg: MotionModelConfig | None = None):
        self.cfg = cfg or MotionModelConfig()
        self.dt = float(dt)
        self.Q = motion_covariance(self.dt, self.cfg)

    def error(self, Ti: gtsam.Pose3, vi: np.ndarray, Tj: gtsam.Pose3, vj: np.ndarray):
        """e (9,) and Jacobians A = de/d(x_i), B = de/d(x_j) (each 9x9, error-state order)."""
        Hi, Hj, Hl = (np.zeros((6, 6), order="F") for _ in range(3))
        d = Ti.between(Tj, Hi, Hj)
        xi = gtsam.Pose3.Logmap(d, Hl)
        e = np.concatenate([xi - np.r_[0.0, 0.0, 0.0, vi * self.dt], vj - vi])
        A = np.zeros((9, 9))
        B = np.zeros((9, 9))
        A[:6, :6] = Hl @ Hi
        A[3:6, 6:9] = -self.dt * np.eye(3)
        A[6:9, 6:9] = -np.eye(3)
        B[:6, :6] = Hl @ Hj
        B[6:9, 6:9] = np.eye(3)
        return e, A, B

    def factors(self, ki: StateKeys, kj: StateKeys, robust: bool = True) -> list[gtsam.NonlinearFactor]:
        def fn(values: gtsam.Values):
            e, A, B = self.error(values.atPose3(ki.pose), values.atVector(ki.vel),
                                 values.atPose3(kj.pose), values.atVector(kj.vel))
            return e, [A[:, :6], A[:, 6:], B[:, :6], B[:, 6:]]

        return [custom_factor(noise_model(self.Q), [ki.pose, ki.vel, kj.pose, kj.vel], fn)]

    def predict(self, state: State) -> tuple[State, np.ndarray, np.ndarray]:
        """(predicted state, F, Q) with d_j = F d_i + w, w ~ N(0, Q), from this model's own Jacobians."""
        pose = state.pose.compose(gtsam.Pose3(gtsam.Rot3(), state.v * self.dt))
        pred = State(pose.matrix(), state.v.copy())
        _, A, B = self.error(state.pose, state.v, pose, pred.v)
        Binv = np.linalg.inv(B)
        return pred, -Binv @ A, Binv @ self.Q @ Binv.T


class StatePrior(Measurement):
    """A Gaussian prior on one state (pose and body velocity), e.g. the weak anchor of the first state."""

    dim = 9

    def __init__(self, t: float, state: State, cov: np.ndarray):
        self.t = float(t)
        self.state = state
        self.R = np.asarray(cov, float)

    @staticmethod
    def weak(t: float, state: State, cfg: MotionModelConfig) -> "StatePrior":
        s = np.r_[np.full(3, np.deg2rad(cfg.first_pose_sigma_deg)), np.full(3, cfg.first_pose_sigma_m),
                  cfg.first_velocity_sigma * np.asarray(cfg.accel_axis_scale)]
        return StatePrior(t, state, np.diag(s ** 2))

    def factors(self, keys: StateKeys, calib_key: int | None = None, robust: bool = True):
        return [gtsam.PriorFactorPose3(keys.pose, self.state.pose, noise_model(self.R[:6, :6])),
                gtsam.PriorFactorVector(keys.vel, self.state.v, noise_model(self.R[6:, 6:]))]

    def linearize(self, state: State) -> Linearization:
        r = self.state.local(state)
        H = np.zeros((9, 9))
        Hl = np.zeros((6, 6), order="F")
        d = self.state.pose.between(state.pose)
        gtsam.Pose3.Logmap(d, Hl)
        H[:6, :6] = Hl
        H[6:, 6:] = np.eye(3)
        return Linearization(r, H, self.R)
