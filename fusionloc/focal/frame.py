"""Self-calibration of the focal length: views' poses and one shared focal adjusted together against their edges.

The residuals are model_edges' oriented chamfer terms (each model edge sample to the line of its nearest image
edge of similar direction, and each image edge pixel to the line through its nearest projected sample), so the
calibration minimises the same cost the matcher aligned the pose with, with a 7th unknown: the focal length's
log scale ``s`` (fx, fy <- fx e^s, fy e^s; the principal point and distortion stay).  For a pixel u = f x + c
(x the distorted normalised coordinate, which the focal does not change) du/ds = u - c, so a residual
r = n . (u - e) has dr/ds = n . (u - c).

Each view alone trades the focal against its position along the optical axis (their correlation is near -1 in a
street view), and a view's own minimum can run off along that valley; with the focal shared by all views and each
pose its own, the views hold each other (the normal equations are solved with the poses eliminated, a Schur
complement onto the focal).  A view that disagrees with the others (a fix in a wrong basin) is found by its own
focal estimate at the joint solution, tested against its sigma, and left out.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from types import SimpleNamespace

import numpy as np
from scipy.spatial import cKDTree

from fusionloc.geometry import se3_exp
from fusionloc.matching.model_edges.config import ModelEdgesConfig
from fusionloc.matching.model_edges.cost import associate, bins_for, jacobian_uv, level_cost, robust_weight
from fusionloc.matching.model_edges.edges import ModelEdges
from fusionloc.matching.model_edges.pyramid import EdgeLevel
from fusionloc.types import CameraModel


def with_focal_scale(camera: CameraModel, scale: float) -> CameraModel:
    """The camera with fx, fy multiplied by ``scale`` (size, principal point and distortion kept)."""
    return CameraModel(camera.width, camera.height, camera.fx * scale, camera.fy * scale, camera.cx, camera.cy,
                       camera.dist)


def focal_jacobian(uv: np.ndarray, nx: np.ndarray, ny: np.ndarray, camera: CameraModel) -> np.ndarray:
    """(N,) d r / d s of point-to-line residuals r = n . (uv - e) for the log focal scale s (uv: (N,2) the
    projections with ``camera``, n = (nx, ny) the lines' unit normals)."""
    return nx * (uv[:, 0] - camera.cx) + ny * (uv[:, 1] - camera.cy)


@dataclass
class EdgeTerms:
    """The chamfer terms of one level at (pose, focal scale): r (M,) px of the level, J (M,7) d r / d [w, v, s],
    w (M,) term weights (1 forward, the reverse weight's share backward), valid (M,) bool, cost (robust)."""

    r: np.ndarray
    J: np.ndarray
    w: np.ndarray
    valid: np.ndarray
    cost: float
    n_forward: int


def edge_terms(T_world_cam: np.ndarray, s: float, me: ModelEdges, lvl: EdgeLevel, cfg: ModelEdgesConfig,
               reverse_weight: float) -> EdgeTerms:
    """Forward terms by model_edges' own association at the scaled focal; reverse terms: each image edge pixel of
    the level to its nearest projected sample within the truncation whose direction is within 45 degrees."""
    cam = with_focal_scale(lvl.camera, float(np.exp(s)))
    lvl_s = replace(lvl, camera=cam)
    trunc = cfg.dt_truncate_px
    a = associate(T_world_cam, me, lvl_s, trunc, bins_for(me.theta, cfg.n_orientation_bins), True, 0.0)
    H, W = lvl.dist.shape[1:]
    n = len(a.r)
    ui = np.clip(np.rint(a.u[:, 0]), 0, W - 1).astype(np.int64)
    vi = np.clip(np.rint(a.u[:, 1]), 0, H - 1).astype(np.int64)
    nn = lvl.nearest[bins_for(me.theta, cfg.n_orientation_bins), vi, ui]
    Js = np.where(a.valid, focal_jacobian(a.u, lvl.nx[nn], lvl.ny[nn], cam), 0.0)
    r, J, w, valid = [a.r], [np.column_stack([a.J, Js])], [np.ones(n)], [a.valid]
    z_ok = a.X_cam[:, 2] > 0.3
    inside = z_ok & (a.u[:, 0] >= 0) & (a.u[:, 0] < W) & (a.u[:, 1] >= 0) & (a.u[:, 1] < H)
    e = lvl.edge_idx
    if reverse_weight > 0 and inside.sum() >= 2 and len(e):
        pts = np.flatnonzero(inside)
        ex, ey = (e % W).astype(float), (e // W).astype(float)
        d, k = cKDTree(a.u[pts]).query(np.column_stack([ex, ey]), distance_upper_bound=trunc)
        found = np.isfinite(d)
        j = pts[np.where(found, k, 0)]
        dth = np.abs(np.mod(me.theta[j] - lvl.theta[e] + np.pi / 2, np.pi) - np.pi / 2)
        ok = found & (dth <= np.pi / 4)
        nx, ny = lvl.nx[e], lvl.ny[e]
        uvj = a.u[j]
        rr = nx * (uvj[:, 0] - ex) + ny * (uvj[:, 1] - ey)
        Ju, Jv = jacobian_uv(a.X_cam[j], cam)
        Jr = np.column_stack([nx[:, None] * Ju + ny[:, None] * Jv, focal_jacobian(uvj, nx, ny, cam)])
        r.append(np.where(ok, rr, 0.0))
        J.append(np.where(ok[:, None], Jr, 0.0))
        w.append(np.full(len(e), reverse_weight * n / len(e)))
        valid.append(ok)
    out = SimpleNamespace(r=np.concatenate(r), w=np.concatenate(w), valid=np.concatenate(valid))
    cost = level_cost(out, cfg, cfg.loss_scale_px, trunc)
    return EdgeTerms(out.r, np.vstack(J), out.w, out.valid, cost, int(a.valid.sum()))


@dataclass
class View:
    """One view to calibrate: its image edge levels (finest first), model edge samples, the starting pose (its fix
    with the initial focal) and the full image's width (the levels' pixels are scaled to it for the sigmas)."""

    levels: list[EdgeLevel]
    me: ModelEdges
    T_world_cam: np.ndarray
    full_width: int


@dataclass
class JointFocal:
    """The shared log focal scale s with its sigma, the views' poses, and per view its own estimate at the joint
    solution (s + one Gauss-Newton step with its pose eliminated), that estimate's sigma and its edge inliers."""

    s: float
    sigma: float
    T_world_cam: list[np.ndarray]
    view_s: np.ndarray
    view_sigma: np.ndarray
    n_inliers: np.ndarray

    @property
    def scale(self) -> float:
        return float(np.exp(self.s))


def _normal(terms: EdgeTerms, cfg: ModelEdgesConfig) -> tuple[np.ndarray, np.ndarray]:
    p = np.where(terms.valid, terms.w * robust_weight(terms.r, cfg.loss, cfg.loss_scale_px), 0.0)
    return terms.J.T @ (p[:, None] * terms.J), terms.J.T @ (p * terms.r)


def _eliminate(N: np.ndarray, g: np.ndarray) -> tuple[float, float, np.ndarray, np.ndarray]:
    """(information on s, gradient on s, N_pp^-1 N_ps, N_pp^-1 g_p) with the pose eliminated."""
    Npp = N[:6, :6] + 1e-9 * np.eye(6) * max(np.trace(N[:6, :6]), 1e-12)
    A = np.linalg.solve(Npp, np.column_stack([N[:6, 6], g[:6]]))
    return float(N[6, 6] - N[6, :6] @ A[:, 0]), float(g[6] - N[6, :6] @ A[:, 1]), A[:, 0], A[:, 1]


def _joint_level(views: list[View], Ts: list[np.ndarray], s: float, lv: int, cfg: ModelEdgesConfig,
                 iterations: int, free_focal: bool = True) -> tuple[list[np.ndarray], float, list[float]]:
    """Levenberg-Marquardt over every view's pose and the shared s (held where not ``free_focal``) on pyramid
    level lv, re-associating at every evaluation; returns the poses, s and each view's cost."""
    rw = cfg.reverse_weight if (lv > 0 or cfg.reverse_on_finest) else 0.0

    def terms_at(Ts_, s_):
        return [edge_terms(T, s_, v.me, v.levels[min(lv, len(v.levels) - 1)], cfg, rw) for T, v in zip(Ts_, views)]

    cur = terms_at(Ts, s)
    cost = sum(t.cost for t in cur)
    lam = 1e-3
    for _ in range(iterations):
        systems = [_normal(t, cfg) for t in cur]
        accepted = False
        ds = 0.0
        for _ in range(6):
            damped = [(N + lam * np.diag(np.diag(N) + 1e-12), g) for N, g in systems]
            elim = [_eliminate(N, g) for N, g in damped]
            info, grad = sum(e[0] for e in elim), sum(e[1] for e in elim)
            ds = -grad / info if (info > 0 and free_focal) else 0.0
            Ts_new = [T @ se3_exp(-(e[3] + e[2] * ds)) for T, e in zip(Ts, elim)]
            new = terms_at(Ts_new, s + ds)
            c_new = sum(t.cost for t in new)
            if c_new <= cost:
                Ts, s, cur, cost, accepted = Ts_new, s + ds, new, c_new, True
                lam = max(lam / 3, 1e-7)
                break
            lam *= 4
        if not accepted or (free_focal and abs(ds) < 1e-6):
            break
    return Ts, s, [t.cost for t in cur]


def calibrate_views(views: list[View], cfg: ModelEdgesConfig, n_levels: int = 2, iterations: int = 15,
                    s0: float = 0.0) -> JointFocal:
    """The shared focal scale of ``views`` from s0, over the coarsest of ``n_levels`` pyramid levels to the finest.
    Sigmas as model_edges' fixes have them: the finest level's normal matrix in full-image pixels, scaled per view
    by its sigma0^2 (at least 1) and inflated for correlated neighbouring samples."""
    Ts, s = [np.asarray(v.T_world_cam, float) for v in views], float(s0)
    for lv in range(max(min(n_levels, max(len(v.levels) for v in views)), 1) - 1, -1, -1):
        Ts, s, _ = _joint_level(views, Ts, s, lv, cfg, iterations)
    rw0 = cfg.reverse_weight if cfg.reverse_on_finest else 0.0
    info_s, n_in = np.zeros(len(views)), np.zeros(len(views), int)
    step = np.zeros(len(views))
    for k, (T, v) in enumerate(zip(Ts, views)):
        lvl = v.levels[0]
        t = edge_terms(T, s, v.me, lvl, cfg, rw0)
        sx = lvl.camera.width / v.full_width
        inl = t.valid & (np.abs(t.r) <= 3 * cfg.loss_scale_px)
        n_in[k] = int(inl[:t.n_forward].sum())
        if n_in[k] < cfg.min_points:
            continue
        r, J = t.r[inl] / sx, t.J[inl] / sx
        p = t.w[inl] * robust_weight(t.r[inl], cfg.loss, cfg.loss_scale_px) / cfg.sigma_px**2
        sigma0_sq = float(np.sum(p * r**2) / max(n_in[k] - 7, 1))
        inflation = max(1.0, cfg.correlation_length_px / max(v.me.spacing_px * sx, 1e-9))
        c = max(1.0, sigma0_sq) * inflation
        N, g = J.T @ (p[:, None] * J) / c, J.T @ (p * r) / c
        try:
            i_s, g_s, _, _ = _eliminate(N, g)
        except np.linalg.LinAlgError:
            continue
        if i_s > 0:
            info_s[k], step[k] = i_s, -g_s / i_s
    with np.errstate(divide="ignore"):
        view_sigma = np.where(info_s > 0, 1.0 / np.sqrt(info_s), np.inf)
    total = float(info_s.sum())
    return JointFocal(s, 1.0 / np.sqrt(total) if total > 0 else float("inf"), Ts, s + step, view_sigma, n_in)
