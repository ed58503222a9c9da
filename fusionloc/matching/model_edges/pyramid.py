"""The image's edges on a pyramid: Canny (near the building mask; the mask's outline against the sky counts too)
and per-orientation distance transforms with nearest-edge labels (the oriented chamfer's lookup tables)."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from fusionloc.matching.model_edges.config import ModelEdgesConfig
from fusionloc.types import CameraModel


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


@dataclass(frozen=True)
class LevelGradients:
    """What one pyramid level takes from the image alone (neither the prior nor the masks enter): the level's
    grey image as resized, as filtered (CLAHE, blur), its Sobel gradients and the detector's edges."""

    grey: np.ndarray
    filtered: np.ndarray
    gx: np.ndarray
    gy: np.ndarray
    edges: np.ndarray


def level_gradients(grey: np.ndarray, cfg: ModelEdgesConfig) -> LevelGradients:
    """The image-only part of one pyramid level (grey: the level's uint8 grey image)."""
    g = grey
    if cfg.clahe_clip > 0:  # local contrast: windows in a shaded facade are as visible as in a sunlit one
        tiles = max(2, int(round(g.shape[1] / 80)))
        g = cv2.createCLAHE(clipLimit=cfg.clahe_clip, tileGridSize=(tiles, tiles)).apply(g)
    if cfg.blur_sigma_px > 0:
        g = cv2.GaussianBlur(g, (0, 0), cfg.blur_sigma_px)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)
    if cfg.edge_detector == "canny":
        edges = cv2.Canny(g, cfg.canny_low, cfg.canny_high, L2gradient=True) > 0
    else:
        edges = np.hypot(gx, gy) / 8.0 > cfg.gradient_threshold
    return LevelGradients(grey, g, gx, gy, edges)


def image_edge_level(grey: np.ndarray | LevelGradients, mask: np.ndarray | None, camera: CameraModel,
                     cfg: ModelEdgesConfig, mask_only: bool, sky_mask: np.ndarray | None = None) -> EdgeLevel:
    """The edges and distance transforms of one pyramid level (grey: its uint8 grey image, or what
    ``level_gradients`` made of it with the same cfg).  sky_mask: the segmentation's sky (a Cityscapes mask),
    which says where the building mask's outline is a true building outline; without it the sky is guessed
    from smooth non-building pixels (sky_std_max > 0) or not used."""
    lg = grey if isinstance(grey, LevelGradients) else level_gradients(grey, cfg)
    grey, g, gx, gy = lg.grey, lg.filtered, lg.gx, lg.gy
    if cfg.skyline_edges is True and sky_mask is not None:
        return _edge_level(*_sky_outline(sky_mask), g.shape, camera, cfg, None, False)
    # a copy: the mask's terms below change it in place, and the gradients may serve several calls
    edges = np.zeros(g.shape, bool) if mask_only and mask is not None else lg.edges.copy()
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
    support = None
    if mask is not None and cfg.occlusion_gate:
        # where the photo shows no building (trees, cars, poles in front of the facade), the model's inner
        # edges are hidden: such samples must not snap to the occluder's texture
        k = 2 * cfg.occlusion_dilate_px + 1
        support = cv2.dilate(mask.astype(np.uint8), np.ones((k, k), np.uint8)) > 0
        if sky is not None:
            support |= sky
    return _edge_level(edges, theta, g.shape, camera, cfg, support,
                       sky is not None and cfg.occlusion_gate_silhouette)


def _sky_outline(sky_mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(edges, theta): the not-sky pixels next to the sky (the side a render marks its silhouette on) and the
    direction of the smoothed mask's gradient there."""
    s8 = sky_mask.astype(np.uint8)
    edges = (cv2.dilate(s8, np.ones((3, 3), np.uint8)) > 0) & (s8 == 0)
    sf = cv2.GaussianBlur(s8.astype(np.float32), (0, 0), 1.0)
    theta = np.arctan2(cv2.Sobel(sf, cv2.CV_32F, 0, 1, ksize=3), cv2.Sobel(sf, cv2.CV_32F, 1, 0, ksize=3))
    return edges, theta


def _edge_level(edges: np.ndarray, theta: np.ndarray, shape: tuple[int, ...], camera: CameraModel,
                cfg: ModelEdgesConfig, support: np.ndarray | None, gate_silhouette: bool) -> EdgeLevel:
    """The oriented distance transforms of an edge map (theta: each pixel's edge normal angle)."""
    theta = np.mod(theta, np.pi)
    B = cfg.n_orientation_bins
    H, W = shape[:2]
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
    return EdgeLevel(camera=camera, dist=dist, nearest=nearest, nx=np.cos(flat_theta).astype(np.float64),
                     ny=np.sin(flat_theta).astype(np.float64), n_edge_px=int(edges.sum()), edges=edges,
                     theta=flat_theta, edge_idx=edge_idx[::step], support=support, gate_silhouette=gate_silhouette)


def is_mask_only_level(lv: int, cfg: ModelEdgesConfig, has_mask: bool) -> bool:
    """Whether pyramid level ``lv`` sees only the building mask's outline (the coarsest, never the finest)."""
    return has_mask and lv >= cfg.pyramid_levels - cfg.mask_only_levels and lv > 0


@dataclass(frozen=True)
class ImageGradients:
    """The image-only part of an image's pyramid (``image_gradients``), finest level first, with what it was
    made from: ``image_pyramid`` takes it only where the image's size, the camera and the settings match."""

    key: tuple
    cameras: tuple[CameraModel, ...]
    levels: tuple[LevelGradients, ...]


def _gradients_key(image: np.ndarray, full_cam: CameraModel, cfg: ModelEdgesConfig) -> tuple:
    return (image.shape, image.dtype.str, full_cam, cfg.work_width, cfg.pyramid_levels, cfg.clahe_clip,
            cfg.blur_sigma_px, cfg.edge_detector, cfg.canny_low, cfg.canny_high, cfg.gradient_threshold)


def image_gradients(image: np.ndarray, full_cam: CameraModel, cfg: ModelEdgesConfig) -> ImageGradients:
    """Every pyramid level's grey image, gradients and edges (RGB or grey ``image``, full size): the levels
    at most work_width wide, each coarser one half as wide, none under 32 px.  They do not depend on the prior
    or the masks, so the frame loop makes them ahead, beside the previous frame (``ModelEdgesMatcher.prepare``)."""
    grey_full = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    f0 = min(1.0, cfg.work_width / image.shape[1])
    cameras, levels = [], []
    for lv in range(cfg.pyramid_levels):
        cam_l = full_cam.scaled(f0 / 2**lv)
        if cam_l.width < 32:
            break
        g = cv2.resize(grey_full, (cam_l.width, cam_l.height), interpolation=cv2.INTER_AREA)
        cameras.append(cam_l)
        levels.append(level_gradients(g, cfg))
    return ImageGradients(_gradients_key(image, full_cam, cfg), tuple(cameras), tuple(levels))


def image_pyramid(image: np.ndarray, mask: np.ndarray | None, sky: np.ndarray | None, full_cam: CameraModel,
                  cfg: ModelEdgesConfig, gradients: ImageGradients | None = None) -> list[EdgeLevel]:
    """The edge levels of ``image`` (RGB or grey, full size), finest first (``image_gradients``' levels).
    sky is used only with cfg.use_sky_mask.  gradients: ``image_gradients`` of this image, made ahead; made
    here where it is None or was made for another size, camera or settings."""
    if gradients is None or gradients.key != _gradients_key(image, full_cam, cfg):
        gradients = image_gradients(image, full_cam, cfg)
    levels: list[EdgeLevel] = []
    # bool -> uint8 once for every level (a view: the same bytes)
    mask_u8 = None if mask is None else np.ascontiguousarray(mask, bool).view(np.uint8)
    sky_u8 = None if sky is None or not cfg.use_sky_mask else np.ascontiguousarray(sky, bool).view(np.uint8)
    for lv, (cam_l, lg) in enumerate(zip(gradients.cameras, gradients.levels)):
        size = (cam_l.width, cam_l.height)
        m = s_l = None
        if mask_u8 is not None:
            m = cv2.resize(mask_u8, size, interpolation=cv2.INTER_NEAREST) > 0
        if sky_u8 is not None:
            s_l = cv2.resize(sky_u8, size, interpolation=cv2.INTER_NEAREST) > 0
        levels.append(image_edge_level(lg, m, cam_l, cfg, is_mask_only_level(lv, cfg, mask is not None), s_l))
    return levels
