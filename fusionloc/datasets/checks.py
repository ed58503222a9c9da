"""Checks of a drive folder's tables: each bad value ends in one line naming the file and the field, or in a
counted warning where the value can be read safely (never a traceback, a hang or a silently wrong answer)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fusionloc.counted import count
from fusionloc.errors import ConfigError, InputError

#: positions in a drive's local frame beyond this are not positions (a local frame spans a city, not a planet)
MAX_LOCAL_COORDINATE_M = 1.0e7
#: tolerance of R^T R = I for T_body_cam (a mount written with 6 decimals passes)
ORTHONORMAL_TOL = 1e-4


def check_camera(cam, T_body_cam: np.ndarray, lever_arm: np.ndarray, path: Path) -> None:
    """Intrinsics positive and finite, the mount a rotation (orthonormal, not mirrored) and finite."""
    for name in ("fx", "fy", "cx", "cy"):
        if not np.isfinite(getattr(cam, name)):
            raise InputError(path, f"'{name}' is not a finite number")
    for name in ("fx", "fy"):
        if getattr(cam, name) <= 0:
            raise InputError(path, f"'{name}' = {getattr(cam, name):g}: the focal length in pixels must be > 0")
    if cam.width < 2 or cam.height < 2:
        raise InputError(path, f"'width' x 'height' = {cam.width} x {cam.height}: at least 2 x 2 pixels")
    if not (-cam.width <= cam.cx <= 2 * cam.width and -cam.height <= cam.cy <= 2 * cam.height):
        raise InputError(path, f"'cx', 'cy' = {cam.cx:g}, {cam.cy:g} lie far outside the "
                               f"{cam.width} x {cam.height} image")
    if not np.all(np.isfinite(cam.dist)):
        raise InputError(path, "'dist' holds a value that is not a finite number")
    if not np.all(np.isfinite(T_body_cam)):
        raise InputError(path, "'T_body_cam' holds a value that is not a finite number")
    if not np.allclose(T_body_cam[3], [0, 0, 0, 1]):
        raise InputError(path, "'T_body_cam' must end in the row [0, 0, 0, 1]")
    R = T_body_cam[:3, :3]
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > ORTHONORMAL_TOL:
        raise InputError(path, f"'T_body_cam' rotation is not orthonormal (|R^T R - I| = {err:.2g}); "
                               f"a skewed or scaled mount is not a camera pose")
    if np.linalg.det(R) < 0:
        raise InputError(path, "'T_body_cam' rotation is mirrored (determinant -1); a right-handed rotation "
                               "is needed")
    if not np.all(np.isfinite(lever_arm)):
        raise InputError(path, "'lever_arm' holds a value that is not a finite number")


def check_origin(origin, path: Path) -> np.ndarray:
    try:
        o = np.asarray(origin, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(path, f"'origin' must be 3 numbers [x, y, z], not {origin!r}") from None
    if o.shape != (3,) or not np.all(np.isfinite(o)):
        raise InputError(path, f"'origin' must be 3 finite numbers [x, y, z], not {origin!r}")
    return o


def _check_finite_positions(a: np.ndarray, cols: list[str], path: Path, row_word: str, first_row: int) -> None:
    """Every value finite, and columns 1-3 (a position) within the local frame's bounds; the first offending
    value named by its row (``row_word`` and number, rows counted from ``first_row``) and column."""
    bad = ~np.isfinite(a)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raise InputError(path, f"{row_word} {r + first_row}: '{cols[c]}' = {a[r, c]} is not a finite number")
    big = np.abs(a[:, 1:4]) > MAX_LOCAL_COORDINATE_M
    if big.any():
        r, c = np.argwhere(big)[0]
        raise InputError(path, f"{row_word} {r + first_row}: '{cols[c + 1]}' = {a[r, c + 1]:g} m is no position "
                               f"in the drive's local frame (|value| <= {MAX_LOCAL_COORDINATE_M:g} m)")


def check_crs(crs, path: Path) -> None:
    """A manifest's 'crs' (None: a drive in its own coordinates) names a projected CRS pyproj knows."""
    if crs is None:
        return
    from fusionloc.citymodel import check_given_crs

    try:
        check_given_crs(project_crs=crs)
    except ConfigError as e:
        raise InputError(path, f"'crs': {e}") from None


def check_gnss(a: np.ndarray, path: Path) -> np.ndarray:
    """Rows t,x,y,z,sx,sy,sz: finite, positions plausible, sigma > 0 (0 is counted and left to the floor),
    identical duplicate times dropped (counted), conflicting ones refused; returned sorted by time."""
    cols = ["t", "x", "y", "z", "sigma_x", "sigma_y", "sigma_z"]
    _check_finite_positions(a, cols, path, "row", 2)
    neg = a[:, 4:7] < 0
    if neg.any():
        r, c = np.argwhere(neg)[0]
        raise InputError(path, f"row {r + 2}: '{cols[c + 4]}' = {a[r, c + 4]:g}: a standard deviation is >= 0")
    zero = int(np.count_nonzero(np.any(a[:, 4:7] == 0, axis=1)))
    for _ in range(zero):
        count(f"{path}: GNSS rows with sigma 0 (the fusion's sigma_floor_m stands in)")
    order = np.argsort(a[:, 0], kind="stable")
    s = a[order]
    same = np.nonzero(np.diff(s[:, 0]) == 0)[0]
    drop = []
    for k in same:
        if not np.array_equal(s[k, 1:], s[k + 1, 1:]):
            rows = sorted([order[k] + 2, order[k + 1] + 2])
            raise InputError(path, f"rows {rows[0]} and {rows[1]}: 't' = {s[k, 0]:.6f} twice with different "
                                   f"positions or sigmas")
        drop.append(k + 1)
        count(f"{path}: repeated GNSS rows (same time and values) dropped")
    return np.delete(s, drop, axis=0)


def check_tum(a: np.ndarray, path: Path) -> np.ndarray:
    """Rows t tx ty tz qx qy qz qw: finite, times strictly increasing, quaternions of non-zero norm."""
    cols = ["t", "tx", "ty", "tz", "qx", "qy", "qz", "qw"]
    _check_finite_positions(a, cols, path, "pose", 1)
    dt = np.diff(a[:, 0])
    if np.any(dt <= 0):
        k = int(np.argmax(dt <= 0))
        raise InputError(path, f"pose {k + 2}: 't' = {a[k + 1, 0]:.6f} does not come after {a[k, 0]:.6f} "
                               f"(poses must be in strictly increasing time)")
    qn = np.linalg.norm(a[:, 4:8], axis=1)
    if np.any(qn < 1e-6):
        k = int(np.argmax(qn < 1e-6))
        raise InputError(path, f"pose {k + 1}: the quaternion 'qx qy qz qw' is zero (no rotation)")
    return a


#: frames this far outside the GNSS span still get a prior (the predictor carries the motion that long)
GNSS_SPAN_SLACK_S = 1.0


def frames_within_span(frames: list, gnss_t: np.ndarray, ref_t: np.ndarray | None, path: Path) -> list:
    """The frames inside the GNSS time span (give or take GNSS_SPAN_SLACK_S) and, where there is a reference,
    inside its span: outside it the score would compare with a clamped reference. Left-out frames are counted."""
    lo, hi = -np.inf, np.inf
    if len(gnss_t):
        lo, hi = float(gnss_t.min()) - GNSS_SPAN_SLACK_S, float(gnss_t.max()) + GNSS_SPAN_SLACK_S
    if ref_t is not None and len(ref_t):
        lo, hi = max(lo, float(ref_t.min()) - 1e-6), min(hi, float(ref_t.max()) + 1e-6)
    keep = [f for f in frames if lo <= f.t <= hi]
    for _ in range(len(frames) - len(keep)):
        count(f"{path}: frames outside the GNSS and reference time span left out")
    if frames and not keep:
        raise InputError(path, f"no frame lies within the GNSS and reference time span {lo:.3f} .. {hi:.3f} s")
    return keep


def check_image_size(frames: list, camera, camera_path: Path) -> None:
    """The first readable frame must have camera.json's size (the intrinsics belong to that size)."""
    for f in frames[:1]:
        if not Path(f.image).is_file():
            return
        from PIL import Image, UnidentifiedImageError

        try:
            with Image.open(f.image) as im:
                w, h = im.size
        except (UnidentifiedImageError, OSError):
            return  # the frame loop reports an unreadable image with its reason
        if (w, h) != (camera.width, camera.height):
            raise InputError(f.image, f"the image is {w} x {h} pixels but {camera_path.name} says 'width' x "
                                      f"'height' = {camera.width} x {camera.height}; scale the images or the "
                                      f"intrinsics")
