"""``model_edges``: align the city model's edges at the prior pose to the real image's edges (6-DoF).

Why: the paper's matchers compare a textureless virtual image with a photo through ORB, which finds few and
unreliable matches.  What a city model does carry are *edges*: the skyline, building outlines, creases
between walls and roofs and, in LoD3, window and door outlines.  One frame goes through these steps
(``ModelEdgesMatcher.match``), each a module of this package:

1. ``pyramid``: the image's edges (Canny, near the building mask; the mask's outline against the sky counts
   too) on an image pyramid, with per-orientation distance transforms and nearest-edge labels;
2. ``fusionloc.matching.region_align``: with a building mask, a start pose inside the edges' basin from the
   model's silhouette against the segmentation;
3. ``edges``: the model's edge pixels of the render at the start (silhouette against the sky, depth
   discontinuities, creases, opening outlines), sampled evenly and lifted to 3D through ``render.xyz``;
4. ``search`` with ``cost``: robust oriented-chamfer point-to-edge-line distances minimised over the pose
   ``T_world_cam * Exp(delta)`` (delta = [w, v], right perturbation) by Levenberg-Marquardt, coarse to fine,
   re-rendering the model at the winner for fresh visibility;
5. ``matcher``: the final residuals, gates and a covariance from the normal matrix (scaled by sigma0^2 and
   inflated for the correlation of neighbouring edge samples), returned as a MatcherFix with the edge
   correspondences.

Pixel conventions: OpenCV, origin at the centre of the top-left pixel; a pyramid level's camera is
``CameraModel.scaled`` of the full image's camera.
"""

from importlib import import_module

#: public name -> the stage module that defines it (imported on first use: the settings are read by
#: fusionloc.config without the matcher's heavy imports)
_WHERE = {"EDGE_KINDS": "config", "ModelEdgesConfig": "config",
          "associate": "cost", "bins_for": "cost", "jacobian_uv": "cost", "project": "cost",
          "KIND_CODES": "edges", "ModelEdges": "edges", "RenderEdges": "edges", "edge_normal_angle": "edges",
          "model_edge_maps": "edges", "sample_model_edges": "edges",
          "ModelEdgesMatcher": "matcher",
          "EdgeLevel": "pyramid", "image_edge_level": "pyramid", "image_pyramid": "pyramid"}


def __getattr__(name):  # PEP 562
    if name in _WHERE:
        return getattr(import_module(f"{__name__}.{_WHERE[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = sorted(_WHERE)
