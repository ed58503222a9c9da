"""Which masks a frame of a drive goes with: the drive's mask files first, then the user's ONNX model (the
frontend runs it), else fusionloc's shipped segmentation; counted, so that a run says how many frames went
without any."""

from __future__ import annotations

import logging
from collections import Counter
from dataclasses import dataclass

import numpy as np

log = logging.getLogger("fusionloc.segmentation")


@dataclass(frozen=True)
class PriorView:
    """The city model seen from a frame's prior: vc a VirtualCamera of the run's mesh, the camera, the prior's
    T_world_cam and its 1-sigma position (m) and rotation (rad) uncertainty (``sigmas_from_cov``); where the
    prior's covariance is known per axis, its (3,3) rotation covariance in world axes (rad², ``cov_rot_world``:
    the band then follows each axis, refine.band_from_prior)."""

    vc: object
    camera: object
    T_world_cam: np.ndarray
    sigma_pos_m: float
    sigma_rot_rad: float
    cov_rot_world: np.ndarray | None = None


def sigmas_from_cov(cov6: np.ndarray) -> tuple[float, float]:
    """(position sigma m, rotation sigma rad) of a [rot, trans] 6x6 pose covariance: the largest axis of each."""
    c = np.asarray(cov6, float)
    return (float(np.sqrt(max(np.linalg.eigvalsh(c[3:, 3:]).max(), 0.0))),
            float(np.sqrt(max(np.linalg.eigvalsh(c[:3, :3]).max(), 0.0))))


def shipped_segmentation(image: np.ndarray, network: str = "per_pixel"):
    """The shipped model's ``Segmentation`` of ``image`` (``network``: a ``matching.shipped_network`` name), None
    where the model cannot take it (too small, not RGB: the frame goes without)."""
    from fusionloc.segmentation.street import SHIPPED_MODELS, segment_image

    try:
        return segment_image(image, model=SHIPPED_MODELS[network])
    except ValueError as e:
        log.debug("no segmentation: %s", e)
        return None


def frame_masks(image: np.ndarray, mask: np.ndarray | None, sky: np.ndarray | None, matching_cfg,
                counts: Counter, prior_view: PriorView | None = None,
                segment=shipped_segmentation) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(building, sky) (H,W) bool masks for ``image`` ((H,W,3) uint8 RGB); mask / sky: those read from the
    frame's mask file (None without one).  With ``prior_view`` the shipped segmentation is refined by the city
    model rendered at the prior (``refine_with_model``).  segment(image): the shipped segmentation or None
    (``shipped_segmentation``; the frame loop hands in one computed ahead).  counts gains one of 'files',
    'onnx_model', 'shipped', 'shipped+model', 'none'."""
    if mask is not None:
        counts["files"] += 1
        return mask, sky
    if matching_cfg.segmentation_model:
        counts["onnx_model"] += 1
        return None, sky
    if not matching_cfg.shipped_segmentation:
        counts["none"] += 1
        return None, sky
    seg = segment(image)
    if seg is None:
        counts["none"] += 1
        return None, sky
    if prior_view is not None:
        import cv2

        from fusionloc.segmentation.refine import band_from_prior, refine_with_model, render_prior

        try:
            r = render_prior(prior_view.vc, prior_view.camera, prior_view.T_world_cam)
            seg = refine_with_model(image, seg, r, band_from_prior(r, prior_view.sigma_pos_m, prior_view.sigma_rot_rad,
                                                                   cov_rot_world=prior_view.cov_rot_world),
                                    max_band_share=matching_cfg.refine_max_band_share,
                                    vegetation_on_wall=matching_cfg.refine_vegetation_on_wall,
                                    open_sky_above_share=matching_cfg.refine_open_sky_band_share)
        except cv2.error as e:  # GrabCut on a degenerate crop: the frame keeps the model's labels
            log.debug("no model-guided refinement: %s", e)
        else:
            # refine_with_model hands the network's labels back where the band leaves the render too little
            counts["shipped+model" if seg.method.endswith("+model") else "shipped (band too wide)"] += 1
            return seg.building, seg.sky
    counts["shipped"] += 1
    return seg.building, seg.sky


def frame_masks_refined_later(image: np.ndarray, mask: np.ndarray | None, sky: np.ndarray | None, matching_cfg,
                              counts: Counter, prior_view: PriorView, sigma_pos_m: float, sigma_rot_rad: float,
                              segment=shipped_segmentation):
    """(building, sky, refine or None): as ``frame_masks``, but the shipped segmentation unrefined, with
    refine(T_world_cam) -> (building, sky) that refines it by the city model rendered at that pose (a band of
    sigma_pos_m / sigma_rot_rad, never wider than the prior's; prior_band=True: the prior's own band, as
    frame_masks).  Given masks, a user's model or none: refine
    None.  segment: as frame_masks.  counts gains 'shipped, refined later' for a frame with refine."""
    if mask is not None or matching_cfg.segmentation_model or not matching_cfg.shipped_segmentation:
        return (*frame_masks(image, mask, sky, matching_cfg, counts), None)
    seg = segment(image)
    if seg is None:  # as frame_masks
        counts["none"] += 1
        return None, sky, None
    counts["shipped, refined later"] += 1
    band_pos, band_rot = min(sigma_pos_m, prior_view.sigma_pos_m), min(sigma_rot_rad, prior_view.sigma_rot_rad)

    def refine(T_world_cam: np.ndarray, prior_band: bool = False) -> tuple[np.ndarray, np.ndarray]:
        import cv2

        from fusionloc.segmentation.refine import band_from_prior, refine_with_model, render_prior

        try:
            r = render_prior(prior_view.vc, prior_view.camera, T_world_cam)
            if prior_band:  # the prior's own band, as frame_masks refines at the prior
                out = refine_with_model(image, seg, r, band_from_prior(r, prior_view.sigma_pos_m,
                                                                       prior_view.sigma_rot_rad,
                                                                       cov_rot_world=prior_view.cov_rot_world),
                                        max_band_share=matching_cfg.refine_max_band_share,
                                        vegetation_on_wall=matching_cfg.refine_vegetation_on_wall,
                                        open_sky_above_share=matching_cfg.refine_open_sky_band_share)
                return out.building, out.sky
            out = refine_with_model(image, seg, r, band_from_prior(r, band_pos, band_rot),
                                    vegetation_on_wall=matching_cfg.refine_vegetation_on_wall,
                                    open_sky_above_share=matching_cfg.refine_open_sky_band_share)
        except cv2.error as e:  # as frame_masks: the frame keeps the model's labels
            log.debug("no model-guided refinement: %s", e)
            return seg.building, seg.sky
        return out.building, out.sky

    return seg.building, seg.sky, refine


def warn_unsegmented(counts: Counter, what: str) -> None:
    """One warning when frames went without a building mask (the mask matchers and the region search need
    one), one info line on where the masks came from."""
    total = sum(counts.values())
    if counts["none"]:
        log.warning("%s: %d of %d frames went without segmentation (no mask files, no segmentation_model and "
                    "matching.shipped_segmentation off or impossible): no region search on them", what,
                    counts["none"], total)
    if total:
        log.info("%s masks: %s", what, ", ".join(f"{k} {v}" for k, v in sorted(counts.items()) if v))
