"""Building blocks of the paper's matchers: feature images, ORB, descriptor matching, verification, lifting.

Roles, fixed against the reference code (reference-findings.md, defect 2): the *real* image's keypoints are the
observations (uv); the *virtual* image's matched keypoints are only used to look up the world point (xyz) through
the render at the prior pose.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from fusionloc.matching.config import (
    DescriptorMatchConfig,
    EdgeFilterConfig,
    FeatureImageConfig,
    GeometricVerificationConfig,
    OrbConfig,
)
from fusionloc.types import NO_HIT_CLASS, CameraModel, Correspondences


# ----------------------------------------------------------------------------------------------- feature images
def to_grey(img: np.ndarray) -> np.ndarray:
    """(H,W) uint8 from an (H,W,3) RGB or (H,W) image."""
    img = np.asarray(img)
    if img.ndim == 3:
        img = cv2.cvtColor(np.ascontiguousarray(img[..., :3]), cv2.COLOR_RGB2GRAY)
    return np.ascontiguousarray(img.astype(np.uint8))


def _blur(img: np.ndarray, k: int) -> np.ndarray:
    k = int(k) | 1
    return cv2.GaussianBlur(img, (k, k), 0) if k > 1 else img


def sobel_image(img: np.ndarray, cfg: EdgeFilterConfig) -> np.ndarray:
    """(H,W) uint8 Sobel gradient magnitude, the maximum over colour channels (two walls whose normal colours have
    the same grey value still show their boundary), scaled so that the strongest 0.5 % saturate."""
    img = np.asarray(img)
    chans = [img[..., c] for c in range(min(3, img.shape[2]))] if img.ndim == 3 else [img]
    mag = np.zeros(img.shape[:2], np.float32)
    for ch in chans:
        ch = _blur(np.ascontiguousarray(ch), cfg.blur_ksize).astype(np.float32)
        gx = cv2.Sobel(ch, cv2.CV_32F, 1, 0, ksize=cfg.sobel_ksize)
        gy = cv2.Sobel(ch, cv2.CV_32F, 0, 1, ksize=cfg.sobel_ksize)
        mag = np.maximum(mag, cv2.magnitude(gx, gy))
    top = float(np.percentile(mag, 99.5)) if mag.size else 0.0
    if top <= 0:
        return np.zeros(mag.shape, np.uint8)
    return np.clip(mag * (255.0 / top), 0, 255).astype(np.uint8)


def canny_image(img: np.ndarray, cfg: EdgeFilterConfig) -> np.ndarray:
    """(H,W) uint8 0/255 Canny edges, OR over colour channels, dilated by ``cfg.dilate_px``."""
    img = np.asarray(img)
    chans = [img[..., c] for c in range(min(3, img.shape[2]))] if img.ndim == 3 else [img]
    edges = np.zeros(img.shape[:2], np.uint8)
    for ch in chans:
        ch = _blur(np.ascontiguousarray(ch.astype(np.uint8)), cfg.blur_ksize)
        edges |= cv2.Canny(ch, cfg.canny_low, cfg.canny_high)
    if cfg.dilate_px > 0:
        r = cfg.dilate_px
        edges = cv2.dilate(edges, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)))
    return edges


def apply_mask(img: np.ndarray, mask: np.ndarray, dilate_px: int = 0) -> np.ndarray:
    """The image with everything outside the (dilated) mask set to black, as the virtual image's sky is."""
    m = np.asarray(mask, bool)
    if dilate_px > 0:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * dilate_px + 1, 2 * dilate_px + 1))
        m = cv2.dilate(m.astype(np.uint8), k).astype(bool)
    out = np.array(img, copy=True)
    out[~m] = 0
    return out


def feature_image(img: np.ndarray, orb: cv2.ORB, cfg: FeatureImageConfig) -> np.ndarray:
    """The paper's 'feature image': a constant image in which only the keypoints that ORB finds in the image
    itself are drawn (discs whose value encodes the keypoint's orientation or response)."""
    grey = to_grey(img)
    out = np.full(grey.shape, cfg.background, np.uint8)
    kps = orb.detect(grey, None)
    if not kps:
        return out
    resp = np.array([k.response for k in kps])
    rmax = float(resp.max()) or 1.0
    # draw the weakest first so that strong keypoints stay on top
    for k in sorted(kps, key=lambda k: k.response):
        if cfg.value == "constant":
            val = 255
        elif cfg.value == "response":
            val = 64 + int(191 * k.response / rmax)
        else:
            val = 32 + int(223 * (k.angle % 360.0) / 360.0)
        if val == cfg.background:
            val = (val + 128) % 256
        c = (int(round(k.pt[0])), int(round(k.pt[1])))
        cv2.circle(out, c, cfg.radius_px, int(val), thickness=-1)
    return out


# ----------------------------------------------------------------------------------------------- ORB + matching
def make_orb(cfg: OrbConfig) -> cv2.ORB:
    return cv2.ORB_create(nfeatures=cfg.n_features, scaleFactor=cfg.scale_factor, nlevels=cfg.n_levels,
                          edgeThreshold=cfg.edge_threshold, patchSize=max(cfg.edge_threshold, 2),
                          fastThreshold=cfg.fast_threshold)


def detect(orb: cv2.ORB, img: np.ndarray, mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """(N,2) float64 keypoint pixels and (N,32) uint8 descriptors (None when there are none)."""
    grey = to_grey(img)
    m = None if mask is None else (np.asarray(mask, bool).astype(np.uint8) * 255)
    kps, desc = orb.detectAndCompute(grey, m)
    if desc is None or not kps:
        return np.zeros((0, 2)), None
    return np.array([k.pt for k in kps], float), desc


def match_descriptors(d_real: np.ndarray | None, d_virt: np.ndarray | None, cfg: DescriptorMatchConfig,
                      uv_real: np.ndarray | None = None, uv_virt: np.ndarray | None = None) -> np.ndarray:
    """(M,2) int index pairs (real, virtual) after the ratio test, cross-check and distance gate, best first.

    With ``cfg.max_pixel_distance`` and the keypoint pixels given, matching is *guided*: a real keypoint is only
    compared with virtual keypoints within that radius (the virtual image is rendered at the prior, so the true
    partner is near), and the ratio test and cross-check run within those candidates."""
    if d_real is None or d_virt is None or len(d_real) == 0 or len(d_virt) == 0:
        return np.zeros((0, 2), int)
    bf = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=False)
    gate = cfg.max_pixel_distance if (uv_real is not None and uv_virt is not None) else None
    if gate is not None:
        return _guided(d_real, d_virt, np.asarray(uv_real), np.asarray(uv_virt), gate, cfg)
    k = 2 if (cfg.ratio is not None and len(d_virt) >= 2) else 1
    fwd = bf.knnMatch(d_real, d_virt, k=k)
    pairs, dist = [], []
    for m in fwd:
        if not m:
            continue
        if k == 2 and len(m) == 2 and m[0].distance > cfg.ratio * m[1].distance:
            continue
        if m[0].distance > cfg.max_distance:
            continue
        pairs.append((m[0].queryIdx, m[0].trainIdx))
        dist.append(m[0].distance)
    if not pairs:
        return np.zeros((0, 2), int)
    pairs = np.array(pairs, int)
    dist = np.array(dist)
    if cfg.cross_check:
        back = bf.match(d_virt, d_real)  # best real for every virtual descriptor
        best_real = np.full(len(d_virt), -1)
        for m in back:
            best_real[m.queryIdx] = m.trainIdx
        keep = best_real[pairs[:, 1]] == pairs[:, 0]
        pairs, dist = pairs[keep], dist[keep]
    order = np.argsort(dist, kind="stable")[: cfg.max_matches]
    return pairs[order]


def _guided(d_r, d_v, uv_r, uv_v, gate, cfg: DescriptorMatchConfig) -> np.ndarray:
    from scipy.spatial import cKDTree

    pairs = cKDTree(uv_v).query_ball_point(uv_r, r=gate)
    big = np.int32(10_000)
    D = np.full((len(d_r), len(d_v)), big, np.int32)
    rows = np.repeat(np.arange(len(d_r)), [len(p) for p in pairs])
    cols = np.fromiter((j for p in pairs for j in p), int, count=len(rows))
    if len(rows) == 0:
        return np.zeros((0, 2), int)
    # distances only for the candidate pairs, in chunks to bound memory
    for s0 in range(0, len(rows), 200_000):
        r, c = rows[s0:s0 + 200_000], cols[s0:s0 + 200_000]
        D[r, c] = np.unpackbits(np.bitwise_xor(d_r[r], d_v[c]), axis=1).sum(axis=1, dtype=np.int32)
    best = np.argmin(D, axis=1)
    d1 = D[np.arange(len(d_r)), best]
    keep = d1 <= min(cfg.max_distance, big - 1)
    if cfg.ratio is not None:
        D2 = D.copy()
        D2[np.arange(len(d_r)), best] = big
        d2 = D2.min(axis=1)
        keep &= (d2 >= big) | (d1 <= cfg.ratio * d2)
    if cfg.cross_check:
        keep &= np.argmin(D, axis=0)[best] == np.arange(len(d_r))
    idx = np.nonzero(keep)[0]
    order = idx[np.argsort(d1[idx], kind="stable")][: cfg.max_matches]
    return np.column_stack([order, best[order]]).astype(int)


def verify(uv_real: np.ndarray, uv_virt: np.ndarray, cfg: GeometricVerificationConfig) -> np.ndarray:
    """(M,) bool inliers of a RANSAC fundamental matrix or homography between the two images' matched pixels.
    With too few matches (or a failed fit) every match is kept: the resection's own RANSAC still follows."""
    n = len(uv_real)
    if not cfg.enabled or n < cfg.min_matches:
        return np.ones(n, bool)
    p1 = np.ascontiguousarray(uv_real, np.float32)
    p2 = np.ascontiguousarray(uv_virt, np.float32)
    try:
        if cfg.model == "homography":
            _, inl = cv2.findHomography(p1, p2, cv2.RANSAC, cfg.threshold_px, maxIters=cfg.max_iterations,
                                        confidence=cfg.confidence)
        else:
            _, inl = cv2.findFundamentalMat(p1, p2, cv2.FM_RANSAC, cfg.threshold_px, cfg.confidence,
                                            cfg.max_iterations)
    except cv2.error:
        return np.ones(n, bool)
    if inl is None or len(inl) != n:
        return np.ones(n, bool)
    return inl.ravel().astype(bool)


# ----------------------------------------------------------------------------------------------- lifting
@dataclass(frozen=True)
class Lifted:
    xyz: np.ndarray        # (N,3) world points, NaN where off the model
    surface_class: np.ndarray  # (N,) uint8, NO_HIT_CLASS where off the model
    on_model: np.ndarray   # (N,) bool


def lift_pixels(uv_virt: np.ndarray, render, vc=None) -> Lifted:
    """World points seen at sub-pixel positions of the virtual image.

    With the virtual camera, each position gets its own ray (exact, sub-pixel); without it, the render's per-pixel
    xyz at the nearest pixel centre is used.  Either way the lift is the correct barycentric one
    (reference-findings.md, defect 1) and pixels that see no model surface are marked off the model.
    """
    uv_virt = np.asarray(uv_virt, float).reshape(-1, 2)
    n = len(uv_virt)
    cam: CameraModel = render.camera
    if n == 0:
        return Lifted(np.zeros((0, 3)), np.zeros(0, np.uint8), np.zeros(0, bool))
    if vc is not None:
        if np.any(cam.dist_array != 0):
            # the same iterative undistortion as the renderer's rays (the 5-iteration default is not enough)
            xy = cv2.undistortPoints(uv_virt.reshape(-1, 1, 2), cam.K, cam.dist_array,
                                     criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-9)
                                     ).reshape(-1, 2)
        else:
            xy = np.column_stack([(uv_virt[:, 0] - cam.cx) / cam.fx, (uv_virt[:, 1] - cam.cy) / cam.fy])
        d = np.column_stack([xy, np.ones(n)])
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        R, t = render.T_world_cam[:3, :3], render.T_world_cam[:3, 3]
        res = vc.cast(np.broadcast_to(t, (n, 3)), d @ R.T)
        tri = res["triangle_id"]
        on = tri >= 0
        xyz = vc.lift(tri, res["uv"])
        cls = np.where(on, vc.mesh.tri_class[np.clip(tri, 0, None)], NO_HIT_CLASS).astype(np.uint8)
        return Lifted(xyz, cls, on)
    H, W = render.hit.shape
    iu = np.clip(np.rint(uv_virt[:, 0]).astype(int), 0, W - 1)
    iv = np.clip(np.rint(uv_virt[:, 1]).astype(int), 0, H - 1)
    on = render.hit[iv, iu]
    xyz = np.where(on[:, None], render.xyz[iv, iu], np.nan)
    cls = np.where(on, render.surface_class[iv, iu], NO_HIT_CLASS).astype(np.uint8)
    return Lifted(xyz, cls, on)


def empty_correspondences(method: str, n_features: int = 0, n_matched: int = 0, n_off_model: int = 0
                          ) -> Correspondences:
    return Correspondences(uv=np.zeros((0, 2)), xyz=np.zeros((0, 3)), surface_class=np.zeros(0, np.uint8),
                           method=method, n_features=n_features, n_matched=n_matched, n_off_model=n_off_model)
