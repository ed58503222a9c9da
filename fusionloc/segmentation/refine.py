"""Model-guided refinement of a segmentation: the city model rendered at the prior pose says where sky and
building must be, except in a band along its silhouette as wide as the prior's uncertainty projected into
the image; OpenCV's GrabCut, seeded from the render outside the band and from the per-pixel labels inside it,
draws the outlines from the photo's colours.  Where the band covers most of the image the render vouches for
too little, and the network's labels are kept as they are.

    render = render_prior(vc, camera, T_world_cam)            # at REFINE_WORK_WIDTH px
    band = band_from_prior(render, sigma_pos_m, sigma_rot_rad)  # px at the render's size, per pixel
    seg = refine_with_model(image, seg, render, band)
"""

from __future__ import annotations

import cv2
import numpy as np

from fusionloc.segmentation.labels import BUILDING, GROUND, OTHER, SKY, VEGETATION, VEHICLE
from fusionloc.segmentation.sky import SEED_PROBABILITY, open_sky_at
from fusionloc.segmentation.street import Segmentation
from fusionloc.types import SurfaceClass

#: width (px) at which the render and GrabCut work: the outline to a few full-resolution pixels, GrabCut's
#: cost a few tens of ms
REFINE_WORK_WIDTH = 240
#: the band's half-width in prior sigmas (outside it the render's seeds are mostly probable ones, not sure)
BAND_SIGMAS = 1.0
#: a LoD2 model's own geometric error (roof overhangs, generalised facades), added to the prior's position sigma
MODEL_SIGMA_M = 0.5
#: the band never narrower than this (px at the working size): the render's and the resampling's own pixel
MIN_BAND_PX = 2.0
#: GrabCut's iterations: its colour models settle within a few
GRABCUT_ITERATIONS = 2
#: surface classes that are the building (what the photo's building pixels show); OTHER too: a city model
#: without surface semantics (an OBJ) is all building
_BUILDING_CLASSES = np.array([c in (SurfaceClass.OTHER, SurfaceClass.WALL, SurfaceClass.ROOF, SurfaceClass.CLOSURE,
                                    SurfaceClass.OUTER_CEILING, SurfaceClass.OUTER_FLOOR, SurfaceClass.WINDOW,
                                    SurfaceClass.DOOR, SurfaceClass.INSTALLATION, SurfaceClass.WINDOW_FRAME)
                              for c in range(256)])

#: a run's city model ends near the cull radius; beyond it stand buildings and trees of about this height, so
#: a miss below the elevation they subtend there does not vouch for the sky
UNMODELLED_HEIGHT_M = 20.0
MODEL_RADIUS_M = 250.0

_CROP_MARGIN_PX = 8

#: the network's label is sure at this probability (the grown sky's seeds use the same): GrabCut's colour models
#: may not overrule it
SURE_PROBABILITY = SEED_PROBABILITY

# what the render says of a pixel: a building, open sky, a miss near the horizon, a miss below it
_R_BUILDING, _R_SKY, _R_FAR, _R_BELOW = 0, 1, 2, 3


def render_prior(vc, camera, T_world_cam: np.ndarray, width: int = REFINE_WORK_WIDTH):
    """The city model (a VirtualCamera) rendered at ``T_world_cam`` with ``camera`` scaled to ``width`` px."""
    return vc.render(camera.scaled(min(1.0, width / camera.width)), T_world_cam)


def _world_up_elevation(render) -> np.ndarray:
    """(H,W) elevation (rad) of each pixel's ray above the local horizontal (world z up)."""
    H, W = render.hit.shape
    d = render.rays_cam.astype(np.float64) @ render.T_world_cam[:3, :3].T
    return np.arcsin(np.clip(d[:, 2], -1.0, 1.0)).reshape(H, W)


def render_regions(render, model_radius_m: float = MODEL_RADIUS_M) -> np.ndarray:
    """(H,W) uint8: building where the ray hits a building surface; sky where it hits nothing above what stands
    beyond the model's reach, far between that and the horizon; below elsewhere (the ground, which a city model
    mostly lacks)."""
    bld = render.hit & _BUILDING_CLASSES[render.surface_class]
    elev = _world_up_elevation(render)
    far = np.arctan2(UNMODELLED_HEIGHT_M, model_radius_m)
    return np.where(bld, _R_BUILDING, np.where(render.hit | (elev <= 0), _R_BELOW,
                                               np.where(elev > far, _R_SKY, _R_FAR))).astype(np.uint8)


def band_from_prior(render, sigma_pos_m: float, sigma_rot_rad: float, *, sigmas: float = BAND_SIGMAS,
                    model_sigma_m: float = MODEL_SIGMA_M, cov_rot_world: np.ndarray | None = None) -> np.ndarray:
    """(H,W) bool at the render's size: the pixels whose class the render cannot vouch for, within
    f·σ_pos/depth + f·σ_rot (times ``sigmas``) of the silhouette's building edge or of the horizon.

    cov_rot_world: the prior's (3,3) rotation covariance (rad², world axes) where it is known per axis; the
    rotation part is then each edge pixel's own displacement across its edge (a yaw error slides the image
    sideways and barely moves a level outline) and the horizon's from the tilt about the horizontal axes
    alone (a yaw error does not move the horizon); sigma_rot_rad is then not used."""
    f = float(np.hypot(render.camera.fx, render.camera.fy) / np.sqrt(2.0))
    regions = render_regions(render)
    bld = (regions == _R_BUILDING).astype(np.uint8)
    edge = (bld > 0) & (cv2.erode(bld, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_REPLICATE) == 0)
    sig_pos = float(np.hypot(sigma_pos_m, model_sigma_m))
    depth = np.where(edge, render.depth, np.inf)
    if cov_rot_world is None:
        rot_px = f * sigma_rot_rad
        tilt = sigma_rot_rad
    else:
        cov_w = np.asarray(cov_rot_world, float)
        rot_px = _rotation_shift_px(render, edge, bld, cov_w)
        tilt = float(np.sqrt(max(np.linalg.eigvalsh(cov_w[:2, :2]).max(), 0.0)))
    radius = np.maximum(sigmas * (f * sig_pos / np.maximum(depth, 0.5) + rot_px), MIN_BAND_PX)
    band = np.zeros(bld.shape, bool)
    if edge.any():  # each pixel within the radius of its nearest edge pixel
        dist, nearest = cv2.distanceTransformWithLabels((~edge).astype(np.uint8), cv2.DIST_L2, 5,
                                                        labelType=cv2.DIST_LABEL_PIXEL)
        ys, xs = np.nonzero(edge)
        # labels number the edge pixels 1.. in scan order, the order np.nonzero gives them
        r_of_label = np.r_[0.0, radius[ys, xs]]
        band = dist <= r_of_label[nearest]
    band |= np.abs(_world_up_elevation(render)) <= max(sigmas * tilt, MIN_BAND_PX / f)
    return band


def _rotation_shift_px(render, edge: np.ndarray, bld: np.ndarray, cov_rot_world: np.ndarray) -> np.ndarray:
    """(H,W) px: the 1-sigma shift of each edge pixel across its edge (along the silhouette's normal) when
    the camera turns by a rotation of covariance ``cov_rot_world``; 0 off the edge.  A pixel's ray d (camera
    axes) turns by d x w for a camera rotation w (camera axes), and the pinhole maps that to the image."""
    H, W = edge.shape
    out = np.zeros((H, W))
    ys, xs = np.nonzero(edge)
    if not len(ys):
        return out
    cam = render.camera
    R_cam_world = np.asarray(render.T_world_cam, float)[:3, :3].T
    cov_c = R_cam_world @ cov_rot_world @ R_cam_world.T
    d = render.rays_cam.reshape(H, W, 3)[ys, xs].astype(np.float64)
    d = d / d[:, 2:3]  # (x, y, 1): the pinhole's Jacobian is then [[fx, 0, -fx x], [0, fy, -fy y]]
    P = np.zeros((len(d), 2, 3))
    P[:, 0, 0], P[:, 0, 2] = cam.fx, -cam.fx * d[:, 0]
    P[:, 1, 1], P[:, 1, 2] = cam.fy, -cam.fy * d[:, 1]
    skew = np.zeros((len(d), 3, 3))  # [d]x: d x w = [d]x w
    skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -d[:, 2], d[:, 1], -d[:, 0]
    skew = skew - skew.transpose(0, 2, 1)
    J = P @ skew  # (n,2,3): pixel shift per camera rotation
    C = J @ cov_c @ J.transpose(0, 2, 1)
    bf = cv2.GaussianBlur(bld.astype(np.float32), (0, 0), 1.0)
    n = np.stack([cv2.Sobel(bf, cv2.CV_32F, 1, 0, ksize=3)[ys, xs],
                  cv2.Sobel(bf, cv2.CV_32F, 0, 1, ksize=3)[ys, xs]], axis=1).astype(np.float64)
    norm = np.linalg.norm(n, axis=1)
    across = np.einsum("ni,nij,nj->n", n, C, n) / np.maximum(norm, 1e-12) ** 2
    worst = np.linalg.eigvalsh(C)[:, -1]  # a pixel without a clear normal (a corner): its largest shift
    out[ys, xs] = np.sqrt(np.maximum(np.where(norm > 1e-3, across, worst), 0.0))
    return out


def _grabcut(image: np.ndarray, gc: np.ndarray, iterations: int = GRABCUT_ITERATIONS) -> np.ndarray:
    """GrabCut from a GC_* seed mask; the seeds' foreground where it cannot run (one side without pixels)."""
    fg = (gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD)
    if fg.all() or not fg.any():
        return fg
    # only the rows and columns holding undecided pixels (and a margin of sure ones for the colour models)
    rows, cols = np.nonzero(np.any((gc == cv2.GC_PR_FGD) | (gc == cv2.GC_PR_BGD), axis=1))[0], \
        np.nonzero(np.any((gc == cv2.GC_PR_FGD) | (gc == cv2.GC_PR_BGD), axis=0))[0]
    if not len(rows):
        return fg
    m = _CROP_MARGIN_PX
    y0, y1 = max(rows[0] - m, 0), min(rows[-1] + m + 1, gc.shape[0])
    x0, x1 = max(cols[0] - m, 0), min(cols[-1] + m + 1, gc.shape[1])
    sub = gc[y0:y1, x0:x1].copy()
    sub_fg = (sub == cv2.GC_FGD) | (sub == cv2.GC_PR_FGD)
    if sub_fg.all() or not sub_fg.any():
        return fg
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    cv2.setRNGSeed(0)  # GrabCut's k-means starts from OpenCV's global RNG: the same frame, the same cut
    cv2.grabCut(np.ascontiguousarray(image[y0:y1, x0:x1]), sub, None, bgd, fgd, iterations, cv2.GC_INIT_WITH_MASK)
    fg[y0:y1, x0:x1] = (sub == cv2.GC_FGD) | (sub == cv2.GC_PR_FGD)
    return fg


def _seeds(band: np.ndarray, label_fg: np.ndarray, rules: list[tuple[np.ndarray, int]]) -> np.ndarray:
    """GC_* mask: outside the band each (where, GC value) of ``rules`` in turn (later ones win), sure
    background elsewhere; inside the band the labels' vote, probable only."""
    gc = np.full(band.shape, cv2.GC_BGD, np.uint8)
    for where, value in rules:
        gc[where] = value
    gc[band] = np.where(label_fg[band], cv2.GC_PR_FGD, cv2.GC_PR_BGD)
    return gc


def refine_with_model(image: np.ndarray, seg: Segmentation, render, band_px, *, keep_sure_labels: bool = False,
                      max_band_share: float = 1.0, only_open_sky: bool = False,
                      vegetation_on_wall: bool = False, open_sky_above_share: float = 1.0,
                      grabcut_iterations: int = GRABCUT_ITERATIONS) -> Segmentation:
    """``seg`` ((H,W) labels of ``image``, (H,W,3) uint8 RGB) with its sky and building redrawn by GrabCut
    seeded from ``render`` (the city model at the prior pose) outside the uncertain band and from ``seg``
    inside it.  band_px: (h,w) bool at the render's size (``band_from_prior``) or a width in px there.

    Outside the band: a modelled wall hides the sky (sky: sure background); the render's open sky is probably
    sky (unmodelled things may stand in it: the colours decide), surely so where the labels agree, a tree or a
    wall the labels see there probably not; near the horizon, where unmodelled things stand beyond the model's reach,
    the labels stand; below the horizon a miss is no sky.  The render's wall is probably building (trees in
    front: the colours decide) unless the labels see a vehicle or the ground there, surely so where the labels
    agree; elsewhere the labels' building is probable only (a city model mostly lacks the ground, and its
    walls' foot may end above the real one: a miss below the horizon says little of buildings), their vehicle
    or ground there surely none.

    Where the band covers more than ``max_band_share`` of the image (a poor prior) the render is not used:
    ``seg`` comes back as it is (its method without "+model").  keep_sure_labels (with ``seg.label_prob``):
    inside the band the network's sure labels (probability >= SURE_PROBABILITY) stay: its sure sky is sure sky,
    its sure other classes sure background of the sky cut, its sure building sure building.  only_open_sky:
    inside the band a pixel the labels do not call sky becomes sky only where the photo is smooth all around
    (``sky.open_sky_at``): a facade's window grid or a far street's clutter stays out of the sky.
    vegetation_on_wall: inside the band the labels' vegetation where the render shows a wall is probable
    building (a facade the network mistakes for foliage, or a tree in front of it: the colours decide).
    open_sky_above_share: only_open_sky where the band covers more of the image than this (a poor prior, whose
    walls stand off the photo's).  grabcut_iterations: of each of the two cuts (docs/benchmarks.md).
    """
    H, W = image.shape[:2]
    h, w = render.hit.shape
    regions = render_regions(render)
    if np.isscalar(band_px):
        bld = (regions == _R_BUILDING).astype(np.uint8)
        edge = bld - cv2.erode(bld, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_REPLICATE)
        band = cv2.distanceTransform(1 - edge, cv2.DIST_L2, 3) <= max(float(band_px), MIN_BAND_PX)
    else:
        band = np.asarray(band_px, bool)
    if band.mean() > max_band_share:
        return seg
    only_open_sky = only_open_sky or band.mean() > open_sky_above_share
    small = np.ascontiguousarray(cv2.resize(image[..., :3], (w, h), interpolation=cv2.INTER_AREA)[..., ::-1])
    labels = cv2.resize(seg.labels, (w, h), interpolation=cv2.INTER_NEAREST)
    r_bld, r_sky, r_far, r_below = (regions == k for k in (_R_BUILDING, _R_SKY, _R_FAR, _R_BELOW))
    l_sky, l_bld = labels == SKY, labels == BUILDING
    l_not_city = (labels == VEHICLE) | (labels == GROUND)  # what no city model holds
    sure = np.zeros((h, w), bool)
    if keep_sure_labels and seg.label_prob is not None:
        sure = band & (cv2.resize(seg.label_prob, (w, h), interpolation=cv2.INTER_NEAREST) >= SURE_PROBABILITY)

    # the labels' sky is grown to its own edges (fusionloc.segmentation.sky): a tree or a wall they see in the
    # render's open sky is an unmodelled one, probably
    l_unmodelled = (labels == VEGETATION) | l_bld
    sky_gc = _seeds(band, l_sky, [(r_sky, cv2.GC_PR_FGD), (r_sky & l_unmodelled, cv2.GC_PR_BGD),
                                  ((r_sky | r_far) & l_sky, cv2.GC_FGD)])
    sky_gc[sure] = np.where(l_sky[sure], cv2.GC_FGD, cv2.GC_BGD)
    if only_open_sky:  # the sky is smooth all around: a pixel that is not is sky only where the labels say so
        sky_gc[band & ~l_sky & ~open_sky_at(image, (w, h))] = cv2.GC_BGD
    sky = _grabcut(small, sky_gc, grabcut_iterations)
    bld_gc = _seeds(band, l_bld, [(r_sky | r_far | r_below, cv2.GC_PR_BGD), (r_below & l_not_city, cv2.GC_BGD),
                                  (r_bld, cv2.GC_PR_FGD), (r_bld & l_not_city, cv2.GC_PR_BGD),
                                  (l_bld, cv2.GC_PR_FGD), (r_bld & l_bld, cv2.GC_FGD)])
    if vegetation_on_wall:
        bld_gc[band & r_bld & (labels == VEGETATION)] = cv2.GC_PR_FGD
    bld_gc[sky] = cv2.GC_BGD
    bld_gc[sure & l_bld] = cv2.GC_FGD
    building = _grabcut(small, bld_gc, grabcut_iterations) & ~sky

    def up(m: np.ndarray) -> np.ndarray:
        return cv2.resize(m.astype(np.float32), (W, H), interpolation=cv2.INTER_LINEAR) > 0.5

    sky_full, bld_full = up(sky), up(building)
    out = seg.labels.copy()
    out[((out == SKY) & ~sky_full) | ((out == BUILDING) & ~bld_full)] = OTHER
    out[bld_full] = BUILDING
    out[sky_full] = SKY
    return Segmentation(out, seg.method + "+model")
