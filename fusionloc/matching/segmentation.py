"""Moved to fusionloc.segmentation.onnx_model; this name stays for the code that imports it from here."""

from fusionloc.segmentation.onnx_model import IMAGENET_MEAN, IMAGENET_STD, OnnxSegmenter, segment_buildings

__all__ = ["IMAGENET_MEAN", "IMAGENET_STD", "OnnxSegmenter", "segment_buildings"]
