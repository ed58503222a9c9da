"""The virtual camera: ray casting a SemanticMesh into per-pixel depth, xyz, normals, ids and classes."""

from fusionloc.render.camera import Render, VirtualCamera, pixel_rays_cam

__all__ = ["Render", "VirtualCamera", "pixel_rays_cam"]
