"""``model_edges``: align the city model's edges at the prior pose to the real image's edges (6-DoF).

Why: the paper's matchers compare a textureless virtual image with a photo through ORB, which finds few and
unreliable matches.  What a city model does carry are *edges*: the skyline, building outlines, creases
between walls and roofs and, in LoD3, window and door outlines.  This matcher

1. samples model edge pixels of the render (silhouette against the sky, depth discontinuities, creases,
   opening outlines) and lifts them to 3D through ``render.xyz``, with their edge direction in the image;
2. detects the image's edges (Canny, optionally only near the building mask; the mask's outline counts as
   an edge too) on an image pyramid and builds per-orientation distance transforms with nearest-pixel
   labels (oriented chamfer: a model edge only snaps to image edges of similar direction);
3. minimises robust point-to-edge-line distances of the projected 3D samples over the pose
   ``T_world_cam * Exp(delta)`` (delta = [w, v], right perturbation) by Levenberg-Marquardt, coarse to
   fine, re-rendering the model at the updated pose for fresh visibility;
4. returns the pose, a covariance from the normal matrix (scaled by sigma0^2 and inflated for the
   correlation of neighbouring edge samples) and the final edge correspondences.

Pixel conventions: OpenCV, origin at the centre of the top-left pixel; a pyramid level's camera is
``CameraModel.scaled`` of the full image's camera.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import cv2
import numpy as np

from fusionloc.geometry import inv_T, se3_exp, se3_log
from fusionloc.matching.edges_config import ModelEdgesConfig
from fusionloc.matching.region_align import region_align
from fusionloc.matching.registry import MatchResult, register_matcher
from fusionloc.types import CameraModel, Correspondences, SurfaceClass

log = logging.getLogger("fusionloc.matching.model_edges")

KIND_CODES = {"silhouette": 0, "depth": 1, "crease": 2, "openings": 3}
_OPENING_CLASSES = (int(SurfaceClass.WINDOW), int(SurfaceClass.DOOR))


# ----------------------------------------------------------------------------------------------- model edges
@dataclass
class ModelEdges:
    """Edge samples of one render.  xyz (N,3) world; theta (N,) edge-normal angle in [0, pi) in the image;
    kind (N,) KIND_CODES; cls (N,) surface class; uv (N,2) render pixel; spacing_px: the sampling spacing in
    full-image pixels; n_edge_px: edge pixels before subsampling."""

    xyz: np.ndarray
    theta: np.ndarray
    kind: np.ndarray
    cls: np.ndarray
    uv: np.ndarray
    spacing_px: float
    n_edge_px: int


def _edge_normal_angle(edge: np.ndarray, sigma: float = 1.5) -> np.ndarray:
    """Angle in [0, pi) of the normal of the edge lines in a binary edge map (structure tensor)."""
    e = cv2.GaussianBlur(edge.astype(np.float32), (0, 0), sigma)
    gx = cv2.Sobel(e, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(e, cv2.CV_32F, 0, 1, ksize=3)
    jxx = cv2.GaussianBlur(gx * gx, (0, 0), sigma)
    jyy = cv2.GaussianBlur(gy * gy, (0, 0), sigma)
    jxy = cv2.GaussianBlur(gx * gy, (0, 0), sigma)
    return np.mod(0.5 * np.arctan2(2 * jxy, jxx - jyy), np.pi)


def model_edge_maps(render, cfg: ModelEdgesConfig) -> np.ndarray:
    """(H,W) int8 edge kind per render pixel (-1 = no edge), marked on the nearer / model side of the edge."""
    hit = render.hit
    depth = np.where(hit, render.depth, np.float32(1e9)).astype(np.float32)
    nrm = [np.ascontiguousarray(render.normal[..., k], dtype=np.float32) for k in range(3)]
    cls = render.surface_class
    H, W = hit.shape
    kind = np.full((H, W), -1, np.int8)
    cos_c = np.float32(np.cos(np.deg2rad(cfg.crease_angle_deg)))
    rel = np.float32(cfg.depth_jump_rel)
    want = set(cfg.edge_kinds)
    is_open = np.isin(cls, _OPENING_CLASSES)
    for axis in (0, 1):  # compare each pixel with its neighbour below / to the right
        a = (slice(0, -1), slice(None)) if axis == 0 else (slice(None), slice(0, -1))
        b = (slice(1, None), slice(None)) if axis == 0 else (slice(None), slice(1, None))
        ha, hb = hit[a], hit[b]
        da, db = depth[a], depth[b]
        both = ha & hb
        dmin = np.minimum(da, db)
        jump = both & (np.abs(da - db) > rel * dmin)
        # a grazing plane has large depth steps too: a true jump leaves the neighbour off the near plane
        ja = np.nonzero(jump)
        if len(ja[0]):
            ia = (ja[0], ja[1])
            ib = (ja[0] + (axis == 0), ja[1] + (axis == 1))
            dX = render.xyz[ib] - render.xyz[ia]
            off_a = np.abs(np.sum(render.normal[ia] * dX, axis=-1))
            off_b = np.abs(np.sum(render.normal[ib] * dX, axis=-1))
            keep = np.minimum(off_a, off_b) > 0.5 * cfg.depth_jump_rel * dmin[ia]
            jump[ia[0][~keep], ia[1][~keep]] = False
        a_near = da <= db
        marks = []
        if "silhouette" in want:
            # axis 0, a hit above a miss: the model's bottom outline (facade on the ground), in photos mostly
            # hidden by cars, kerbs and people; left out unless bottom_outlines
            below = (ha & ~hb) if (axis == 1 or cfg.bottom_outlines) else np.zeros_like(ha)
            marks.append((below, hb & ~ha, 0))
        if "depth" in want:
            marks.append((jump & a_near, jump & ~a_near, 1))
        if "crease" in want:
            dot = nrm[0][a] * nrm[0][b] + nrm[1][a] * nrm[1][b] + nrm[2][a] * nrm[2][b]
            cr = both & ~jump & (dot < cos_c)
            marks.append((cr & a_near, cr & ~a_near, 2))
        if "openings" in want:
            op = both & ~jump & (is_open[a] != is_open[b])
            marks.append((op & is_open[a], op & is_open[b], 3))
        for ma, mb, code in marks:
            ka, kb = kind[a], kind[b]  # views
            ka[ma & (ka < 0)] = code
            kb[mb & (kb < 0)] = code
    kind[~hit] = -1
    kind[depth > cfg.max_depth_m] = -1
    return kind


class RenderEdges:
    """The model edge map of one render (computed once), sampled per set of edge kinds."""

    def __init__(self, render, cfg: ModelEdgesConfig, full_width: int):
        self.render, self.cfg = render, cfg
        self.kind = model_edge_maps(render, cfg)
        self.theta = _edge_normal_angle(self.kind >= 0)
        self.scale = full_width / render.hit.shape[1]
        self.n_edge_px = int((self.kind >= 0).sum())

    def sets(self, coarse_kinds: tuple[str, ...]) -> tuple[ModelEdges, ModelEdges, ModelEdges]:
        """The samples the levels use: (all kinds: the finest level, coarse_kinds: coarser levels, silhouette:
        mask-only levels)."""
        return self.sample(), self.sample(coarse_kinds), self.sample(("silhouette",))

    def sample(self, kinds: tuple[str, ...] | None = None, max_points: int | None = None) -> ModelEdges:
        """Edge samples of the given kinds (None: all), one per grid cell, at most ~max_points."""
        kind = self.kind
        edge = kind >= 0 if kinds is None else np.isin(kind, [KIND_CODES[k] for k in kinds])
        v, u = np.nonzero(edge)
        n_edge = len(u)
        max_points = max_points or self.cfg.max_points
        cell = max(1, int(np.ceil(n_edge / max_points)))
        if cell > 1 and n_edge:
            # one sample per grid cell (spatially even); a seeded shuffle picks which
            order = np.random.default_rng(0).permutation(n_edge)
            key = (v[order] // cell) * (kind.shape[1] // cell + 1) + u[order] // cell
            _, first = np.unique(key, return_index=True)
            sel = order[first]
            if len(sel) > max_points:
                sel = np.sort(np.random.default_rng(1).choice(sel, max_points, replace=False))
            u, v = u[sel], v[sel]
        r = self.render
        return ModelEdges(xyz=r.xyz[v, u].astype(np.float64), theta=self.theta[v, u].astype(np.float64),
                          kind=kind[v, u].astype(np.int8), cls=r.surface_class[v, u].astype(np.uint8),
                          uv=(np.column_stack([u, v]) + 0.5) * self.scale - 0.5,
                          spacing_px=float(cell * self.scale), n_edge_px=int(n_edge))


def sample_model_edges(render, cfg: ModelEdgesConfig, full_width: int, kinds: tuple[str, ...] | None = None,
                       max_points: int | None = None) -> ModelEdges:
    """Edge samples of ``render`` (see RenderEdges.sample)."""
    return RenderEdges(render, cfg, full_width).sample(kinds, max_points)


# ----------------------------------------------------------------------------------------------- image edges
@dataclass
class EdgeLevel:
    """One pyramid level of the image's edges.  dist (B,H,W) px to the nearest edge of orientation bin b;
    nearest (B,H,W) flat index of that edge pixel; nx, ny (H*W,) unit edge normal per pixel."""

    camera: CameraModel
    dist: np.ndarray
    nearest: np.ndarray
    nx: np.ndarray
    ny: np.ndarray
    n_edge_px: int
    edges: np.ndarray
    theta: np.ndarray
    edge_idx: np.ndarray
    support: np.ndarray | None = None
    gate_silhouette: bool = False


def _image_edge_level(grey: np.ndarray, mask: np.ndarray | None, camera: CameraModel, cfg: ModelEdgesConfig,
                      mask_only: bool, sky_mask: np.ndarray | None = None) -> EdgeLevel:
    """The edges and distance transforms of one pyramid level.  sky_mask: the segmentation's sky (a
    Cityscapes mask), which says where the building mask's outline is a true building outline; without it
    the sky is guessed from smooth non-building pixels (sky_std_max > 0) or not used."""
    g = grey
    if cfg.clahe_clip > 0:  # local contrast: windows in a shaded facade are as visible as in a sunlit one
        tiles = max(2, int(round(g.shape[1] / 80)))
        g = cv2.createCLAHE(clipLimit=cfg.clahe_clip, tileGridSize=(tiles, tiles)).apply(g)
    if cfg.blur_sigma_px > 0:
        g = cv2.GaussianBlur(g, (0, 0), cfg.blur_sigma_px)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)
    if mask_only and mask is not None:
        edges = np.zeros(g.shape, bool)
    elif cfg.edge_detector == "canny":
        edges = cv2.Canny(g, cfg.canny_low, cfg.canny_high, L2gradient=True) > 0
    else:
        mag = np.hypot(gx, gy) / 8.0
        edges = mag > cfg.gradient_threshold
    theta = np.arctan2(gy, gx)
    sky = None
    if mask is not None and sky_mask is not None:
        sky = cv2.dilate(sky_mask.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    elif mask is not None and cfg.sky_std_max > 0:
        # smooth non-building pixels (sky, also plain road): where the mask's outline is a true building
        # outline; trees, cars and poles in front of a facade are textured and make false outlines
        # (statistics over the non-building pixels of each window only: the facade must not count)
        nb = (~mask).astype(np.float32)
        gf = grey.astype(np.float32) * nb
        n = np.maximum(cv2.blur(nb, (7, 7)), 1e-3)
        mu = cv2.blur(gf, (7, 7)) / n
        sd = np.sqrt(np.maximum(cv2.blur(gf * gf, (7, 7)) / n - mu * mu, 0))
        sky = (sd < cfg.sky_std_max) & ~mask
        sky = cv2.dilate(sky.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    if mask is not None:
        if cfg.use_building_mask and not mask_only:
            k = 2 * cfg.mask_dilate_px + 1
            near = cv2.dilate(mask.astype(np.uint8), np.ones((k, k), np.uint8)) > 0
            edges &= near
        if cfg.mask_edges or mask_only:
            m8 = mask.astype(np.uint8)
            outline = (cv2.dilate(m8, np.ones((3, 3), np.uint8)) > 0) & (m8 > 0) & \
                      (cv2.erode(m8, np.ones((3, 3), np.uint8)) == 0)
            mf = cv2.GaussianBlur(m8.astype(np.float32), (0, 0), 1.0)
            mgx = cv2.Sobel(mf, cv2.CV_32F, 1, 0, ksize=3)
            mgy = cv2.Sobel(mf, cv2.CV_32F, 0, 1, ksize=3)
            if not cfg.bottom_outlines:  # the mask's lower outline: building above, occluders or ground below
                outline &= ~(mgy < -0.5 * np.abs(mgx))
            if sky is not None:
                outline &= sky
            theta = np.where(outline & ~edges, np.arctan2(mgy, mgx), theta)
            edges = edges | outline
    theta = np.mod(theta, np.pi)
    B = cfg.n_orientation_bins
    H, W = g.shape
    dist = np.empty((B, H, W), np.float32)
    nearest = np.empty((B, H, W), np.int32)
    flat_theta = theta.ravel()
    edge_idx = np.flatnonzero(edges.ravel())
    tol = 0.75 * np.pi / B if B > 1 else np.pi
    for b in range(B):
        c = b * np.pi / B
        d = np.abs(np.mod(flat_theta[edge_idx] - c + np.pi / 2, np.pi) - np.pi / 2)
        idx = edge_idx[d <= tol]
        src = np.full(H * W, 255, np.uint8)
        src[idx] = 0
        if len(idx) == 0:
            dist[b] = 1e6
            nearest[b] = 0
            continue
        dt, lab = cv2.distanceTransformWithLabels(src.reshape(H, W), cv2.DIST_L2, 5,
                                                  labelType=cv2.DIST_LABEL_PIXEL)
        lut = np.zeros(int(lab.max()) + 1, np.int32)
        lut[lab.ravel()[idx]] = idx
        dist[b] = dt
        nearest[b] = lut[lab]
    step = max(1, int(np.ceil(len(edge_idx) / max(1, cfg.max_reverse_points))))
    support = None
    if mask is not None and cfg.occlusion_gate:
        # where the photo shows no building (trees, cars, poles in front of the facade), the model's inner
        # edges are hidden: such samples must not snap to the occluder's texture
        k = 2 * cfg.occlusion_dilate_px + 1
        support = cv2.dilate(mask.astype(np.uint8), np.ones((k, k), np.uint8)) > 0
        if sky is not None:
            support |= sky
    return EdgeLevel(camera=camera, dist=dist, nearest=nearest, nx=np.cos(flat_theta).astype(np.float64),
                     ny=np.sin(flat_theta).astype(np.float64), n_edge_px=int(edges.sum()), edges=edges,
                     theta=flat_theta, edge_idx=edge_idx[::step], support=support,
                     gate_silhouette=sky is not None and cfg.occlusion_gate_silhouette)


# ----------------------------------------------------------------------------------------------- projection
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


def _jacobian_uv(X_cam: np.ndarray, cam: CameraModel) -> tuple[np.ndarray, np.ndarray]:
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


# ----------------------------------------------------------------------------------------------- matcher
def _robust_weight(r: np.ndarray, loss: str, k: float) -> np.ndarray:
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


class _Assoc:
    """Residuals of edge samples against one pyramid level at a pose (point-to-image-edge-line)."""

    __slots__ = ("valid", "r", "u", "foot", "J", "dist", "X_cam", "w", "n_fwd")


def _associate(T_world_cam: np.ndarray, me: ModelEdges, lvl: EdgeLevel, trunc: float, bins: np.ndarray,
               want_J: bool, reverse_weight: float = 0.0) -> _Assoc:
    R, t = T_world_cam[:3, :3], T_world_cam[:3, 3]
    Xc = (me.xyz - t) @ R
    cam = lvl.camera
    out = _Assoc()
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
    Ju = Jv = None
    if want_J:
        Ju, Jv = _jacobian_uv(np.where(z_ok[:, None], Xc, 1.0), cam)
        out.J = nx[:, None] * Ju + ny[:, None] * Jv
    if reverse_weight > 0 and inside.any() and len(lvl.edge_idx):
        _add_reverse(out, uv, inside, ui, vi, Ju, Jv, me.theta, lvl, trunc, reverse_weight)
    return out


def _add_reverse(out: _Assoc, uv, inside, ui, vi, Ju, Jv, theta_pts, lvl: EdgeLevel, trunc: float,
                 weight: float) -> None:
    """Append image-to-model terms: each image edge pixel to its nearest projected model sample.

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
    out.valid = np.r_[out.valid, valid]
    out.r = np.r_[out.r, np.where(valid, r, 0.0)]
    out.w = np.r_[out.w, np.full(len(e), wr)]
    if Ju is not None:
        out.J = np.vstack([out.J, nx[:, None] * Ju[j] + ny[:, None] * Jv[j]])


def _bins_for(theta: np.ndarray, B: int) -> np.ndarray:
    return (np.rint(theta / (np.pi / B)).astype(np.int64)) % B if B > 1 else np.zeros(len(theta), np.int64)


def _level_cost(assoc: _Assoc, cfg: ModelEdgesConfig, k: float, trunc: float) -> float:
    c = _robust_cost(assoc.r, cfg.loss, k)
    c_out = float(_robust_cost(np.array([trunc]), cfg.loss, k)[0])
    return float(np.sum(assoc.w * np.where(assoc.valid, np.minimum(c, c_out), c_out)))


def _prior_terms(T: np.ndarray, T_prior: np.ndarray, cfg: ModelEdgesConfig) -> tuple[np.ndarray, np.ndarray, float]:
    """Weak Gaussian prior on the pose relative to the prior pose: (H_p, g_p, cost)."""
    xi = se3_log(inv_T(T_prior) @ T)
    s = np.r_[np.full(3, np.deg2rad(cfg.prior_sigma_deg)), np.full(3, cfg.prior_sigma_m)]
    Hp = np.diag(1.0 / s**2)
    return Hp, Hp @ xi, 0.5 * float(xi @ Hp @ xi)


@register_matcher("model_edges")
class ModelEdgesMatcher:
    """Model-edge alignment matcher (estimates the pose itself; see the module docstring)."""

    name = "model_edges"
    # the frontend hands over the prior's render uncast: after a region search that moved, it is not needed
    defers_render = True

    def __init__(self, cfg=None):
        if cfg is None:
            cfg = ModelEdgesConfig()
        elif not isinstance(cfg, ModelEdgesConfig):
            cfg = getattr(cfg, "model_edges", None) or ModelEdgesConfig()
        self.cfg: ModelEdgesConfig = cfg
        self.trace: list = []

    # -------------------------------------------------------------------------------------------- helpers
    def render_camera(self, camera: CameraModel) -> CameraModel:
        """The camera the frontend should render this matcher's virtual image with (render_width)."""
        f = min(1.0, self.cfg.render_width / camera.width)
        return camera if f >= 1.0 else camera.scaled(f)

    def _fail(self, reason: str, info: dict, t0: float) -> MatchResult:
        info = dict(info, reason=reason, ok=False, seconds=dict(info.get("seconds", {}), total=time.perf_counter() - t0))
        empty = Correspondences(uv=np.zeros((0, 2)), xyz=np.zeros((0, 3)), surface_class=np.zeros(0, np.uint8),
                                method=self.name, n_features=int(info.get("n_model_edge_px", 0)))
        return MatchResult(correspondences=empty, T_world_cam=None, cov=None, info=info)

    def _starts(self, T_prior: np.ndarray) -> list[np.ndarray]:
        """Start poses: the prior and, with search_m > 0, shifts along the camera's horizontal forward and
        sideways directions (the weakly constrained ones in a street canyon)."""
        cfg = self.cfg
        if cfg.search_m <= 0 or cfg.search_steps < 1:
            return [T_prior.copy()]
        R = T_prior[:3, :3]
        dirs = []
        for col in (2, 0):
            d = R[:, col].copy()
            d[2] = 0.0
            n = np.linalg.norm(d)
            dirs.append(d / n if n > 1e-6 else R[:, col])
        steps = np.linspace(-cfg.search_m, cfg.search_m, 2 * cfg.search_steps + 1)
        out = []
        for a in steps:
            for b in (steps if cfg.search_lateral else [0.0]):
                T = T_prior.copy()
                T[:3, 3] += a * dirs[0] + b * dirs[1]
                out.append(T)
        out.sort(key=lambda T: np.linalg.norm(T[:3, 3] - T_prior[:3, 3]))
        return out

    def _lm(self, T: np.ndarray, me: ModelEdges, lvl: EdgeLevel, T_prior: np.ndarray, lv: int,
            max_it: int | None = None):
        """Levenberg-Marquardt on one pyramid level (re-associating every evaluation): (T, cost, iterations)."""
        cfg = self.cfg
        bins = _bins_for(me.theta, cfg.n_orientation_bins)
        k, trunc = cfg.loss_scale_px, cfg.dt_truncate_px
        rw = cfg.reverse_weight if (lv > 0 or cfg.reverse_on_finest) else 0.0
        a = _associate(T, me, lvl, trunc, bins, True, rw)
        cost = _level_cost(a, cfg, k, trunc) + _prior_terms(T, T_prior, cfg)[2]
        lam = 1e-3
        it = 0
        n_max = max_it or (cfg.iterations if lv == 0 else cfg.coarse_iterations)
        for it in range(1, n_max + 1):
            w = np.where(a.valid, a.w * _robust_weight(a.r, cfg.loss, k), 0.0)
            J = a.J[a.valid]
            wv = w[a.valid]
            Hp, gp, _ = _prior_terms(T, T_prior, cfg)
            Hn = J.T @ (wv[:, None] * J) + Hp
            gn = J.T @ (wv * a.r[a.valid]) + gp
            accepted = False
            delta = np.zeros(6)
            for _ in range(6):
                try:
                    delta = -np.linalg.solve(Hn + lam * np.diag(np.diag(Hn)), gn)
                except np.linalg.LinAlgError:
                    lam *= 10
                    continue
                Tn = T @ se3_exp(delta)
                an = _associate(Tn, me, lvl, trunc, bins, True, rw)
                cn = _level_cost(an, cfg, k, trunc) + _prior_terms(Tn, T_prior, cfg)[2]
                if cn <= cost:
                    T, a, cost = Tn, an, cn
                    lam = max(lam / 3, 1e-7)
                    accepted = True
                    break
                lam *= 4
            if not accepted or (np.linalg.norm(delta[:3]) < cfg.convergence_rad
                                and np.linalg.norm(delta[3:]) < cfg.convergence_m * (2 ** lv)):
                break
        return T, cost, it

    # -------------------------------------------------------------------------------------------- match
    def match(self, image: np.ndarray, mask: np.ndarray | None, render, vc, sky: np.ndarray | None = None) -> MatchResult:
        """Align the model edges of ``render`` (the model at the prior pose) to ``image``.  mask: (H,W) bool
        building mask or None; sky: (H,W) bool sky mask or None (from a Cityscapes mask: the region search
        then knows where the model must not be); vc: the VirtualCamera (re-renders; None = no re-render)."""
        cfg = self.cfg
        t0 = time.perf_counter()
        sec: dict[str, float] = {}
        info: dict = {"seconds": sec}
        rcam = render.camera
        Hf, Wf = image.shape[:2]
        full_cam = rcam if (rcam.width, rcam.height) == (Wf, Hf) else rcam.scaled(Wf / rcam.width)
        if (full_cam.width, full_cam.height) != (Wf, Hf):
            full_cam = CameraModel(Wf, Hf, full_cam.fx, full_cam.fy, full_cam.cx, full_cam.cy, full_cam.dist)
        T_prior = np.asarray(render.T_world_cam, float)

        # ---- image pyramid and edges
        grey_full = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
        f0 = min(1.0, cfg.work_width / Wf)
        L = cfg.pyramid_levels
        levels: list[EdgeLevel] = []
        for lv in range(L):
            cam_l = full_cam.scaled(f0 / 2**lv)
            if cam_l.width < 32:
                break
            g = cv2.resize(grey_full, (cam_l.width, cam_l.height), interpolation=cv2.INTER_AREA)
            m = s_l = None
            if mask is not None:
                m = cv2.resize(mask.astype(np.uint8), (cam_l.width, cam_l.height), interpolation=cv2.INTER_NEAREST) > 0
            if sky is not None and cfg.use_sky_mask:
                s_l = cv2.resize(sky.astype(np.uint8), (cam_l.width, cam_l.height), interpolation=cv2.INTER_NEAREST) > 0
            mask_only = mask is not None and lv >= L - cfg.mask_only_levels and lv > 0
            levels.append(_image_edge_level(g, m, cam_l, cfg, mask_only, s_l))
        sec["image_edges"] = time.perf_counter() - t0
        info["n_image_edge_px"] = int(levels[0].n_edge_px)
        if levels[0].n_edge_px < cfg.min_image_edge_px:
            return self._fail("too few image edges", info, t0)

        # ---- coarse region alignment: a start inside the edges' basin
        T_start, render_prior, re_ = T_prior, render, None
        region_ran = cfg.region_search and mask is not None and vc is not None
        if region_ran:
            t1 = time.perf_counter()
            ra = region_align(vc, full_cam, mask, sky, T_prior, sigma_m=cfg.region_sigma_m,
                              sigma_deg=cfg.region_sigma_deg, width=cfg.region_width,
                              samples=cfg.region_samples, iterations=cfg.region_iterations,
                              elites=min(cfg.region_elites, cfg.region_samples), smoothing=cfg.region_smoothing,
                              occluder_weight=cfg.region_occluder_weight,
                              nonbuilding_weight=cfg.region_nonbuilding_weight)
            info.update(region_cost=ra.cost, region_cost_prior=ra.cost_prior, region_hypotheses=ra.hypotheses)
            if ra.cost < ra.cost_prior:
                re_start = RenderEdges(vc.render(self.render_camera(full_cam), ra.T_world_cam), cfg, Wf)
                if re_start.n_edge_px >= cfg.min_points:  # else keep the prior's view
                    T_start, render, re_ = ra.T_world_cam, re_start.render, re_start
            sec["region"] = time.perf_counter() - t1

        # ---- model edges at the start pose
        t1 = time.perf_counter()
        coarse_kinds = tuple(k for k in cfg.coarse_edge_kinds if k in cfg.edge_kinds) or tuple(cfg.edge_kinds)
        if re_ is None:
            re_ = RenderEdges(render, cfg, Wf)
        me_fine, me_coarse, me_sil = re_.sets(coarse_kinds)
        sec["model_edges"] = time.perf_counter() - t1
        info["n_model_edge_px"] = re_.n_edge_px
        if len(me_fine.xyz) < cfg.min_points:
            return self._fail("too few model edges", info, t0)

        # ---- coarse to fine: multi-start on the coarsest level, best candidates through the finer levels
        t2 = time.perf_counter()
        order = list(range(len(levels) - 1, -1, -1))
        edges_prior = (me_fine, me_coarse, me_sil)

        def edges_for(lv, sets):
            fine, coarse, sil = sets
            mask_only = mask is not None and lv >= L - cfg.mask_only_levels and lv > 0
            me = sil if mask_only else (coarse if lv > 0 else fine)
            return me if len(me.xyz) >= cfg.min_points else fine

        n_it = [0]

        def run(T, lvs, sets, trace=None, max_it=None):
            cost = np.inf
            for lv in lvs:
                T, cost, it = self._lm(T, edges_for(lv, sets), levels[lv], T_prior, lv, max_it)
                n_it[0] += it
                if trace is not None:
                    trace.append((lv, T.copy()))
            return T, cost

        # the region search's pose is inside the edges' basin: the along-street multi-start and the basin
        # hopping are the search without it (no segmentation), unless asked for
        wide = not region_ran or cfg.search_after_region
        starts = self._starts(T_start) if wide else [T_start]
        # each start sees the model from its own pose: with start_renders its edge samples come from a render
        # there (what is visible from 4 m further down the street differs), and the survivors are rendered
        # afresh at full width before the finest level, so that their finest costs compare like with like
        per_start = cfg.start_renders and vc is not None and len(starts) > 1
        rcam = self.render_camera(full_cam)

        def sets_at(T, factor):
            return RenderEdges(vc.render(rcam.scaled(factor) if factor < 1 else rcam, T), cfg, Wf).sets(coarse_kinds)

        n_renders = [0]

        def own_sets(T, factor):
            if not per_start or np.array_equal(T, T_start):
                return edges_prior
            n_renders[0] += 1
            return sets_at(T, factor)

        # every start through the coarsest two levels; then the best search_keep through the rest.  Starts
        # that end at the same pose are merged (they would cost the same time again).
        cands = [(np.inf, Ts, [(-1, Ts.copy())], own_sets(Ts, 0.5)) for Ts in starts]
        for j, lv in enumerate(order):
            if lv == 0 and j > 0 and per_start:
                cands = [(c, Tc, tr, own_sets(Tc, 1.0)) for c, Tc, tr, _ in cands]
            nxt = []
            for _, Tc, tr, sets in cands:
                Tn, cn = run(Tc, [lv], sets, tr)
                if not any(np.linalg.norm(Tn[:3, 3] - Tq[:3, 3]) < 0.05 * 2**lv for _, Tq, _, _ in nxt):
                    nxt.append((cn, Tn, tr, sets))
            cands = sorted(nxt, key=lambda c: c[0])
            if j >= 1:
                cands = cands[:max(1, cfg.search_keep)]
        if cfg.local_candidate and len(order) > 1 and (wide or cfg.region_local_candidates):
            # the start (and the prior itself, where the region search moved away from it) refined on the
            # finest level only: wins when it is already good (the coarse levels can be pulled away by
            # occluders that a photo has and the model lacks, the region search by buildings the model lacks)
            local = [(T_start, edges_prior)]
            if T_start is not T_prior:
                local.append((T_prior, RenderEdges(render_prior, cfg, Wf).sets(coarse_kinds)))
            for T0, sets in local:
                tr = [(-1, T0.copy())]
                T_l, c_l = run(T0.copy(), order[-1:], sets, tr)
                cands.append((c_l, T_l, tr, sets))
            cands.sort(key=lambda c: c[0])
        info["start_renders"] = n_renders[0]
        best_sets = cands[0][3]
        cands = [(c, Tc, tr) for c, Tc, tr, _ in cands]
        cost, T, self.trace = cands[0]
        # basin hopping on the finest level: restarts shifted along the camera axes from the best pose; a
        # lower cost wins (the cost tells the right pose from clutter minima better than the coarse levels)
        n_hops = 0
        for _ in range(cfg.hop_rounds if cfg.hop_m > 0 and wide else 0):
            improved = False
            for ax in range(3):
                for sgn in (-1.0, 1.0):
                    # sideways and vertical hops turn to keep the point hop_pivot_m ahead in view (the
                    # far structure stays aligned; a translation-rotation trade-off is what goes wrong)
                    v = np.zeros(3)
                    v[ax] = sgn * cfg.hop_m
                    w = np.zeros(3)
                    if cfg.hop_pivot_m > 0:
                        w = np.array([v[1], -v[0], 0.0]) / cfg.hop_pivot_m
                    Th = T @ se3_exp(np.r_[w, v])
                    tr = list(self.trace)
                    Tn, cn = run(Th, order[-1:], best_sets, tr, cfg.hop_iterations)
                    n_hops += 1
                    if cn < cost and np.linalg.norm(Tn[:3, 3] - T[:3, 3]) > 0.05:
                        cands.append((cost, T, self.trace))
                        cost, T, self.trace = cn, Tn, tr
                        improved = True
                    else:
                        cands.append((cn, Tn, tr))
            if not improved:
                break
        cands.sort(key=lambda c: c[0])
        info["hops"] = n_hops
        # rival solutions: distinct candidates whose finest-level cost is close to the best one's (repetitive
        # facades, a street that looks alike along its length); their spread goes into the covariance
        rivals = [se3_log(inv_T(T) @ Tc) for c, Tc, _ in cands[1:]
                  if c <= cfg.rival_cost_ratio * cost and np.linalg.norm(Tc[:3, 3] - T[:3, 3]) > 0.2]
        info["rivals"] = len(rivals)
        renders = 0
        final_lvs = order[-1:]
        me_fine = best_sets[0]  # the samples the winner was refined with (the final residuals use them)
        for _ in range(cfg.rerenders if vc is not None else 0):
            tr0 = time.perf_counter()
            rr = vc.render(self.render_camera(full_cam), T)
            renders += 1
            re_ = RenderEdges(rr, cfg, Wf)
            sets = re_.sets(coarse_kinds)
            me_fine = sets[0]
            sec["rerender"] = sec.get("rerender", 0.0) + time.perf_counter() - tr0
            T, cost = run(T, final_lvs, sets, self.trace)
        sec["optimise"] = time.perf_counter() - t2 - sec.get("rerender", 0.0)
        info.update(iterations=n_it[0], rerenders=renders, starts=len(starts), final_cost=float(cost))

        # ---- final residuals, covariance, gates (finest level, full-image pixels)
        lvl = levels[0]
        me = me_fine
        bins = _bins_for(me.theta, cfg.n_orientation_bins)
        a = _associate(T, me, lvl, cfg.dt_truncate_px, bins, True)
        sx = lvl.camera.width / Wf
        k = cfg.loss_scale_px
        inl = a.valid & (np.abs(a.r) <= 3 * k)
        n_in = int(inl.sum())
        r_full = a.r[inl] / sx
        J_full = a.J[inl] / sx
        w = _robust_weight(a.r[inl], cfg.loss, k)
        info["n_points"] = int(len(me.xyz))
        info["n_inliers"] = n_in
        info["inlier_fraction"] = n_in / max(1, int(a.valid.sum() + (~a.valid).sum()))
        rms = float(np.sqrt(np.sum(w * r_full**2) / max(np.sum(w), 1e-9))) if n_in else float("inf")
        info["final_residual_px"] = rms
        info["residual_rms_px"] = rms  # the frontend's record key
        jump_m = float(np.linalg.norm(T[:3, 3] - T_prior[:3, 3]))
        jump_deg = float(np.rad2deg(np.linalg.norm(se3_log(inv_T(T_prior) @ T)[:3])))
        info["jump_m"], info["jump_deg"] = jump_m, jump_deg
        if n_in < cfg.min_points:
            return self._fail("too few edge inliers", info, t0)
        if jump_m > cfg.max_jump_m or jump_deg > cfg.max_jump_deg:
            return self._fail("jump beyond the gates", info, t0)
        if info["inlier_fraction"] < cfg.min_inlier_fraction:
            return self._fail("too few edge inliers", info, t0)
        if rms * sx > cfg.max_final_residual_px:
            return self._fail("no alignment (residual too large)", info, t0)

        p = w / cfg.sigma_px**2
        N = J_full.T @ (p[:, None] * J_full)
        try:
            if np.linalg.cond(N) > 1e12:
                raise np.linalg.LinAlgError
            Qxx = np.linalg.inv(N)
        except np.linalg.LinAlgError:
            return self._fail("degenerate edge geometry", info, t0)
        sigma0_sq = float(np.sum(p * r_full**2) / max(n_in - 6, 1))
        s = {"aposteriori": sigma0_sq, "apriori": 1.0, "max": max(1.0, sigma0_sq)}[cfg.covariance_scale]
        inflation = max(1.0, cfg.correlation_length_px / max(me.spacing_px * sx, 1e-9))
        cov = s * inflation * Qxx
        for xi in rivals:  # a two-point mixture around the solution: its second moment
            cov = cov + np.outer(xi, xi)
        cov = 0.5 * (cov + cov.T)
        info.update(sigma0=float(np.sqrt(sigma0_sq)), cov_inflation=inflation, spacing_px=me.spacing_px)

        uv_full = np.column_stack([(a.foot[inl, 0] + 0.5) / sx - 0.5,
                                   (a.foot[inl, 1] + 0.5) / (lvl.camera.height / Hf) - 0.5])
        ruv = me.uv[inl]
        corr = Correspondences(uv=uv_full, xyz=me.xyz[inl], surface_class=me.cls[inl], method=self.name,
                               n_features=int(len(me.xyz)), n_matched=n_in, n_off_model=0, uv_virtual=ruv)
        sec["total"] = time.perf_counter() - t0
        info["ok"] = True
        info["reason"] = ""
        return MatchResult(correspondences=corr, T_world_cam=T, cov=cov, info=info)
