"""Along-track 1-D search: where along the street do the model's near-vertical outlines fit the image's edges?

Why: on a straight street the long facade, eave and roof lines run through the vanishing point, so they look the
same from every position along the street, and model_edges' 6-DoF alignment keeps the along-track position it
starts from.  What does move with the along-track position are the model's *near-vertical outlines* (building
corners, the ends of facades, roof-height steps against the sky): they spread out from the vanishing point as the
camera advances.  This module slides the camera along one horizontal direction, renders the model at each shift,
and scores only those outlines (depth discontinuities and silhouette pixels whose image edge is near vertical)
by their mean truncated distance to the image's near-vertical edges, minimised over a horizontal image shift
that absorbs a small yaw error.  The result is the best shift and its whole cost curve, so that a caller can
judge how sharp (and how trustworthy) the minimum is.

Frames: ``T_world_cam`` maps camera to world (OpenCV camera axes), ``direction`` is a world vector.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from fusionloc.matching.model_edges.config import ModelEdgesConfig
from fusionloc.matching.model_edges.edges import KIND_CODES, edge_normal_angle, model_edge_maps
from fusionloc.types import CameraModel


@dataclass
class ImageVerticalEdges:
    """Truncated distance transform (px, padded by ``pad`` on every side) to the image's near-vertical edges at
    ``camera``'s resolution; ``n_edge_px`` edge pixels."""

    dt: np.ndarray
    pad: int
    trunc_px: float
    camera: CameraModel
    n_edge_px: int


@dataclass
class AlongTrackResult:
    """shift_m: the best shift along ``direction`` (sub-step, parabola through the minimum); shifts_m, cost: the
    cost curve (mean truncated distance, px; NaN where too few model outlines were visible); du_px: the image
    shift at the best step; curvature: second derivative of the cost at the minimum (px / m^2, from a parabola
    over +-``fit_m``); contrast: median cost minus the minimum (px); T_world_cam: the pose moved by shift_m;
    ok/reason: whether the minimum is usable (inside the range, positive curvature, enough contrast); where it is
    not, T_world_cam is the input pose unmoved (shift_m still says where the minimum was)."""

    shift_m: float
    shifts_m: np.ndarray
    cost: np.ndarray
    du_px: int
    curvature: float
    contrast: float
    T_world_cam: np.ndarray
    ok: bool
    reason: str = ""
    n_model_px: list = field(default_factory=list)


def image_vertical_edges(grey: np.ndarray, camera: CameraModel, mask: np.ndarray | None = None, *,
                         trunc_px: float = 8.0, canny_low: int = 40, canny_high: int = 120,
                         vertical_ratio: float = 2.5, mask_dilate_px: int = 3, pad: int = 48) -> ImageVerticalEdges:
    """The image's near-vertical Canny edges (|gx| > vertical_ratio |gy|) near the building mask, as a truncated,
    padded distance transform at ``camera``'s resolution.  Why near the mask: the road, cars and trees carry
    edges that no city model has."""
    g = cv2.cvtColor(grey, cv2.COLOR_RGB2GRAY) if grey.ndim == 3 else grey
    if (g.shape[1], g.shape[0]) != (camera.width, camera.height):
        g = cv2.resize(g, (camera.width, camera.height), interpolation=cv2.INTER_AREA)
    e = cv2.Canny(cv2.GaussianBlur(g, (3, 3), 0), canny_low, canny_high) > 0
    if mask is not None:
        m = mask.astype(np.uint8)
        if m.shape != g.shape:
            m = cv2.resize(m, (camera.width, camera.height), interpolation=cv2.INTER_NEAREST)
        k = 2 * mask_dilate_px + 1
        e &= cv2.dilate(m, np.ones((k, k), np.uint8)) > 0
    gx = cv2.Sobel(g.astype(np.float32), cv2.CV_32F, 1, 0)
    gy = cv2.Sobel(g.astype(np.float32), cv2.CV_32F, 0, 1)
    ev = e & (np.abs(gx) > vertical_ratio * np.abs(gy))
    dt = np.minimum(cv2.distanceTransform((~ev).astype(np.uint8), cv2.DIST_L2, 5), np.float32(trunc_px))
    return ImageVerticalEdges(dt=np.pad(dt, pad, constant_values=trunc_px), pad=pad, trunc_px=float(trunc_px),
                              camera=camera, n_edge_px=int(ev.sum()))


def model_vertical_outlines(render, cfg: ModelEdgesConfig | None = None, kinds=("silhouette", "depth"),
                            tol_deg: float = 15.0) -> tuple[np.ndarray, np.ndarray]:
    """(v, u) pixels of the render's model edges of ``kinds`` whose image edge is within ``tol_deg`` of vertical.

    Why only silhouettes and depth discontinuities: creases and building-id boundaries on a continuous facade
    (party walls) are mostly invisible in a photo, while a facade's end against the sky or a farther facade is a
    strong edge."""
    cfg = cfg or ModelEdgesConfig()
    kind = model_edge_maps(render, cfg)
    th = edge_normal_angle(kind >= 0)
    sel = np.isin(kind, [KIND_CODES[k] for k in kinds])
    tol = np.radians(tol_deg)
    sel &= (th < tol) | (th > np.pi - tol)
    return np.nonzero(sel)


def along_track_direction(T_world_cam: np.ndarray) -> np.ndarray:
    """The camera's optical axis projected on the horizontal plane (unit world vector)."""
    d = np.asarray(T_world_cam, float)[:3, 2].copy()
    d[2] = 0.0
    n = np.linalg.norm(d)
    if n < 1e-6:
        raise ValueError("the camera looks straight up or down: no along-track direction")
    return d / n


def along_track_costs(vc, camera: CameraModel, T_world_cam: np.ndarray, edges: ImageVerticalEdges,
                      direction: np.ndarray, shifts_m: np.ndarray, *, max_du_px: int = 40,
                      cfg: ModelEdgesConfig | None = None, kinds=("silhouette", "depth"), tol_deg: float = 15.0,
                      min_px: int = 20) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """(cost per shift, best image shift du per shift, model outline pixels per shift).  The camera is moved by
    shift x direction (orientation kept), the model rendered at ``camera`` (the resolution of ``edges``)."""
    if (camera.width, camera.height) != (edges.camera.width, edges.camera.height):
        raise ValueError("camera and image edges differ in resolution")
    max_du_px = min(int(max_du_px), edges.pad - 1)
    dus = np.arange(-max_du_px, max_du_px + 1)
    d = np.asarray(direction, float)
    cost = np.full(len(shifts_m), np.nan)
    du_best = np.zeros(len(shifts_m), int)
    n_px = []
    p = edges.pad
    for i, s in enumerate(shifts_m):
        T = np.array(T_world_cam, float)
        T[:3, 3] += s * d
        v, u = model_vertical_outlines(vc.render(camera, T), cfg, kinds, tol_deg)
        n_px.append(int(len(u)))
        if len(u) < min_px:
            continue
        # all image shifts at once: (n_du, n_px) lookups
        c = edges.dt[(v + p)[None, :], (u + p)[None, :] + dus[:, None]].mean(axis=1)
        j = int(np.argmin(c))
        cost[i], du_best[i] = float(c[j]), int(dus[j])
    return cost, du_best, n_px


def parabolic_minimum(shifts: np.ndarray, cost: np.ndarray, fit_m: float) -> tuple[int, float, float]:
    """(index of the minimum, sub-step shift, curvature of a parabola over +-fit_m)."""
    i = int(np.nanargmin(cost))
    s = float(shifts[i])
    if 0 < i < len(shifts) - 1 and np.all(np.isfinite(cost[i - 1:i + 2])):
        a, b, c = cost[i - 1:i + 2]
        den = a - 2 * b + c
        if den > 0:
            s += 0.5 * (a - c) / den * float(shifts[i + 1] - shifts[i])
    sel = (np.abs(shifts - shifts[i]) <= fit_m + 1e-9) & np.isfinite(cost)
    curv = float(2 * np.polyfit(shifts[sel], cost[sel], 2)[0]) if sel.sum() >= 3 else float("nan")
    return i, s, curv


def along_track_search(vc, camera: CameraModel, T_world_cam: np.ndarray, edges: ImageVerticalEdges, *,
                       direction: np.ndarray | None = None, range_m: float = 6.0, step_m: float = 0.25,
                       max_du_px: int = 40, cfg: ModelEdgesConfig | None = None, kinds=("silhouette", "depth"),
                       tol_deg: float = 15.0, fit_m: float = 0.75, min_contrast_px: float = 0.1) -> AlongTrackResult:
    """The best shift of ``T_world_cam`` along ``direction`` (default: the optical axis, horizontal) within
    +-range_m, by the fit of the model's near-vertical outlines to the image's near-vertical edges.  The pose
    is returned moved (orientation kept); ok is False (pose unmoved) where the minimum is at the end of the
    range, the curve is flat (contrast below min_contrast_px) or too few outlines were seen."""
    T0 = np.asarray(T_world_cam, float)
    d = along_track_direction(T0) if direction is None else np.asarray(direction, float) / np.linalg.norm(direction)
    n = int(round(range_m / step_m))
    shifts = np.arange(-n, n + 1) * float(step_m)
    cost, du, n_px = along_track_costs(vc, camera, T0, edges, d, shifts, max_du_px=max_du_px, cfg=cfg,
                                       kinds=kinds, tol_deg=tol_deg)
    if not np.isfinite(cost).any():
        return AlongTrackResult(0.0, shifts, cost, 0, float("nan"), 0.0, T0.copy(), False,
                                "too few model outlines", n_px)
    i, s, curv = parabolic_minimum(shifts, cost, fit_m)
    contrast = float(np.nanmedian(cost) - cost[i])
    reason = ""
    if i in (0, len(shifts) - 1):
        reason = "minimum at the end of the range"
    elif not curv > 0:
        reason = "no curvature at the minimum"
    elif contrast < min_contrast_px:
        reason = "flat cost curve"
    T = T0.copy()
    if not reason:
        T[:3, 3] += s * d
    return AlongTrackResult(s, shifts, cost, int(du[i]), curv, contrast, T, not reason, reason, n_px)


def set_along_track_variance(T_world_cam: np.ndarray, cov: np.ndarray, direction: np.ndarray,
                             sigma_m: float) -> np.ndarray:
    """A copy of the 6x6 fix covariance ([rotation, translation], right perturbation in camera axes) whose
    translation variance along the world ``direction`` is sigma_m^2, uncorrelated with everything else; the
    components across it are kept.

    Why: on a straight LoD2 street an edge fit's covariance claims decimetres along the track where the fix is
    metres off (it keeps the along-track position it started from); stating that lets the fusion take the
    along-track position from the GNSS and the motion instead."""
    R = np.asarray(T_world_cam, float)[:3, :3]
    d = np.asarray(direction, float)
    dc = R.T @ (d / np.linalg.norm(d))
    P = np.eye(3) - np.outer(dc, dc)
    out = np.array(cov, float, copy=True)
    out[3:, 3:] = P @ out[3:, 3:] @ P + sigma_m ** 2 * np.outer(dc, dc)
    out[3:, :3] = P @ out[3:, :3]
    out[:3, 3:] = out[3:, :3].T
    return 0.5 * (out + out.T)
