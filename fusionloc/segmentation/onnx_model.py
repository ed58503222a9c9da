"""Building segmentation by an ONNX model (the paper used a SegFormer; any semantic-segmentation network exported
to ONNX works).

Contract of the model: one input, float32 NCHW (1, 3, h, w) RGB; scaled by ``MatchingConfig.segmentation_normalize``
(``imagenet``: (rgb/255 - mean) / std with mean (0.485, 0.456, 0.406), std (0.229, 0.224, 0.225); ``unit``: rgb/255;
``none``: 0-255).  The image is resized to ``segmentation_input_size`` (width, height) when given, else fed at its
own size.  Output: class scores (1, C, h', w') -> argmax over C, or labels (1, h', w') / (h', w') already; pixels
whose class is ``segmentation_building_class`` (2 = building in the Cityscapes train-id order) are building.  The
result is resized back to the image with nearest-neighbour.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from fusionloc.errors import ConfigError, InputError

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)


def open_session(path: Path, threads: int):
    """An onnxruntime CPU session on ``path`` with ``threads`` intra-op threads; a file it cannot load ends in
    one line naming it."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    try:
        return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own exception types
        raise InputError(path, f"cannot load the ONNX model ({e})") from None


class OnnxSegmenter:
    """Callable: (H,W,3) uint8 RGB -> (H,W) bool building mask.  The session is made once per model."""

    def __init__(self, model_path: str | Path, building_class: int = 2,
                 input_size: tuple[int, int] | None = None, normalize: str = "imagenet", threads: int = 1):
        self.path = Path(model_path)
        if not self.path.is_file():
            raise ConfigError(f"matching.segmentation_model: file not found: {self.path}")
        if normalize not in ("imagenet", "unit", "none"):
            raise ConfigError(f"matching.segmentation_normalize: {normalize!r} (allowed: imagenet, unit, none)")
        self.session = open_session(self.path, threads)
        self.input_name = self.session.get_inputs()[0].name
        self.building_class = int(building_class)
        self.input_size = tuple(input_size) if input_size else None
        self.normalize = normalize

    @classmethod
    def from_config(cls, cfg) -> OnnxSegmenter:
        return cls(cfg.segmentation_model, cfg.segmentation_building_class, cfg.segmentation_input_size,
                   cfg.segmentation_normalize)

    def preprocess(self, image: np.ndarray) -> np.ndarray:
        img = np.asarray(image)
        if img.ndim != 3 or img.shape[2] < 3:
            raise ValueError(f"segmentation needs an (H,W,3) RGB image, got {img.shape}")
        img = img[..., :3]
        if self.input_size is not None and (img.shape[1], img.shape[0]) != self.input_size:
            img = cv2.resize(img, self.input_size, interpolation=cv2.INTER_AREA)
        x = img.astype(np.float32)
        if self.normalize != "none":
            x /= 255.0
        if self.normalize == "imagenet":
            x = (x - IMAGENET_MEAN) / IMAGENET_STD
        return np.ascontiguousarray(x.transpose(2, 0, 1)[None])

    def __call__(self, image: np.ndarray) -> np.ndarray:
        H, W = np.asarray(image).shape[:2]
        out = self.session.run(None, {self.input_name: self.preprocess(image)})[0]
        out = np.asarray(out)
        if out.ndim == 4:
            labels = np.argmax(out[0], axis=0) if out.shape[1] > 1 else (out[0, 0] > 0).astype(int)
        elif out.ndim == 3:
            labels = out[0]
        elif out.ndim == 2:
            labels = out
        else:
            raise InputError(self.path, f"unexpected model output shape {out.shape}")
        m = (labels == self.building_class).astype(np.uint8)
        if m.shape != (H, W):
            m = cv2.resize(m, (W, H), interpolation=cv2.INTER_NEAREST)
        return m.astype(bool)


_CACHE: dict[tuple, OnnxSegmenter] = {}


def segment_buildings(image: np.ndarray, cfg) -> np.ndarray:
    """The building mask of ``image`` by the model in ``cfg.segmentation_model`` (a MatchingConfig)."""
    key = (cfg.segmentation_model, cfg.segmentation_building_class, cfg.segmentation_input_size,
           cfg.segmentation_normalize)
    seg = _CACHE.get(key)
    if seg is None:
        seg = _CACHE[key] = OnnxSegmenter.from_config(cfg)
    return seg(image)
