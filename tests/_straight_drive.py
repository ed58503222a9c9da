"""A car driving east at 10 m/s with a forward camera: the exact truth the map-fix checks are tested on."""

from __future__ import annotations

import numpy as np

from fusionloc.fusion import FusionConfig
from fusionloc.geometry import R_BODY_CAM_FORWARD, body_pose_from_heading, make_T
from fusionloc.measurements import MapFixMeasurement
from fusionloc.types import MapFix

T_BODY_CAM = make_T(R_BODY_CAM_FORWARD, np.zeros(3))
LEVER = np.zeros(3)


def truth(t: float) -> np.ndarray:
    """T_world_body at time t."""
    return body_pose_from_heading(np.array([10.0 * t, 0.0, 0.0]), 0.0)


def map_fix(t: float, north_m: float, sigma_m: float, cfg: FusionConfig) -> MapFixMeasurement:
    """A LoD3 map fix at t, ``north_m`` north of the truth, with an isotropic position sigma."""
    T = truth(t).copy()
    T[1, 3] += north_m
    cov = np.diag([1e-6] * 3 + [sigma_m ** 2] * 3)
    return MapFixMeasurement(MapFix(t, T @ T_BODY_CAM, cov, lod=3), T_BODY_CAM, cfg.map_fix)
