"""Images made from a Render, for matching and for looking at.

- ``normal_image``: the paper's colouring, |n| * 255 per world axis (the absolute value, so that walls facing
  opposite ways are both visible), black where no surface was hit.
- ``semantic_image``: one colour per SurfaceClass (``fusionloc.viz.plots.CLASS_COLORS``), black sky.
- ``edge_image``: where a matcher should expect an image edge: the outline against the sky, boundaries between
  buildings and between classes, occlusion (depth) boundaries and creases between faces.
- ``building_mask``: pixels on a building (what a segmentation network calls "building").
"""

from __future__ import annotations

import numpy as np

from fusionloc.render.camera import Render
from fusionloc.types import NO_HIT_CLASS, SurfaceClass

#: classes that a segmentation network would call "building" (the CityGML building surfaces and window frames)
BUILDING_CLASSES = tuple(int(c) for c in SurfaceClass if int(c) < int(SurfaceClass.ROAD)) + (
    int(SurfaceClass.WINDOW_FRAME),)


def normal_image(render: Render) -> np.ndarray:
    """(H,W,3) uint8: |n_x|, |n_y|, |n_z| of the world-axis normal times 255; black where nothing was hit."""
    img = np.abs(render.normal) * 255.0
    img[~render.hit] = 0.0
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def _class_lut(sky: tuple[int, int, int] = (0, 0, 0)) -> np.ndarray:
    from fusionloc.viz.plots import CLASS_COLORS

    lut = np.full((256, 3), 160, np.uint8)
    for c, rgb in CLASS_COLORS.items():
        lut[int(c)] = rgb
    lut[NO_HIT_CLASS] = sky
    return lut


def semantic_image(render: Render, sky: tuple[int, int, int] = (0, 0, 0)) -> np.ndarray:
    """(H,W,3) uint8 class colours (CLASS_COLORS), ``sky`` where nothing was hit."""
    return _class_lut(sky)[render.surface_class]


def building_mask(render: Render) -> np.ndarray:
    """(H,W) bool: the pixel sees a building surface."""
    lut = np.zeros(256, bool)
    lut[list(BUILDING_CLASSES)] = True
    return lut[render.surface_class] & render.hit


def edge_image(render: Render, *, depth_rel: float = 0.02, crease_deg: float = 20.0,
               classes: bool = True) -> np.ndarray:
    """(H,W) bool edge pixels of the virtual image, one pixel wide, on the nearer side of each boundary.

    Two neighbouring pixels (right or down) are separated by an edge where
    - one sees the model and the other the sky, or they see different buildings, or (``classes``) classes;
    - depth: the neighbour's point lies off this pixel's plane by more than ``depth_rel`` x depth (an occlusion
      boundary; measured off the plane, not as a depth difference, so that a wall seen at a grazing angle,
      whose depth changes fast from pixel to pixel, is not an edge everywhere);
    - crease: the face normals differ by more than ``crease_deg`` (the sign of a normal is ignored, because
      the winding of city-model polygons is not reliable).
    The edge pixel is the one nearer the camera (the sky counts as infinitely far), so that lifting an edge
    pixel to 3D lands on the occluding surface.
    """
    H, W = render.hit.shape
    n_px = H * W
    hit = render.hit.reshape(n_px)
    depth = np.where(hit, render.depth.reshape(n_px), np.inf).astype(np.float32)
    # components as contiguous float32 rows (structure of arrays: fast elementwise dot products); points
    # relative to the camera, so that neighbour differences stay exact to well under 1 mm
    xyz = np.empty((3, n_px), np.float32)
    nrm = np.empty((3, n_px), np.float32)
    for k in range(3):
        np.subtract(render.xyz[..., k].reshape(n_px), render.T_world_cam[k, 3], out=xyz[k], casting="same_kind")
        nrm[k] = render.normal[..., k].reshape(n_px)
    lab = render.building.reshape(n_px).astype(np.int64)
    if classes:
        lab = lab * 256 + render.surface_class.reshape(n_px)
    cos_crease = np.float32(np.cos(np.radians(crease_deg)))
    edge = np.zeros(n_px, bool)

    def dot(p, q):
        return p[0] * q[0] + p[1] * q[1] + p[2] * q[2]

    # neighbours in the flattened image: +1 (right; not across a row end) and +W (down); contiguous slices
    for step in (1, W):
        m = n_px - step
        a, b = slice(0, m), slice(step, n_px)
        ha, hb = hit[a], hit[b]
        both = ha & hb
        e = (ha != hb) | (both & (lab[a] != lab[b]))
        dx = xyz[:, b] - xyz[:, a]
        na, nb = nrm[:, a], nrm[:, b]
        off = np.maximum(np.abs(dot(na, dx)), np.abs(dot(nb, dx)))
        with np.errstate(invalid="ignore"):
            e |= both & (off > depth_rel * np.minimum(depth[a], depth[b]))
            e |= both & (np.abs(dot(na, nb)) < cos_crease)
        if step == 1:
            e[W - 1::W] = False  # the last pixel of a row and the first of the next are not neighbours
        a_near = depth[a] <= depth[b]
        edge[a] |= e & a_near
        edge[b] |= e & ~a_near
    return edge.reshape(H, W)
