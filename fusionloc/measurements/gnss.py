"""GNSS antenna position with the lever arm: z = p + R l (l = antenna in the body frame)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import cast

import gtsam
import numpy as np

from fusionloc.geometry import skew
from fusionloc.measurements.base import (
    GNSS,
    Linearization,
    Measurement,
    State,
    StateKeys,
    custom_factor,
    noise_model,
    with_kernel,
)
from fusionloc.measurements.config import GnssModelConfig, RobustConfig
from fusionloc.types import GnssFix


def stated_gnss_sigma(fix: GnssFix, cfg: GnssModelConfig) -> np.ndarray:
    """The sigma (E, N, U) a fix states: reported or overridden, scaled."""
    s = np.asarray(cfg.sigma_override_m if cfg.sigma_override_m is not None else fix.sigma, float)
    return s * cfg.sigma_scale


def gnss_sigma(fix: GnssFix, cfg: GnssModelConfig) -> np.ndarray:
    """The sigma (E, N, U) used for a fix: the stated one, floored."""
    return np.maximum(stated_gnss_sigma(fix, cfg), cfg.sigma_floor_m)


class GnssMeasurement(Measurement):
    """One GNSS fix; ``with_noise`` scales its white share (the bias share stays as stated)."""

    dim = 3
    kind = GNSS

    def __init__(self, fix: GnssFix, lever_arm: np.ndarray, cfg: GnssModelConfig | None = None):
        cfg = cfg or GnssModelConfig()
        self.t = float(fix.t)
        self.z = np.asarray(fix.position, float)
        self.lever_arm = np.asarray(lever_arm, float)
        self._skew_lever = skew(self.lever_arm)  # the filter linearises each fix a few times
        self.R = np.diag(gnss_sigma(fix, cfg) ** 2)
        self.robust = cfg.robust
        # the bias share comes from the sigma as stated; what the floor adds on top is white: a receiver that
        # states centimetres states no multipath to correlate
        self._bias_var = cfg.bias.fraction * stated_gnss_sigma(fix, cfg) ** 2

    def factors(self, keys: StateKeys, calib_key: int | None = None, robust: bool = True
                ) -> list[gtsam.NonlinearFactor]:
        return [gtsam.GPSFactorArm(keys.pose, self.z, self.lever_arm, self.noise(robust))]

    def bias_sigma(self) -> np.ndarray:
        """(3,) stationary sigma of the bias part of this fix's error: GnssBiasConfig.fraction of the stated
        variance (the floor's share is white)."""
        return np.sqrt(self._bias_var)

    def biased_factor(self, keys: StateKeys, bias_key: int, robust: bool = True) -> gtsam.NonlinearFactor:
        """z = p + R l + b + white: the fix on the pose and the bias variable ``bias_key`` (Vector3), with
        the white share of the noise."""
        noise = noise_model(self.R - np.diag(self._bias_var), self.robust if robust else None)

        def fn(values: gtsam.Values) -> tuple[np.ndarray, list[np.ndarray]]:
            r, H, _ = self.linearize(State(values.atPose3(keys.pose).matrix(), np.zeros(3)))
            return r + values.atVector(bias_key), [H[:, :6], np.eye(3)]

        return custom_factor(noise, [keys.pose, bias_key], fn)

    def linearize(self, state: State) -> Linearization:
        Rwb, p = state.T[:3, :3], state.T[:3, 3]
        r = p + Rwb @ self.lever_arm - self.z
        H = np.zeros((3, 12))
        H[:, :3] = -Rwb @ self._skew_lever
        H[:, 3:6] = Rwb
        return Linearization(r, H, self.R)

    @classmethod
    def linearize_many(cls, ms: Sequence[Measurement], states: Sequence[State]
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``linearize`` of many fixes at once (a drive's variance components read every fix)."""
        gs = cast(Sequence[GnssMeasurement], ms)
        T = np.array([s.T for s in states])
        Rwb = T[:, :3, :3]
        lever = np.array([m.lever_arm for m in gs])
        r = T[:, :3, 3] + np.einsum("nij,nj->ni", Rwb, lever) - np.array([m.z for m in gs])
        H = np.zeros((len(gs), 3, 12))
        H[:, :, :3] = -Rwb @ np.array([m._skew_lever for m in gs])
        H[:, :, 3:6] = Rwb
        return r, H, np.array([m.R for m in gs])

    def body_position(self, R_world_body: np.ndarray) -> np.ndarray:
        """The body origin implied by this fix for a given attitude."""
        return self.z - R_world_body @ self.lever_arm


class GaussMarkovBias:
    """Between two GNSS biases dt apart: b_j = phi b_i + w, phi = exp(-dt / tau),
    w ~ N(0, sigma_j^2 (1 - phi^2)) per axis (sigma_j: the later fix's bias sigma); ``robust``: an
    M-estimator on w, which lets the bias jump (GnssBiasConfig.robust)."""

    def __init__(self, dt: float, tau_s: float, sigma: np.ndarray, robust: RobustConfig | None = None):
        self.phi = float(np.exp(-max(float(dt), 0.0) / tau_s))
        self.q = np.maximum(np.asarray(sigma, float) ** 2 * (1.0 - self.phi ** 2), 1e-6)
        self.robust = robust

    def error(self, bi: np.ndarray, bj: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return bj - self.phi * bi, -self.phi * np.eye(3), np.eye(3)

    def factor(self, ki: int, kj: int) -> gtsam.NonlinearFactor:
        def fn(values: gtsam.Values) -> tuple[np.ndarray, list[np.ndarray]]:
            e, Hi, Hj = self.error(values.atVector(ki), values.atVector(kj))
            return e, [Hi, Hj]

        return custom_factor(with_kernel(gtsam.noiseModel.Diagonal.Variances(self.q), self.robust), [ki, kj], fn)

    @staticmethod
    def prior(key: int, sigma: np.ndarray, robust: RobustConfig | None = None,
              mean: np.ndarray | None = None) -> gtsam.NonlinearFactor:
        """The stationary prior b ~ N(mean, sigma^2) of the first bias (mean 0 unless given)."""
        noise = with_kernel(gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigma, float)), robust)
        return gtsam.PriorFactorVector(key, np.zeros(3) if mean is None else np.asarray(mean, float), noise)
