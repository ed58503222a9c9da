"""The oriented chamfer cost: model edge samples projected at a pose, each to the line of its nearest image
edge of similar direction (point-to-line residuals with their pose Jacobians), the reverse image-to-model
term, the robust loss and the weak pose prior.  Poses are ``T_world_cam * Exp(delta)``, delta = [w, v]."""

from __future__ import annotations

import cv2
import numpy as np

from fusionloc.geometry import inv_T, se3_log
from fusionloc.matching.model_edges.config import ModelEdgesConfig
from fusionloc.matching.model_edges.edges import KIND_CODES, ModelEdges
from fusionloc.matching.model_edges.pyramid import EdgeLevel
from fusionloc.types import CameraModel


def project(X_cam: np.ndarray, cam: CameraModel) -> np.ndarray:
    """(N,2) pixels of camera-frame points (z > 0), OpenCV distortion (k1, k2, p1, p2, k3)."""
    x = X_cam[:, 0] / X_cam[:, 2]
    y = X_cam[:, 1] / X_cam[:, 2]
    k1, k2, p1, p2, k3 = cam.dist
    if k1 or k2 or p1 or p2 or k3:
        r2 = x * x + y * y
        rad = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        x, y = (x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
                y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y)
    return np.column_stack([cam.fx * x + cam.cx, cam.fy * y + cam.cy])


def jacobian_uv(X_cam: np.ndarray, cam: CameraModel) -> tuple[np.ndarray, np.ndarray]:
    """d(u)/d(delta), d(v)/d(delta) (N,6) for T*Exp(delta), delta = [w, v] (distortion neglected)."""
    x, y, z = X_cam[:, 0], X_cam[:, 1], X_cam[:, 2]
    iz = 1.0 / z
    # X_cam' = Exp(-delta) X_cam: dX/dw = [X]x, dX/dv = -I
    du_dX = np.column_stack([cam.fx * iz, np.zeros_like(z), -cam.fx * x * iz * iz])
    dv_dX = np.column_stack([np.zeros_like(z), cam.fy * iz, -cam.fy * y * iz * iz])

    def chain(d):  # d (N,3) -> (N,6)
        # d^T [X]x w = d . (X x w) = w . (d x X)
        return np.column_stack([np.cross(d, X_cam), -d])

    return chain(du_dX), chain(dv_dX)


def robust_weight(r: np.ndarray, loss: str, k: float) -> np.ndarray:
    a = np.abs(r)
    if loss == "huber":
        return np.where(a <= k, 1.0, k / np.maximum(a, 1e-12))
    if loss == "cauchy":
        return 1.0 / (1.0 + (a / k) ** 2)
    return np.ones_like(a)


def _robust_cost(r: np.ndarray, loss: str, k: float) -> np.ndarray:
    a = np.abs(r)
    if loss == "huber":
        return np.where(a <= k, 0.5 * a * a, k * (a - 0.5 * k))
    if loss == "cauchy":
        return 0.5 * k * k * np.log1p((a / k) ** 2)
    return 0.5 * a * a


class Association:
    """Residuals of edge samples against one pyramid level at a pose (point-to-image-edge-line).  J, the
    residuals' (N,6) pose Jacobian, is formed on first use: a rejected LM step never reads it."""

    __slots__ = ("valid", "r", "u", "foot", "dist", "X_cam", "w", "n_fwd", "_J", "_J_parts")

    @property
    def J(self) -> np.ndarray:
        if self._J is None:
            if self._J_parts is None:
                raise AttributeError("J: the association was made without want_J")
            Xc, z_ok, cam, nx, ny, rev = self._J_parts
            Ju, Jv = jacobian_uv(np.where(z_ok[:, None], Xc, 1.0), cam)
            J = nx[:, None] * Ju + ny[:, None] * Jv
            if rev is not None:
                j, nxr, nyr = rev
                J = np.vstack([J, nxr[:, None] * Ju[j] + nyr[:, None] * Jv[j]])
            self._J, self._J_parts = J, None
        return self._J

    @J.setter
    def J(self, value: np.ndarray) -> None:
        self._J, self._J_parts = value, None


def associate(T_world_cam: np.ndarray, me: ModelEdges, lvl: EdgeLevel, trunc: float, bins: np.ndarray,
               want_J: bool, reverse_weight: float = 0.0) -> Association:
    R, t = T_world_cam[:3, :3], T_world_cam[:3, 3]
    Xc = (me.xyz - t) @ R
    cam = lvl.camera
    out = Association()
    z_ok = Xc[:, 2] > 0.3
    uv = np.full((len(Xc), 2), -1e6)
    uv[z_ok] = project(Xc[z_ok], cam)
    H, W = lvl.dist.shape[1:]
    ui = np.rint(uv[:, 0]).astype(np.int64)
    vi = np.rint(uv[:, 1]).astype(np.int64)
    inside = z_ok & (ui >= 0) & (ui < W) & (vi >= 0) & (vi < H)
    ui, vi = np.where(inside, ui, 0), np.where(inside, vi, 0)
    d = lvl.dist[bins, vi, ui]
    nn = lvl.nearest[bins, vi, ui]
    valid = inside & (d <= trunc)
    if lvl.support is not None:
        valid &= lvl.support[vi, ui] | (lvl.gate_silhouette is False and me.kind == KIND_CODES["silhouette"])
    eu, ev = (nn % W).astype(np.float64), (nn // W).astype(np.float64)
    nx, ny = lvl.nx[nn], lvl.ny[nn]
    r = nx * (uv[:, 0] - eu) + ny * (uv[:, 1] - ev)
    out.valid, out.r, out.u, out.dist, out.X_cam = valid, np.where(valid, r, 0.0), uv, d, Xc
    out.foot = np.column_stack([uv[:, 0] - r * nx, uv[:, 1] - r * ny])
    out.w = np.ones(len(r))
    out.n_fwd = len(r)
    out._J = None
    rev = None
    if reverse_weight > 0 and inside.any() and len(lvl.edge_idx):
        rev = _add_reverse(out, uv, inside, ui, vi, me.theta, lvl, trunc, reverse_weight)
    out._J_parts = (Xc, z_ok, cam, nx, ny, rev) if want_J else None
    return out


def _add_reverse(out: Association, uv, inside, ui, vi, theta_pts, lvl: EdgeLevel, trunc: float,
                 weight: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Append image-to-model terms: each image edge pixel to its nearest projected model sample; returns
    (sample index, normal x, normal y) of each term, for their Jacobian rows.

    Why: the model-to-image distance alone is smallest when the projected model shrinks into a cluster of
    image edges (moving the camera back along the street); the reverse term penalises image edges that the
    model leaves unexplained, which makes the along-track minimum sharp."""
    H, W = lvl.dist.shape[1:]
    # the nearest model sample is looked up on a grid at most 320 px wide (speed: the distance transform
    # runs at every evaluation); the residual itself is exact (point-to-line from the chosen sample)
    f = -(-W // 320)
    Hs, Ws = (H + f - 1) // f, (W + f - 1) // f
    pts = np.flatnonzero(inside)
    pix = (vi[pts] // f) * Ws + ui[pts] // f
    src = np.full(Hs * Ws, 255, np.uint8)
    src[pix] = 0
    dt, lab = cv2.distanceTransformWithLabels(src.reshape(Hs, Ws), cv2.DIST_L2, 3, labelType=cv2.DIST_LABEL_PIXEL)
    lut = np.zeros(int(lab.max()) + 1, np.int64)
    lut[lab.ravel()[pix]] = pts
    e = lvl.edge_idx
    es = ((e // W) // f) * Ws + (e % W) // f
    d = dt.ravel()[es] * f
    j = lut[lab.ravel()[es]]
    nx, ny = lvl.nx[e], lvl.ny[e]
    r = nx * (uv[j, 0] - (e % W)) + ny * (uv[j, 1] - (e // W))
    dth = np.abs(np.mod(theta_pts[j] - lvl.theta[e] + np.pi / 2, np.pi) - np.pi / 2)
    valid = (d <= trunc) & (dth <= np.pi / 4)
    wr = weight * out.n_fwd / len(e)
    out.valid = np.concatenate([out.valid, valid])
    out.r = np.concatenate([out.r, np.where(valid, r, 0.0)])
    out.w = np.concatenate([out.w, np.full(len(e), wr)])
    return j, nx, ny


def bins_for(theta: np.ndarray, B: int) -> np.ndarray:
    return (np.rint(theta / (np.pi / B)).astype(np.int64)) % B if B > 1 else np.zeros(len(theta), np.int64)


def level_cost(assoc: Association, cfg: ModelEdgesConfig, k: float, trunc: float) -> float:
    c = _robust_cost(assoc.r, cfg.loss, k)
    c_out = float(_robust_cost(np.array([trunc]), cfg.loss, k)[0])
    return float(np.sum(assoc.w * np.where(assoc.valid, np.minimum(c, c_out), c_out)))


#: the last few prior_terms results by their inputs: LM asks for a pose's terms when it scores the step and
#: again when it solves from the pose it accepted
_PRIOR_TERMS: dict[bytes, tuple[np.ndarray, np.ndarray, float]] = {}


def prior_terms(T: np.ndarray, T_prior: np.ndarray, cfg: ModelEdgesConfig) -> tuple[np.ndarray, np.ndarray, float]:
    """Weak Gaussian prior on the pose relative to the prior pose: (H_p, g_p, cost); H_p and g_p read-only."""
    T, T_prior = np.asarray(T, np.float64), np.asarray(T_prior, np.float64)
    key = T.tobytes() + T_prior.tobytes() + np.array([cfg.prior_sigma_deg, cfg.prior_sigma_m], np.float64).tobytes()
    hit = _PRIOR_TERMS.get(key)
    if hit is not None:
        return hit
    xi = se3_log(inv_T(T_prior) @ T)
    s = np.r_[np.full(3, np.deg2rad(cfg.prior_sigma_deg)), np.full(3, cfg.prior_sigma_m)]
    Hp = np.diag(1.0 / s**2)
    gp = Hp @ xi
    Hp.flags.writeable = gp.flags.writeable = False
    if len(_PRIOR_TERMS) >= 8:
        _PRIOR_TERMS.clear()
    out = _PRIOR_TERMS[key] = (Hp, gp, 0.5 * float(xi @ Hp @ xi))
    return out
