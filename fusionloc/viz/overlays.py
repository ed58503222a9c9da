"""What a user judges a map fix by: the frame's segmentation tinted over the photo and the model's silhouette
(the outline of the rendered model) at the prior pose and at the fix pose.

The same pieces go to the rerun recording (``log_frame_overlays``, every frame) and to the report's gallery
(``write_gallery``: a few frames per LoD, picked by error or by sigma, written as PNGs into the run folder).
"""

from __future__ import annotations

import base64
import html
import json
import logging
from pathlib import Path

import numpy as np

from fusionloc.runs import RunFolder

log = logging.getLogger(__name__)

#: outline colours (RGB): orange and white stand apart from every segmentation colour
PRIOR_COLOUR = (255, 140, 0)
FIX_COLOUR = (255, 255, 255)
#: frames shown per LoD in the report (worst, median, best)
GALLERY_FRAMES = 3
#: width (px) at which outlines are cast; the render's cost grows with its pixels
OUTLINE_WIDTH = 640


def frame_labels(image: np.ndarray, mask_path: Path | None, matching_cfg) -> np.ndarray | None:
    """(H,W) uint8 class labels (fusionloc.segmentation.CLASSES) of ``image``: the frame's mask file (building
    and sky, the rest 'other') where it has one, else the shipped segmentation; None when neither applies."""
    from fusionloc.segmentation import BUILDING, OTHER, SKY

    if mask_path is not None and Path(mask_path).is_file():
        import cv2

        from fusionloc.matching.masks import read_building_mask, read_sky_mask

        building = read_building_mask(mask_path)
        labels = np.full(building.shape, OTHER, np.uint8)
        labels[building] = BUILDING
        sky = read_sky_mask(mask_path)
        if sky is not None:
            labels[sky] = SKY
        if labels.shape != image.shape[:2]:
            labels = cv2.resize(labels, (image.shape[1], image.shape[0]), interpolation=cv2.INTER_NEAREST)
        return labels
    if matching_cfg is not None and (matching_cfg.segmentation_model or not matching_cfg.shipped_segmentation):
        return None
    from fusionloc.segmentation.street import SHIPPED_MODELS, segment_image

    network = matching_cfg.shipped_network if matching_cfg is not None else "per_pixel"
    try:
        return segment_image(image, model=SHIPPED_MODELS[network]).labels
    except ValueError as e:  # an image the model cannot take: shown without segmentation
        log.debug("no segmentation to show: %s", e)
        return None


def silhouette_strips(hit: np.ndarray) -> list[np.ndarray]:
    """(N,2) float pixel polylines (x right, y down, pixel centres at +0.5) of the outline of the rendered
    model ``hit`` ((H,W) bool); stretches along the image border are left out (they are no silhouette)."""
    import cv2

    H, W = hit.shape
    contours, _ = cv2.findContours(np.ascontiguousarray(hit, np.uint8), cv2.RETR_LIST, cv2.CHAIN_APPROX_SIMPLE)
    strips: list[np.ndarray] = []
    for c in contours:
        p = c.reshape(-1, 2)
        if len(p) < 2:
            continue
        on_border = (p[:, 0] == 0) | (p[:, 1] == 0) | (p[:, 0] == W - 1) | (p[:, 1] == H - 1)
        keep = ~(on_border & np.roll(on_border, -1))  # segment i -> i+1 kept unless both ends lie on the border
        if keep.all():
            strips.append(np.vstack([p, p[:1]]) + 0.5)
            continue
        start = int(np.argmin(keep))  # walk the closed contour from a dropped segment so runs do not wrap
        run: list[np.ndarray] = []
        for j in range(1, len(p) + 1):
            i = (start + j) % len(p)
            if keep[i]:
                if not run:
                    run.append(p[i])
                run.append(p[(i + 1) % len(p)])
            elif run:
                strips.append(np.array(run, float) + 0.5)
                run = []
        if run:
            strips.append(np.array(run, float) + 0.5)
    return strips


def model_silhouette(vc, camera, T_world_cam: np.ndarray | None) -> list[np.ndarray]:
    """The model's outline in ``camera``'s pixels at ``T_world_cam`` ([] without a model or a finite pose);
    cast at most ``OUTLINE_WIDTH`` px wide, since a picture needs no finer outline than that."""
    if vc is None or T_world_cam is None or not np.isfinite(T_world_cam).all():
        return []
    cast = camera.scaled(OUTLINE_WIDTH / camera.width) if camera.width > OUTLINE_WIDTH else camera
    strips = silhouette_strips(vc.render(cast, np.asarray(T_world_cam, float)).hit)
    scale = np.array([camera.width / cast.width, camera.height / cast.height])
    return [s * scale for s in strips]  # pixel-corner coordinates scale with the image


def draw_overlay(image: np.ndarray, labels: np.ndarray | None, prior: list[np.ndarray],
                 fix: list[np.ndarray]) -> np.ndarray:
    """(H,W,3) uint8: the photo, its segmentation tinted ('other' left untinted), the model outline at the
    prior (orange) and at the fix (white), each on a dark border so that it shows on any background."""
    import cv2

    from fusionloc.segmentation import OTHER, overlay

    rgb = np.ascontiguousarray(image[..., :3] if image.ndim == 3 else np.repeat(image[..., None], 3, axis=2),
                               np.uint8)
    out = rgb.copy()
    if labels is not None:
        out = overlay(rgb, labels)
        out[labels == OTHER] = rgb[labels == OTHER]
    for strips, colour in ((prior, PRIOR_COLOUR), (fix, FIX_COLOUR)):
        polys = [np.rint(s - 0.5).astype(np.int32).reshape(-1, 1, 2) for s in strips]
        cv2.polylines(out, polys, False, (0, 0, 0), 4, cv2.LINE_8)
        cv2.polylines(out, polys, False, colour, 2, cv2.LINE_8)  # crisp: exact colours
    return out


def log_frame_overlays(logger, name: str, camera, image: np.ndarray, mask_path: Path | None, matching_cfg,
                       vc, T_prior_cam: np.ndarray, fix, labels: np.ndarray | None = None) -> None:
    """Segmentation and model outlines at the prior and at the fix over the frame's image in the recording
    (``image`` at the resolution of ``camera``, the one the recording shows).  ``labels``: the segmentation
    the frame loop used, at that resolution, where it hands it over (else computed as ``frame_labels``)."""
    if logger is None or not logger.enabled:
        return
    if labels is None:
        labels = frame_labels(image, mask_path, matching_cfg)
    fix_pose = fix.T_world_cam if fix.ok else None
    logger.log_overlays(name, labels, model_silhouette(vc, camera, T_prior_cam),
                        model_silhouette(vc, camera, fix_pose))


# ------------------------------------------------------------------------------------------------ gallery
def pick_frames(records: list[dict], n: int = GALLERY_FRAMES) -> list[tuple[str, dict]]:
    """(why, record) of the worst, median and best map fix by position error, or by horizontal sigma when
    the run has no reference; frames without a fix pose count only when no fix succeeded."""
    ok = [r for r in records if r.get("ok") and isinstance(r.get("frame"), int)]

    def sigma_h(r):
        s = r.get("sigma_pos")
        return float(np.hypot(s[0], s[1])) if isinstance(s, list) and len(s) >= 2 and None not in s[:2] else None

    scored = [(r["pos_error"], "error", r) for r in ok if isinstance(r.get("pos_error"), (int, float))]
    if not scored:
        scored = [(sigma_h(r), "σ_h", r) for r in ok if sigma_h(r) is not None]
    if not scored:
        return [("no map fix", r) for r in records[:1] if isinstance(r.get("frame"), int)]
    scored.sort(key=lambda s: -s[0])
    idx = sorted({0, len(scored) // 2, len(scored) - 1})[:n]
    names = {0: "worst", len(scored) // 2: "median", len(scored) - 1: "best"}
    return [(f"{names[i]} by {scored[i][1]} ({scored[i][0]:.2f} m)", scored[i][2]) for i in idx]


def _pose(value) -> np.ndarray | None:
    """A finite (4,4) pose from a record's JSON value, else None (missing, or NaN written as null)."""
    try:
        T = np.asarray(value, float)
    except (TypeError, ValueError):
        return None
    return T if T.shape == (4, 4) and np.isfinite(T).all() else None


def _fix_pose(run: RunFolder, lod: int, rec: dict) -> np.ndarray | None:
    """The fix's pose from the frame's record (frames.jsonl holds it), None without a fix."""
    return _pose(rec.get("T_world_cam")) if rec.get("ok") else None


def write_gallery(run: RunFolder, lod: int, frames, camera, vc, matching_cfg, width: int = 640) -> list[Path]:
    """PNGs of the picked frames of ``lod`` (segmentation, outline at the prior and at the fix) and a
    gallery.json of why each was picked, into the LoD's folder; returns the PNG paths."""
    import cv2

    from fusionloc.datasets.drive import read_image

    records, _ = run.read_frames(lod)
    by_index = {f.index: f for f in frames}
    scale = min(1.0, width / camera.width)
    cam = camera.scaled(scale)
    written, picked = [], []
    for why, rec in pick_frames(records):
        frame = by_index.get(rec["frame"])
        if frame is None:
            continue
        image = read_image(frame.image)
        small = image if scale == 1.0 else cv2.resize(image, (cam.width, cam.height), interpolation=cv2.INTER_AREA)
        prior = model_silhouette(vc, cam, _pose(rec.get("T_prior_cam")))
        fix = model_silhouette(vc, cam, _fix_pose(run, lod, rec))
        png = run.gallery_path(lod, frame.index)
        png.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(png), cv2.cvtColor(draw_overlay(small, frame_labels(small, frame.mask, matching_cfg),
                                                        prior, fix), cv2.COLOR_RGB2BGR))
        written.append(png)
        picked.append({"frame": frame.index, "png": png.name, "why": why,
                       "prior_outline": bool(prior), "fix_outline": bool(fix)})
    if picked:
        run.gallery_path(lod, 0).with_name("gallery.json").write_text(json.dumps(picked, indent=1))
    return written


def gallery_html(run_dir: Path, lods: list[int]) -> str:
    """The report's gallery section from the PNGs ``write_gallery`` left in the run folder ('' without any)."""
    run = RunFolder(Path(run_dir))
    cells = []
    for lod in lods:
        index = run.gallery_path(lod, 0).with_name("gallery.json")
        try:
            picked = json.loads(index.read_text())
        except (OSError, ValueError):
            continue
        for p in picked if isinstance(picked, list) else []:
            png = index.parent / str(p.get("png", ""))
            if not png.is_file():
                continue
            b64 = base64.b64encode(png.read_bytes()).decode("ascii")
            missing = [w for w, k in (("prior", "prior_outline"), ("fix", "fix_outline")) if not p.get(k)]
            note = f" (no outline at the {' or '.join(missing)})" if missing else ""
            cells.append(f"<figure><img alt='frame {p.get('frame')}' src='data:image/png;base64,{b64}'>"
                         f"<figcaption>LoD{lod}, frame {p.get('frame')}: {html.escape(str(p.get('why')))}"
                         f"{html.escape(note)}</figcaption></figure>")
    if not cells:
        return ""
    return ("<h2>Frames: segmentation and model outline</h2><p>The photo with its segmentation tinted (sky blue, "
            "building red, ground violet, vegetation green, vehicles yellow) and the model's outline at the prior "
            "pose (orange) and at the map fix (white): where the white outline follows the buildings' edges in the "
            "photo, the fix is right.</p>" + "".join(cells))
