"""GNSS as it behaves in a city.

Error of each fix = white noise + a multipath bias (first-order Gauss-Markov, correlation time ``tau_s``) whose
standard deviation grows linearly with the fraction of the sky hidden by buildings, + non-line-of-sight
outliers of tens of metres (more likely where more sky is hidden), with outages (random intervals and where
almost no sky is visible).  The reported sigma follows the true error level, except in a fraction of fixes
(and in every outlier) where it is too optimistic, as receivers' are.

The hidden-sky fraction is found by ray casting a hemisphere of directions above the elevation mask from the
antenna through the city model (VirtualCamera.occluded).
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict

from fusionloc.types import GnssFix, Trajectory


class GnssErrorModel(BaseModel):
    """Urban GNSS error model (metres, seconds).  sigma_* are per horizontal axis unless noted."""

    model_config = ConfigDict(extra="forbid")

    rate_hz: float = 5.0
    sigma_white_h: float = 0.3
    sigma_white_v: float = 0.6
    sigma_mp_open: float = 0.4         # multipath bias under open sky
    sigma_mp_blocked: float = 8.0      # ... with the whole sky hidden (linear in between)
    mp_vertical_factor: float = 1.6
    tau_s: float = 30.0                # Gauss-Markov correlation time (10-60 s)
    nlos_prob_open: float = 0.0        # outlier probability per fix under open sky
    nlos_prob_blocked: float = 0.12    # ... with the whole sky hidden (linear in between)
    nlos_range_m: tuple[float, float] = (15.0, 50.0)  # horizontal outlier size
    nlos_burst_s: float = 2.0          # mean duration of one NLOS episode (same reflection, same offset)
    outage_per_min: float = 0.3        # random outages per minute
    outage_s: tuple[float, float] = (3.0, 8.0)
    outage_hidden: float = 0.85        # no fix where more of the sky is hidden
    optimistic_prob: float = 0.25      # share of fixes whose reported sigma is too small
    optimistic_factor: tuple[float, float] = (0.2, 0.5)
    elevation_mask_deg: float = 10.0

    def sigma_mp(self, hidden: np.ndarray) -> np.ndarray:
        return self.sigma_mp_open + (self.sigma_mp_blocked - self.sigma_mp_open) * np.clip(hidden, 0, 1)

    def nlos_prob(self, hidden: np.ndarray) -> np.ndarray:
        return self.nlos_prob_open + (self.nlos_prob_blocked - self.nlos_prob_open) * np.clip(hidden, 0, 1)

    def expected_horizontal_rms(self, hidden: np.ndarray) -> float:
        """RMS of the horizontal error of the fixes that are not outliers, for these hidden fractions."""
        return float(np.sqrt(np.mean(2 * (self.sigma_white_h ** 2 + self.sigma_mp(hidden) ** 2))))


def sky_directions(elevation_mask_deg: float = 10.0, n_az: int = 16, n_el: int = 6) -> np.ndarray:
    """(n_az*n_el, 3) unit directions spread over the sky above the mask (uniform in azimuth and elevation)."""
    el = np.deg2rad(np.linspace(elevation_mask_deg, 85.0, n_el))
    az = np.linspace(0, 2 * np.pi, n_az, endpoint=False)
    E, A = np.meshgrid(el, az)
    A = A + 0.5 * (2 * np.pi / n_az) * (np.arange(n_el)[None, :] % 2)  # staggered rings
    return np.column_stack([(np.cos(E) * np.cos(A)).ravel(), (np.cos(E) * np.sin(A)).ravel(), np.sin(E).ravel()])


def hidden_sky_fraction(vc, positions: np.ndarray, elevation_mask_deg: float = 10.0) -> np.ndarray:
    """(N,) fraction of sky directions (above the mask) blocked by the model, seen from each position."""
    positions = np.asarray(positions, float).reshape(-1, 3)
    dirs = sky_directions(elevation_mask_deg)
    o = np.repeat(positions + [0, 0, 0.05], len(dirs), axis=0)
    d = np.tile(dirs, (len(positions), 1))
    occ = vc.occluded(o, d).reshape(len(positions), len(dirs))
    return occ.mean(axis=1)


def simulate_errors(t: np.ndarray, hidden: np.ndarray, model: GnssErrorModel, rng: np.random.Generator) -> dict:
    """Errors at times ``t`` (sorted) for hidden-sky fractions ``hidden``.

    Returns error (N,3), sigma (N,3) reported, outlier (N,) bool, valid (N,) bool (False = no fix: outage).
    """
    t = np.asarray(t, float)
    hidden = np.broadcast_to(np.asarray(hidden, float), t.shape)
    n = len(t)
    vf = np.array([1.0, 1.0, model.mp_vertical_factor])
    # unit-variance first-order Gauss-Markov bias per axis
    b = np.empty((n, 3))
    w = rng.standard_normal((n, 3))
    if n:
        b[0] = w[0]
        dt = np.diff(t)
        phi = np.exp(-dt / model.tau_s)
        q = np.sqrt(1 - phi ** 2)
        for k in range(1, n):
            b[k] = phi[k - 1] * b[k - 1] + q[k - 1] * w[k]
    smp = model.sigma_mp(hidden)
    swh = np.array([model.sigma_white_h, model.sigma_white_h, model.sigma_white_v])
    err = smp[:, None] * vf * b + rng.standard_normal((n, 3)) * swh
    # NLOS episodes: a two-state Markov chain whose stationary probability is nlos_prob(hidden); one offset
    # per episode (one reflecting facade), with a small drift
    p = np.clip(model.nlos_prob(hidden), 0.0, 0.95)
    u = rng.random(n)
    ang = rng.uniform(0, 2 * np.pi, n)
    mag = rng.uniform(*model.nlos_range_m, n)
    vert = rng.normal(0, 0.5 * model.nlos_range_m[0], n)
    outlier = np.zeros(n, bool)
    offset = np.zeros((n, 3))
    dts = np.diff(t, prepend=t[0] - (t[1] - t[0] if n > 1 else 1.0))
    cur = None
    for k in range(n):
        q_exit = min(1.0, dts[k] / model.nlos_burst_s) if model.nlos_burst_s > 0 else 1.0
        q_enter = min(1.0, p[k] / max(1 - p[k], 1e-9) * q_exit)
        if cur is None:
            if (u[k] < p[k]) if k == 0 or q_exit >= 1.0 else (u[k] < q_enter):
                cur = np.array([mag[k] * np.cos(ang[k]), mag[k] * np.sin(ang[k]), vert[k]])
        elif u[k] < q_exit:
            cur = None
            if q_exit >= 1.0 and rng.random() < p[k]:  # independent epochs
                cur = np.array([mag[k] * np.cos(ang[k]), mag[k] * np.sin(ang[k]), vert[k]])
        if cur is not None:
            outlier[k] = True
            offset[k] = cur * (1 + 0.05 * w[k, 0])
    err += offset
    # reported sigma
    honest = np.sqrt(swh ** 2 + (smp[:, None] * vf) ** 2) * rng.uniform(0.8, 1.25, (n, 1))
    optimistic = (rng.random(n) < model.optimistic_prob) | outlier
    honest[optimistic] *= rng.uniform(*model.optimistic_factor, (int(optimistic.sum()), 1))
    # outages
    valid = hidden <= model.outage_hidden
    if n and model.outage_per_min > 0:
        span = t[-1] - t[0]
        n_out = rng.poisson(model.outage_per_min * span / 60.0)
        for _ in range(n_out):
            t0 = rng.uniform(t[0], t[-1])
            valid &= ~((t >= t0) & (t < t0 + rng.uniform(*model.outage_s)))
    return {"error": err, "sigma": honest, "outlier": outlier, "valid": valid, "hidden": hidden.copy()}


def simulate_gnss(t: np.ndarray, antenna: np.ndarray, hidden: np.ndarray, model: GnssErrorModel,
                  rng: np.random.Generator) -> tuple[list[GnssFix], dict]:
    """GNSS fixes of the antenna at times t (true positions ``antenna`` (N,3)), and the truth behind them."""
    sim = simulate_errors(t, hidden, model, rng)
    meas = np.asarray(antenna, float) + sim["error"]
    fixes = [GnssFix(float(t[i]), meas[i].copy(), sim["sigma"][i].copy()) for i in np.flatnonzero(sim["valid"])]
    sim["t"] = np.asarray(t, float)
    sim["antenna"] = np.asarray(antenna, float)
    return fixes, sim


def antenna_positions(poses: np.ndarray, lever_arm: np.ndarray) -> np.ndarray:
    """(N,3) antenna position: T_world_body applied to the lever arm (rotated with the body)."""
    return poses[:, :3, :3] @ np.asarray(lever_arm, float) + poses[:, :3, 3]


def degrade_reference_gnss(reference: Trajectory, lever_arm, sigma_m: float = 5.0, seed: int = 0, vc=None,
                           model: GnssErrorModel | None = None) -> list[GnssFix]:
    """Urban-GNSS fixes generated from a (high-grade) reference trajectory of a real drive.

    sigma_m: multipath sigma per horizontal axis with the whole sky hidden (``sigma_mp_blocked``).
    vc: a VirtualCamera over the city model for the hidden-sky fraction; None assumes 0.35 everywhere.
    """
    from fusionloc.geometry import interpolate_poses

    model = (model or GnssErrorModel()).model_copy(update={"sigma_mp_blocked": float(sigma_m)})
    if len(reference) == 0:
        return []
    t = np.arange(reference.t[0], reference.t[-1] + 1e-9, 1.0 / model.rate_hz)
    poses = interpolate_poses(reference.t, reference.poses, t)
    ant = antenna_positions(poses, lever_arm)
    hidden = hidden_sky_fraction(vc, ant, model.elevation_mask_deg) if vc is not None else np.full(len(t), 0.35)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 8080]))
    return simulate_gnss(t, ant, hidden, model, rng)[0]
