"""Sky, building, ground, vegetation and vehicles of real street images, computed by fusionloc itself.

``segment_image(image)`` runs the shipped model (``street.onnx``, per-pixel MLPs trained on CamVid by
``python -m fusionloc.segmentation.train``; ``street_cnn.onnx``, a small CNN by ``.train_cnn``, is the
``matching.shipped_network = "cnn"`` option); a user's own ONNX network runs through ``OnnxSegmenter``
(``matching.segmentation_model``) and given mask files take precedence over both.  The names load lazily, so
that the training script can set its thread limits before numpy loads.
"""

from __future__ import annotations

import importlib

_NAMES = {
    "labels": ("BUILDING", "CLASSES", "GROUND", "OTHER", "PALETTE", "SKY", "VEGETATION", "VEHICLE", "WORK_WIDTH",
               "VIEW_COLOURS", "overlay"),
    "street": ("Segmentation", "StreetSegmenter", "segment_image"),
    "onnx_model": ("OnnxSegmenter", "segment_buildings"),
    "refine": ("band_from_prior", "refine_with_model", "render_prior"),
}
_WHERE = {name: mod for mod, names in _NAMES.items() for name in names}
__all__ = sorted(_WHERE)


def __getattr__(name: str):
    if name in _WHERE:
        return getattr(importlib.import_module(f"fusionloc.segmentation.{_WHERE[name]}"), name)
    raise AttributeError(f"module 'fusionloc.segmentation' has no attribute {name!r}")
