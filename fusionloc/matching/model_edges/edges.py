"""The model's edges in a render: silhouette against the sky, depth discontinuities, creases and opening
outlines, marked per pixel and sampled evenly, each lifted to 3D through ``render.xyz``."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from fusionloc.matching.model_edges.config import ModelEdgesConfig
from fusionloc.types import SurfaceClass

KIND_CODES = {"silhouette": 0, "depth": 1, "crease": 2, "openings": 3}
_OPENING_CLASSES = (int(SurfaceClass.WINDOW), int(SurfaceClass.DOOR))


@dataclass
class ModelEdges:
    """Edge samples of one render.  xyz (N,3) world; theta (N,) edge-normal angle in [0, pi) in the image;
    kind (N,) KIND_CODES; cls (N,) surface class; uv (N,2) render pixel; spacing_px: the sampling spacing in
    full-image pixels; n_edge_px: edge pixels before subsampling."""

    xyz: np.ndarray
    theta: np.ndarray
    kind: np.ndarray
    cls: np.ndarray
    uv: np.ndarray
    spacing_px: float
    n_edge_px: int


def edge_structure_tensor(edge: np.ndarray, sigma: float = 1.5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(jxx, jyy, jxy): the smoothed structure tensor of a binary edge map, (H,W) float32 each."""
    e = cv2.GaussianBlur(edge.astype(np.float32), (0, 0), sigma)
    gx = cv2.Sobel(e, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(e, cv2.CV_32F, 0, 1, ksize=3)
    return (cv2.GaussianBlur(gx * gx, (0, 0), sigma), cv2.GaussianBlur(gy * gy, (0, 0), sigma),
            cv2.GaussianBlur(gx * gy, (0, 0), sigma))


def normal_angle_at(tensor: tuple[np.ndarray, np.ndarray, np.ndarray], v, u) -> np.ndarray:
    """Angle in [0, pi) of the edge normal at pixels (v, u) (or at every pixel: v = u = slice(None)) from
    ``edge_structure_tensor``: the arctangent only where it is read, most of a render's cost otherwise."""
    jxx, jyy, jxy = (j[v, u] for j in tensor)
    return np.mod(0.5 * np.arctan2(2 * jxy, jxx - jyy), np.pi)


def edge_normal_angle(edge: np.ndarray, sigma: float = 1.5) -> np.ndarray:
    """Angle in [0, pi) of the normal of the edge lines in a binary edge map (structure tensor), every pixel."""
    return normal_angle_at(edge_structure_tensor(edge, sigma), slice(None), slice(None))


def model_edge_maps(render, cfg: ModelEdgesConfig) -> np.ndarray:
    """(H,W) int8 edge kind per render pixel (-1 = no edge), marked on the nearer / model side of the edge."""
    hit = render.hit
    depth = np.where(hit, render.depth, np.float32(1e9)).astype(np.float32)
    nrm = [np.ascontiguousarray(render.normal[..., k], dtype=np.float32) for k in range(3)]
    cls = render.surface_class
    H, W = hit.shape
    kind = np.full((H, W), -1, np.int8)
    cos_c = np.float32(np.cos(np.deg2rad(cfg.crease_angle_deg)))
    rel = np.float32(cfg.depth_jump_rel)
    skyline = cfg.skyline_edges is True  # the silhouette against the sky only: no bottom outline
    want = {"silhouette"} if skyline else set(cfg.edge_kinds)
    is_open = np.isin(cls, _OPENING_CLASSES)
    for axis in (0, 1):  # compare each pixel with its neighbour below / to the right
        a = (slice(0, -1), slice(None)) if axis == 0 else (slice(None), slice(0, -1))
        b = (slice(1, None), slice(None)) if axis == 0 else (slice(None), slice(1, None))
        ha, hb = hit[a], hit[b]
        da, db = depth[a], depth[b]
        both = ha & hb
        dmin = np.minimum(da, db)
        jump = both & (np.abs(da - db) > rel * dmin)
        # a grazing plane has large depth steps too: a true jump leaves the neighbour off the near plane
        ja = np.nonzero(jump)
        if len(ja[0]):
            ia = (ja[0], ja[1])
            ib = (ja[0] + (axis == 0), ja[1] + (axis == 1))
            dX = render.xyz_at(*ib) - render.xyz_at(*ia)
            off_a = np.abs(np.sum(render.normal[ia] * dX, axis=-1))
            off_b = np.abs(np.sum(render.normal[ib] * dX, axis=-1))
            keep = np.minimum(off_a, off_b) > 0.5 * cfg.depth_jump_rel * dmin[ia]
            jump[ia[0][~keep], ia[1][~keep]] = False
        a_near = da <= db
        marks = []
        if "silhouette" in want:
            # axis 0, a hit above a miss: the model's bottom outline (facade on the ground), in photos mostly
            # hidden by cars, kerbs and people; left out unless bottom_outlines
            below = (ha & ~hb) if (axis == 1 or (cfg.bottom_outlines and not skyline)) else np.zeros_like(ha)
            marks.append((below, hb & ~ha, 0))
        if "depth" in want:
            marks.append((jump & a_near, jump & ~a_near, 1))
        if "crease" in want:
            dot = nrm[0][a] * nrm[0][b] + nrm[1][a] * nrm[1][b] + nrm[2][a] * nrm[2][b]
            cr = both & ~jump & (dot < cos_c)
            marks.append((cr & a_near, cr & ~a_near, 2))
        if "openings" in want:
            op = both & ~jump & (is_open[a] != is_open[b])
            marks.append((op & is_open[a], op & is_open[b], 3))
        for ma, mb, code in marks:
            ka, kb = kind[a], kind[b]  # views
            ka[ma & (ka < 0)] = code
            kb[mb & (kb < 0)] = code
    kind[~hit] = -1
    kind[depth > cfg.max_depth_m] = -1
    return kind


class RenderEdges:
    """The model edge map of one render (computed once), sampled per set of edge kinds."""

    def __init__(self, render, cfg: ModelEdgesConfig, full_width: int):
        self.render, self.cfg = render, cfg
        self.kind = model_edge_maps(render, cfg)
        self._tensor = edge_structure_tensor(self.kind >= 0)  # the normals are read at the samples only
        self.scale = full_width / render.hit.shape[1]
        self.n_edge_px = int((self.kind >= 0).sum())

    def sets(self, coarse_kinds: tuple[str, ...]) -> tuple[ModelEdges, ModelEdges, ModelEdges]:
        """The samples the levels use: (all kinds: the finest level, coarse_kinds: coarser levels, silhouette:
        mask-only levels)."""
        return self.sample(), self.sample(coarse_kinds), self.sample(("silhouette",))

    def sample(self, kinds: tuple[str, ...] | None = None, max_points: int | None = None) -> ModelEdges:
        """Edge samples of the given kinds (None: all), one per grid cell, at most ~max_points."""
        kind = self.kind
        edge = kind >= 0 if kinds is None else np.isin(kind, [KIND_CODES[k] for k in kinds])
        v, u = np.nonzero(edge)
        n_edge = len(u)
        max_points = max_points or self.cfg.max_points
        cell = max(1, int(np.ceil(n_edge / max_points)))
        if cell > 1 and n_edge:
            # one sample per grid cell (spatially even); a seeded shuffle picks which
            order = np.random.default_rng(0).permutation(n_edge)
            key = (v[order] // cell) * (kind.shape[1] // cell + 1) + u[order] // cell
            _, first = np.unique(key, return_index=True)
            sel = order[first]
            if len(sel) > max_points:
                sel = np.sort(np.random.default_rng(1).choice(sel, max_points, replace=False))
            u, v = u[sel], v[sel]
        r = self.render
        theta = normal_angle_at(self._tensor, v, u).astype(np.float64)
        return ModelEdges(xyz=r.xyz_at(v, u).astype(np.float64), theta=theta,
                          kind=kind[v, u].astype(np.int8), cls=r.surface_class[v, u].astype(np.uint8),
                          uv=(np.column_stack([u, v]) + 0.5) * self.scale - 0.5,
                          spacing_px=float(cell * self.scale), n_edge_px=int(n_edge))


def sample_model_edges(render, cfg: ModelEdgesConfig, full_width: int, kinds: tuple[str, ...] | None = None,
                       max_points: int | None = None) -> ModelEdges:
    """Edge samples of ``render`` (see RenderEdges.sample)."""
    return RenderEdges(render, cfg, full_width).sample(kinds, max_points)
