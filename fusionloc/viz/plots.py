"""Colours shared by the rerun recording and the report, and image overlays drawn with numpy.

Pixel convention (as everywhere in fusionloc): OpenCV, origin at the centre of the top-left pixel,
u to the right, v down.  Overlays are drawn with numpy only (no OpenCV) and written with matplotlib.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fusionloc.types import SurfaceClass

#: RGB colour per semantic class, used for the rerun mesh and the report's footprints
CLASS_COLORS: dict[int, tuple[int, int, int]] = {
    SurfaceClass.OTHER: (160, 160, 160),
    SurfaceClass.WALL: (230, 220, 200),
    SurfaceClass.ROOF: (200, 60, 50),
    SurfaceClass.GROUND: (120, 110, 100),
    SurfaceClass.CLOSURE: (180, 180, 230),
    SurfaceClass.OUTER_CEILING: (190, 170, 140),
    SurfaceClass.OUTER_FLOOR: (150, 130, 110),
    SurfaceClass.WINDOW: (70, 140, 230),
    SurfaceClass.DOOR: (140, 80, 30),
    SurfaceClass.INSTALLATION: (240, 170, 40),
    SurfaceClass.ROAD: (80, 80, 80),
    SurfaceClass.SIDEWALK: (170, 150, 170),
    SurfaceClass.VEHICLE: (20, 20, 160),
    SurfaceClass.VEGETATION: (60, 150, 50),
    SurfaceClass.POLE: (200, 200, 60),
    SurfaceClass.FURNITURE: (120, 60, 140),
    SurfaceClass.WINDOW_FRAME: (240, 240, 240),
    SurfaceClass.TERRAIN: (140, 170, 90),
}

#: colour per estimator / trajectory name; anything else cycles through _EXTRA
ESTIMATOR_COLORS: dict[str, tuple[int, int, int]] = {
    "reference": (20, 20, 20),
    "gnss": (150, 150, 150),
    "ekf": (230, 130, 20),
    "isam2": (40, 110, 220),
    "batch": (210, 30, 40),
    "map": (40, 170, 80),
}
_EXTRA = [(140, 80, 200), (20, 170, 170), (200, 80, 160), (120, 120, 0)]


def class_colors(tri_class: np.ndarray) -> np.ndarray:
    """(T,) class codes -> (T,3) uint8 RGB."""
    lut = np.full((256, 3), 160, np.uint8)
    for c, rgb in CLASS_COLORS.items():
        lut[int(c)] = rgb
    return lut[np.asarray(tri_class, np.uint8)]


def estimator_color(name: str, as_float: bool = False):
    """A stable colour for a trajectory name (0-255 ints, or 0-1 floats for matplotlib)."""
    base = name.lower().split("_")[0]
    if base in ESTIMATOR_COLORS:
        rgb = ESTIMATOR_COLORS[base]
    else:
        rgb = _EXTRA[sum(map(ord, name)) % len(_EXTRA)]
    return tuple(c / 255.0 for c in rgb) if as_float else rgb


def _as_rgb(image: np.ndarray) -> np.ndarray:
    """Any (H,W) or (H,W,3|4) image (uint8, bool or float in [0,1]) -> (H,W,3) uint8 copy."""
    img = np.asarray(image)
    if img.dtype == bool:
        img = img.astype(np.uint8) * 255
    elif img.dtype != np.uint8:
        img = np.clip(np.nan_to_num(img.astype(float)) * (255.0 if img.max(initial=0) <= 1.0 else 1.0), 0, 255)
        img = img.astype(np.uint8)
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    return np.ascontiguousarray(img[:, :, :3]).copy()


def _stamp(img: np.ndarray, u: np.ndarray, v: np.ndarray, color, radius: int) -> None:
    """Paint filled discs of ``radius`` px at integer-rounded (u, v), clipped to the image."""
    h, w = img.shape[:2]
    u = np.rint(u).astype(int)
    v = np.rint(v).astype(int)
    color = np.asarray(color, np.uint8)
    per_point = color.ndim == 2
    for du in range(-radius, radius + 1):
        for dv in range(-radius, radius + 1):
            if du * du + dv * dv > radius * radius + radius:
                continue
            uu, vv = u + du, v + dv
            ok = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
            img[vv[ok], uu[ok]] = color[ok] if per_point else color


def _segment_pixels(p0: np.ndarray, p1: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sample points along segments (N,2)->(N,2) about one per pixel; returns u, v, segment index."""
    n = np.maximum(np.ceil(np.abs(p1 - p0).max(axis=1)), 1).astype(int)
    n = np.minimum(n, 4000)  # a segment far outside the image must not explode memory
    idx = np.repeat(np.arange(len(p0)), n + 1)
    s = np.concatenate([np.linspace(0.0, 1.0, k + 1) for k in n]) if len(n) else np.zeros(0)
    pts = p0[idx] + (p1[idx] - p0[idx]) * s[:, None]
    return pts[:, 0], pts[:, 1], idx


def draw_overlay(
    image: np.ndarray,
    uv_points: np.ndarray | None = None,
    *,
    colors: np.ndarray | tuple[int, int, int] = (255, 40, 40),
    radius: int = 2,
    segments: np.ndarray | None = None,
    segment_color: tuple[int, int, int] = (255, 230, 0),
    edges: np.ndarray | None = None,
    edge_color: tuple[int, int, int] = (0, 255, 255),
) -> np.ndarray:
    """The image (H,W,3 uint8) with edge pixels, line segments and points painted on it.

    uv_points: (N,2) px; colors: one RGB or (N,3) per point; segments: (M,2,2) px, e.g. a match's
    real pixel to its virtual pixel; edges: (H,W) bool/uint8 mask of edge pixels (e.g. model edges
    rendered at the estimated pose).  Non-finite coordinates are ignored.
    """
    img = _as_rgb(image)
    if edges is not None:
        e = np.asarray(edges)
        if e.shape[:2] == img.shape[:2]:
            img[e.astype(bool) if e.ndim == 2 else e[..., 0].astype(bool)] = edge_color
    if segments is not None and len(segments):
        seg = np.asarray(segments, float).reshape(-1, 2, 2)
        seg = seg[np.isfinite(seg).all(axis=(1, 2))]
        if len(seg):
            u, v, _ = _segment_pixels(seg[:, 0], seg[:, 1])
            _stamp(img, u, v, segment_color, 0)
    if uv_points is not None and len(uv_points):
        uv = np.asarray(uv_points, float).reshape(-1, 2)
        ok = np.isfinite(uv).all(axis=1)
        col = np.asarray(colors, np.uint8)
        if col.ndim == 2:
            col = col[ok]
        _stamp(img, uv[ok, 0], uv[ok, 1], col, radius)
    return img


def save_overlay(path: str | Path, image: np.ndarray, uv_points: np.ndarray | None = None, **kwargs) -> Path:
    """Draw :func:`draw_overlay` and write it as a PNG; returns the path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.image as mpimg

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    mpimg.imsave(path, draw_overlay(image, uv_points, **kwargs))
    return path


def save_matches(
    path: str | Path,
    image: np.ndarray,
    virtual_image: np.ndarray,
    uv: np.ndarray,
    uv_virtual: np.ndarray,
    inliers: np.ndarray | None = None,
    max_lines: int = 300,
) -> Path:
    """Real image (left) and virtual render (right) side by side with match lines; inliers green,
    outliers red.  Both images are brought to the real image's height."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.image as mpimg

    a = _as_rgb(image)
    b = _as_rgb(virtual_image)
    sy = a.shape[0] / b.shape[0]
    if b.shape[0] != a.shape[0]:  # nearest-neighbour resize, numpy only
        rows = np.minimum((np.arange(a.shape[0]) / sy).astype(int), b.shape[0] - 1)
        cols = np.minimum((np.arange(int(round(b.shape[1] * sy))) / sy).astype(int), b.shape[1] - 1)
        b = b[rows][:, cols]
    canvas = np.concatenate([a, b], axis=1)
    uv = np.asarray(uv, float).reshape(-1, 2)
    uvv = np.asarray(uv_virtual, float).reshape(-1, 2) * sy + [a.shape[1], 0.0]
    n = min(len(uv), len(uvv))
    inl = np.ones(n, bool) if inliers is None else np.asarray(inliers, bool)[:n]
    keep = np.arange(n)
    if n > max_lines:  # a readable picture, not a solid block of lines
        keep = np.random.default_rng(0).choice(n, max_lines, replace=False)
    col = np.where(inl[keep, None], [[40, 220, 60]], [[240, 40, 40]]).astype(np.uint8)
    for good in (False, True):  # inliers on top
        k = keep[inl[keep] == good]
        if len(k):
            u, v, idx = _segment_pixels(uv[k], uvv[k])
            _stamp(canvas, u, v, col[inl[keep] == good][idx], 0)
    canvas = draw_overlay(canvas, np.concatenate([uv[keep], uvv[keep]]), colors=np.concatenate([col, col]))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    mpimg.imsave(path, canvas)
    return path
