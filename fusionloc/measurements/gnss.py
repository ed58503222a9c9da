"""GNSS antenna position with the lever arm: z = p + R l (l = antenna in the body frame)."""

from __future__ import annotations

import gtsam
import numpy as np

from fusionloc.fusion.config import GnssModelConfig
from fusionloc.geometry import skew
from fusionloc.measurements.base import Linearization, Measurement, State, StateKeys, noise_model
from fusionloc.types import GnssFix


def gnss_sigma(fix: GnssFix, cfg: GnssModelConfig) -> np.ndarray:
    """The sigma (E, N, U) used for a fix: reported or overridden, scaled, floored."""
    s = np.asarray(cfg.sigma_override_m if cfg.sigma_override_m is not None else fix.sigma, float)
    return np.maximum(s * cfg.sigma_scale, cfg.sigma_floor_m)


class GnssMeasurement(Measurement):
    dim = 3

    def __init__(self, fix: GnssFix, lever_arm: np.ndarray, cfg: GnssModelConfig | None = None):
        self.cfg = cfg or GnssModelConfig()
        self.t = float(fix.t)
        self.z = np.asarray(fix.position, float)
        self.lever_arm = np.asarray(lever_arm, float)
        self.R = np.diag(gnss_sigma(fix, self.cfg) ** 2)

    def factors(self, keys: StateKeys, calib_key: int | None = None, robust: bool = True):
        noise = noise_model(self.R, self.cfg.robust if robust else None)
        return [gtsam.GPSFactorArm(keys.pose, self.z, self.lever_arm, noise)]

    def linearize(self, state: State) -> Linearization:
        Rwb, p = state.T[:3, :3], state.T[:3, 3]
        r = p + Rwb @ self.lever_arm - self.z
        H = np.zeros((3, 12))
        H[:, :3] = -Rwb @ skew(self.lever_arm)
        H[:, 3:6] = Rwb
        return Linearization(r, H, self.R)

    def body_position(self, R_world_body: np.ndarray) -> np.ndarray:
        """The body origin implied by this fix for a given attitude."""
        return self.z - R_world_body @ self.lever_arm
