"""A smooth vehicle drive along the city's route: speed profile, curves, lane changes, stops; the camera mount.

The speed profile is planned over arc length (cruise speed, lateral-acceleration limit in curves, stops before
some intersections) with forward/backward acceleration passes, then integrated in time.  The body frame is
x forward, y left, z up at ``BODY_HEIGHT`` above the road; small pitch and roll follow the accelerations.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from fusionloc.datasets.synthetic.city import CityConfig, Route
from fusionloc.geometry import R_BODY_CAM_FORWARD, make_T
from fusionloc.types import Trajectory

BODY_HEIGHT = 0.5  # IMU / body origin above the road


@dataclass
class DrivePlan:
    t: np.ndarray        # (N,) dense times (100 Hz)
    s: np.ndarray        # (N,) arc length on the route
    poses: np.ndarray    # (N,4,4) T_world_body
    speed: np.ndarray    # (N,)
    stops: list[tuple[float, float]]  # (t_start, t_end) of standstills

    def trajectory(self, t_query: np.ndarray, name: str = "reference") -> Trajectory:
        from fusionloc.geometry import interpolate_poses

        return Trajectory(np.asarray(t_query, float), interpolate_poses(self.t, self.poses, t_query), name=name)


def camera_mount(variant: str = "forward", pitch_down_deg: float = 7.0, rng: np.random.Generator | None = None
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(T_body_cam, lever_arm): camera on the windscreen looking forward (or right for ``side``) and down,
    with a small misalignment; the GNSS antenna on the roof."""
    mis = np.zeros(3) if rng is None else rng.normal(0, np.deg2rad(0.4), 3)
    yaw = 0.0 if variant == "forward" else -np.pi / 2
    R = (Rotation.from_euler("zyx", [yaw + mis[0], np.deg2rad(pitch_down_deg) + mis[1], mis[2]]).as_matrix()
         @ R_BODY_CAM_FORWARD)
    t = np.array([1.6, 0.0, 1.0]) if variant == "forward" else np.array([0.8, -0.7, 1.1])
    return make_T(R, t), np.array([0.2, 0.0, 1.25])


def plan_drive(route: Route, cfg: CityConfig, rng: np.random.Generator, duration: float, s_start: float = 25.0,
               ds: float = 0.25) -> DrivePlan:
    v_cruise = rng.uniform(7.5, 10.0)
    a_acc, a_dec, a_lat = 1.2, 1.8, 1.5
    s = np.arange(s_start, route.length - 5.0, ds)
    kap = np.interp(s, route.s, route.curvature)
    kap = np.convolve(kap, np.ones(41) / 41, mode="same")  # drivers cut curves smoothly
    vmax = np.minimum(v_cruise, np.sqrt(a_lat / np.maximum(np.abs(kap), 1e-6)))
    vmax[0] = min(vmax[0], 4.0)
    stops = []
    for si in route.intersections:
        if si > s_start + 30 and rng.random() < 0.5:
            stops.append((si - 9.0, rng.uniform(3.0, 6.0)))
    stop_idx = {}
    for s_stop, dwell in stops:
        i = int(np.searchsorted(s, s_stop))
        if 0 < i < len(s):
            vmax[i] = 0.0
            stop_idx[i] = dwell
    v = vmax.copy()
    for i in range(1, len(v)):
        v[i] = min(v[i], np.sqrt(v[i - 1] ** 2 + 2 * a_acc * ds))
    for i in range(len(v) - 2, -1, -1):
        v[i] = min(v[i], np.sqrt(v[i + 1] ** 2 + 2 * a_dec * ds))
    # time nodes; between nodes the acceleration is constant (speed continuous), stops add a dwell
    dt = 2 * ds / np.maximum(v[:-1] + v[1:], 1e-6)
    t_n, s_n, v_n, a_n = [0.0], [s[0]], [v[0]], []
    stop_times = []
    for i in range(len(dt)):
        a_n.append((v[i + 1] ** 2 - v[i] ** 2) / (2 * ds))
        t_n.append(t_n[-1] + dt[i])
        s_n.append(s[i + 1])
        v_n.append(v[i + 1])
        if (i + 1) in stop_idx:
            t0 = t_n[-1]
            a_n.append(0.0)
            t_n.append(t0 + stop_idx[i + 1])
            s_n.append(s[i + 1])
            v_n.append(0.0)
            stop_times.append((t0, t0 + stop_idx[i + 1]))
        if t_n[-1] > duration + 2.0:
            break
    a_n.append(0.0)
    t_n, s_n, v_n, a_n = map(np.asarray, (t_n, s_n, v_n, a_n))
    if t_n[-1] < duration:
        raise ValueError("route too short for the drive duration")
    t = np.arange(0.0, duration + 1.0 + 1e-9, 0.01)
    k = np.clip(np.searchsorted(t_n, t, side="right") - 1, 0, len(t_n) - 1)
    tau = t - t_n[k]
    s_t = s_n[k] + v_n[k] * tau + 0.5 * a_n[k] * tau ** 2
    speed = v_n[k] + a_n[k] * tau
    # lateral offset: outer right lane, with lane changes to the inner lane and back
    lw = cfg.lane_width
    lanes = [-(cfg.lanes_per_direction - 0.5) * lw, -0.5 * lw]
    s_grid = np.arange(s_t[0] - 5, s_t[-1] + 5, 0.5)
    off = np.full(len(s_grid), lanes[0])
    cur = 0
    s_change = s_t[0] + rng.uniform(30, 80)
    while s_change < s_grid[-1]:
        L = rng.uniform(35, 55)
        w = np.clip((s_grid - s_change) / L, 0, 1)
        blend = 0.5 - 0.5 * np.cos(np.pi * w)
        nxt = 1 - cur
        off = np.where(s_grid >= s_change, lanes[cur] + (lanes[nxt] - lanes[cur]) * blend, off)
        cur = nxt
        s_change += L + rng.uniform(60, 140)
    p, tan, nrm = route.frame(s_grid)
    path = p + off[:, None] * nrm
    dpath = np.gradient(path, s_grid, axis=0)
    yaw_grid = np.unwrap(np.arctan2(dpath[:, 1], dpath[:, 0]))
    xy = np.column_stack([np.interp(s_t, s_grid, path[:, 0]), np.interp(s_t, s_grid, path[:, 1])])
    yaw = np.interp(s_t, s_grid, yaw_grid)
    acc = np.convolve(a_n[k], np.ones(50) / 50, mode="same")  # the body pitches smoothly (0.5 s)
    yaw_rate = np.gradient(yaw, t)
    pitch = -0.006 * acc
    roll = 0.004 * speed * yaw_rate
    poses = np.tile(np.eye(4), (len(t), 1, 1))
    poses[:, :3, :3] = Rotation.from_euler("ZYX", np.column_stack([yaw, pitch, roll])).as_matrix()
    poses[:, 0, 3], poses[:, 1, 3], poses[:, 2, 3] = xy[:, 0], xy[:, 1], BODY_HEIGHT
    return DrivePlan(t=t, s=s_t, poses=poses, speed=speed, stops=stop_times)
