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
