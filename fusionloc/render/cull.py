"""Culling a city model to the part a drive can see: fewer triangles, a faster scene, less memory."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from fusionloc.types import SemanticMesh


def _densify(xy: np.ndarray, step: float) -> np.ndarray:
    """The track polyline resampled so that no two consecutive points are more than ``step`` apart."""
    if len(xy) < 2:
        return xy
    out = [xy[:1]]
    for p, q in zip(xy[:-1], xy[1:]):
        k = max(int(np.ceil(np.linalg.norm(q - p) / step)), 1)
        s = np.arange(1, k + 1)[:, None] / k
        out.append(p + (q - p) * s)
    return np.concatenate(out)


def cull_near(mesh: SemanticMesh, positions: np.ndarray, radius_m: float) -> SemanticMesh:
    """The triangles with any corner or the centroid within ``radius_m`` (horizontally) of the track.

    positions: (N,3) or (N,2) track points in the mesh's local frame, in driving order (the polyline between
    them counts, so sparse fixes do not leave gaps).
    """
    pos = np.asarray(positions, float).reshape(-1, np.shape(positions)[-1])[:, :2]
    if mesh.n_triangles == 0 or len(pos) == 0:
        return mesh.select(np.zeros(mesh.n_triangles, bool))
    track = _densify(pos, max(radius_m / 8.0, 0.5))
    tree = cKDTree(track)
    vert_near = np.isfinite(tree.query(mesh.vertices[:, :2], distance_upper_bound=radius_m)[0])
    keep = vert_near[mesh.triangles].any(axis=1)
    rest = ~keep
    if rest.any():
        centroid = mesh.vertices[mesh.triangles[rest]].mean(axis=1)[:, :2]
        keep[rest] = np.isfinite(tree.query(centroid, distance_upper_bound=radius_m)[0])
    return mesh.select(keep)
