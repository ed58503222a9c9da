"""Score fusionloc's own segmentation: median IoU over frames of sky and building against Route 3's Cityscapes
masks, CamVid's validation split and the truth masks of a synthetic drive, and its time per image.

    PYTHONPATH=. FUSIONLOC_SHARED=../shared python bench/segmentation.py --synthetic drives/canyon \
        --out docs/segmentation-table.md

Route 3's images are scored at 1232x1028 (the size the pipeline works at), its masks resized by nearest neighbour.
A frame whose truth has none of a class is left out of that class's median.  --overlays DIR writes each frame's
photo with its labels painted over (left) beside the truth (right).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fusionloc.segmentation import BUILDING, SKY, segment_image  # noqa: E402
from fusionloc.segmentation.labels import VIEW_COLOURS, overlay  # noqa: E402

CITYSCAPES_SKY = (70, 130, 180)
CITYSCAPES_BUILDING = (70, 70, 70)
ROUTE3_SIZE = (1232, 1028)


def _rgb(path: Path) -> np.ndarray:
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise SystemExit(f"{path}: cannot read")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _palette_truth(mask_rgb: np.ndarray) -> np.ndarray:
    """Cityscapes palette RGB -> (H,W) uint8 with SKY, BUILDING, 255 elsewhere."""
    out = np.full(mask_rgb.shape[:2], 255, np.uint8)
    out[np.all(np.abs(mask_rgb.astype(int) - CITYSCAPES_SKY) <= 8, axis=2)] = SKY
    out[np.all(np.abs(mask_rgb.astype(int) - CITYSCAPES_BUILDING) <= 8, axis=2)] = BUILDING
    return out


def route3_frames(shared: Path):
    root = shared / "data" / "route3-munich"
    for img in sorted((root / "images").glob("*.jpg")):
        rgb = cv2.resize(_rgb(img), ROUTE3_SIZE, interpolation=cv2.INTER_AREA)
        truth = _palette_truth(_rgb(root / "masks-cityscapes" / f"{img.stem}_seg.png"))
        yield img.stem, rgb, cv2.resize(truth, ROUTE3_SIZE, interpolation=cv2.INTER_NEAREST)


def camvid_frames(shared: Path):
    root = shared / "data" / "camvid" / "val"
    for img in sorted((root / "images").glob("*.png")):
        lab = cv2.imread(str(root / "labels" / img.name), cv2.IMREAD_UNCHANGED)
        truth = np.full(lab.shape, 255, np.uint8)
        truth[lab == 0], truth[lab == 1] = SKY, BUILDING
        yield img.stem, _rgb(img), truth


def synthetic_frames(drive: Path):
    for mask in sorted((drive / "masks").glob("*.png")):
        img = next((drive / "images").glob(f"{mask.stem}.*"))
        yield mask.stem, _rgb(img), _palette_truth(_rgb(mask))


def iou(pred: np.ndarray, truth: np.ndarray) -> float:
    """Intersection over union; NaN when the truth has none of it."""
    if not truth.any():
        return float("nan")
    return float((pred & truth).sum() / (pred | truth).sum())


def overlay_with_truth(rgb: np.ndarray, labels: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """The photo with the labels blended over it; the truth's sky / building beside it."""
    t = np.where(truth[..., None] == 255, rgb // 3, VIEW_COLOURS[np.minimum(truth, len(VIEW_COLOURS) - 1)])
    return np.hstack([overlay(rgb, labels), t.astype(np.uint8)])


def score(name: str, frames, overlays: Path | None) -> dict:
    sky, bld, secs = [], [], []
    for stem, rgb, truth in frames:
        t0 = time.perf_counter()
        seg = segment_image(rgb)
        secs.append(time.perf_counter() - t0)
        sky.append(iou(seg.sky, truth == SKY))
        bld.append(iou(seg.building, truth == BUILDING))
        if overlays is not None:
            (overlays / name).mkdir(parents=True, exist_ok=True)
            big = overlay_with_truth(rgb, seg.labels, truth)
            big = cv2.resize(big, (min(big.shape[1], 1280), round(big.shape[0] * min(big.shape[1], 1280)
                                                                  / big.shape[1])), interpolation=cv2.INTER_AREA)
            cv2.imwrite(str(overlays / name / f"{stem}.png"), cv2.cvtColor(big, cv2.COLOR_RGB2BGR))
    h, w = rgb.shape[:2]
    return {"set": name, "frames": len(sky), "size": f"{w}x{h}", "sky": float(np.nanmedian(sky)),
            "building": float(np.nanmedian(bld)), "sky_p10": float(np.nanpercentile(sky, 10)),
            "building_p10": float(np.nanpercentile(bld, 10)), "ms": 1000 * float(np.median(secs))}


def time_full_frame(n: int = 10) -> float:
    """Median seconds of one 1232x1028 segmentation (a Route 3 sized frame of noise after a warm-up)."""
    rgb = np.random.default_rng(0).integers(0, 255, (1028, 1232, 3), dtype=np.uint8)
    segment_image(rgb)
    ts = []
    for _ in range(n):
        t0 = time.perf_counter()
        segment_image(rgb)
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shared", type=Path, default=Path(os.environ.get("FUSIONLOC_SHARED", "../shared")))
    ap.add_argument("--synthetic", type=Path, action="append", default=[],
                    help="drive folder(s) written by `fusionloc simulate` (its masks/ are the truth)")
    ap.add_argument("--out", type=Path, help="write the table (markdown) here too")
    ap.add_argument("--sets", default="route3,camvid", help="real sets to score (comma separated)")
    ap.add_argument("--overlays", type=Path, help="write overlay PNGs under this folder")
    a = ap.parse_args()
    rows = []
    if "route3" in a.sets and (a.shared / "data" / "route3-munich").is_dir():
        rows.append(score("route3", route3_frames(a.shared), a.overlays))
    if "camvid" in a.sets and (a.shared / "data" / "camvid" / "val").is_dir():
        rows.append(score("camvid-val", camvid_frames(a.shared), a.overlays))
    for d in a.synthetic:
        rows.append(score(f"synthetic:{d.name}", synthetic_frames(d), a.overlays))
    lines = ["| set | frames | size | sky IoU median | building IoU median | sky p10 | building p10 | ms / image |",
             "| --- | ---: | --- | ---: | ---: | ---: | ---: | ---: |"]
    lines += [f"| {r['set']} | {r['frames']} | {r['size']} | {r['sky']:.3f} | {r['building']:.3f} | "
              f"{r['sky_p10']:.3f} | {r['building_p10']:.3f} | {r['ms']:.0f} |" for r in rows]
    lines.append(f"\nOne 1232x1028 frame: {1000 * time_full_frame():.0f} ms (median of 10, 1 thread).")
    text = "\n".join(lines)
    print(text)
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
