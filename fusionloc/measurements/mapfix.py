"""A map fix: the camera pose from the city model, z = T_world_cam = T_world_body * T_body_cam.

Residual e = Log(Z^-1 * T_world_body * T_body_cam) in the camera's tangent [rot, trans] (right
perturbation, the convention of MapFix.cov).  Noise = cov_scale * MapFix.cov + the LoD's model error
(isotropic rotation and position), since a generalised LoD2 wall is off by decimetres regardless of
how well the image was matched.
"""

from __future__ import annotations

import gtsam
import numpy as np

from fusionloc.measurements.base import (
    MAP_FIX,
    Linearization,
    Measurement,
    State,
    StateKeys,
    custom_factor,
    noise_model,
)
from fusionloc.measurements.config import MapFixModelConfig
from fusionloc.types import MapFix

_DIAG6 = np.diag_indices(6)


def mapfix_covariance(fix: MapFix, cfg: MapFixModelConfig) -> np.ndarray:
    me = cfg.error_for(fix.lod)
    cov = np.asarray(fix.cov, float) * cfg.cov_scale
    cov = 0.5 * (cov + cov.T)
    rot, pos = np.deg2rad(me.rotation_deg) ** 2, me.position_m ** 2
    cov[_DIAG6] += (rot, rot, rot, pos, pos, pos)  # = cov + np.diag(...): a drive has a fix a frame
    return cov


class MapFixMeasurement(Measurement):
    dim = 6
    kind = MAP_FIX
    uses_mount = True

    def __init__(self, fix: MapFix, T_body_cam: np.ndarray, cfg: MapFixModelConfig | None = None):
        if not fix.ok:
            raise ValueError("MapFixMeasurement needs an ok MapFix")
        cfg = cfg or MapFixModelConfig()
        self.t = float(fix.t)
        self.Z = gtsam.Pose3(np.asarray(fix.T_world_cam, float))
        self.C = gtsam.Pose3(np.asarray(T_body_cam, float))
        self.R = mapfix_covariance(fix, cfg)
        self.robust = cfg.robust

    def body_position_cov(self) -> np.ndarray:
        """3x3 world covariance of the implied body position (camera translation part, first order)."""
        T = self.body_pose()
        Ad = self.C.AdjointMap()
        cov_b = Ad @ self.R @ Ad.T  # the body pose's own tangent
        Rw = T[:3, :3]
        return Rw @ cov_b[3:, 3:] @ Rw.T

    def body_pose(self, T_body_cam: np.ndarray | None = None) -> np.ndarray:
        """T_world_body implied by the fix."""
        C = self.C if T_body_cam is None else gtsam.Pose3(T_body_cam)
        return self.Z.compose(C.inverse()).matrix()

    def error(self, T: gtsam.Pose3, C: gtsam.Pose3, mount_jacobian: bool = True
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """e and its Jacobians with respect to T_world_body and T_body_cam (each 6x6; the latter None
        unless ``mount_jacobian``)."""
        HT, HC, HZ, HL = (np.zeros((6, 6), order="F") for _ in range(4))
        TC = T.compose(C, HT, HC)
        E = self.Z.between(TC, HZ, HL)
        Hlog = np.zeros((6, 6), order="F")
        e = gtsam.Pose3.Logmap(E, Hlog)
        J = Hlog @ HL
        return e, J @ HT, J @ HC if mount_jacobian else None

    def factors(self, keys: StateKeys, calib_key: int | None = None, robust: bool = True
                ) -> list[gtsam.NonlinearFactor]:
        if calib_key is None:
            # exact re-expression as a prior on the body pose: e_prior = Ad(C) e_cam
            Ad = self.C.AdjointMap()
            noise = noise_model(Ad @ self.R @ Ad.T, self.robust if robust else None)
            return [gtsam.PriorFactorPose3(keys.pose, gtsam.Pose3(self.body_pose()), noise)]
        mount = calib_key

        def fn(values: gtsam.Values) -> tuple[np.ndarray, list[np.ndarray]]:
            e, HT, HC = self.error(values.atPose3(keys.pose), values.atPose3(mount))
            assert HC is not None  # asked for: mount_jacobian defaults to True
            return e, [HT, HC]

        return [custom_factor(self.noise(robust), [keys.pose, mount], fn)]

    def linearize(self, state: State) -> Linearization:
        e, HT, _ = self.error(state.pose, self.C, mount_jacobian=False)  # the filter has no mount state
        H = np.zeros((6, 12))
        H[:, :6] = HT
        return Linearization(e, H, self.R)
