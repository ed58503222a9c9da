"""Small rigid-body helpers shared by every stage (SE(3) in 4x4 matrices, GTSAM tangent order)."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def inv_T(T: np.ndarray) -> np.ndarray:
    """The inverse of rigid transforms (...,4,4)."""
    T = np.asarray(T, float)
    out = np.zeros_like(T)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -(Rt @ T[..., :3, 3, None])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def skew(w: np.ndarray) -> np.ndarray:
    """(...,3) -> (...,3,3) cross-product matrices."""
    w = np.asarray(w, float)
    W = np.zeros(w.shape[:-1] + (3, 3))
    W[..., 0, 1], W[..., 0, 2], W[..., 1, 2] = -w[..., 2], w[..., 1], -w[..., 0]
    W[..., 1, 0], W[..., 2, 0], W[..., 2, 1] = w[..., 2], -w[..., 1], w[..., 0]
    return W


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rotation vectors (...,3) -> rotation matrices (...,3,3)."""
    w = np.asarray(w, float)
    return Rotation.from_rotvec(w.reshape(-1, 3)).as_matrix().reshape(w.shape[:-1] + (3, 3))


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (...,3,3) -> rotation vectors (...,3)."""
    R = np.asarray(R, float)
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec().reshape(R.shape[:-2] + (3,))


def _V(w: np.ndarray) -> np.ndarray:
    """The left Jacobian of SO(3) for rotation vectors (...,3): (...,3,3) (the translation part of Exp)."""
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    W = skew(w)
    small = th < 1e-8
    ths = np.where(small, 1.0, th)
    a = np.where(small, 0.5, (1 - np.cos(ths)) / ths**2)
    b = np.where(small, 1.0 / 6.0, (ths - np.sin(ths)) / ths**3)
    return np.eye(3) + a * W + (b * W) @ W


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """xi = [omega (3), v (3)] (GTSAM order), (...,6) -> (...,4,4)."""
    xi = np.asarray(xi, float)
    T = np.zeros(xi.shape[:-1] + (4, 4))
    T[..., :3, :3] = so3_exp(xi[..., :3])
    T[..., :3, 3] = (_V(xi[..., :3]) @ xi[..., 3:, None])[..., 0]
    T[..., 3, 3] = 1.0
    return T


def se3_log(T: np.ndarray) -> np.ndarray:
    """(...,4,4) -> (...,6) [omega, v], the inverse of se3_exp."""
    T = np.asarray(T, float)
    w = so3_log(T[..., :3, :3])
    return np.concatenate([w, np.linalg.solve(_V(w), T[..., :3, 3, None])[..., 0]], axis=-1)


def pose_error(T_est: np.ndarray, T_ref: np.ndarray) -> tuple[float, float]:
    """(position error in m, rotation error in rad) between two poses."""
    dR = T_ref[:3, :3].T @ T_est[:3, :3]
    return float(np.linalg.norm(T_est[:3, 3] - T_ref[:3, 3])), float(np.linalg.norm(so3_log(dR)))


def position_cov_world(T: np.ndarray, cov6: np.ndarray) -> np.ndarray:
    """3x3 covariance of the position of pose T in world axes, from a [rot, trans] local-tangent cov.

    With T_true = T * Exp(xi), the position perturbation is R * v to first order.
    """
    R = T[:3, :3]
    return R @ cov6[3:, 3:] @ R.T


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> np.ndarray:
    """T_world_cam of an OpenCV camera at ``eye`` looking at ``target`` (x right, y down, z forward)."""
    z = np.asarray(target, float) - np.asarray(eye, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, np.array([0.0, 1.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_T(np.column_stack([x, y, z]), eye)


#: rotation from an OpenCV camera looking along the body's x axis (forward) to the body frame
#: (body x forward, y left, z up; camera x right, y down, z forward)
R_BODY_CAM_FORWARD = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def body_pose_from_heading(position: np.ndarray, yaw: float, pitch: float = 0.0, roll: float = 0.0) -> np.ndarray:
    """T_world_body from a position and yaw (from east, counter-clockwise), pitch, roll (ZYX)."""
    R = Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix()
    return make_T(R, position)


def quat_xyzw_from_R(R: np.ndarray) -> np.ndarray:
    return Rotation.from_matrix(R).as_quat()


def R_from_quat_xyzw(q: np.ndarray) -> np.ndarray:
    return Rotation.from_quat(q).as_matrix()


def perturb_pose(T: np.ndarray, rng: np.random.Generator, off_m: float, off_deg: float) -> np.ndarray:
    """T rotated by exactly off_deg about a random axis (right-multiplied) and moved by exactly off_m in a random
    direction: the perturbed priors of the benchmarks and of ``run.prior = "reference_perturbed"``."""

    def rand_dir(n):
        v = rng.normal(size=n)
        return v / np.linalg.norm(v)

    Tp = T @ se3_exp(np.concatenate([rand_dir(3) * np.deg2rad(off_deg), np.zeros(3)]))
    Tp[:3, 3] = T[:3, 3] + rand_dir(3) * off_m
    return Tp


def interpolate_poses(t_src: np.ndarray, poses: np.ndarray, t_query: np.ndarray) -> np.ndarray:
    """Poses at ``t_query``: linear in position, slerp in rotation; clamped at the ends.  (N,4,4)."""
    from scipy.spatial.transform import Slerp

    t_src = np.asarray(t_src, float)
    tq = np.clip(np.asarray(t_query, float), t_src[0], t_src[-1])
    if len(t_src) == 1:
        return np.repeat(poses[:1], len(tq), axis=0)
    slerp = Slerp(t_src, Rotation.from_matrix(poses[:, :3, :3]))
    out = np.tile(np.eye(4), (len(tq), 1, 1))
    out[:, :3, :3] = slerp(tq).as_matrix()
    for k in range(3):
        out[:, k, 3] = np.interp(tq, t_src, poses[:, k, 3])
    return out
