"""Whether colour tells the facades the shipped network calls vegetation from real foliage: docs/route3_nomask.md.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/vegetation_colour.py camvid ../shared/data/camvid/train --every 3
    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/vegetation_colour.py drive logs/bench/nomask/route3-munich

Of the pixels the network labels vegetation, the Lab chroma (a 9 px box mean at the label resolution) of those
that the truth calls building against those it calls vegetation, its 10/50/90th percentiles, and for chroma
thresholds the share of each below it (what a "low chroma is no foliage" rule would turn into building); with
--relative the chroma is divided by each image's 90th percentile first (a camera's saturation factored out).
Then the building IoU median of the network's building and of building | vegetation against the truth.  camvid:
a CamVid split folder (images/, labels/); drive: a drive folder whose frames.csv names Cityscapes-palette masks.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import cv2
import numpy as np

VEGETATION_RGB = (107, 142, 35)  # the Cityscapes palette's vegetation
THRESHOLDS = (6, 8, 10, 12, 15, 20)


def chroma(rgb: np.ndarray, shape: tuple[int, int], relative: bool) -> np.ndarray:
    small = cv2.resize(rgb, shape[::-1], interpolation=cv2.INTER_AREA)
    lab = cv2.blur(cv2.cvtColor(small, cv2.COLOR_RGB2LAB).astype(np.float32), (9, 9))
    c = np.hypot(lab[..., 1] - 128.0, lab[..., 2] - 128.0)
    return c / max(float(np.percentile(c, 90)), 1.0) * 20.0 if relative else c


def frames(which: str, folder: Path, every: int):
    """(RGB, truth building, truth vegetation or None, scored pixels) per frame."""
    if which == "camvid":
        from fusionloc.segmentation.labels import BUILDING, VEGETATION
        from fusionloc.segmentation.train import load_camvid

        for rgb, lab, _ in load_camvid(folder)[::every]:
            yield rgb, lab == BUILDING, lab == VEGETATION, lab != 255
        return
    from fusionloc.frame_loop import read_mask

    for r in list(csv.DictReader(open(folder / "frames.csv")))[::every]:
        rgb = cv2.cvtColor(cv2.imread(str(folder / r["image"])), cv2.COLOR_BGR2RGB)
        m = cv2.imread(str(folder / r["mask"]), cv2.IMREAD_COLOR)[..., ::-1]
        building = read_mask(folder / r["mask"])
        yield rgb, building, np.all(m == VEGETATION_RGB, axis=2), np.ones(building.shape, bool)


def _resized(mask: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    return cv2.resize(mask.astype(np.uint8), shape[::-1], interpolation=cv2.INTER_NEAREST) > 0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("which", choices=("camvid", "drive"))
    ap.add_argument("folder", type=Path)
    ap.add_argument("--every", type=int, default=1, help="every n-th frame")
    ap.add_argument("--relative", action="store_true")
    a = ap.parse_args()
    from fusionloc.segmentation.labels import VEGETATION
    from fusionloc.segmentation.street import segment_image

    on_building, on_vegetation, iou, iou_union = [], [], [], []
    for rgb, t_bld, t_veg, scored in frames(a.which, a.folder, a.every):
        seg = segment_image(rgb)
        t = cv2.resize(t_bld.astype(np.uint8), seg.labels.shape[::-1], interpolation=cv2.INTER_NEAREST) > 0
        for out, m in ((iou, seg.building), (iou_union, seg.building | seg.vegetation)):
            out.append(((t & m) & scored).sum() / max(((t | m) & scored).sum(), 1))
        h, w = seg.label_prob.shape
        labels = cv2.resize(seg.labels, (w, h), interpolation=cv2.INTER_NEAREST)
        c = chroma(rgb, (h, w), a.relative)
        pv = labels == VEGETATION

        on_building.append(c[pv & _resized(t_bld, (h, w))])
        on_vegetation.append(c[pv & _resized(t_veg, (h, w))])
    b, v = np.concatenate(on_building), np.concatenate(on_vegetation)
    print(f"network vegetation on truth building: {len(b)} px, chroma p10/50/90 "
          f"{np.percentile(b, [10, 50, 90]).round(1).tolist()}")
    print(f"network vegetation on truth vegetation: {len(v)} px, chroma p10/50/90 "
          f"{np.percentile(v, [10, 50, 90]).round(1).tolist()}")
    for thr in THRESHOLDS:
        print(f"  chroma < {thr}: {np.mean(b < thr):.2f} of those facades, {np.mean(v < thr):.2f} of that foliage")
    print(f"building IoU median: network {np.median(iou):.3f}, building | vegetation {np.median(iou_union):.3f}")


if __name__ == "__main__":
    main()
