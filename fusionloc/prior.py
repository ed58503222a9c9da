"""The causal prior of each frame: where the camera is before its image is looked at, from the past only.

Parts: the robust GNSS-track fit (``fit_track``: the one line/parabola fit of the antenna track in the code),
the heading alignment and guard that use it, the search sizing of model_edges from the prior's covariance
(``search_for_prior``) and ``CausalPrior``, which feeds the predictor (a light EKF) the GNSS fixes up to each
frame time and the map fixes of the frames before it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from fusionloc.types import GnssFix, MapFix

if TYPE_CHECKING:
    from fusionloc.config import FusionlocConfig
    from fusionloc.matching.config import MatchingConfig

#: residuals (in each fix's sigma) beyond which a fix does not count for a candidate track line (2-D, 99 %)
INLIER_SIGMAS = 3.03

#: what each platform changes in the defaults (a run's own settings win): a handheld camera has no car
#: constraints (it slips sideways, tilts, turns on the spot), and its track says nothing about where it looks
PLATFORMS: dict[str, dict] = {
    "vehicle": {},
    "handheld": {
        # not the photos' compass: fewer headings searched lose the comparison that refuses wrong fixes
        # (docs/rehearsal.md, "The photos' compass")
        "run": {"prior_attitude": "unknown"},
        "fusion": {"motion": {"nonholonomic_sigma": 0.0, "upright_sigma_deg": [0.0, 0.0], "accel_sigma": 3.0,
                              "accel_axis_scale": [1.0, 1.0, 1.0], "angular_accel_sigma_deg": 90.0,
                              "angular_axis_scale": [1.0, 1.0, 1.0]},
                   # photos minutes apart still confirm each other: the GNSS bias has decorrelated by then,
                   # and the test widens with it
                   "map_fix": {"corroboration": {"window_s": 600.0}}},
    },
}


@dataclass(frozen=True)
class TrackFit:
    """The GNSS antenna track near time ``t`` from a robust fit.

    position: (2,) east/north at t (local frame, m); velocity: (2,) m/s; yaw: rad from east, counter-clockwise;
    yaw_sigma: rad; span_m: distance covered by the inlying fixes; inliers: (n,) bool over ``times``;
    times: (n,) the fixes' times that entered the fit.
    """

    t: float
    position: np.ndarray
    velocity: np.ndarray
    yaw: float
    yaw_sigma: float
    span_m: float
    scatter_m: float
    inliers: np.ndarray
    times: np.ndarray

    @property
    def speed(self) -> float:
        return float(np.hypot(*self.velocity))


def _horizontal_sigma(g: GnssFix) -> float:
    s = np.asarray(g.sigma, float)[:2]
    return float(np.sqrt(np.mean(s ** 2)))


def fit_track(gnss: Sequence[GnssFix], t: float, t0: float, t1: float | None = None, *, order: int = 1,
              sigma_floor_m: float = 0.05) -> TrackFit | None:
    """The antenna track at ``t`` from the fixes in [t0, t1] (t1 = t: the past only), robust to outliers.

    Candidate lines through every pair of fixes (a seeded subset when there are many) are scored by the
    truncated squared residuals in each fix's own sigma (MSAC); the best start is refined with a Cauchy loss
    (scipy least_squares), as a line or, with ``order`` 2, a parabola.  A burst of fixes metres off (multipath,
    a wrong fix run) then neither turns nor shifts the track.  None with fewer than 2 usable fixes."""
    from scipy.optimize import least_squares

    t1 = t if t1 is None else t1
    near = [g for g in gnss if t0 - 1e-9 <= g.t <= t1 + 1e-9 and np.all(np.isfinite(g.position[:2]))
            and np.all(np.isfinite(g.sigma[:2]))]
    if len(near) < 2:
        return None
    tau = np.array([g.t for g in near]) - t
    z = np.array([g.position[:2] for g in near], float)
    sig = np.maximum(np.array([_horizontal_sigma(g) for g in near]), sigma_floor_m)
    n = len(near)
    i, j = np.triu_indices(n, 1)
    keep = np.abs(tau[j] - tau[i]) > 1e-6
    i, j = i[keep], j[keep]
    if len(i) == 0:
        return None
    if len(i) > 400:  # enough candidates to find an outlier-free pair; seeded, so a run repeats itself
        pick = np.random.default_rng(0).choice(len(i), 400, replace=False)
        i, j = i[pick], j[pick]
    v = (z[j] - z[i]) / (tau[j] - tau[i])[:, None]  # (P,2)
    a = z[i] - v * tau[i][:, None]
    r = np.linalg.norm(z[None] - a[:, None] - v[:, None] * tau[None, :, None], axis=2) / sig[None]
    cost = np.minimum(r, INLIER_SIGMAS) ** 2
    best = int(np.argmin(cost.sum(axis=1)))
    inl = r[best] < INLIER_SIGMAS
    deg = order if inl.sum() > order + 1 else 1

    def design(tt):
        return np.column_stack([tt ** k for k in range(deg + 1)])  # 1, tau, tau^2

    A = design(tau)
    x0 = np.zeros((deg + 1, 2))
    x0[0], x0[1] = a[best], v[best]

    def resid(x):
        return ((z - A @ x.reshape(deg + 1, 2)) / sig[:, None]).ravel()

    J = -np.kron(A / sig[:, None], np.eye(2))  # resid is linear in x: its Jacobian is constant

    sol = least_squares(resid, x0.ravel(), jac=lambda x: J, loss="cauchy", f_scale=1.0)
    coef = sol.x.reshape(deg + 1, 2)
    res = np.linalg.norm(z - A @ coef, axis=1)
    inl = res / sig < INLIER_SIGMAS
    if inl.sum() < 2:
        return None
    vel = coef[1]
    speed = float(np.hypot(*vel))
    tin = tau[inl]
    span = speed * float(tin.max() - tin.min())
    dof = max(2 * (int(inl.sum()) - deg - 1), 1)
    scatter = float(np.sqrt(np.sum(res[inl] ** 2) / dof))
    s_eff = max(float(np.median(sig[inl])), scatter) if inl.sum() > deg + 1 else float(np.median(sig[inl]))
    stt = float(np.sum((tin - tin.mean()) ** 2))
    yaw_sigma = float(np.arctan2(s_eff / np.sqrt(max(stt, 1e-12)), speed)) if speed > 0 else np.pi
    return TrackFit(t=float(t), position=coef[0].copy(), velocity=vel.copy(), yaw=float(np.arctan2(vel[1], vel[0])),
                    yaw_sigma=yaw_sigma, span_m=span, scatter_m=scatter, inliers=inl,
                    times=tau + t)


def turn_to_heading(T_world_body: np.ndarray, yaw: float, lever_arm: np.ndarray, *, level: bool = False
                    ) -> np.ndarray:
    """The body pose turned about the antenna (which GNSS measures) to heading ``yaw``; with ``level`` the
    attitude is the heading alone (pitch and roll zero)."""
    from scipy.spatial.transform import Rotation

    R = np.asarray(T_world_body, float)[:3, :3]
    antenna = T_world_body[:3, 3] + R @ lever_arm
    if level:
        R_new = Rotation.from_euler("z", yaw).as_matrix()
    else:
        d = yaw - float(np.arctan2(R[1, 0], R[0, 0]))
        R_new = Rotation.from_euler("z", d).as_matrix() @ R
    T = np.eye(4)
    T[:3, :3] = R_new
    T[:3, 3] = antenna - R_new @ lever_arm
    return T


def align_heading(T_world_body: np.ndarray, gnss: Sequence[GnssFix], t: float, lever_arm: np.ndarray,
                  window_s: float, *, with_sigma: bool = False, level: bool = True
                  ) -> np.ndarray | tuple[np.ndarray, float | None]:
    """Initial alignment: the heading of the past GNSS track (``window_s`` before ``t``), the antenna position
    kept, the attitude level (``level``) or the prior's roll and pitch kept.  Used only while the causal prior
    cannot know the heading yet (the first seconds); a track shorter than its noise leaves the prior as it
    is.  ``with_sigma``: (pose, the fitted heading's sigma in rad, None where the prior was left as it is)."""
    fit = fit_track(gnss, t, t - window_s)
    if fit is None:
        return (T_world_body, None) if with_sigma else T_world_body
    sigma = float(np.median([_horizontal_sigma(g) for g in gnss if fit.times[0] <= g.t <= t + 1e-9]))
    if fit.span_m < max(2.0, 2.0 * sigma):  # standing still or too noisy: no better heading than the prior's
        return (T_world_body, None) if with_sigma else T_world_body
    T = turn_to_heading(T_world_body, fit.yaw, lever_arm, level=level)
    return (T, fit.yaw_sigma) if with_sigma else T


def level_attitude_known(cov6: np.ndarray, upright_sigma_deg: Sequence[float]) -> bool:
    """Whether the prior knows its roll and pitch better than a level body would (the motion model's upright
    sigmas); without upright sigmas (a platform that tilts) a level body says nothing, so it is always kept."""
    upright = np.deg2rad(np.asarray(upright_sigma_deg, float)[:2])
    return bool(np.any(upright <= 0) or np.all(np.sqrt(np.clip(np.diag(cov6)[:2], 0, None)) < upright))


def aligned_covariance(cov6: np.ndarray, yaw_sigma: float, upright_sigma_deg: Sequence[float], level: bool
                       ) -> np.ndarray:
    """The prior's covariance after ``align_heading``: its heading is the track fit's (that fit's sigma), so
    the predictor's yaw row, which described the heading it replaced, goes; a ``level`` attitude's roll and
    pitch take the motion model's upright sigmas (a car's attitude is near level); the position block stays."""
    cov = np.array(cov6, float, copy=True)
    if level:
        cov[:3, :] = cov[:, :3] = 0.0
        cov[0, 0], cov[1, 1] = np.deg2rad(np.asarray(upright_sigma_deg, float)[:2]) ** 2
    else:
        cov[2, :] = cov[:, 2] = 0.0
    cov[2, 2] = yaw_sigma ** 2
    return cov


def guard_heading(T_world_body: np.ndarray, gnss: Sequence[GnssFix], t: float, lever_arm: np.ndarray,
                  window_s: float, guard_deg: float, sigma_prior_yaw: float = 0.0) -> np.ndarray:
    """Heading guard: when the prior's heading disagrees with the past GNSS track's by more than
    ``guard_deg`` and 3 sigma of the difference, turn the prior to the track's heading about the antenna
    (wrong map fixes can turn a filter that GNSS positions alone turn back only slowly)."""
    fit = fit_track(gnss, t, t - window_s, order=2)
    if fit is None or int(fit.inliers.sum()) < 4 or fit.span_m < 5.0 or fit.speed < 1.0:
        return T_world_body
    sigma = float(np.hypot(fit.yaw_sigma, sigma_prior_yaw))
    R = T_world_body[:3, :3]
    d = (fit.yaw - float(np.arctan2(R[1, 0], R[0, 0])) + np.pi) % (2 * np.pi) - np.pi
    if abs(d) <= max(np.deg2rad(guard_deg), 3.0 * sigma):
        return T_world_body
    return turn_to_heading(T_world_body, fit.yaw, lever_arm)


def search_for_prior(cfg: FusionlocConfig, T_world_body: np.ndarray, cov6: np.ndarray) -> MatchingConfig:
    """model_edges searches only as far as the prior is uncertain: with a good causal prior the far starts
    only find window aliases, and the region search is not needed (it is sized to twice the prior's sigma,
    at most its configured spread)."""
    if not cfg.run.adapt_search or cfg.run.method != "model_edges" or not np.all(np.isfinite(cov6)):
        return cfg.matching
    from fusionloc.geometry import position_cov_world

    sigma_h = float(np.sqrt(max(np.trace(position_cov_world(T_world_body, cov6)[:2, :2]) / 2.0, 0.0)))
    sigma_deg = float(np.rad2deg(np.sqrt(max(np.max(np.linalg.eigvalsh(cov6[:3, :3])), 0.0))))
    me = cfg.matching.model_edges
    search = min(me.search_m, 2.5 * sigma_h)
    if search < 1.0:
        search = 0.0
    region = me.region_search and (sigma_h > 0.75 or sigma_deg > 1.5)
    update = {"search_m": search, "region_search": region,
              "region_sigma_m": float(np.clip(2.0 * sigma_h, min(cfg.run.region_sigma_floor_m, me.region_sigma_m),
                                              me.region_sigma_m)),
              "region_sigma_deg": float(np.clip(2.0 * sigma_deg, 0.5, me.region_sigma_deg))}
    if all(getattr(me, k) == v for k, v in update.items()):
        return cfg.matching
    return cfg.matching.model_copy(update={"model_edges": me.model_copy(update=update)})


#: the end of a causal prior's source while its heading is not known yet (the frontend searches it)
NO_HEADING_YET = "+no heading yet"


@dataclass(frozen=True)
class Prior:
    """One frame's prior: the camera pose to render at, the body pose and its covariance (None where the
    prior is the reference perturbed) and the matcher settings sized to it."""

    T_world_cam: np.ndarray
    T_world_body: np.ndarray | None
    cov: np.ndarray | None
    matching: MatchingConfig
    source: str
    #: None: the heading is the prior's; a value (degrees, 1 sigma): the frontend searches headings over twice
    #: that around it (180: all round)
    heading_sigma_deg: float | None = None

    @property
    def heading_known(self) -> bool:
        return self.heading_sigma_deg is None


def prior_attitude(cfg: FusionlocConfig) -> str:
    """The attitude part of the configured prior ('auto' resolved: the reference's for a reference_perturbed
    position, else the platform's)."""
    a = cfg.run.prior_attitude
    if a != "auto":
        return a
    if cfg.run.prior == "reference_perturbed":
        return "reference_perturbed"
    return str(PLATFORMS.get(cfg.run.platform, {}).get("run", {}).get("prior_attitude", "track"))


def given_body_rotation(heading_deg: float, pitch_deg: float = 0.0, roll_deg: float = 0.0) -> np.ndarray:
    """R_world_body from a compass heading (clockwise from grid north), pitch (nose up) and roll (right side
    down) in degrees; body x forward, y left, z up."""
    from fusionloc.geometry import body_pose_from_heading

    yaw = np.deg2rad(90.0 - heading_deg)
    # body_pose_from_heading's pitch is about the body y axis (left): nose up is a negative rotation
    return body_pose_from_heading(np.zeros(3), yaw, -np.deg2rad(pitch_deg), np.deg2rad(roll_deg))[:3, :3]


class CausalPrior:
    """Each frame's prior from what was measured before it: GNSS fixes up to the frame time and the map fixes
    of earlier frames, through the predictor, the alignment while its heading is unknown, and the guard."""

    def __init__(self, gnss: Sequence[GnssFix], T_body_cam: np.ndarray, lever_arm: np.ndarray,
                 cfg: FusionlocConfig, lod: int, compass: tuple[np.ndarray, np.ndarray] | None = None):
        """compass: (frame times, headings in degrees from grid north, NaN where a photo has none) for
        prior_attitude = compass."""
        from fusionloc.fusion import CausalPredictor

        self.compass = None if compass is None else (np.asarray(compass[0], float), np.asarray(compass[1], float))
        self.cfg = cfg
        self.T_body_cam = np.asarray(T_body_cam, float)
        self.lever_arm = np.asarray(lever_arm, float)
        self.gnss = sorted(gnss, key=lambda g: g.t)
        self._next = 0
        self.predictor = CausalPredictor(self.T_body_cam, self.lever_arm, cfg.fusion)
        self._rng = np.random.default_rng(cfg.gnss_degrade.seed + 1000 * lod)

    def at(self, t: float, T_true_cam: np.ndarray | None = None, index: int = -1) -> Prior:
        """The prior at frame time t (GNSS up to t is taken in first); ``index``: the frame's place in the loop."""
        from fusionloc.geometry import perturb_pose

        run = self.cfg.run
        while self._next < len(self.gnss) and self.gnss[self._next].t <= t + 1e-9:
            self.predictor.add_gnss(self.gnss[self._next])
            self._next += 1
        T_body, cov = self.predictor.predict(t)
        past = self.gnss[:self._next]
        source = "predictor"
        attitude = prior_attitude(self.cfg)
        needs_reference = run.prior == "reference_perturbed" or attitude == "reference_perturbed"
        if needs_reference and T_true_cam is None:
            from fusionloc.errors import ConfigError

            raise ConfigError("run.prior / run.prior_attitude = reference_perturbed needs a drive with a reference")
        T_ref = np.eye(4) if T_true_cam is None else np.asarray(T_true_cam, float)
        if run.prior == "reference_perturbed":
            T = perturb_pose(T_ref, self._rng, run.prior_offset_m, run.prior_offset_deg)
            if attitude == "reference_perturbed":
                return Prior(T, None, None, self.cfg.matching, "reference_perturbed")
            T_body = T @ np.linalg.inv(self.T_body_cam)  # the position part; the attitude follows below
            source = "reference_perturbed position"
        heading_sigma = None
        if attitude == "track":
            if run.align_heading_window_s > 0 and np.sqrt(cov[2, 2]) > np.deg2rad(run.align_heading_sigma_deg):
                upright = self.cfg.fusion.motion.upright_sigma_deg
                # the predictor's roll and pitch stay where it knows them (the honest covariance describes them)
                level = not (run.honest_aligned_cov and level_attitude_known(cov, upright))
                T_body, yaw_sigma = align_heading(T_body, past, t, self.lever_arm, run.align_heading_window_s,
                                                  with_sigma=True, level=level)
                if yaw_sigma is not None:
                    source += "+track heading"
                    if run.honest_aligned_cov:
                        cov = aligned_covariance(cov, yaw_sigma, upright, level)
                else:
                    # neither the predictor nor a track knows the heading yet (the drive's first frames): the
                    # frontend searches it, where the prior's own heading is an arbitrary one
                    source += NO_HEADING_YET
                    heading_sigma = min(180.0, float(np.degrees(np.sqrt(cov[2, 2]))))
            elif run.heading_guard_deg > 0:
                T_body = guard_heading(T_body, past, t, self.lever_arm, run.align_heading_window_s,
                                       run.heading_guard_deg, float(np.sqrt(max(cov[2, 2], 0.0))))
            return Prior(T_body @ self.T_body_cam, T_body, cov, search_for_prior(self.cfg, T_body, cov), source,
                         heading_sigma_deg=heading_sigma)
        antenna = T_body[:3, 3] + T_body[:3, :3] @ self.lever_arm  # what GNSS measured stays where it is
        if attitude == "compass":
            heading = self._compass_at(t)
            if heading is None:
                from fusionloc.counted import count

                count("no compass heading: searched", "a frame's photo has no GPSImgDirection: its heading is "
                      "searched all round")
                attitude = "unknown"
            else:  # the level body turned so that the optical axis looks along the compass
                b = self.T_body_cam[:3, :3] @ np.array([0.0, 0.0, 1.0])
                R = given_body_rotation(heading + float(np.degrees(np.arctan2(b[1], b[0]))))
                heading_sigma = self.cfg.fusion.compass.sigma_deg
                sigma_rot = np.deg2rad(heading_sigma)
        if attitude == "given":
            if run.prior_heading_deg is None:
                from fusionloc.errors import ConfigError

                raise ConfigError("run.prior_attitude = given needs run.prior_heading_deg")
            R = given_body_rotation(run.prior_heading_deg, run.prior_pitch_deg, run.prior_roll_deg)
            sigma_rot = np.deg2rad(run.prior_attitude_sigma_deg)
        elif attitude == "reference_perturbed":
            R_cam = perturb_pose(T_ref, self._rng, 0.0, run.prior_offset_deg)[:3, :3]
            R = R_cam @ self.T_body_cam[:3, :3].T
            sigma_rot = np.deg2rad(max(run.prior_offset_deg, 0.5))
        elif attitude == "unknown":  # level, heading searched by the frontend
            R = np.eye(3)
            sigma_rot, heading_sigma = np.pi, 180.0
        T_body = np.eye(4)
        T_body[:3, :3] = R
        T_body[:3, 3] = antenna - R @ self.lever_arm
        cov = np.array(cov, float, copy=True)
        cov[:3, :3] = np.eye(3) * sigma_rot ** 2
        cov[:3, 3:] = cov[3:, :3] = 0.0
        return Prior(T_body @ self.T_body_cam, T_body, cov, search_for_prior(self.cfg, T_body, cov),
                     f"{source}+{attitude} attitude", heading_sigma_deg=heading_sigma)

    def _compass_at(self, t: float) -> float | None:
        """The compass heading of the frame at time t, None where there is none."""
        if self.compass is None or len(self.compass[0]) == 0:
            return None
        times, deg = self.compass
        k = int(np.argmin(np.abs(times - t)))
        return float(deg[k]) if abs(times[k] - t) < 1e-6 and np.isfinite(deg[k]) else None

    def add_map_fix(self, fix: MapFix) -> None:
        """A frame's map fix, for the frames after it (only the causal prior takes them)."""
        if fix.ok and self.cfg.run.prior == "causal":
            self.predictor.add_map_fix(fix)


class OfflinePrior:
    """Each frame's prior from the GNSS-only smoother over the whole drive (past and future fixes): a pure
    function of the frame time and the GNSS, so frames can be localised in any order or in parallel chunks."""

    def __init__(self, gnss: Sequence[GnssFix], T_body_cam: np.ndarray, lever_arm: np.ndarray,
                 cfg: FusionlocConfig, times: np.ndarray):
        from fusionloc.fusion import run_estimator

        self.cfg = cfg
        self.T_body_cam = np.asarray(T_body_cam, float)
        self.times = np.asarray(times, float)
        # the smoother evaluates each time on its own (interpolation and a window fit), so a chunk's
        # priors equal the whole drive's at the same frames
        self.smoothed = run_estimator("gnss", self.times, list(gnss), [], self.T_body_cam, lever_arm, cfg.fusion)

    def at(self, t: float, T_true_cam: np.ndarray | None = None, index: int = -1) -> Prior:
        k = int(np.argmin(np.abs(self.times - t)))
        T_body = self.smoothed.poses[k]
        cov = self.smoothed.cov[k] if self.smoothed.cov is not None else np.full((6, 6), np.nan)
        return Prior(T_body @ self.T_body_cam, T_body, cov, search_for_prior(self.cfg, T_body, cov), "offline")

    def add_map_fix(self, fix: MapFix) -> None:
        """Map fixes do not feed the offline prior (it would make the frames depend on each other)."""


def make_prior(gnss: Sequence[GnssFix], T_body_cam: np.ndarray, lever_arm: np.ndarray, cfg: FusionlocConfig,
               lod: int, times: np.ndarray, compass_deg: np.ndarray | None = None) -> CausalPrior | OfflinePrior:
    """The prior of ``cfg.run.prior`` for the frames at ``times``; compass_deg: their photos' compass headings
    (fusionloc.datasets.compass), for prior_attitude = compass."""
    if cfg.run.prior == "offline":
        return OfflinePrior(gnss, T_body_cam, lever_arm, cfg, times)
    compass = None if compass_deg is None else (np.asarray(times, float), np.asarray(compass_deg, float))
    return CausalPrior(gnss, T_body_cam, lever_arm, cfg, lod, compass)
