"""The classes of fusionloc's segmentation and their Cityscapes palette colours (what mask files carry)."""

from __future__ import annotations

import numpy as np

#: class index -> name; the order of the shipped model's output channels
CLASSES = ("sky", "building", "ground", "vegetation", "vehicle", "other")
SKY, BUILDING, GROUND, VEGETATION, VEHICLE, OTHER = range(len(CLASSES))
#: Cityscapes palette RGB of each class (road for ground, car for vehicle, pole for other)
PALETTE = np.array([(70, 130, 180), (70, 70, 70), (128, 64, 128), (107, 142, 35), (0, 0, 142), (153, 153, 153)],
                   np.uint8)
#: width (px) at which the shipped model sees an image; wide enough for facades, cheap enough per frame
WORK_WIDTH = 160
#: overlay colours per class, brighter than the Cityscapes palette so that each class shows over a photo
VIEW_COLOURS = np.array([(40, 140, 255), (255, 40, 40), (200, 60, 255), (40, 220, 40), (255, 230, 0), (0, 240, 240)],
                        np.uint8)


def overlay(rgb: np.ndarray, labels: np.ndarray, alpha: float = 0.45) -> np.ndarray:
    """(H,W,3) uint8: the photo with each pixel's class colour (VIEW_COLOURS) blended over it; for reports and
    recordings, so that a user sees what the segmentation made of the image."""
    return ((1 - alpha) * rgb[..., :3] + alpha * VIEW_COLOURS[labels]).astype(np.uint8)
