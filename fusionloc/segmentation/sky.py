"""The sky grown from the network's confident sky through smooth pixels of the sky's colour.

The network sees the image at 160 px and knows the sky by its appearance in CamVid; the sky it misses (clouds,
the pale sky near the horizon) and the outline it blurs share what every sky has: it is smooth, it joins the
confident sky without an edge between, and its colour varies slowly with the row.  A pale facade beside the
sky is cut off by its roofline's edge.

    sky = grow_sky(image, p_sky)     # (h,w) bool at SKY_WORK_WIDTH px
"""

from __future__ import annotations

import cv2
import numpy as np

#: width (px) at which the sky is grown: outlines to a few pixels of a 1232 px frame, a few ms per frame
SKY_WORK_WIDTH = 320
#: the network's sky probability above which a pixel seeds the growth
SEED_PROBABILITY = 0.9
#: the network's sky probability under which a pixel is surely not sky (the growth never enters it)
REJECT_PROBABILITY = 0.02
#: a pixel is smooth where the luminance gradient (Lab L units per px, after a 1 px blur against sensor grain)
#: within its 3x3 neighbourhood stays under this: the sky's own shading changes by well under it, an edge
#: between the sky and a roof or a branch by several times more
SMOOTH_GRADIENT = 4.0
#: a pixel's colour is the sky's within this many robust sigmas of the row-wise sky colour fitted on the seeds
COLOUR_SIGMAS = 4.0
#: the smallest colour tolerance (Lab units), L then a and b: clouds and the haze near the horizon are whiter
#: than the blue they border
COLOUR_FLOOR = (24.0, 8.0, 10.0)
#: a smooth sky-coloured region on the top border is sky where the network's mean sky probability over it
#: reaches this (it only has to not rule the sky out: the colour and smoothness decide)
OPEN_TOP_PROBABILITY = 0.1
#: and where at least this share of it is open sky (a facade between its windows is open in patches only)
OPEN_TOP_SHARE = 0.5
#: px (at the working size) of the sky's outline that the smoothness test's blur and 3x3 window leave out
EDGE_PX = 2
#: a pixel is in open sky where at most this share of the pixels in its CLUTTER_WINDOW_PX box are not
#: smooth (a window grid, foliage or a tiled roof fill far more of it; an outline crossing the box less)
CLUTTER_SHARE = 0.2
CLUTTER_WINDOW_PX = 9
#: seeds needed to fit the sky's colour (px at the working size)
MIN_SEEDS = 200


def sky_colour_model(lab: np.ndarray, seeds: np.ndarray):
    """Per channel of ``lab`` ((h,w,3) float), the seeds' colour as a line in the row and its robust sigma."""
    ys, xs = np.nonzero(seeds)
    step = max(1, len(ys) // 4000)
    ys, xs = ys[::step], xs[::step]
    A = np.stack([np.ones(len(ys)), ys / lab.shape[0]], axis=1)
    coef, sigma = [], []
    for c in range(3):
        v = lab[ys, xs, c]
        k, *_ = np.linalg.lstsq(A, v, rcond=None)
        r = v - A @ k
        coef.append(k)
        sigma.append(1.4826 * float(np.median(np.abs(r - np.median(r)))))
    return np.array(coef), np.array(sigma)


def smooth_and_open(lab: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(smooth, open sky) (h,w) bool of ``lab`` ((h,w,3) float Lab at the working size): smooth where the
    luminance gradient stays under SMOOTH_GRADIENT in the 3x3 neighbourhood, open where at most CLUTTER_SHARE
    of the CLUTTER_WINDOW_PX box is not smooth."""
    L = cv2.GaussianBlur(lab[..., 0], (0, 0), 1.0)
    grad = np.hypot(cv2.Sobel(L, cv2.CV_32F, 1, 0), cv2.Sobel(L, cv2.CV_32F, 0, 1)) / 8.0
    smooth = cv2.dilate(grad, np.ones((3, 3), np.uint8)) < SMOOTH_GRADIENT
    k = CLUTTER_WINDOW_PX
    return smooth, cv2.blur((~smooth).astype(np.float32), (k, k)) <= CLUTTER_SHARE


def open_sky_at(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(h,w) bool at ``size`` (w, h): the pixels of ``image`` ((H,W,3) uint8 RGB) that are smooth all around,
    as the sky is (taken at SKY_WORK_WIDTH px)."""
    H, W = image.shape[:2]
    w = min(W, SKY_WORK_WIDTH)
    small = cv2.resize(image[..., :3], (w, max(8, round(H * w / W))), interpolation=cv2.INTER_AREA)
    _, open_sky = smooth_and_open(cv2.cvtColor(small, cv2.COLOR_RGB2LAB).astype(np.float32))
    return cv2.resize(open_sky.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0


def grow_sky(image: np.ndarray, p_sky: np.ndarray) -> np.ndarray | None:
    """(h,w) bool sky at SKY_WORK_WIDTH px of ``image`` ((H,W,3) uint8 RGB) from ``p_sky`` (the network's
    sky probability at any size): the connected smooth pixels of the sky's colour that hold a seed, and the
    seeds.  None when there are too few seeds to know the sky's colour."""
    H, W = image.shape[:2]
    w = min(W, SKY_WORK_WIDTH)
    h = max(8, round(H * w / W))
    small = cv2.resize(image[..., :3], (w, h), interpolation=cv2.INTER_AREA)
    p = cv2.resize(p_sky.astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)
    lab = cv2.cvtColor(small, cv2.COLOR_RGB2LAB).astype(np.float32)
    # open sky: smooth all around (a facade's wall between its windows is smooth only in strips)
    smooth, open_sky = smooth_and_open(lab)
    confident = p > SEED_PROBABILITY
    if (confident & open_sky).sum() < MIN_SEEDS:
        return None
    coef, sigma = sky_colour_model(lab, confident & open_sky)
    rows = np.arange(h, dtype=np.float32)[:, None] / h
    tol = np.maximum(COLOUR_SIGMAS * sigma, COLOUR_FLOOR)
    close = np.ones((h, w), bool)
    for c in range(3):
        close &= np.abs(lab[..., c] - (coef[c][0] + coef[c][1] * rows)) <= tol[c]
    # the confident sky seeds where it is open, or of the open sky's colour (sky between branches)
    seeds = confident & (open_sky | close)
    candidate = (smooth & close & (p > REJECT_PROBABILITY)) | seeds
    n, comp = cv2.connectedComponents(candidate.astype(np.uint8), connectivity=4)
    keep = np.zeros(n, bool)
    keep[np.unique(comp[seeds])] = True
    # sky cut off from the seeds by a building that reaches the top of the frame: open upwards, mostly open
    # sky, and the network does not rule it out
    mean_p = np.bincount(comp.ravel(), p.ravel(), n) / np.maximum(np.bincount(comp.ravel(), minlength=n), 1)
    share_open = np.bincount(comp.ravel(), open_sky.ravel().astype(np.float64), n) / \
        np.maximum(np.bincount(comp.ravel(), minlength=n), 1)
    top = np.unique(comp[0])
    keep[top] |= (mean_p[top] >= OPEN_TOP_PROBABILITY) & (share_open[top] >= OPEN_TOP_SHARE)
    keep[0] = False
    sky = keep[comp] & candidate
    # pinholes where the sensor's grain crossed the smoothness test, a pixel or two wide
    sky = cv2.morphologyEx(sky.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8)) > 0
    # the edge pixels the smoothness test left out: those next to the sky that have its colour
    ring = cv2.dilate(sky.astype(np.uint8), np.ones((3, 3), np.uint8), iterations=EDGE_PX) > 0
    return sky | (ring & close & (p > REJECT_PROBABILITY))
