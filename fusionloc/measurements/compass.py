"""A photo's compass: the optical axis horizontal at the measured heading, and the image upright.

GTSAM's compiled attitude factor (a body direction seen along a world direction, error in the tangent plane of
the world direction) carries both parts: the optical axis along the compass direction (loose in elevation) and
the image's down axis along the world's down (tight in roll, loose in elevation again).  One pair of factors
serves the batch, iSAM2 and, through their own linearisation, the filter.  The tangent basis GTSAM picks is not
fixed to these directions, so each noise is its sigmas turned into that basis.
"""

from __future__ import annotations

import gtsam
import numpy as np

from fusionloc.measurements.base import Linearization, Measurement, State, StateKeys, noise_model
from fusionloc.measurements.config import CompassModelConfig
from fusionloc.types import CompassFix

COMPASS = "compass"
_UP = np.array([0.0, 0.0, 1.0])


def _tangent_cov(direction: gtsam.Unit3, axes: list[tuple[np.ndarray, float]]) -> np.ndarray:
    """The 2x2 covariance in GTSAM's tangent basis of ``direction`` of errors with sigma s along each world
    axis a (both perpendicular to the direction)."""
    B = direction.basis()
    return B.T @ sum(s ** 2 * np.outer(a, a) for a, s in axes) @ B


class CompassHeading(Measurement):
    """The heading of the optical axis (``fix.heading_deg`` clockwise from grid north) and the level of the
    image; 4-dim residual (axis direction, image down), the first pair about the heading."""

    dim = 4
    kind = COMPASS

    def __init__(self, fix: CompassFix, T_body_cam: np.ndarray, cfg: CompassModelConfig | None = None):
        cfg = cfg or CompassModelConfig()
        self.t = float(fix.t)
        h = np.deg2rad(fix.heading_deg)
        self.direction = np.array([np.sin(h), np.cos(h), 0.0])  # east, north
        across = np.cross(_UP, self.direction)  # where the heading turns, horizontal
        R_bc = np.asarray(T_body_cam, float)[:3, :3]
        self.axis = (gtsam.Unit3(self.direction), gtsam.Unit3(R_bc @ np.array([0.0, 0.0, 1.0])))
        self.down = (gtsam.Unit3(-_UP), gtsam.Unit3(R_bc @ np.array([0.0, 1.0, 0.0])))  # image y: down
        sigma, vertical, roll = np.deg2rad([cfg.sigma_deg, cfg.vertical_sigma_deg, cfg.roll_sigma_deg])
        R_axis = _tangent_cov(self.axis[0], [(across, sigma), (_UP, vertical)])
        # the image's down axis tips along the optical axis with the elevation, across it with the roll
        R_down = _tangent_cov(self.down[0], [(self.direction, vertical), (across, roll)])
        self.R = np.block([[R_axis, np.zeros((2, 2))], [np.zeros((2, 2)), R_down]])
        self.robust = cfg.robust
        self.sigma = float(sigma)
        b = R_bc @ np.array([0.0, 0.0, 1.0])
        # the level body's yaw (rad from east, counter-clockwise) that turns the optical axis onto the compass's
        self.body_yaw = float(np.arctan2(self.direction[1], self.direction[0]) - np.arctan2(b[1], b[0]))

    def factors(self, keys: StateKeys, calib_key: int | None = None, robust: bool = True
                ) -> list[gtsam.NonlinearFactor]:
        kernel = self.robust if robust else None
        return [gtsam.AttitudeFactorPose3(keys.pose, nZ, noise_model(cov, kernel), bRef)  # R as with_noise left it
                for (nZ, bRef), cov in ((self.axis, self.R[:2, :2]), (self.down, self.R[2:, 2:]))]

    def linearize(self, state: State) -> Linearization:
        values = gtsam.Values()
        values.insert(0, state.pose)
        rows = []
        for nZ, bRef in (self.axis, self.down):
            unit = gtsam.AttitudeFactorPose3(0, nZ, noise_model(np.eye(2)), bRef)
            rows.append(unit.linearize(values).jacobian())  # unit noise: A = dr/dxi, b = -r
        H = np.zeros((4, 12))
        H[:, :6] = np.vstack([A for A, _ in rows])
        return Linearization(-np.concatenate([b for _, b in rows]), H, self.R)
