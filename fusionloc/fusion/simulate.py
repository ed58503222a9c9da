"""Simulated fusion inputs with a known answer (no images): a smooth drive, urban GNSS and map fixes.

Used by the tests and ``bench/fusion.py``.  GNSS error = first-order Gauss-Markov bias (multipath) +
white noise + optional outliers; map-fix error drawn from its own stated covariance plus the LoD's
model error (so a consistent estimator gets NEES ~ dof), plus optional outliers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fusionloc.fusion.config import FusionConfig
from fusionloc.geometry import R_BODY_CAM_FORWARD, make_T, se3_exp, so3_exp
from fusionloc.types import GnssFix, MapFix, Trajectory


@dataclass
class SimDrive:
    frame_times: np.ndarray
    reference: Trajectory
    gnss: list[GnssFix]
    map_fixes: list[MapFix]
    T_body_cam: np.ndarray
    lever_arm: np.ndarray
    T_body_cam_true: np.ndarray | None = None


def simulate_trajectory(frames: int, rate_hz: float = 2.0, speed: float = 8.0, seed: int = 0) -> Trajectory:
    """A drive of straight streets and 90-degree turns (smooth yaw rate) over slight hills: attitude
    Rz(yaw) Ry(pitch) with the road's pitch (up to 5.5 degrees) and no roll, as a car keeps level
    (pitch and yaw integrated as body rates would roll the car by as much as it pitches after a turn)."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    dt_f = 1.0 / rate_hz
    sub = 10
    h = dt_f / sub
    n = frames * sub
    t = np.arange(n) * h
    yaw_rate = np.zeros(n)
    tc = 15.0
    while tc < t[-1]:
        dur = rng.uniform(5.0, 8.0)
        sign = rng.choice([-1.0, 1.0])
        sel = (t >= tc) & (t < tc + dur)
        yaw_rate[sel] = sign * (np.pi / 2) / dur * (1 - np.cos(2 * np.pi * (t[sel] - tc) / dur))
        tc += dur + rng.uniform(15.0, 35.0)
    v = speed * (1 + 0.15 * np.sin(2 * np.pi * t / 40.0))
    yaw = np.concatenate([[0.0], np.cumsum(yaw_rate[:-1] * h)])
    pitch = 0.01 * 60.0 / (2 * np.pi) * np.sin(2 * np.pi * t / 60.0)
    R = Rotation.from_euler("ZY", np.column_stack([yaw, pitch])).as_matrix()
    step = np.einsum("nij,j->ni", R, [1.0, 0.0, 0.0]) * (v * h)[:, None]
    p = np.concatenate([np.zeros((1, 3)), np.cumsum(step[:-1], axis=0)])
    idx = np.arange(frames) * sub
    poses = np.array([make_T(R[i], p[i]) for i in idx])
    return Trajectory(np.arange(frames) * dt_f, poses, name="reference")


def simulate_gnss(ref: Trajectory, lever_arm: np.ndarray, seed: int = 0, sigma_h: float = 5.0,
                  sigma_v: float = 8.0, bias_fraction: float = 0.6, tau_s: float = 60.0,
                  outlier_rate: float = 0.0, outlier_m: tuple[float, float] = (25.0, 60.0),
                  time_offset: float = 0.1) -> list[GnssFix]:
    """One fix per reference pose (at t + time_offset, the antenna interpolated by the constant twist):
    bias (share ``bias_fraction`` of the variance, correlation time tau) + white noise, reported sigma."""
    rng = np.random.default_rng(seed + 101)
    sig = np.array([sigma_h, sigma_h, sigma_v])
    sb, sw = sig * np.sqrt(bias_fraction), sig * np.sqrt(1 - bias_fraction)
    out, b = [], rng.normal(0, sb)
    for k in range(len(ref)):
        dt = ref.t[k] - ref.t[k - 1] if k else 0.0
        phi = np.exp(-dt / tau_s)
        b = phi * b + rng.normal(0, sb * np.sqrt(1 - phi ** 2))
        T = ref.poses[k]
        if k + 1 < len(ref) and time_offset:
            from fusionloc.geometry import se3_log

            xi = se3_log(np.linalg.inv(T) @ ref.poses[k + 1])
            T = T @ se3_exp(xi * time_offset / (ref.t[k + 1] - ref.t[k]))
        p = T[:3, 3] + T[:3, :3] @ lever_arm + b + rng.normal(0, sw)
        if rng.random() < outlier_rate:
            a = rng.uniform(0, 2 * np.pi)
            p = p + rng.uniform(*outlier_m) * np.array([np.cos(a), np.sin(a), rng.uniform(-0.3, 0.3)])
        t = ref.t[k] + (time_offset if k + 1 < len(ref) else 0.0)
        out.append(GnssFix(float(t), p, sig.copy()))
    return out


def simulate_map_fixes(ref: Trajectory, T_body_cam: np.ndarray, lod: int = 2, seed: int = 0,
                       availability: float = 0.8, pos_sigma: tuple[float, float] = (0.1, 0.3),
                       rot_sigma_deg: tuple[float, float] = (0.1, 0.3), cfg: FusionConfig | None = None,
                       outlier_rate: float = 0.0, outlier_m: tuple[float, float] = (3.0, 10.0),
                       outlier_deg: tuple[float, float] = (3.0, 10.0), T_body_cam_true: np.ndarray | None = None
                       ) -> list[MapFix]:
    """Camera poses at the frame times with stated covariances; errors drawn from cov + model error.
    ``T_body_cam_true`` (default = T_body_cam) is the mount that really made the images."""
    cfg = cfg or FusionConfig()
    rng = np.random.default_rng(seed + 202)
    me = cfg.map_fix.error_for(lod)
    Tbc = T_body_cam if T_body_cam_true is None else T_body_cam_true
    out = []
    for k in range(len(ref)):
        if rng.random() > availability:
            continue
        Q = so3_exp(rng.normal(0, 1, 3))
        sp = rng.uniform(*pos_sigma, 3)
        sr = np.deg2rad(rng.uniform(*rot_sigma_deg, 3))
        cov = np.zeros((6, 6))
        cov[:3, :3] = Q @ np.diag(sr ** 2) @ Q.T
        cov[3:, 3:] = Q @ np.diag(sp ** 2) @ Q.T
        full = cov + np.diag(np.r_[np.full(3, np.deg2rad(me.rotation_deg) ** 2), np.full(3, me.position_m ** 2)])
        xi = rng.multivariate_normal(np.zeros(6), full)
        if rng.random() < outlier_rate:
            d = rng.normal(0, 1, 6)
            xi = np.r_[d[:3] / np.linalg.norm(d[:3]) * np.deg2rad(rng.uniform(*outlier_deg)),
                       d[3:] / np.linalg.norm(d[3:]) * rng.uniform(*outlier_m)]
        T_true_cam = ref.poses[k] @ Tbc
        out.append(MapFix(t=float(ref.t[k]), T_world_cam=T_true_cam @ se3_exp(xi), cov=cov, lod=lod,
                          method="sim"))
    return out


def simulate_drive(frames: int = 300, seed: int = 0, lod: int = 2, gnss_outliers: float = 0.0,
                   fix_outliers: float = 0.0, availability: float = 0.8, mount_error_deg: float = 0.0,
                   mount_axis_body=(0.0, 0.6, 0.8), rate_hz: float = 2.0, cfg: FusionConfig | None = None,
                   gnss_time_offset: float = 0.1) -> SimDrive:
    """Everything the estimators need, with the truth.  ``mount_error_deg``: the camera that made the map
    fixes is rotated by this much about ``mount_axis_body`` (body axes, about the camera centre) from the
    given T_body_cam; ``SimDrive.T_body_cam_true`` is that mount."""
    ref = simulate_trajectory(frames, rate_hz=rate_hz, seed=seed)
    T_body_cam = make_T(R_BODY_CAM_FORWARD, np.array([1.6, 0.0, 1.4]))
    lever = np.array([0.4, 0.0, 1.7])
    T_true = T_body_cam.copy()
    if mount_error_deg:
        axis = np.asarray(mount_axis_body, float) / np.linalg.norm(mount_axis_body)
        T_true[:3, :3] = so3_exp(axis * np.deg2rad(mount_error_deg)) @ T_body_cam[:3, :3]
    gnss = simulate_gnss(ref, lever, seed=seed, outlier_rate=gnss_outliers, time_offset=gnss_time_offset)
    fixes = simulate_map_fixes(ref, T_body_cam, lod=lod, seed=seed, availability=availability, cfg=cfg,
                               outlier_rate=fix_outliers, T_body_cam_true=T_true)
    return SimDrive(ref.t.copy(), ref, gnss, fixes, T_body_cam, lever, T_true)


def errors(est: Trajectory, ref: Trajectory) -> dict:
    """Simple per-frame errors for tests and the benchmark (the full metrics are fusionloc.evaluation)."""
    from fusionloc.geometry import so3_log

    dp = est.poses[:, :3, 3] - ref.poses[:, :3, 3]
    h = np.hypot(dp[:, 0], dp[:, 1])
    rot = np.array([np.linalg.norm(so3_log(r.T @ e)) for r, e in zip(ref.poses[:, :3, :3], est.poses[:, :3, :3])])
    out = {"h": h, "v": np.abs(dp[:, 2]), "rot_deg": np.rad2deg(rot)}
    if est.cov is not None:
        from fusionloc.geometry import se3_log

        nees6, nees3 = [], []
        for T, R, c in zip(est.poses, ref.poses, est.cov):
            xi = se3_log(np.linalg.inv(T) @ R)  # T_true = T_est Exp(xi)
            if np.all(np.isfinite(c)):
                nees6.append(xi @ np.linalg.solve(c, xi))
                nees3.append(xi[3:] @ np.linalg.solve(c[3:, 3:], xi[3:]))
        out["nees6"] = np.array(nees6)
        out["nees3"] = np.array(nees3)
    return out
