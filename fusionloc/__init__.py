"""fusionloc: camera localisation against semantic 3D city models, fused with GNSS."""

__version__ = "0.1.0"
