"""Robust initialisation of the resection: LO-RANSAC over minimal P3P samples, EPnP/SQPnP, DLT.

Everything here works on *undistorted* observations: the pixels are undistorted once to normalised
coordinates (iterative, cv2.undistortPoints with a tight criterion), and reprojection errors are
measured in ideal-pinhole pixels (normalised * f + c).  For moderate distortion these equal the
distorted-pixel errors to well under the threshold's precision; the final adjustment then works on the
distorted pixels exactly (see adjustment.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from fusionloc.geometry import inv_T, make_T
from fusionloc.resection.adjustment import gauss_markov
from fusionloc.resection.config import ResectionConfig
from fusionloc.types import CameraModel

_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)


def undistort_normalized(uv: np.ndarray, camera: CameraModel) -> np.ndarray:
    """(N,2) normalised ideal coordinates of distorted pixel observations."""
    uv = np.asarray(uv, float)
    if not np.any(camera.dist_array != 0):
        return np.column_stack([(uv[:, 0] - camera.cx) / camera.fx, (uv[:, 1] - camera.cy) / camera.fy])
    out = cv2.undistortPoints(uv.reshape(-1, 1, 2), camera.K, camera.dist_array, criteria=_UNDISTORT_CRITERIA)
    return out.reshape(-1, 2)


def ideal_camera(camera: CameraModel) -> CameraModel:
    """The same camera without distortion (for work on undistorted pixels)."""
    return CameraModel(camera.width, camera.height, camera.fx, camera.fy, camera.cx, camera.cy)


def _T_world_cam(rvec, tvec) -> np.ndarray:
    R, _ = cv2.Rodrigues(np.asarray(rvec, float).reshape(3, 1))
    return inv_T(make_T(R, np.asarray(tvec, float).ravel()))


def p3p(xyz3: np.ndarray, xn3: np.ndarray) -> list[np.ndarray]:
    """Up to four T_world_cam from three correspondences (normalised image coordinates)."""
    try:
        n, rvecs, tvecs = cv2.solveP3P(np.ascontiguousarray(xyz3), np.ascontiguousarray(xn3), np.eye(3), None,
                                       flags=cv2.SOLVEPNP_AP3P)
    except cv2.error:
        return []
    return [_T_world_cam(r, t) for r, t in zip(rvecs[:n], tvecs[:n])]


def pnp(xyz: np.ndarray, xn: np.ndarray, flags: int = cv2.SOLVEPNP_SQPNP) -> np.ndarray | None:
    """T_world_cam by OpenCV's EPnP or SQPnP on all given points, None when it fails."""
    try:
        ok, r, t = cv2.solvePnP(np.ascontiguousarray(xyz), np.ascontiguousarray(xn), np.eye(3), None, flags=flags)
    except cv2.error:
        return None
    if not ok or not np.all(np.isfinite(r)) or not np.all(np.isfinite(t)):
        return None
    return _T_world_cam(r, t)


def dlt(xyz: np.ndarray, xn: np.ndarray) -> np.ndarray | None:
    """T_world_cam by the direct linear transform (>= 6 non-coplanar points), on Hartley-normalised
    world points; the 3x3 part is projected onto the nearest rotation.  None when degenerate."""
    n = len(xyz)
    if n < 6:
        return None
    c = xyz.mean(axis=0)
    s = np.sqrt(3.0) / max(np.mean(np.linalg.norm(xyz - c, axis=1)), 1e-12)
    X = np.column_stack([(xyz - c) * s, np.ones(n)])
    x, y = xn[:, 0], xn[:, 1]
    M = np.zeros((2 * n, 12))
    M[0::2, 0:4] = X
    M[0::2, 8:12] = -x[:, None] * X
    M[1::2, 4:8] = X
    M[1::2, 8:12] = -y[:, None] * X
    _, sv, Vt = np.linalg.svd(M, full_matrices=False)
    if sv[-2] < 1e-9 * sv[0]:
        return None  # a family of solutions: coplanar or otherwise degenerate points
    P = Vt[-1].reshape(3, 4)
    # undo the normalisation: P_world = P_norm @ [[s I, -s c], [0, 1]]
    A = P[:, :3] * s
    b = P[:, 3] - A @ c
    depth = np.column_stack([xyz, np.ones(n)]) @ np.concatenate([A[2], [b[2]]])
    if np.sum(depth > 0) < n / 2:
        A, b = -A, -b
    U, S, Vt3 = np.linalg.svd(A)
    R = U @ Vt3
    if np.linalg.det(R) < 0:
        return None
    lam = S.mean()
    return inv_T(make_T(R, b / lam))


def reprojection_errors(T_world_cam: np.ndarray, xyz: np.ndarray, xn: np.ndarray, f: np.ndarray) -> np.ndarray:
    """(N,) reprojection error in ideal pixels; inf for points behind the camera."""
    T_cw = inv_T(T_world_cam)
    p = xyz @ T_cw[:3, :3].T + T_cw[:3, 3]
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        d = (p[:, :2] / z[:, None] - xn) * f
        e = np.sqrt(np.sum(d * d, axis=1))
    return np.where(z > 1e-6, e, np.inf)


@dataclass
class RansacResult:
    T_world_cam: np.ndarray | None
    inliers: np.ndarray          # (N,) bool
    iterations: int              # samples drawn
    hypotheses: int              # poses scored
    from_prior: bool = False     # the best hypothesis was the prior (possibly after local optimisation)
    reason: str = ""


def _score(T, xyz, xn, f, thr2):
    e = reprojection_errors(T, xyz, xn, f)
    e2 = np.minimum(e * e, thr2)          # MSAC: truncated quadratic
    return float(np.sum(e2)), e2 < thr2


def _local_optimisation(T, xyz, xn, f, thr2, inl, ideal_cam, uv_ideal, cfg, schedule=(4.0, 2.0, 1.0)):
    """LO-RANSAC: re-fit on the points within a shrinking threshold (4, 2, 1 x thr), keeping the
    best MSAC score.  The wide first pass pulls a hypothesis out of a wrong basin that a re-fit on its
    own consensus alone would keep (near points with 10+ px errors from a slightly wrong pose)."""
    best_T, (best_s, best_inl) = T, _score(T, xyz, xn, f, thr2)
    cur = T
    for mult in schedule:
        e = reprojection_errors(cur, xyz, xn, f)
        idx = np.flatnonzero(e * e < thr2 * mult * mult)
        if len(idx) < 6:
            continue
        adj = gauss_markov(uv_ideal[idx], xyz[idx], ideal_cam, cur, cfg, max_iterations=6, statistics=False)
        if not adj.ok and not adj.reason.startswith("no convergence"):
            continue
        cur = adj.T_world_cam
        s, inl_new = _score(cur, xyz, xn, f, thr2)
        if s < best_s:
            best_T, best_s, best_inl = cur, s, inl_new
    return best_T, best_s, best_inl


def lo_ransac(uv: np.ndarray, xyz: np.ndarray, camera: CameraModel, cfg: ResectionConfig,
              T_prior: np.ndarray | None = None, xn: np.ndarray | None = None) -> RansacResult:
    """LO-RANSAC: P3P minimal samples (seeded), MSAC scoring, the prior as an extra hypothesis, local
    optimisation of every new best hypothesis, adaptive number of samples (cfg.ransac_confidence)."""
    n = len(uv)
    xn = undistort_normalized(uv, camera) if xn is None else xn
    f = np.array([camera.fx, camera.fy])
    c = np.array([camera.cx, camera.cy])
    thr2 = cfg.ransac_threshold_px**2
    ideal_cam = ideal_camera(camera)
    uv_ideal = xn * f + c
    rng = np.random.default_rng(cfg.seed)
    best_T, best_s, best_inl, from_prior = None, math.inf, np.zeros(n, bool), False
    hyps = 0

    needed = cfg.ransac_max_iterations
    log_fail = math.log(1.0 - cfg.ransac_confidence)

    def consider(T, prior=False):
        """Score a hypothesis; on a new best, optimise it locally and update the number of samples needed."""
        nonlocal best_T, best_s, best_inl, from_prior, needed
        s, inl = _score(T, xyz, xn, f, thr2)
        if s >= best_s:
            return
        if cfg.local_optimisation and (prior or inl.sum() >= 6):
            # the prior may be metres off: a wider threshold schedule pulls it in
            sched = (8.0, 4.0, 2.0, 1.0) if prior else (4.0, 2.0, 1.0)
            T, s, inl = _local_optimisation(T, xyz, xn, f, thr2, inl, ideal_cam, uv_ideal, cfg, sched)
        best_T, best_s, best_inl, from_prior = T, s, inl, prior
        w = best_inl.sum() / n
        if w >= 1.0:
            needed = cfg.ransac_min_iterations
        elif w > 0.0:
            needed = max(cfg.ransac_min_iterations, int(math.ceil(log_fail / math.log(1.0 - w**3))))

    if T_prior is not None and np.all(np.isfinite(T_prior)):
        hyps += 1
        consider(np.asarray(T_prior, float), prior=True)
    it = 0
    while it < min(needed, cfg.ransac_max_iterations):
        it += 1
        sample = rng.choice(n, 3, replace=False)
        for T in p3p(xyz[sample], xn[sample]):
            hyps += 1
            consider(T)
    if best_T is None:
        return RansacResult(None, best_inl, it, hyps, reason="no pose hypothesis")
    return RansacResult(best_T, best_inl, it, hyps, from_prior)
