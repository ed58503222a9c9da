"""The sky grown from the network's confident sky: it recovers the pale sky near the horizon that the network
was unsure of, stops at a roofline, and drops a textured facade that the network took for sky."""

from __future__ import annotations

import numpy as np

from fusionloc.segmentation.sky import SKY_WORK_WIDTH, grow_sky


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / (a | b).sum())


def _street(seed: int = 0):
    """(H,W,3) photo: a sky from blue to pale at its horizon row 150, a beige facade with a window grid on the
    left up to row 40, a smooth white wall on the right up to row 80; its true sky."""
    H, W = 240, 320
    rng = np.random.default_rng(seed)
    rows = np.linspace(0.0, 1.0, 150)[:, None, None]
    img = np.zeros((H, W, 3))
    img[:150] = np.array([90, 150, 230]) * (1 - rows) + np.array([215, 225, 240]) * rows  # paler downwards
    img[150:] = (100, 100, 105)  # the street
    sky = np.zeros((H, W), bool)
    sky[:150] = True
    img[40:150, :110] = (200, 180, 140)
    sky[40:150, :110] = False
    for y in range(50, 140, 14):  # windows
        for x in range(8, 100, 16):
            img[y:y + 8, x:x + 8] = (60, 70, 80)
    img[80:150, 230:] = (245, 245, 240)
    sky[80:150, 230:] = False
    img = np.clip(img + rng.normal(0, 3, img.shape), 0, 255).astype(np.uint8)
    return img, sky


def test_grows_the_pale_sky_and_stops_at_the_walls():
    img, sky = _street()
    p = np.where(sky, 0.3, 0.05)
    p[:60, 120:220] = 0.97  # the network is sure only of the blue sky high up
    p[45:100, 10:100] = 0.95  # and wrong on the facade with windows
    grown = grow_sky(img, p)
    assert grown is not None and grown.shape == (240, SKY_WORK_WIDTH)
    assert _iou(grown, sky) > 0.95, _iou(grown, sky)
    assert not grown[60:140, 10:100].any()  # the facade the network took for sky
    assert grown[100:145, 120:220].mean() > 0.98  # the pale sky near the horizon


def test_without_confident_sky_nothing_is_grown():
    img, _ = _street()
    assert grow_sky(img, np.full(img.shape[:2], 0.5)) is None
