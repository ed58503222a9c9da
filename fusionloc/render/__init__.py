"""The virtual camera: ray casting a SemanticMesh into per-pixel depth, xyz, normals, ids and classes,
and the images made from it (normal colouring, semantic colouring, edges, building mask)."""

from fusionloc.render.camera import DeferredRender, Render, VirtualCamera, pixel_rays_cam
from fusionloc.render.cull import cull_near
from fusionloc.render.images import building_mask, edge_image, normal_image, semantic_image

__all__ = ["DeferredRender", "Render", "VirtualCamera", "pixel_rays_cam", "cull_near", "building_mask", "edge_image",
           "normal_image", "semantic_image"]
