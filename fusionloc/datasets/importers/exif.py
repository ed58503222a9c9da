"""What a photo's EXIF says about where, when and with which lens it was taken (read with Pillow)."""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass
from pathlib import Path

from fusionloc.errors import InputError

# EXIF tag numbers (CIPA DC-008)
_ORIENTATION, _EXIF_IFD, _GPS_IFD = 0x0112, 0x8769, 0x8825
_DATETIME_ORIGINAL, _OFFSET_ORIGINAL, _SUBSEC_ORIGINAL = 0x9003, 0x9011, 0x9291
_FOCAL_LENGTH, _FOCAL_35MM = 0x920A, 0xA405
_FOCAL_PLANE_XRES, _FOCAL_PLANE_UNIT = 0xA20E, 0xA210
_GPS_LAT_REF, _GPS_LAT, _GPS_LON_REF, _GPS_LON, _GPS_ALT_REF, _GPS_ALT = 1, 2, 3, 4, 5, 6
_GPS_TIME, _GPS_IMG_DIR_REF, _GPS_IMG_DIR, _GPS_DATE, _GPS_H_ERROR = 7, 16, 17, 29, 31
_PLANE_UNIT_MM = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}


@dataclass(frozen=True)
class PhotoExif:
    """width/height: the stored pixel array's size (before the orientation is applied)."""

    path: Path
    width: int
    height: int
    orientation: int
    lat_deg: float | None
    lon_deg: float | None
    alt_m: float | None           # above sea level (GPSAltitudeRef applied)
    h_error_m: float | None       # GPSHPositioningError
    t_unix: float | None          # UTC seconds
    time_source: str              # "DateTimeOriginal+offset", "DateTimeOriginal (no offset: read as UTC)", "GPS"
    focal_mm: float | None
    focal_35mm: float | None
    focal_plane_px_per_mm: float | None
    heading_deg: float | None     # GPSImgDirection: where the camera looked, clockwise from north
    heading_ref: str | None       # "T" true north, "M" magnetic


def _f(v) -> float | None:
    try:
        x = float(v)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return x if x == x and abs(x) != float("inf") else None


def _text(v) -> str | None:
    if isinstance(v, bytes):
        v = v.decode("ascii", "replace")
    return v.strip("\x00 ").strip() if isinstance(v, str) else None


def _dms(v, ref, positive: str, path: Path, field: str) -> float | None:
    if v is None:
        return None
    try:
        d, m, s = (float(x) for x in v)
    except (TypeError, ValueError, ZeroDivisionError):
        raise InputError(path, f"EXIF {field} is not degrees, minutes, seconds ({v!r})") from None
    deg = d + m / 60.0 + s / 3600.0
    r = (_text(ref) or positive).upper()
    return -deg if r and r[0] != positive else deg


def _offset(text: str | None) -> dt.timezone | None:
    if not text or len(text) < 6 or text[0] not in "+-":
        return None
    try:
        h, m = int(text[1:3]), int(text[4:6])
    except ValueError:
        return None
    sign = 1 if text[0] == "+" else -1
    return dt.timezone(sign * dt.timedelta(hours=h, minutes=m))


def _time(exif_ifd: dict, gps: dict, path: Path) -> tuple[float | None, str]:
    raw = _text(exif_ifd.get(_DATETIME_ORIGINAL))
    if raw:
        try:
            t = dt.datetime.strptime(raw[:19], "%Y:%m:%d %H:%M:%S")
        except ValueError:
            raise InputError(path, f"EXIF DateTimeOriginal '{raw}' is not YYYY:MM:DD HH:MM:SS") from None
        sub = _text(exif_ifd.get(_SUBSEC_ORIGINAL))
        frac = float("0." + sub) if sub and sub.isdigit() else 0.0
        tz = _offset(_text(exif_ifd.get(_OFFSET_ORIGINAL)))
        src = "DateTimeOriginal+offset" if tz else "DateTimeOriginal (no offset: read as UTC)"
        return t.replace(tzinfo=tz or dt.timezone.utc).timestamp() + frac, src
    date, hms = _text(gps.get(_GPS_DATE)), gps.get(_GPS_TIME)
    if date and hms is not None:
        try:
            day = dt.datetime.strptime(date, "%Y:%m:%d").replace(tzinfo=dt.timezone.utc)
            h, m, s = (float(x) for x in hms)
        except (TypeError, ValueError, ZeroDivisionError):
            raise InputError(path, f"EXIF GPSDateStamp/GPSTimeStamp unreadable ({date!r}, {hms!r})") from None
        return day.timestamp() + h * 3600 + m * 60 + s, "GPS"
    return None, "none"


def read_photo_exif(path: str | Path) -> PhotoExif:
    """The EXIF fields of one photo; InputError naming the file when it is no readable image."""
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    try:
        with Image.open(path) as im:
            width, height = im.size
            exif = im.getexif()
    except (UnidentifiedImageError, OSError, ValueError, Image.DecompressionBombError) as e:
        raise InputError(path, f"cannot read image ({e})") from None
    try:
        exif_ifd = dict(exif.get_ifd(_EXIF_IFD))
        gps = dict(exif.get_ifd(_GPS_IFD))
    except Exception as e:  # Pillow raises struct, type and value errors on broken IFDs
        raise InputError(path, f"broken EXIF ({type(e).__name__}: {e})") from None
    orientation = int(exif.get(_ORIENTATION, 1) or 1)
    if orientation not in range(1, 9):
        orientation = 1
    lat = _dms(gps.get(_GPS_LAT), gps.get(_GPS_LAT_REF), "N", path, "GPSLatitude")
    lon = _dms(gps.get(_GPS_LON), gps.get(_GPS_LON_REF), "E", path, "GPSLongitude")
    if lat is not None and not -90 <= lat <= 90 or lon is not None and not -180 <= lon <= 180:
        raise InputError(path, f"EXIF GPS position ({lat}, {lon}) is not a latitude/longitude")
    alt = _f(gps.get(_GPS_ALT))
    ref = gps.get(_GPS_ALT_REF)
    if alt is not None and (ref in (1, b"\x01") or (isinstance(ref, bytes) and ref[:1] == b"\x01")):
        alt = -alt  # reference 1: below sea level
    unit = _PLANE_UNIT_MM.get(int(_f(exif_ifd.get(_FOCAL_PLANE_UNIT)) or 0))
    xres = _f(exif_ifd.get(_FOCAL_PLANE_XRES))
    t, tsrc = _time(exif_ifd, gps, path)
    focal = _f(exif_ifd.get(_FOCAL_LENGTH))
    f35 = _f(exif_ifd.get(_FOCAL_35MM))
    herr = _f(gps.get(_GPS_H_ERROR))
    return PhotoExif(path=path, width=int(width), height=int(height), orientation=orientation, lat_deg=lat,
                     lon_deg=lon, alt_m=alt, h_error_m=herr if herr and herr > 0 else None, t_unix=t,
                     time_source=tsrc, focal_mm=focal if focal and focal > 0 else None,
                     focal_35mm=f35 if f35 and f35 > 0 else None,
                     focal_plane_px_per_mm=xres / unit if xres and unit and xres > 0 else None,
                     heading_deg=_f(gps.get(_GPS_IMG_DIR)), heading_ref=_text(gps.get(_GPS_IMG_DIR_REF)))
