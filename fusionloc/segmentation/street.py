"""The shipped street segmentation: ``street.onnx`` (the per-pixel model of fusionloc.segmentation.train) or
``street_cnn.onnx`` (the small CNN of fusionloc.segmentation.train_cnn, ``matching.shipped_network = "cnn"``) at
low resolution, the sky kept where it reaches the top of the image, the class scores interpolated up.

The network sees the image at ``WORK_WIDTH`` px; the scores are upsampled bilinearly to at most ``REFINE_WIDTH``
px and the labels taken there, then enlarged to the image with nearest neighbour (the outline is smooth to a
pixel of the refine resolution).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from fusionloc.errors import InputError
from fusionloc.segmentation.labels import BUILDING, CLASSES, GROUND, OTHER, SKY, VEGETATION, VEHICLE, WORK_WIDTH
from fusionloc.segmentation.onnx_model import open_session
from fusionloc.segmentation.sky import grow_sky

MODEL_PATH = Path(__file__).with_name("street.onnx")
#: the shipped networks by their ``matching.shipped_network`` name
SHIPPED_MODELS = {"per_pixel": MODEL_PATH, "cnn": Path(__file__).with_name("street_cnn.onnx")}
#: width (px) at which the labels are taken from the interpolated scores
REFINE_WIDTH = 640
#: a sky region not touching the top border is kept only above this share of the image (sky seen through
#: gaps in trees or between buildings is open upwards; a bright wall or window is not)
ISOLATED_SKY_MIN_SHARE = 0.01


class Segmentation:
    """labels: (H,W) uint8 class index into CLASSES (sky 0, building 1, ground 2, vegetation 3, vehicle 4,
    other 5); method: what made it ("street.onnx", "onnx:<file>", "masks"); label_prob: the network's
    probability of each pixel's label (float, at the size the labels were taken, which may be smaller than
    theirs), None where no network gave one; given as a function of no arguments, it is computed when first
    read (a run's frames mostly never read it)."""

    __slots__ = ("labels", "method", "_label_prob")

    def __init__(self, labels: np.ndarray, method: str = "street.onnx",
                 label_prob: np.ndarray | Callable[[], np.ndarray] | None = None):
        self.labels, self.method, self._label_prob = labels, method, label_prob

    @property
    def label_prob(self) -> np.ndarray | None:
        if callable(self._label_prob):
            self._label_prob = self._label_prob()
        return self._label_prob

    def mask(self, cls: int) -> np.ndarray:
        return self.labels == cls

    @property
    def sky(self) -> np.ndarray:
        return self.labels == SKY

    @property
    def building(self) -> np.ndarray:
        return self.labels == BUILDING

    @property
    def ground(self) -> np.ndarray:
        return self.labels == GROUND

    @property
    def vegetation(self) -> np.ndarray:
        return self.labels == VEGETATION

    @property
    def vehicle(self) -> np.ndarray:
        return self.labels == VEHICLE

    @property
    def other(self) -> np.ndarray:
        return self.labels == OTHER


class StreetSegmenter:
    """The shipped model in one onnxruntime session (made once per process; single-threaded so that frames can
    run in parallel processes)."""

    def __init__(self, path: str | Path = MODEL_PATH, threads: int = 1, grow_sky: bool = True):
        self.path = Path(path)
        self.grow_sky = grow_sky
        if not self.path.is_file():
            raise InputError(self.path, "the shipped segmentation model is missing (reinstall fusionloc or "
                             "retrain it: python -m fusionloc.segmentation.train or .train_cnn)")
        self.session = open_session(self.path, threads)
        meta = self.session.get_modelmeta().custom_metadata_map
        self.work_width = int(meta.get("work_width", WORK_WIDTH))
        self.classes = tuple(json.loads(meta["classes"])) if "classes" in meta else CLASSES

    def scores(self, image: np.ndarray) -> np.ndarray:
        """(C, h, w) float32 class logits at the working width."""
        H, W = image.shape[:2]
        size = (self.work_width, max(8, round(H * self.work_width / W)))
        small = cv2.resize(image[..., :3], size, interpolation=cv2.INTER_AREA).astype(np.float32)
        return self.session.run(None, {"image": np.ascontiguousarray(small.transpose(2, 0, 1)[None])})[0][0]

    def __call__(self, image: np.ndarray) -> Segmentation:
        img = np.asarray(image)
        if img.ndim != 3 or img.shape[2] < 3 or img.shape[0] < 8 or img.shape[1] < 8:
            raise ValueError(f"segmentation needs an (H,W,3) RGB image, got {img.shape}")
        H, W = img.shape[:2]
        s = np.ascontiguousarray(self.scores(img).transpose(1, 2, 0))
        _close_isolated_sky(s)
        rw = min(W, REFINE_WIDTH)
        rh = max(8, round(H * rw / W))
        up = cv2.resize(s, (rw, rh), interpolation=cv2.INTER_LINEAR)
        labels = np.argmax(up, axis=2).astype(np.uint8)
        if self.grow_sky:
            _apply_grown_sky(img, s, up, labels)
        taken = labels

        def label_prob() -> np.ndarray:
            e = np.exp(up - up.max(axis=2, keepdims=True))
            prob = np.take_along_axis(e, taken[..., None].astype(np.intp), axis=2)[..., 0] / e.sum(axis=2)
            return prob.astype(np.float32)

        if (rh, rw) != (H, W):
            labels = cv2.resize(labels, (W, H), interpolation=cv2.INTER_NEAREST)
        return Segmentation(labels, self.path.name, label_prob)


def _close_isolated_sky(scores: np.ndarray) -> None:
    """Sky regions (of the working-resolution argmax) that neither touch the top border nor are large lose the
    sky class in place (scores: (h,w,C) logits)."""
    sky = (np.argmax(scores, axis=2) == SKY).astype(np.uint8)
    n, comp, stats, _ = cv2.connectedComponentsWithStats(sky, connectivity=8)
    if n <= 2:
        return
    keep = np.zeros(n, bool)
    keep[1:] = (stats[1:, cv2.CC_STAT_TOP] == 0) | (stats[1:, cv2.CC_STAT_AREA] >= ISOLATED_SKY_MIN_SHARE * sky.size)
    drop = (comp > 0) & ~keep[comp]
    scores[drop, SKY] = -1e9


def _apply_grown_sky(image: np.ndarray, scores: np.ndarray, up: np.ndarray, labels: np.ndarray) -> None:
    """Replace the sky of ``labels`` (at the size of ``up``, the upsampled (h,w,C) logits) in place by the sky
    grown from the network's confident sky (fusionloc.segmentation.sky); a pixel that loses the sky takes its
    next best class."""
    e = np.exp(scores - scores.max(axis=2, keepdims=True))
    grown = grow_sky(image, e[..., SKY] / e.sum(axis=2))
    if grown is None:
        return
    rh, rw = labels.shape
    sky = cv2.resize(grown.astype(np.float32), (rw, rh), interpolation=cv2.INTER_LINEAR) > 0.5
    lost = (labels == SKY) & ~sky
    if lost.any():
        rest = up[lost].copy()
        rest[:, SKY] = -np.inf
        labels[lost] = np.argmax(rest, axis=1)
    labels[sky] = SKY


_SEGMENTER: dict[str, StreetSegmenter] = {}


def segment_image(image: np.ndarray, *, model: str | Path | None = None) -> Segmentation:
    """Sky, building, ground, vegetation, vehicle and other of a street photo ((H,W,3) uint8 RGB) by the shipped
    model (or another file trained by fusionloc.segmentation.train_cnn or .train)."""
    key = str(model or MODEL_PATH)
    seg = _SEGMENTER.get(key)
    if seg is None:
        seg = _SEGMENTER[key] = StreetSegmenter(key)
    return seg(image)


__all__ = ["Segmentation", "StreetSegmenter", "segment_image", "SKY", "BUILDING", "GROUND", "VEGETATION",
           "VEHICLE", "OTHER"]
