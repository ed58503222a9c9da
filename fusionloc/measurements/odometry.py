"""Relative pose between two times (visual odometry), z = T_body_i^-1 T_body_j, as a graph plug-in.

The filter has no cloned past state, so this plug-in is used by the factor graph only.
"""

from __future__ import annotations

import gtsam
import numpy as np

from fusionloc.fusion.config import RobustConfig
from fusionloc.measurements.base import StateKeys, noise_model


class RelativePoseMeasurement:
    """z = T_i^-1 T_j (4x4) with cov (6x6 [rot, trans], right perturbation of T_j in frame i)."""

    dim = 6

    def __init__(self, t_i: float, t_j: float, T_i_j: np.ndarray, cov: np.ndarray,
                 robust: RobustConfig | None = None):
        self.t_i, self.t_j = float(t_i), float(t_j)
        self.Z = gtsam.Pose3(np.asarray(T_i_j, float))
        self.R = np.asarray(cov, float)
        self.robust = robust

    def factors(self, ki: StateKeys, kj: StateKeys, robust: bool = True) -> list[gtsam.NonlinearFactor]:
        noise = noise_model(self.R, self.robust if robust else None)
        return [gtsam.BetweenFactorPose3(ki.pose, kj.pose, self.Z, noise)]
