"""Building masks of real images from files: binary (0/255 or 0/1) or the Cityscapes colour palette.

Route 3 ships both kinds (``masks-buildings``: 8-bit 0/255; ``masks-cityscapes``: RGB palette where building is
(70, 70, 70)).  The kind is recognised from the pixels, so a drive's ``mask`` column may point at either.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fusionloc.errors import InputError

#: Cityscapes palette colours of the "building" and "sky" classes
CITYSCAPES_BUILDING_RGB = (70, 70, 70)
CITYSCAPES_SKY_RGB = (70, 130, 180)


def _near_binary(a: np.ndarray, tol: int = 16, frac: float = 0.97) -> bool:
    a = a.astype(np.int16)
    return bool(np.mean((a <= tol) | (a >= 255 - tol)) >= frac)


def _read_pixels(path: Path) -> np.ndarray:
    """The pixels of a mask file (a palette image as RGB); InputError naming the file if it cannot be read."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            return np.asarray(im.convert("RGB") if im.mode == "P" else im)
    except FileNotFoundError:
        raise InputError(path, "mask file not found") from None
    except (UnidentifiedImageError, OSError) as e:
        raise InputError(path, f"cannot read the mask image ({e})") from None


def read_building_mask(path: str | Path, shape: tuple[int, int] | None = None, *, tol: int = 12) -> np.ndarray:
    """(H,W) bool building mask from an image file.

    - one channel (or RGB with R = G = B), values 0/1 or near 0/255 (JPEG noise allowed): binary, > half is building;
    - colour: the Cityscapes palette, building where every channel is within ``tol`` of (70, 70, 70);
    ``shape`` (H, W), when given, must match.  Unreadable or ambiguous files raise InputError.
    """
    path = Path(path)
    a = _read_pixels(path)
    if a.dtype == bool:
        m = a if a.ndim == 2 else a[..., 0]
    else:
        if a.dtype != np.uint8:
            a = a.astype(np.float64)
            a = np.clip(a * (255.0 / a.max()) if a.max() > 255 else a, 0, 255).astype(np.uint8)
        if a.ndim == 3:
            a = a[..., :3]
            if a.shape[2] == 1 or (np.array_equal(a[..., 0], a[..., 1]) and np.array_equal(a[..., 1], a[..., 2])
                                   and not _has_building_grey(a[..., 0], tol)):
                a = a[..., 0]
        if a.ndim == 2:
            if a.max() <= 1:
                m = a > 0
            elif _near_binary(a):
                m = a >= 128
            else:
                raise InputError(path, "single-channel mask is neither binary (0/255, 0/1) nor a colour palette; "
                                 "label-id images are not supported, convert them to 0/255")
        else:
            d = np.abs(a.astype(np.int16) - np.array(CITYSCAPES_BUILDING_RGB, np.int16))
            m = np.all(d <= tol, axis=2)
    if shape is not None and m.shape != tuple(shape):
        raise InputError(path, f"mask is {m.shape[1]}x{m.shape[0]} but the image is {shape[1]}x{shape[0]}")
    return np.ascontiguousarray(m, bool)


def read_sky_mask(path: str | Path | None, *, tol: int = 12) -> np.ndarray | None:
    """(H,W) bool sky mask from a Cityscapes-palette mask file; None for a binary building mask (it does not
    tell sky from trees and cars) or no file.  Unreadable files raise InputError (as read_building_mask)."""
    if path is None:
        return None
    a = _read_pixels(Path(path))
    if a.ndim != 3 or a.shape[2] < 3 or np.array_equal(a[..., 0], a[..., 2]):  # grey: a binary mask
        return None
    d = np.abs(a[..., :3].astype(np.int16) - np.array(CITYSCAPES_SKY_RGB, np.int16))
    return np.ascontiguousarray(np.all(d <= tol, axis=2))


def _has_building_grey(grey: np.ndarray, tol: int) -> bool:
    """An all-grey RGB image that is not binary but has (70,70,70) pixels is a palette image (e.g. only
    building, road-free crops); one that is near-binary is a binary mask saved as RGB."""
    return not _near_binary(grey) and bool(np.any(np.abs(grey.astype(np.int16) - 70) <= tol))
