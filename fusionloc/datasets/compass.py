"""The photos' compass: where each photo's camera looked (EXIF GPSImgDirection, kept by ``fusionloc import photos``
in the drive's ``meta.photos``), as a heading from the drive's grid north.

A phone writes the direction clockwise from true north ("T") or magnetic north ("M"); the grid's north differs from
true north by the meridian convergence (pyproj), and from magnetic north by the local declination, which needs a
geomagnetic model that none of our dependencies carries: a magnetic heading is taken as true, counted.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from fusionloc.counted import count
from fusionloc.datasets.drive import Drive, Frame
from fusionloc.types import CompassFix


def compass_headings(drive: Drive, frames: Sequence[Frame]) -> np.ndarray:
    """(N,) each frame's compass heading in degrees clockwise from the drive's grid north, NaN where its photo has
    none (or the drive is not from photos, or names no CRS)."""
    out = np.full(len(frames), np.nan)
    photos = {str(p.get("image")): p for p in (drive.meta or {}).get("photos") or [] if isinstance(p, dict)}
    if not photos or not drive.crs:
        return out
    from fusionloc.geo import parse_srs, true_north_azimuth_deg

    rows = []
    for k, fr in enumerate(frames):
        try:
            name = Path(fr.image).resolve().relative_to(Path(drive.root).resolve()).as_posix()
        except ValueError:
            continue
        p = photos.get(name)
        if p is None or not _finite(p.get("heading_deg")) or not _finite(p.get("lat_deg")) \
                or not _finite(p.get("lon_deg")):
            continue
        if str(p.get("heading_ref") or "T").upper().startswith("M"):
            count("compass heading magnetic", f"{p.get('source', name)}: GPSImgDirectionRef M (magnetic): taken as "
                  "true north, the local declination is not applied")
        rows.append((k, float(p["heading_deg"]), float(p["lon_deg"]), float(p["lat_deg"])))
    if not rows:
        return out
    k, heading, lon, lat = (np.array(c) for c in zip(*rows))
    north = true_north_azimuth_deg(parse_srs(drive.crs, drive.root / "manifest.json"), lon, lat)
    out[k.astype(int)] = (heading + north + 180.0) % 360.0 - 180.0
    return out


def compass_fixes(drive: Drive, frames: Sequence[Frame]) -> list[CompassFix]:
    """The frames' compass headings as measurements for the fusion (frames without one left out)."""
    return [CompassFix(fr.t, float(h)) for fr, h in zip(frames, compass_headings(drive, frames)) if np.isfinite(h)]


def _finite(x) -> bool:
    try:
        return x is not None and bool(np.isfinite(float(x)))
    except (TypeError, ValueError):
        return False
