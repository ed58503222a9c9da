"""Score fusionloc's own segmentation: median IoU over frames of sky and building against Route 3's Cityscapes
masks, CamVid's validation split and the truth masks of a synthetic drive, and its time per image.

    PYTHONPATH=. FUSIONLOC_SHARED=../shared python bench/segmentation.py --synthetic drives/canyon \
        --out docs/segmentation-table.md

Route 3's images are scored at 1232x1028 (the size the pipeline works at), its masks resized by nearest neighbour.
A frame whose truth has none of a class is left out of that class's median.  --overlays DIR writes each frame's
photo with its labels painted over (left) beside the truth (right).

--prior truth|perturbed refines the labels with the city model rendered at the prior pose (Route 3: its
GNSS/INS track poses; a synthetic drive: its reference) exactly (σ 5 cm / 1° on Route 3, 5 cm / 0.2° on a
synthetic drive) or moved by 1 m / 1° in a random direction per frame (σ 1 m / 1°).  CamVid has no model.
--model FILE scores another file written by fusionloc.segmentation.train_cnn or .train (another recipe or seed).
--refine-options JSON: keyword arguments of refine_with_model, e.g. '{"keep_sure_labels": true}' or
'{"max_band_share": 0.5}' (no refinement where the band covers more than half the image; the default 1.0
refines whatever the band covers, as matching.refine_max_band_share does).
"""

from __future__ import annotations

import argparse
import json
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


class ModelPriors:
    """Per image stem: the prior's render of a drive's city model (LoD ``lod``) and its uncertain band."""

    def __init__(self, drive, lod: int, mode: str, sigma_pos_m: float, sigma_rot_rad: float, seed: int = 0,
                 options: dict | None = None):
        from scipy.spatial.transform import Rotation

        from fusionloc.config import FusionlocConfig
        from fusionloc.geometry import make_T
        from fusionloc.pipeline import _reference_at, load_run_mesh
        from fusionloc.render import VirtualCamera

        self.options = options or {}
        self.vc = VirtualCamera(load_run_mesh(drive, lod, FusionlocConfig()))
        self.camera = drive.camera
        rng = np.random.default_rng(seed)
        T_ref = _reference_at(drive, np.array([f.t for f in drive.frames])) @ drive.T_body_cam
        self.T = {}
        for f, T in zip(drive.frames, T_ref):
            if mode == "perturbed":  # 1 m / 1 deg in a random direction, about a random axis
                d, a = rng.normal(size=3), rng.normal(size=3)
                dT = make_T(Rotation.from_rotvec(np.deg2rad(1.0) * a / np.linalg.norm(a)).as_matrix(),
                            d / np.linalg.norm(d))
                T = T @ dT
            self.T[Path(f.image).stem] = T
        self.sigma_pos_m, self.sigma_rot_rad = (1.0, np.deg2rad(1.0)) if mode == "perturbed" else \
            (sigma_pos_m, sigma_rot_rad)

    def refine(self, stem: str, rgb: np.ndarray, seg):
        from fusionloc.segmentation.refine import band_from_prior, refine_with_model, render_prior

        r = render_prior(self.vc, self.camera, self.T[stem])
        return refine_with_model(rgb, seg, r, band_from_prior(r, self.sigma_pos_m, self.sigma_rot_rad),
                                 **self.options)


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


def score(name: str, frames, overlays: Path | None, priors: ModelPriors | None = None,
          model: Path | None = None) -> dict:
    sky, bld, secs, secs_refine = [], [], [], []
    for stem, rgb, truth in frames:
        t0 = time.perf_counter()
        seg = segment_image(rgb, model=model)
        secs.append(time.perf_counter() - t0)
        if priors is not None:
            t0 = time.perf_counter()
            seg = priors.refine(stem, rgb, seg)
            secs_refine.append(time.perf_counter() - t0)
        sky.append(iou(seg.sky, truth == SKY))
        bld.append(iou(seg.building, truth == BUILDING))
        if overlays is not None:
            folder = overlays / "".join(c if c.isalnum() or c in "-_" else "_" for c in name).strip("_")
            folder.mkdir(parents=True, exist_ok=True)
            big = overlay_with_truth(rgb, seg.labels, truth)
            big = cv2.resize(big, (min(big.shape[1], 1280), round(big.shape[0] * min(big.shape[1], 1280)
                                                                  / big.shape[1])), interpolation=cv2.INTER_AREA)
            cv2.imwrite(str(folder / f"{stem}.png"), cv2.cvtColor(big, cv2.COLOR_RGB2BGR))
    h, w = rgb.shape[:2]
    return {"set": name, "frames": len(sky), "size": f"{w}x{h}", "sky": float(np.nanmedian(sky)),
            "building": float(np.nanmedian(bld)), "sky_p10": float(np.nanpercentile(sky, 10)),
            "building_p10": float(np.nanpercentile(bld, 10)), "ms": 1000 * float(np.median(secs)),
            "refine_ms": 1000 * float(np.median(secs_refine)) if secs_refine else float("nan")}


def time_full_frame(rgb: np.ndarray | None, n: int = 10, model: Path | None = None) -> float:
    """Median seconds of one segmentation of ``rgb`` resized to 1232x1028 (a frame of noise, which has no sky
    to grow, without one) after a warm-up."""
    if rgb is None:
        rgb = np.random.default_rng(0).integers(0, 255, (1028, 1232, 3), dtype=np.uint8)
    rgb = cv2.resize(rgb, ROUTE3_SIZE, interpolation=cv2.INTER_LINEAR)
    segment_image(rgb, model=model)
    ts = []
    for _ in range(n):
        t0 = time.perf_counter()
        segment_image(rgb, model=model)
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
    ap.add_argument("--prior", choices=("none", "truth", "perturbed"), default="none",
                    help="refine with the city model at the reference pose, or at it moved by 1 m / 1 deg")
    ap.add_argument("--model", type=Path,
                    help="another model file trained by fusionloc.segmentation.train_cnn or .train")
    ap.add_argument("--lod", type=int, default=2, help="the city model's LoD a synthetic drive's prior renders")
    ap.add_argument("--refine-options", type=json.loads, default={}, help="JSON of refine_with_model's keywords")
    a = ap.parse_args()
    rows = []
    tag = "" if a.prior == "none" else f" +model ({a.prior})"
    if "route3" in a.sets and (a.shared / "data" / "route3-munich").is_dir():
        priors = None
        if a.prior != "none":
            import tempfile

            from fusionloc.datasets.route3 import route3_drive

            drive = route3_drive(a.shared / "data" / "route3-munich", Path(tempfile.mkdtemp(prefix="segbench")))
            priors = ModelPriors(drive, 2, a.prior, 0.05, np.deg2rad(1.0),
                                 options=a.refine_options)  # track attitude: roll taken as 0
        rows.append(score("route3" + tag, route3_frames(a.shared), a.overlays, priors, a.model))
    if "camvid" in a.sets and (a.shared / "data" / "camvid" / "val").is_dir():
        rows.append(score("camvid-val", camvid_frames(a.shared), a.overlays, model=a.model))
    for d in a.synthetic:
        priors = None
        if a.prior != "none":
            from fusionloc.datasets.drive import load_drive

            priors = ModelPriors(load_drive(d), a.lod, a.prior, 0.05, np.deg2rad(0.2), options=a.refine_options)
        rows.append(score(f"synthetic:{d.name}" + (tag and f" +LoD{a.lod} ({a.prior})"), synthetic_frames(d),
                          a.overlays, priors, a.model))
    lines = ["| set | frames | size | sky IoU median | building IoU median | sky p10 | building p10 | ms / image "
             "| refine ms |", "| --- | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: |"]
    lines += [f"| {r['set']} | {r['frames']} | {r['size']} | {r['sky']:.3f} | {r['building']:.3f} | "
              f"{r['sky_p10']:.3f} | {r['building_p10']:.3f} | {r['ms']:.0f} | "
              f"{'' if np.isnan(r['refine_ms']) else round(r['refine_ms'])} |" for r in rows]
    first = next(route3_frames(a.shared), None) if (a.shared / "data" / "route3-munich").is_dir() else \
        next(synthetic_frames(a.synthetic[0]), None) if a.synthetic else None
    ms = 1000 * time_full_frame(None if first is None else first[1], model=a.model)
    lines.append(f"\nOne 1232x1028 frame ({'noise' if first is None else first[0]}): {ms:.0f} ms (median of 10, "
                 "1 thread).")
    text = "\n".join(lines)
    print(text)
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
