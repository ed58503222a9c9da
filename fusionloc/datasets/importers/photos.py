"""``fusionloc import photos``: a drive folder from geotagged photos (EXIF GNSS, time, orientation, focal length).

Each photo becomes a frame at its own time with its own GNSS fix; nothing assumes a vehicle (the manifest's
``meta.platform`` is ``handheld``).  The body frame looks along the optical axis (common.T_BODY_CAM_VIEW) and the
GNSS antenna is the camera (lever arm zero).
"""

from __future__ import annotations

import datetime as dt
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fusionloc.datasets.importers.common import (
    DEFAULT_MAX_SIDE_PX,
    T_BODY_CAM_VIEW,
    WarningCounter,
    check_inside_model,
    load_model_context,
    log,
    mark_intrinsics_source,
    oriented_camera,
    resize_rgb,
    scaled_size,
    write_rgb,
)
from fusionloc.datasets.importers.exif import PhotoExif, read_photo_exif
from fusionloc.errors import FusionlocError, InputError
from fusionloc.types import CameraModel, GnssFix

PHOTO_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".webp")
# EXIF altitude is "above sea level": WGS 84 with EGM96 heights is the CRS that says so.
EXIF_CRS = "EPSG:4326+5773"
# A phone's fix without GPSHPositioningError: about what phones report in streets between buildings.
DEFAULT_SIGMA_H_M = 5.0
# Phone heights are poorer than their horizontal fixes.
VERTICAL_SIGMA_FACTOR = 1.5
# A hand-held camera above the ground under it; and its spread from person to person and pose to pose.
EYE_HEIGHT_M, GROUND_HEIGHT_SIGMA_M = 1.5, 1.0
# auto height: an EXIF altitude this far from ground + eye height is taken as wrong (datum or barometer error)
HEIGHT_DISAGREE_M = 10.0
# Without a calibration the EXIF focal length is this uncertain (relative 1-sigma): phones round it.
EXIF_FOCAL_SIGMA_REL = 0.05
# a reference this far from the GNSS is in another CRS (a phone's GNSS error stays far below it)
REFERENCE_MAX_OFFSET_M = 500.0


@dataclass
class ImportSummary:
    out: Path
    frames: int
    skipped: int
    warnings: str
    camera: CameraModel
    focal_source: str
    crs: str

    def text(self) -> str:
        c = self.camera
        return (f"{self.frames} frames written to {self.out} ({self.skipped} skipped; warnings: {self.warnings})\n"
                f"camera {c.width}x{c.height} fx {c.fx:.1f} fy {c.fy:.1f} px from {self.focal_source}; "
                f"CRS {self.crs}")


def _exif_camera(e: PhotoExif) -> tuple[CameraModel, str] | None:
    """The stored image's pinhole camera from EXIF focal length: sensor resolution, else the 35 mm equivalent."""
    W, H = e.width, e.height
    if e.focal_mm and e.focal_plane_px_per_mm:
        f, src = e.focal_mm * e.focal_plane_px_per_mm, "EXIF FocalLength and FocalPlaneXResolution"
    elif e.focal_35mm:
        # the 35 mm equivalent is defined on the diagonal (CIPA DC-008), so it holds whatever the aspect ratio
        f, src = e.focal_35mm * np.hypot(W, H) / np.hypot(36.0, 24.0), "EXIF FocalLengthIn35mmFilm"
    else:
        return None
    return CameraModel(W, H, f, f, (W - 1) / 2.0, (H - 1) / 2.0), src


def _calibrated_camera(calib: CameraModel, e: PhotoExif) -> CameraModel | None:
    """The calibration at this photo's stored size (given for the stored or for the displayed orientation)."""
    if (calib.width, calib.height) == (e.width, e.height):
        return calib
    if (calib.width, calib.height) == (e.height, e.width) and e.orientation >= 5:
        return None  # given for the displayed image: the caller uses it after orientation
    if abs(calib.width / calib.height - e.width / e.height) < 1e-3:
        return calib.scaled(e.width / calib.width)
    return None


def _displayed_camera(calib: CameraModel | None, e: PhotoExif) -> tuple[CameraModel, str] | None:
    if calib is not None:
        cam = _calibrated_camera(calib, e)
        if cam is None:
            if (calib.width, calib.height) == (e.height, e.width) and e.orientation >= 5:
                return calib, "calibration"
            return None
        return oriented_camera(cam, e.orientation), "calibration"
    got = _exif_camera(e)
    return None if got is None else (oriented_camera(got[0], e.orientation), got[1])


def _reference(path: Path, t0: float, origin: np.ndarray, frame_times: list[float], gnss_xyz: np.ndarray,
               crs: str | None):
    """The drive's reference body poses from a TUM file of camera poses in absolute model-CRS coordinates."""
    from fusionloc.datasets.tum import read_tum
    from fusionloc.geometry import inv_T
    from fusionloc.types import Trajectory

    cams = read_tum(path, name="reference")
    if len(cams) == 0:
        raise InputError(path, "the reference holds no pose")
    t = cams.t - t0
    if t.max() < min(frame_times) - 1.0 or t.min() > max(frame_times) + 1.0:
        raise InputError(path, f"the reference's times ({cams.t.min():.3f}..{cams.t.max():.3f}) do not overlap the "
                               f"photos' (UTC seconds from {t0:.3f}); they must be UTC seconds like the EXIF times")
    poses = cams.poses.copy()
    poses[:, :3, 3] -= origin
    near = np.abs(t[None, :] - np.asarray(frame_times)[:, None]).argmin(axis=1)
    off_m = float(np.median(np.hypot(*(poses[near, :2, 3] - gnss_xyz[:, :2]).T)))
    if off_m > REFERENCE_MAX_OFFSET_M:
        raise InputError(path, f"the reference lies {off_m / 1000:.1f} km from the photos' GNSS positions: give "
                               f"its poses in the model's CRS ({crs})")
    poses = poses @ inv_T(T_BODY_CAM_VIEW)
    order = np.argsort(t)
    return Trajectory(t[order], poses[order], name="reference")


def _camera_key(c: CameraModel) -> tuple:
    return (c.width, c.height, round(c.fx, 1), round(c.fy, 1), round(c.cx, 1), round(c.cy, 1))


def import_photos(src_dir: str | Path, model: str | Path, out: str | Path, *, calibration: str | Path | None = None,
                  max_side: int | None = DEFAULT_MAX_SIDE_PX, height: str = "auto", force: bool = False,
                  reference: str | Path | None = None, source_crs: str | None = None) -> ImportSummary:
    """Write a drive folder at ``out`` from the photos in ``src_dir`` for the city model ``model``.

    reference: a TUM file of camera poses T_world_cam in the model's CRS (absolute coordinates, axes x right,
    y down, z forward), timed in UTC seconds like the photos; it becomes the drive's reference (for evaluation
    and the reference-perturbed prior).
    height: "exif" (GPSAltitude), "ground" (the model's ground under the fix + eye height) or "auto" (EXIF unless
    it is missing or over HEIGHT_DISAGREE_M from ground + eye height).
    """
    from PIL import Image, ImageOps

    from fusionloc.datasets.drive import write_drive_tables
    from fusionloc.datasets.importers.calibration import read_calibration
    from fusionloc.geo import parse_srs, transformer

    src_dir, out = Path(src_dir), Path(out)
    if height not in ("auto", "exif", "ground"):
        raise FusionlocError(f"--height must be auto, exif or ground, not '{height}'")
    if not src_dir.is_dir():
        raise InputError(src_dir, "photo folder not found")
    if (out / "manifest.json").exists() and not force:
        raise InputError(out, "a drive folder is already there (give --force to overwrite it)")
    files = sorted(p for p in src_dir.iterdir() if p.suffix.lower() in PHOTO_SUFFIXES and p.is_file())
    if not files:
        heic = any(p.suffix.lower() in (".heic", ".heif") for p in src_dir.iterdir())
        raise InputError(src_dir, f"no photos ({', '.join(PHOTO_SUFFIXES)})"
                                  + ("; HEIC photos: convert them to JPEG first" if heic else ""))
    calib = read_calibration(calibration) if calibration else None
    ctx = load_model_context(model, source_crs)
    to_model = transformer(parse_srs(EXIF_CRS), parse_srs(ctx.crs, model))
    warn = WarningCounter()

    photos = []
    for p in files:
        try:
            e = read_photo_exif(p)
        except InputError as err:
            warn.warn("unreadable", f"skipped: {err}")
            continue
        if e.lat_deg is None or e.lon_deg is None:
            warn.warn("no GPS", f"skipped: {p}: no EXIF GPSLatitude/GPSLongitude")
            continue
        if e.t_unix is None:
            warn.warn("no time", f"skipped: {p}: no EXIF DateTimeOriginal nor GPSDateStamp/GPSTimeStamp")
            continue
        cam = _displayed_camera(calib, e)
        if cam is None:
            why = (f"size {e.width}x{e.height} does not fit the calibration's {calib.width}x{calib.height}"
                   if calib else "no EXIF FocalLengthIn35mmFilm nor FocalLength with FocalPlaneXResolution "
                                 "(give --calibration)")
            warn.warn("no camera", f"skipped: {p}: {why}")
            continue
        photos.append((e, cam))
    if not photos:
        raise InputError(src_dir, f"no usable photo among {len(files)} (skipped: {warn.summary()})")

    # one camera per drive: the most common one (portrait and landscape shots are different cameras)
    key, _ = Counter(_camera_key(c) for _, (c, _) in photos).most_common(1)[0]
    kept = []
    for e, (c, src) in photos:
        if _camera_key(c) != key:
            warn.warn("other camera", f"skipped: {e.path}: camera {c.width}x{c.height} fx {c.fx:.0f} differs "
                                      f"from the drive's ({key[0]}x{key[1]} fx {key[2]:.0f})")
        else:
            kept.append((e, c, src))
    kept.sort(key=lambda r: r[0].t_unix)
    unique = [kept[0]]
    for r in kept[1:]:
        if r[0].t_unix <= unique[-1][0].t_unix:
            warn.warn("same time", f"skipped: {r[0].path}: same time as {unique[-1][0].path.name}")
        else:
            unique.append(r)
    kept = unique
    camera_full, focal_source = kept[0][1], kept[0][2]
    if len({r[0].time_source for r in kept}) > 1 or "no offset" in kept[0][0].time_source:
        log.warning("photo times from %s", ", ".join(sorted({r[0].time_source for r in kept})))

    lat = np.array([r[0].lat_deg for r in kept])
    lon = np.array([r[0].lon_deg for r in kept])
    alt = np.array([np.nan if r[0].alt_m is None else r[0].alt_m for r in kept])
    x, y, z = to_model.transform(lon, lat, np.nan_to_num(alt))
    xyz = np.column_stack([x, y, z]) - ctx.origin
    if not np.all(np.isfinite(xyz[:, :2])):
        raise InputError(src_dir, f"GNSS positions cannot be transformed into the model's CRS {ctx.crs}")
    check_inside_model(ctx, xyz, str(src_dir))
    sig_h = np.array([r[0].h_error_m or DEFAULT_SIGMA_H_M for r in kept])
    sig_z = sig_h * VERTICAL_SIGMA_FACTOR
    n_ground = 0
    for i in range(len(kept)):
        ground = ctx.ground_height(xyz[i])
        if ground is None:
            if height == "ground" or np.isnan(alt[i]):
                raise InputError(kept[i][0].path, "no EXIF GPSAltitude usable and no model building within 60 m "
                                                  "to take the ground height from")
            continue
        prior = ground + EYE_HEIGHT_M
        off = abs(xyz[i, 2] - prior) > HEIGHT_DISAGREE_M
        if height == "ground" or np.isnan(alt[i]) or (height == "auto" and off):
            if height == "auto" and not np.isnan(alt[i]):
                warn.warn("height from model", f"{kept[i][0].path.name}: EXIF altitude "
                                               f"{xyz[i, 2] + ctx.origin[2]:.1f} m is "
                                               f"{xyz[i, 2] - prior:+.1f} m from the model's ground + "
                                               f"{EYE_HEIGHT_M} m; the ground is used")
            xyz[i, 2], sig_z[i] = prior, GROUND_HEIGHT_SIGMA_M
            n_ground += 1

    t0 = kept[0][0].t_unix
    ref = None if reference is None else _reference(Path(reference), t0, ctx.origin,
                                                    [r[0].t_unix - t0 for r in kept], xyz, ctx.crs)
    out.mkdir(parents=True, exist_ok=True)
    factor = scaled_size(camera_full.width, camera_full.height, max_side)
    frames, gnss, per_photo, camera = [], [], [], camera_full
    for i, (e, _, _) in enumerate(kept):
        try:
            with Image.open(e.path) as im:
                rgb = np.asarray(ImageOps.exif_transpose(im).convert("RGB"))
        except (OSError, ValueError, SyntaxError) as err:  # a truncated file fails only when its pixels are read
            warn.warn("unreadable", f"skipped: {e.path}: cannot read its pixels ({err})")
            continue
        rgb, camera = resize_rgb(rgb, camera_full, factor)
        name = f"images/{len(frames):06d}.jpg"
        write_rgb(out / name, rgb)
        t = e.t_unix - t0
        frames.append((t, name, ""))
        gnss.append(GnssFix(t, xyz[i].copy(), np.array([sig_h[i], sig_h[i], sig_z[i]])))
        per_photo.append({"image": name, "source": e.path.name, "time_source": e.time_source,
                          "lat_deg": e.lat_deg, "lon_deg": e.lon_deg, "alt_m": e.alt_m,
                          "h_error_m": e.h_error_m, "heading_deg": e.heading_deg, "heading_ref": e.heading_ref})
    if not frames:
        raise InputError(src_dir, f"no photo whose pixels can be read (skipped: {warn.summary()})")
    meta = {"generator": "fusionloc import photos", "platform": "handheld", "source": str(src_dir.resolve()),
            "t0_utc": dt.datetime.fromtimestamp(t0, dt.timezone.utc).isoformat(),
            "exif_crs": EXIF_CRS, "working_max_side_px": max_side, "scale": factor,
            "focal": {"source": focal_source, "uncertain": calibration is None,
                      "sigma_rel": None if calibration else EXIF_FOCAL_SIGMA_REL, "refined": False},
            "height": {"mode": height, "from_model_ground": n_ground, "eye_height_m": EYE_HEIGHT_M},
            "skipped": dict(warn.counts), "photos": per_photo}
    write_drive_tables(out, name=src_dir.name, crs=ctx.crs, origin=ctx.origin, camera=camera,
                       T_body_cam=T_BODY_CAM_VIEW, lever_arm=np.zeros(3), frames=frames, gnss=gnss, reference=ref,
                       models=ctx.drive_models(), meta=meta)
    mark_intrinsics_source(out, "calibration" if calibration is not None else "exif")
    return ImportSummary(out, len(frames), len(files) - len(frames), warn.summary(), camera, focal_source, ctx.crs)
