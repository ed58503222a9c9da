"""Variance components: per sensor (GNSS, map fixes) a noise scale from the residuals of a solve.

The residuals, their redundancies and the whitened series are computed for all measurements of a kind at
once (stacked arrays), since a day-long drive has hundreds of thousands of fixes and one small numpy call
per fix costs more than the arithmetic.
"""

from __future__ import annotations

import numpy as np

from fusionloc.fusion.common import Timeline, _chi2_quantile
from fusionloc.measurements import GNSS, MAP_FIX, Measurement, State


def _correlation_factor(res: np.ndarray, max_lag: int = 50) -> float:
    """1 + 2 sum of the autocorrelation (per axis, up to its first drop below 0.05, mean over axes): how many
    correlated fixes carry the information of one independent fix (the integrated autocorrelation)."""
    res = res - res.mean(axis=0)
    out = []
    for x in res.T:
        v = float(x @ x)
        if v <= 0:
            continue
        f = 1.0
        for lag in range(1, min(max_lag, len(x) // 2)):
            rho = float(x[:-lag] @ x[lag:]) / v
            if rho < 0.05:
                break
            f += 2.0 * rho
        out.append(f)
    return float(np.clip(np.mean(out), 1.0, 25.0)) if out else 1.0


def _ratios(ms: list[Measurement], states: list[State], cov: np.ndarray | None
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per measurement (all of one residual dimension) its whitened residual's square over its redundancy,
    relative to the chi-square median; and its residual r and inverse noise Ri."""
    r, H, R = type(ms[0]).linearize_many(ms, states)
    dim = r.shape[1]
    Ri = np.linalg.inv(R)
    quad = np.einsum("ni,nij,nj->n", r, Ri, r)
    red = np.full(len(ms), float(dim))
    if cov is not None:
        P = cov[:, :6, :6]
        known = np.all(np.isfinite(P), axis=(1, 2))
        if known.any():
            Hp = H[known, :, :6]
            HPHt = Hp @ P[known] @ Hp.transpose(0, 2, 1)
            red[known] = np.maximum(dim - np.einsum("nij,nji->n", Ri[known], HPHt), 0.1 * dim)
    return quad / red * dim / _chi2_quantile(0.5, dim), r, Ri


def _fix_white(fixes: list, T: np.ndarray) -> np.ndarray:
    """Map fixes: the body-position residuals in body axes over their sigma, clipped at 3."""
    body = np.array([m.body_pose() for m in fixes])
    adjoints: dict[int, np.ndarray] = {}
    cov_b = np.empty((len(fixes), 3, 3))
    for i, m in enumerate(fixes):  # the body pose's own tangent, as MapFixMeasurement.body_position_cov
        Ad = adjoints.get(id(m.C))
        if Ad is None:
            Ad = adjoints[id(m.C)] = m.C.AdjointMap()
        cov_b[i] = (Ad @ m.R @ Ad.T)[3:, 3:]
    Rw = body[:, :3, :3]
    Rb = T[:, :3, :3]
    RbT = Rb.transpose(0, 2, 1)
    d = np.einsum("nij,nj->ni", RbT, body[:, :3, 3] - T[:, :3, 3])
    S = RbT @ Rw @ cov_b @ Rw.transpose(0, 2, 1) @ Rb
    return np.clip(d / np.sqrt(np.einsum("nii->ni", S)), -3.0, 3.0)


def rescale_by_residuals(tl: Timeline, states: list[State], cov: np.ndarray | None = None,
                         correlated_gnss: bool = False, gnss: bool = True, correlated_fixes: bool = False
                         ) -> tuple[Timeline, dict[str, float]]:
    """Variance components: per sensor (GNSS, map fixes) a noise scale (>= 1: never shrinking a sensor's
    noise) from the residuals of a solve, and the timeline with scaled copies of the plug-ins.

    Each measurement's whitened residual is compared with what it should be: its redundancy
    dim - tr(R^-1 H P H'), with P the pose covariance of the solve (a smoother fits part of every
    measurement), or dim where P is unknown.  The median ratio ignores the outliers the kernels handle.
    Why: the matcher's covariances are too small by a factor that varies with the scene, so the factor
    is estimated per drive rather than configured.  ``gnss=False``: the GNSS noise is left as it is (with
    bias states its residuals here, which lack the bias, say nothing about its white part)."""
    picked: dict[tuple[str, type, int], tuple[list[Measurement], list[int]]] = {}
    for k, ms in enumerate(tl.measurements):
        for m in ms:
            if m.kind == MAP_FIX or (m.kind == GNSS and gnss):
                group = picked.setdefault((m.kind, type(m), m.dim), ([], []))
                group[0].append(m)
                group[1].append(k)
    T_all = np.array([s.T for s in states])
    ratios: dict[str, list[np.ndarray]] = {GNSS: [], MAP_FIX: []}
    white: list[np.ndarray] = []  # whitened GNSS residuals in time order
    fix_white: list[np.ndarray] = []
    for (kind, _, _), (ms, idx) in picked.items():
        at = np.asarray(idx)
        ratio, r, Ri = _ratios(ms, [states[k] for k in idx], None if cov is None else np.asarray(cov)[at])
        ratios[kind].append(ratio)
        if kind == GNSS:
            white.append(np.einsum("nji,nj->ni", np.linalg.cholesky(Ri), r))
        else:
            fix_white.append(_fix_white(ms, T_all[at]))
    stacked = {kind: np.concatenate(v) if v else np.zeros(0) for kind, v in ratios.items()}
    scales = {kind: max(1.0, float(np.median(v))) for kind, v in stacked.items() if len(v) >= 5}
    gw = np.concatenate(white) if white else np.zeros((0, 3))
    if correlated_gnss and gnss and len(gw) >= 10:
        scales[GNSS] = scales.get(GNSS, 1.0) * _correlation_factor(gw)
    fw = np.concatenate(fix_white) if fix_white else np.zeros((0, 3))
    if correlated_fixes and len(fw) >= 10:
        scales[MAP_FIX] = scales.get(MAP_FIX, 1.0) * _correlation_factor(fw)
    per: list[list[Measurement]] = [[m.with_noise(scales[m.kind]) if scales.get(m.kind, 1.0) > 1.0 else m
                                     for m in ms] for ms in tl.measurements]
    return Timeline(tl.times, tl.frame_state, per), scales
