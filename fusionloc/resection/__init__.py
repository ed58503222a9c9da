"""Spatial resection: robust initialisation (LO-RANSAC / PnP / DLT), Gauss-Markov adjustment of the
collinearity equations with covariance, data snooping.  ``resect`` never raises for bad data: a frame
that cannot be resected gives ``MapFix.failed`` whose reason starts with one of
"too few points", "degenerate geometry", "no convergence", "far from prior", "bad input" (or
"internal error" for a bug, logged as a warning).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from fusionloc.geometry import pose_error
from fusionloc.resection.adjustment import Adjustment, adjust_with_snooping, point_test, project
from fusionloc.resection.config import ResectionConfig
from fusionloc.resection.ransac import dlt, lo_ransac, pnp, reprojection_errors, undistort_normalized
from fusionloc.types import CameraModel, Correspondences, MapFix

__all__ = ["ResectionConfig", "ResectionResult", "resect", "resect_detailed"]

log = logging.getLogger(__name__)


@dataclass
class ResectionResult:
    """A map fix plus per-correspondence diagnostics (all (N,...) arrays index the input correspondences).

    inliers: points in the final adjustment; ransac_inliers: the consensus set of the initialisation;
    snooped: removed by data snooping; residuals_px: f(x_hat) - l at the final pose (NaN if none);
    redundancy / w: redundancy numbers and Baarda's standardised corrections per coordinate (NaN outside the
    adjustment); point_test: statistic / critical value of the point test (> 1 fails); init: how the
    start was found ("ransac", "prior", "pnp", "dlt"); seconds: wall time of the whole resection.
    """

    fix: MapFix
    inliers: np.ndarray
    ransac_inliers: np.ndarray
    snooped: np.ndarray
    residuals_px: np.ndarray
    redundancy: np.ndarray
    w: np.ndarray
    point_test: np.ndarray
    init: str = ""
    ransac_iterations: int = 0
    seconds: float = 0.0
    adjustment: Adjustment | None = field(default=None, repr=False)


def resect(corr: Correspondences, camera: CameraModel, T_world_cam_init, cfg: ResectionConfig | None = None,
           t: float = 0.0, method: str = "", lod: int = 0) -> MapFix:
    """Camera pose T_world_cam with 6x6 covariance ([rot, trans], right perturbation) from 2D-3D
    correspondences; ``T_world_cam_init`` is the prior (a RANSAC hypothesis, the gate's centre), may be None."""
    return resect_detailed(corr, camera, T_world_cam_init, cfg, t=t, method=method, lod=lod).fix


def resect_detailed(corr: Correspondences, camera: CameraModel, T_world_cam_init,
                    cfg: ResectionConfig | None = None, t: float = 0.0, method: str = "",
                    lod: int = 0) -> ResectionResult:
    """As :func:`resect`, with the per-point inlier flags, redundancy numbers and test statistics."""
    cfg = cfg or ResectionConfig()
    t0 = time.perf_counter()
    method = method or getattr(corr, "method", "") or ""
    try:
        res = _resect(corr, camera, T_world_cam_init, cfg, t, method, lod)
    except Exception as e:  # the contract: never raise out of the frame loop (logged, so bugs stay visible)
        log.warning("resection failed unexpectedly: %s", e, exc_info=True)
        n = len(corr.uv) if np.ndim(getattr(corr, "uv", None)) == 2 else 0
        res = _failed(t, f"internal error: {type(e).__name__}: {e}", method, lod, n, n)
    res.seconds = time.perf_counter() - t0
    return res


def _failed(t, reason, method, lod, n_corr, n_total, **kw) -> ResectionResult:
    z = np.zeros(n_total, bool)
    nan2 = np.full((n_total, 2), np.nan)
    return ResectionResult(MapFix.failed(t, reason, method, lod, n_corr), inliers=z, ransac_inliers=kw.get(
        "ransac_inliers", z.copy()), snooped=z.copy(), residuals_px=nan2, redundancy=nan2.copy(), w=nan2.copy(),
        point_test=np.full(n_total, np.nan), init=kw.get("init", ""), ransac_iterations=kw.get("its", 0))


def _valid_pose(T) -> bool:
    if T is None:
        return False
    T = np.asarray(T, float)
    return T.shape == (4, 4) and bool(np.all(np.isfinite(T)))


def _resect(corr, camera, T_init, cfg: ResectionConfig, t, method, lod) -> ResectionResult:
    uv = np.asarray(corr.uv, float)
    xyz = np.asarray(corr.xyz, float)
    n_total = len(uv) if uv.ndim == 2 else 0
    if uv.ndim != 2 or uv.shape[1] != 2 or xyz.shape != (len(uv), 3):
        return _failed(t, f"bad input: uv {uv.shape} and xyz {xyz.shape} do not pair up", method, lod, 0, n_total)
    valid = np.all(np.isfinite(uv), axis=1) & np.all(np.isfinite(xyz), axis=1)
    n = int(valid.sum())
    if n < cfg.min_points:
        return _failed(t, f"too few points: {n} < {cfg.min_points}", method, lod, n, n_total)
    vidx = np.flatnonzero(valid)
    uvv, xyzv = uv[vidx], xyz[vidx]
    sv = np.linalg.svd(xyzv - xyzv.mean(axis=0), compute_uv=False)
    if sv[0] < 1e-9 or sv[1] < 1e-6 * sv[0]:
        return _failed(t, "degenerate geometry: the world points are collinear", method, lod, n, n_total)
    prior = np.asarray(T_init, float) if _valid_pose(T_init) else None
    xn = undistort_normalized(uvv, camera)
    f = np.array([camera.fx, camera.fy])
    thr2 = cfg.ransac_threshold_px**2
    its = 0
    ransac_inl = np.ones(n, bool)
    if cfg.init == "ransac" and n >= cfg.ransac_min_points:
        rr = lo_ransac(uvv, xyzv, camera, cfg, prior, xn=xn)
        its = rr.iterations
        ransac_inl = rr.inliers
        k = int(rr.inliers.sum())
        if rr.T_world_cam is None or k < cfg.min_inliers:
            full = np.zeros(n_total, bool)
            full[vidx] = rr.inliers
            return _failed(t, f"too few points: {k} RANSAC inliers < {cfg.min_inliers}", method, lod, n, n_total,
                           ransac_inliers=full, init="ransac", its=its)
        T0, init = rr.T_world_cam, ("prior" if rr.from_prior else "ransac")
    elif cfg.init == "prior":
        if prior is None:
            return _failed(t, "bad input: init='prior' but no finite prior pose given", method, lod, n, n_total)
        T0, init = prior, "prior"
    else:
        cands = []
        if cfg.init == "dlt":
            T = dlt(xyzv, xn)
            if T is not None:
                cands.append((T, "dlt"))
        if not cands:
            for flags in (cv2.SOLVEPNP_SQPNP, cv2.SOLVEPNP_EPNP):
                T = pnp(xyzv, xn, flags)
                if T is not None:
                    cands.append((T, "pnp"))
            if prior is not None:
                cands.append((prior, "prior"))
        if not cands:
            return _failed(t, "degenerate geometry: no initial pose (DLT/PnP failed, no prior)", method, lod, n,
                           n_total)
        scores = [np.sum(np.minimum(reprojection_errors(T, xyzv, xn, f) ** 2, thr2)) for T, _ in cands]
        T0, init = cands[int(np.argmin(scores))]
    # points behind the camera at the start cannot be inliers
    _, z = project(T0, xyzv, camera)
    use = ransac_inl & (z > 1e-6)
    if use.sum() < cfg.min_points:
        return _failed(t, f"too few points: {int(use.sum())} in front of the camera", method, lod, n, n_total,
                       init=init, its=its)
    idx = np.flatnonzero(use)
    sn = adjust_with_snooping(uvv[idx], xyzv[idx], camera, T0, cfg)
    gn_its = sn.iterations
    snooped = np.zeros(n, bool)
    snooped[idx[~sn.keep]] = True
    if sn.adjustment.ok:
        # re-admit points the final pose explains (outside RANSAC's consensus only by its rougher pose)
        e = reprojection_errors(sn.adjustment.T_world_cam, xyzv, xn, f)
        extra = (~use) & (~snooped) & (e**2 < thr2)
        if extra.any():
            idx2 = np.flatnonzero((use & ~snooped) | extra)
            sn2 = adjust_with_snooping(uvv[idx2], xyzv[idx2], camera, sn.adjustment.T_world_cam, cfg)
            gn_its += sn2.iterations
            if sn2.adjustment.ok:
                sn, idx = sn2, idx2
                snooped[idx2[~sn2.keep]] = True
    adj = sn.adjustment
    if not adj.ok:
        return _failed(t, adj.reason, method, lod, n, n_total, init=init, its=its)
    keep_idx = idx[sn.keep]
    k = len(keep_idx)
    if k < cfg.min_inliers:
        return _failed(t, f"too few points: {k} inliers after data snooping < {cfg.min_inliers}", method, lod, n,
                       n_total, init=init, its=its)
    T = adj.T_world_cam
    if prior is not None:
        dp, dr = pose_error(T, prior)
        if cfg.prior_gate_m is not None and dp > cfg.prior_gate_m:
            return _failed(t, f"far from prior: {dp:.1f} m > {cfg.prior_gate_m} m", method, lod, n, n_total,
                           init=init, its=its)
        if cfg.prior_gate_deg is not None and np.rad2deg(dr) > cfg.prior_gate_deg:
            return _failed(t, f"far from prior: {np.rad2deg(dr):.1f} deg > {cfg.prior_gate_deg} deg", method, lod,
                           n, n_total, init=init, its=its)
    fix = MapFix(t=t, T_world_cam=T, cov=adj.cov, ok=True, reason="", method=method, lod=lod,
                 n_correspondences=n, n_inliers=k, residual_rms_px=adj.rms_px, sigma0=adj.sigma0,
                 iterations=gn_its)
    # per-point diagnostics in input order
    inl = np.zeros(n_total, bool)
    inl[vidx[keep_idx]] = True
    r_inl = np.zeros(n_total, bool)
    r_inl[vidx[ransac_inl]] = True
    snooped_full = np.zeros(n_total, bool)
    snooped_full[vidx[snooped]] = True
    res = np.full((n_total, 2), np.nan)
    pred, zz = project(T, xyzv, camera)
    res[vidx] = np.where((zz > 1e-6)[:, None], pred - uvv, np.nan)
    red = np.full((n_total, 2), np.nan)
    w = np.full((n_total, 2), np.nan)
    pt = np.full(n_total, np.nan)
    red[vidx[keep_idx]] = adj.redundancy
    w[vidx[keep_idx]] = adj.w
    pt[vidx[keep_idx]] = point_test(adj, cfg)[0]
    return ResectionResult(fix, inliers=inl, ransac_inliers=r_inl, snooped=snooped_full, residuals_px=res,
                           redundancy=red, w=w, point_test=pt, init=init, ransac_iterations=its, adjustment=adj)
