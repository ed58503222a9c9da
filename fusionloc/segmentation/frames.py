"""Which masks a frame of a drive goes with: the drive's mask files first, then the user's ONNX model (the
frontend runs it), else fusionloc's shipped segmentation; counted, so that a run says how many frames went
without any."""

from __future__ import annotations

import logging
from collections import Counter

import numpy as np

log = logging.getLogger("fusionloc.segmentation")


def frame_masks(image: np.ndarray, mask: np.ndarray | None, sky: np.ndarray | None, matching_cfg,
                counts: Counter) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(building, sky) (H,W) bool masks for ``image`` ((H,W,3) uint8 RGB); mask / sky: those read from the
    frame's mask file (None without one).  counts gains one of 'files', 'onnx_model', 'shipped', 'none'."""
    if mask is not None:
        counts["files"] += 1
        return mask, sky
    if matching_cfg.segmentation_model:
        counts["onnx_model"] += 1
        return None, sky
    if not matching_cfg.shipped_segmentation:
        counts["none"] += 1
        return None, sky
    from fusionloc.segmentation.street import segment_image

    try:
        seg = segment_image(image)
    except ValueError as e:  # an image the model cannot take (too small, not RGB): the frame goes without
        log.debug("no segmentation: %s", e)
        counts["none"] += 1
        return None, sky
    counts["shipped"] += 1
    return seg.building, seg.sky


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
