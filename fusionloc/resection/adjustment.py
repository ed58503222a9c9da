"""Gauss-Markov adjustment of the collinearity equations (single-image spatial resection).

Model choice: the lens distortion is *inside* the functional model.  The observations are the
distorted pixel coordinates exactly as the matcher measured them, so the weights come straight from
``sigma_px`` (P = I / sigma_px^2, a-priori sigma0 = 1), residuals and redundancy numbers are in pixels,
and no undistortion error enters the adjustment.  (Undistortion is only used by the RANSAC stage.)

Unknowns: a right perturbation of the camera pose, T_world_cam <- T_world_cam * Exp(delta) with
delta = [omega (3), v (3)] as in :func:`fusionloc.geometry.se3_exp` -- the tangent order and frame of
``MapFix.cov``, so Qxx is directly the fix's covariance (times the variance factor).

Camera point p = T_cam_world X; with the perturbation p(delta) = Exp(-delta) p ~= p + [p]x omega - v,
hence dp/domega = [p]x and dp/dv = -I.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import stats

from fusionloc.geometry import inv_T, se3_exp
from fusionloc.resection.config import ResectionConfig
from fusionloc.types import CameraModel

#: points closer to the image plane than this (camera z, metres) count as behind the camera
MIN_DEPTH = 1e-6


def camera_points(T_world_cam: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """(N,3) world points in the camera frame."""
    T_cw = inv_T(T_world_cam)
    return xyz @ T_cw[:3, :3].T + T_cw[:3, 3]


def distort(xn: np.ndarray, dist: np.ndarray, jacobian: bool = False):
    """OpenCV (k1,k2,p1,p2,k3) distortion of normalised coordinates; optionally d(xd)/d(xn) (N,2,2)."""
    k1, k2, p1, p2, k3 = dist
    x, y = xn[:, 0], xn[:, 1]
    r2 = x * x + y * y
    rad = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = np.column_stack([x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
                          y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y])
    if not jacobian:
        return xd
    drad_dr2 = k1 + r2 * (2 * k2 + 3 * k3 * r2)
    drad_dx, drad_dy = 2 * x * drad_dr2, 2 * y * drad_dr2
    J = np.empty((len(x), 2, 2))
    J[:, 0, 0] = rad + x * drad_dx + 2 * p1 * y + 6 * p2 * x
    J[:, 0, 1] = x * drad_dy + 2 * p1 * x + 2 * p2 * y
    J[:, 1, 0] = y * drad_dx + 2 * p1 * x + 2 * p2 * y
    J[:, 1, 1] = rad + y * drad_dy + 6 * p1 * y + 2 * p2 * x
    return xd, J


def project(T_world_cam: np.ndarray, xyz: np.ndarray, camera: CameraModel, jacobian: bool = False):
    """Pixel coordinates of world points (distortion included).

    Returns (uv (N,2), depth (N,)) or, with ``jacobian``, (uv, depth, A (N,2,6)) where A is
    d(uv)/d(delta) for the right perturbation delta = [omega, v].
    """
    p = camera_points(T_world_cam, xyz)
    z = p[:, 2]
    zs = np.where(np.abs(z) < MIN_DEPTH, MIN_DEPTH, z)
    xn = p[:, :2] / zs[:, None]
    dist = camera.dist_array
    has_dist = bool(np.any(dist != 0))
    f = np.array([camera.fx, camera.fy])
    c = np.array([camera.cx, camera.cy])
    if not jacobian:
        xd = distort(xn, dist) if has_dist else xn
        return xd * f + c, z
    if has_dist:
        xd, Jd = distort(xn, dist, jacobian=True)
    else:
        xd, Jd = xn, None
    uv = xd * f + c
    n = len(p)
    # d(xn)/d(p)
    Jp = np.zeros((n, 2, 3))
    Jp[:, 0, 0] = 1.0 / zs
    Jp[:, 1, 1] = 1.0 / zs
    Jp[:, 0, 2] = -xn[:, 0] / zs
    Jp[:, 1, 2] = -xn[:, 1] / zs
    # d(p)/d(delta) = [[p]x, -I]
    Jx = np.zeros((n, 3, 6))
    Jx[:, 0, 1], Jx[:, 0, 2] = -p[:, 2], p[:, 1]
    Jx[:, 1, 0], Jx[:, 1, 2] = p[:, 2], -p[:, 0]
    Jx[:, 2, 0], Jx[:, 2, 1] = -p[:, 1], p[:, 0]
    Jx[:, 0, 3] = Jx[:, 1, 4] = Jx[:, 2, 5] = -1.0
    J = Jp @ Jx
    if Jd is not None:
        J = Jd @ J
    J = J * f[None, :, None]
    return uv, z, J


@dataclass
class Adjustment:
    """Result of one Gauss-Markov adjustment over n points (all arrays over those n points).

    v: (n,2) corrections v = f(x_hat) - l in pixels; qvv: (n,2,2) cofactor blocks of v in px^2 at
    sigma0 = 1; redundancy: (n,2) redundancy numbers r_i (sum = 2n - 6); w: (n,2) Baarda's standardised
    corrections v / sqrt(qvv_ii) (N(0,1) under H0); point_stat: (n,) v_i' Qvv_i^-1 v_i (chi2(2) under H0);
    Qxx: 6x6 cofactor matrix (covariance at sigma0 = 1), cov = scale * Qxx.
    sigma0: sqrt(omega / r), the a-posteriori standard deviation of unit weight (1: sigma_px was right).
    """

    T_world_cam: np.ndarray
    ok: bool
    reason: str = ""
    converged: bool = False
    iterations: int = 0
    n: int = 0
    redundancy_total: int = 0
    omega: float = float("nan")
    sigma0: float = float("nan")
    Qxx: np.ndarray = field(default_factory=lambda: np.full((6, 6), np.nan))
    cov: np.ndarray = field(default_factory=lambda: np.full((6, 6), np.nan))
    scale: float = float("nan")
    condition: float = float("nan")
    global_test_passed: bool = True
    v: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    qvv: np.ndarray = field(default_factory=lambda: np.zeros((0, 2, 2)))
    redundancy: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    w: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    point_stat: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def rms_px(self) -> float:
        return float(np.sqrt(np.mean(np.sum(self.v**2, axis=1)))) if len(self.v) else float("nan")


def _scaled_condition(N: np.ndarray) -> float:
    """Condition number of the Jacobi-scaled normal matrix (unit diagonal): scale-free degeneracy measure."""
    d = np.sqrt(np.diag(N))
    if not np.all(np.isfinite(d)) or np.any(d <= 0):
        return float("inf")
    s = np.linalg.eigvalsh(N / np.outer(d, d))
    return float(s[-1] / s[0]) if s[0] > 0 else float("inf")


def _cost(T, uv, xyz, camera):
    pred, z = project(T, xyz, camera)
    if np.any(z <= MIN_DEPTH) or not np.all(np.isfinite(pred)):
        return float("inf")
    return float(np.sum((pred - uv) ** 2))


def gauss_markov(uv: np.ndarray, xyz: np.ndarray, camera: CameraModel, T_init: np.ndarray,
                 cfg: ResectionConfig, max_iterations: int | None = None, statistics: bool = True) -> Adjustment:
    """Gauss-Newton on the collinearity equations; a step that does not lower the cost switches to
    Levenberg-Marquardt damping until one does.  Converged when the Gauss-Newton step is below the
    config's tolerances (rotation and translation) or below ``step_tol_sigma`` of each parameter's
    standard deviation (the round-off floor of far, weakly determined poses lies above fixed tolerances).
    Degenerate when the Jacobi-scaled normal matrix is ill-conditioned."""
    uv = np.asarray(uv, float)
    xyz = np.asarray(xyz, float)
    n = len(uv)
    max_it = cfg.max_iterations if max_iterations is None else max_iterations
    T = np.array(T_init, float)
    if n < 3:
        return Adjustment(T, ok=False, reason=f"too few points: {n} < 3 in the adjustment", n=n)
    cost = _cost(T, uv, xyz, camera)
    if not np.isfinite(cost):
        return Adjustment(T, ok=False, reason="degenerate geometry: points behind the camera at the start", n=n)
    lam = 0.0
    converged = False
    cond = float("nan")
    it = 0
    for it in range(1, max_it + 1):
        pred, _, A = project(T, xyz, camera, jacobian=True)
        A2 = A.reshape(-1, 6)
        l = (uv - pred).ravel()
        N = A2.T @ A2
        g = A2.T @ l
        cond = _scaled_condition(N)
        if cond > cfg.max_condition:
            return Adjustment(T, ok=False, reason=f"degenerate geometry: condition {cond:.3g} of the normal "
                              f"matrix > {cfg.max_condition:.3g}", n=n, iterations=it, condition=cond)
        Ninv = np.linalg.inv(N)
        dx_gn = Ninv @ g
        sd = cfg.sigma_px * np.sqrt(np.abs(np.diag(Ninv)))  # a-priori sd of the parameters
        if _small(dx_gn, cfg) or np.all(np.abs(dx_gn) <= cfg.step_tol_sigma * sd):  # at the minimum
            T_new = T @ se3_exp(dx_gn)
            cost_new = _cost(T_new, uv, xyz, camera)
            if cost_new <= cost:
                T, cost = T_new, cost_new
            converged = True
            break
        dN = np.diag(np.diag(N))
        accepted = False
        for _ in range(30):
            dx = dx_gn if lam == 0.0 else np.linalg.solve(N + lam * dN, g)
            T_new = T @ se3_exp(dx)
            cost_new = _cost(T_new, uv, xyz, camera)
            if cost_new <= cost:
                accepted = True
                break
            lam = 1e-4 if lam == 0.0 else lam * 10.0
        if not accepted:
            break
        T, cost = T_new, cost_new
        lam = 0.0 if lam < 1e-3 else lam / 10.0
    if not converged:
        return Adjustment(T, ok=False, reason=f"no convergence after {it} iterations", n=n, iterations=it,
                          condition=cond)
    if not statistics:
        return Adjustment(T, ok=True, converged=True, iterations=it, n=n, condition=cond)
    return _statistics(T, uv, xyz, camera, cfg, it, cond)


def _small(dx: np.ndarray, cfg: ResectionConfig) -> bool:
    return bool(np.linalg.norm(dx[:3]) < cfg.step_tol_rad and np.linalg.norm(dx[3:]) < cfg.step_tol_m)


def _statistics(T, uv, xyz, camera, cfg: ResectionConfig, iterations: int, cond: float) -> Adjustment:
    n = len(uv)
    s2 = cfg.sigma_px**2
    pred, _, A = project(T, xyz, camera, jacobian=True)
    A2 = A.reshape(-1, 6)
    N = A2.T @ A2 / s2                      # P = I / sigma_px^2
    Qxx = np.linalg.inv(N)
    Qxx = 0.5 * (Qxx + Qxx.T)
    v = pred - uv
    r = 2 * n - 6
    omega = float(np.sum(v**2) / s2)
    sigma0 = float(np.sqrt(omega / r)) if r > 0 else float("nan")
    # Qvv = P^-1 - A Qxx A', only its 2x2 diagonal blocks
    qvv = s2 * np.eye(2)[None] - np.einsum("nij,jk,nlk->nil", A, Qxx, A)
    red = np.stack([qvv[:, 0, 0], qvv[:, 1, 1]], axis=1) / s2
    with np.errstate(invalid="ignore", divide="ignore"):
        w = v / np.sqrt(np.maximum(np.stack([qvv[:, 0, 0], qvv[:, 1, 1]], axis=1), 1e-300))
        det = qvv[:, 0, 0] * qvv[:, 1, 1] - qvv[:, 0, 1] * qvv[:, 1, 0]
        inv = np.stack([np.stack([qvv[:, 1, 1], -qvv[:, 0, 1]], -1),
                        np.stack([-qvv[:, 1, 0], qvv[:, 0, 0]], -1)], 1) / det[:, None, None]
        stat = np.einsum("ni,nij,nj->n", v, inv, v)
    stat = np.where(det > 0, stat, np.nan)
    passed = True
    if r > 0:
        passed = bool(omega <= stats.chi2.ppf(1.0 - cfg.global_test_alpha, r))
    if cfg.covariance_scale == "apriori" or r <= 0:
        scale = 1.0
    elif cfg.covariance_scale == "aposteriori":
        scale = sigma0**2
    else:
        scale = sigma0**2 if (r >= cfg.min_redundancy_aposteriori and not passed) else 1.0
    return Adjustment(T, ok=True, converged=True, iterations=iterations, n=n, redundancy_total=r, omega=omega,
                      sigma0=sigma0, Qxx=Qxx, cov=scale * Qxx, scale=float(scale), condition=cond,
                      global_test_passed=passed, v=v, qvv=qvv, redundancy=red, w=w, point_stat=stat)


@dataclass
class SnoopingResult:
    """The final adjustment over the kept points, which of the input points were kept, and the removals."""

    adjustment: Adjustment
    keep: np.ndarray                       # (n,) bool over the points given to :func:`adjust_with_snooping`
    removed: list[int] = field(default_factory=list)   # in removal order
    tests: list[str] = field(default_factory=list)     # "baarda"/"pope" per removal
    iterations: int = 0                    # Gauss-Newton iterations over all re-adjustments


def point_test(adj: Adjustment, cfg: ResectionConfig) -> tuple[np.ndarray, np.ndarray, str]:
    """(test ratio per point = statistic / critical value, testable mask, test name).

    Baarda: T_i = v_i' Qvv_i^-1 v_i ~ chi2(2) with the a-priori sigma0 (the 2-D point version of the
    w-test).  Pope: the externally studentised form, sigma0 estimated without point i,
    F_i = (T_i / 2) / ((omega - T_i) / (r - 2)) ~ F(2, r - 2) -- exact, no tau tables needed.
    """
    mode = cfg.snooping
    if mode == "auto":
        mode = "baarda" if adj.global_test_passed else "pope"
    testable = np.all(adj.redundancy >= cfg.min_point_redundancy, axis=1) & np.isfinite(adj.point_stat)
    T = np.where(testable, adj.point_stat, 0.0)
    r = adj.redundancy_total
    if mode == "pope" and r > 2:
        rest = np.maximum(adj.omega - T, 1e-300)
        ratio = (T / 2.0) / (rest / (r - 2)) / stats.f.ppf(1.0 - cfg.snooping_alpha, 2, r - 2)
    else:
        mode = "baarda"
        ratio = T / stats.chi2.ppf(1.0 - cfg.snooping_alpha, 2)
    return np.where(testable, ratio, 0.0), testable, mode


def adjust_with_snooping(uv: np.ndarray, xyz: np.ndarray, camera: CameraModel, T_init: np.ndarray,
                         cfg: ResectionConfig) -> SnoopingResult:
    """Adjust, test every point, remove the worst failing one, re-adjust -- until none fails, or the
    removals reach ``max_snooping_fraction`` of the points, or too few points would remain."""
    n = len(uv)
    keep = np.ones(n, bool)
    removed, tests = [], []
    max_remove = int(np.floor(cfg.max_snooping_fraction * n))
    T = T_init
    total_it = 0
    while True:
        idx = np.flatnonzero(keep)
        adj = gauss_markov(uv[idx], xyz[idx], camera, T, cfg)
        total_it += adj.iterations
        if not adj.ok:
            return SnoopingResult(adj, keep, removed, tests, total_it)
        if cfg.snooping == "off" or len(removed) >= max_remove or len(idx) - 1 < max(cfg.min_points, 4):
            return SnoopingResult(adj, keep, removed, tests, total_it)
        ratio, _, mode = point_test(adj, cfg)
        worst = int(np.argmax(ratio))
        if ratio[worst] <= 1.0:
            return SnoopingResult(adj, keep, removed, tests, total_it)
        keep[idx[worst]] = False
        removed.append(int(idx[worst]))
        tests.append(mode)
        T = adj.T_world_cam
