"""Polygon (exterior + interior rings, 3D) -> triangles.

City-model polygons are planar only up to measurement noise, and LoD3 walls carry interior rings where windows
and doors sit.  We fit the best plane (SVD of the ring points), project the rings into it, run earcut on the 2D
rings (holes included) and keep the original 3D corners, so nothing moves.  Triangles are wound like the exterior
ring (counter-clockwise seen from outside in GML).
"""

from __future__ import annotations

from dataclasses import dataclass

import mapbox_earcut
import numpy as np

#: a ring whose area is below this (m^2) or a polygon whose plane fit is this flat (m) is degenerate
MIN_AREA_M2 = 1e-8


@dataclass
class TriangulationStats:
    """Counts of polygons seen, skipped as degenerate, and triangles made."""

    polygons: int = 0
    degenerate: int = 0
    triangles: int = 0

    def add(self, other: TriangulationStats) -> None:
        self.polygons += other.polygons
        self.degenerate += other.degenerate
        self.triangles += other.triangles


def clean_ring(ring: np.ndarray) -> np.ndarray:
    """Drop the closing point and consecutive duplicates (GML rings repeat the first point at the end)."""
    ring = np.asarray(ring, dtype=np.float64).reshape(-1, 3)
    if len(ring) < 2:
        return ring
    prev = np.concatenate((ring[-1:], ring[:-1]))
    d = np.abs(ring - prev).max(axis=1) > 1e-9  # differs from its predecessor (cyclic)
    if d.all():
        return ring
    d[0] = True
    ring = ring[d]
    while len(ring) > 1 and np.abs(ring[-1] - ring[0]).max() <= 1e-9:
        ring = ring[:-1]
    return ring


def newell_normal(ring: np.ndarray) -> np.ndarray:
    """Newell's vector: its direction is the ring's normal (right-hand rule), its length twice the area."""
    r = np.asarray(ring, np.float64)
    r = r - r.mean(axis=0)  # centre first: big UTM coordinates would cost precision
    n = np.concatenate((r[1:], r[:1]))
    x, y, z = r.T
    xn, yn, zn = n.T
    return np.array([(y * zn - z * yn).sum(), (z * xn - x * zn).sum(), (x * yn - y * xn).sum()])


def ring_area(ring: np.ndarray) -> float:
    """Area of a (near-)planar 3D ring."""
    return 0.5 * float(np.linalg.norm(newell_normal(clean_ring(ring))))


def polygon_area(exterior: np.ndarray, interiors=()) -> float:
    """Area of a polygon with holes: exterior area minus the hole areas."""
    return ring_area(exterior) - sum(ring_area(h) for h in interiors)


def triangulate_polygon(exterior: np.ndarray, interiors=()) -> tuple[np.ndarray, np.ndarray] | None:
    """Triangulate one polygon.

    Returns (vertices (V,3) float64, triangles (T,3) int32 indices into vertices), or None when the polygon is
    degenerate (fewer than 3 distinct points, no area, or earcut finds no triangle).
    """
    ext = clean_ring(exterior)
    if len(ext) < 3:
        return None
    holes = [h for h in (clean_ring(r) for r in interiors) if len(h) >= 3]
    normal = newell_normal(ext)
    nlen = np.linalg.norm(normal)
    if not np.isfinite(nlen) or 0.5 * nlen < MIN_AREA_M2:
        return None
    normal = normal / nlen
    pts = np.concatenate([ext, *holes]) if holes else ext
    centre = ext.mean(axis=0)
    # best-fit plane of the exterior ring; its normal is the smallest singular vector
    _, _, vt = np.linalg.svd(ext - centre, full_matrices=False)
    if len(vt) < 3:
        return None
    n_fit = vt[2]
    if np.dot(n_fit, normal) < 0:
        n_fit = -n_fit
    # the in-plane axes with (u, v, n_fit) right-handed, so the exterior keeps its winding in 2D
    u = vt[0]
    v = np.array([n_fit[1] * u[2] - n_fit[2] * u[1], n_fit[2] * u[0] - n_fit[0] * u[2],
                  n_fit[0] * u[1] - n_fit[1] * u[0]])
    local = pts - centre
    xy = np.column_stack([local @ u, local @ v])
    ends = np.cumsum([len(ext)] + [len(h) for h in holes]).astype(np.uint32)
    idx = mapbox_earcut.triangulate_float64(np.ascontiguousarray(xy), ends)
    if len(idx) == 0:
        return None
    tris = np.asarray(idx, dtype=np.int64).reshape(-1, 3)
    # earcut's output winding is not specified: orient every triangle like the exterior ring
    a, b, c = xy[tris[:, 0]], xy[tris[:, 1]], xy[tris[:, 2]]
    cross = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    flip = cross < 0
    tris[flip] = tris[flip][:, [0, 2, 1]]
    tris = tris[np.abs(cross) > 0]
    if len(tris) == 0:
        return None
    return pts, tris.astype(np.int32)


def triangulated_area(vertices: np.ndarray, triangles: np.ndarray) -> float:
    tv = vertices[triangles]
    return 0.5 * float(np.linalg.norm(np.cross(tv[:, 1] - tv[:, 0], tv[:, 2] - tv[:, 0]), axis=1).sum())
