"""The focal length refined across a drive against the city model (phone EXIF focal lengths are a few per cent
off): per-view self-calibration in ``frame``, the drive-wide combination and the run's hook in ``refine``.
Only the config is imported eagerly (the configuration imports it); the rest on first use."""

from fusionloc.focal.config import FocalConfig

_LAZY = {"View": "frame", "calibrate_views": "frame", "focal_jacobian": "frame", "with_focal_scale": "frame",
         "profile_focal": "profile", "FocalResult": "refine", "estimate": "refine", "intrinsics_source": "refine",
         "refine_run_focal": "refine"}

__all__ = ["FocalConfig", *_LAZY]


def __getattr__(name):  # PEP 562
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f"fusionloc.focal.{_LAZY[name]}"), name)
    raise AttributeError(name)
