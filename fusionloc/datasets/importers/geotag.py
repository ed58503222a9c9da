"""Photos the way a phone writes them (JPEG with EXIF GPS, time and focal length), from any image.

``drive_as_photos`` turns a drive folder's frames (a simulated drive's, say) into geotagged photos at the camera's
reference positions, so that ``fusionloc import photos`` can be checked against a known answer.
"""

from __future__ import annotations

import datetime as dt
from fractions import Fraction
from pathlib import Path

import numpy as np


def _rational(x: float, den: int):
    from PIL import TiffImagePlugin

    return TiffImagePlugin.IFDRational(Fraction(round(x * den), den))


def _dms(deg: float):
    """Degrees as EXIF (degrees, minutes, seconds) rationals; seconds to 1e-5 (0.3 mm)."""
    d = int(abs(deg))
    m = int((abs(deg) - d) * 60)
    s = (abs(deg) - d - m / 60) * 3600
    return (_rational(d, 1), _rational(m, 1), _rational(s, 100_000))


def write_geotagged_jpeg(path: str | Path, rgb: np.ndarray, *, lat: float | None = None, lon: float | None = None,
                         alt: float | None = None, when: str | None = "2024:05:01 14:00:00", subsec: str | None = None,
                         offset: str | None = "+02:00", orientation: int = 1, f35: float | None = 26,
                         focal_mm: float | None = None, plane_px_per_mm: float | None = None,
                         h_error: float | None = None, heading_deg: float | None = None) -> Path:
    """A JPEG with a phone's EXIF: GPS IFD (lat/lon/alt above sea level, GPSHPositioningError, GPSImgDirection),
    DateTimeOriginal with SubSecTimeOriginal and OffsetTimeOriginal, Orientation and the focal length."""
    from PIL import ExifTags, Image

    path = Path(path)
    exif = Image.Exif()
    exif[ExifTags.Base.Orientation] = orientation
    e = exif.get_ifd(ExifTags.IFD.Exif)
    if when:
        e[ExifTags.Base.DateTimeOriginal] = when
    if subsec:
        e[ExifTags.Base.SubsecTimeOriginal] = subsec
    if offset:
        e[ExifTags.Base.OffsetTimeOriginal] = offset
    if f35:
        e[ExifTags.Base.FocalLengthIn35mmFilm] = int(round(f35))
    if focal_mm:
        e[ExifTags.Base.FocalLength] = _rational(focal_mm, 1000)
    if plane_px_per_mm:
        e[ExifTags.Base.FocalPlaneXResolution] = _rational(plane_px_per_mm, 1000)
        e[ExifTags.Base.FocalPlaneResolutionUnit] = 4  # millimetres
    if lat is not None and lon is not None:
        g = exif.get_ifd(ExifTags.IFD.GPSInfo)
        g[ExifTags.GPS.GPSLatitudeRef] = "N" if lat >= 0 else "S"
        g[ExifTags.GPS.GPSLatitude] = _dms(lat)
        g[ExifTags.GPS.GPSLongitudeRef] = "E" if lon >= 0 else "W"
        g[ExifTags.GPS.GPSLongitude] = _dms(lon)
        if alt is not None:
            g[ExifTags.GPS.GPSAltitudeRef] = b"\x00" if alt >= 0 else b"\x01"
            g[ExifTags.GPS.GPSAltitude] = _rational(abs(alt), 1000)
        if h_error is not None:
            g[ExifTags.GPS.GPSHPositioningError] = _rational(h_error, 100)
        if heading_deg is not None:
            g[ExifTags.GPS.GPSImgDirectionRef] = "T"
            g[ExifTags.GPS.GPSImgDirection] = _rational(heading_deg % 360.0, 100)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.ascontiguousarray(rgb)).save(path, exif=exif, quality=95)
    return path


def drive_as_photos(drive_dir: str | Path, out: str | Path, *, frames: int | None = None,
                    start: str = "2024-05-01T12:00:10+00:00", h_error: float = 1.0, noise_m: float = 0.0,
                    seed: int = 0, reference_tum: str | Path | None = None,
                    heading_sigma_deg: float | None = None) -> list[Path]:
    """The drive's first ``frames`` frames as geotagged JPEGs in ``out``: EXIF GPS at the camera's reference
    position (camera_reference.tum, else the body reference) plus white noise of ``noise_m`` per horizontal axis
    (seeded), time = ``start`` + the frame's time, the 35 mm equivalent of the drive's focal length (EXIF stores
    it as a whole number); ``h_error`` is written as GPSHPositioningError.  ``reference_tum``: also write the true
    camera poses T_world_cam there, in absolute CRS coordinates and UTC seconds (``import photos --reference``).
    ``heading_sigma_deg``: also write GPSImgDirection, where the camera looked from true north, plus white noise
    of that sigma (a phone's compass; seeded apart from the positions, which stay as without it)."""
    from PIL import Image

    from fusionloc.datasets.drive import load_drive
    from fusionloc.datasets.tum import read_tum
    from fusionloc.errors import InputError
    from fusionloc.geo import parse_srs, transformer, true_north_azimuth_deg

    drive = load_drive(drive_dir)
    cam_ref = drive.meta.get("camera_reference")
    if cam_ref:
        cams = read_tum(Path(drive_dir) / cam_ref, name="camera")
        t_ref, T_ref = cams.t, cams.poses
    elif drive.reference is not None:
        t_ref, T_ref = drive.reference.t, drive.reference.poses @ drive.T_body_cam
    else:
        raise InputError(drive_dir, "the drive has no reference to place the photos at")
    if drive.crs is None:
        raise InputError(drive_dir, "the drive names no CRS")
    to_ll = transformer(parse_srs(drive.crs), parse_srs("EPSG:4326"))
    t0 = dt.datetime.fromisoformat(start)
    c = drive.camera
    f35 = c.fx * np.hypot(36.0, 24.0) / np.hypot(c.width, c.height)
    written, rng, truth = [], np.random.default_rng(seed), []
    compass_rng = np.random.default_rng([seed, 1])
    for fr in drive.frames[:frames]:
        k = int(np.argmin(np.abs(t_ref - fr.t)))
        T_abs = T_ref[k].copy()
        T_abs[:3, 3] += drive.origin
        truth.append((t0.timestamp() + fr.t, T_abs))
        x, y, z = T_abs[:3, 3] + np.r_[rng.normal(0.0, noise_m, 2), 0.0]
        lon, lat = to_ll.transform(x, y)
        heading = None
        if heading_sigma_deg is not None:
            axis = T_abs[:3, 2]  # the optical axis; its grid azimuth less true north's is the compass heading
            grid = np.degrees(np.arctan2(axis[0], axis[1]))
            north = float(true_north_azimuth_deg(parse_srs(drive.crs), lon, lat)[0])
            heading = grid - north + compass_rng.normal(0.0, heading_sigma_deg)
        local = (t0 + dt.timedelta(seconds=fr.t)).astimezone(dt.timezone(dt.timedelta(hours=2)))
        with Image.open(fr.image) as im:
            rgb = np.asarray(im.convert("RGB"))
        written.append(write_geotagged_jpeg(
            Path(out) / f"IMG_{fr.index:04d}.jpg", rgb, lat=lat, lon=lon, alt=z,
            when=local.strftime("%Y:%m:%d %H:%M:%S"), subsec=f"{local.microsecond // 1000:03d}", offset="+02:00",
            f35=f35, h_error=h_error, heading_deg=heading))
    if reference_tum is not None:
        from fusionloc.datasets.tum import write_tum
        from fusionloc.types import Trajectory

        write_tum(reference_tum, Trajectory(np.array([t for t, _ in truth]), np.array([T for _, T in truth])))
    return written
