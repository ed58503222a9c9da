"""The ONNX graph of the shipped street segmentation: fixed per-pixel filters, a small per-pixel MLP, and an
auto-context stage that sees the first stage's class probabilities pooled over the image.

Built with ``onnx`` (a training-time dependency, the ``train`` extra); the runtime only loads the written file
with onnxruntime.  Every feature is an ONNX operator, so training and inference compute the very same numbers.

Input ``image``: float32 (1, 3, H, W) RGB in 0..255 at the working resolution (any H, W).
Output ``scores``: float32 (1, C, H, W) class logits (softmax gives the probabilities) in the order of
``fusionloc.segmentation.CLASSES``.
"""

from __future__ import annotations

import numpy as np
from onnx import TensorProto, helper, numpy_helper

#: box sizes (px at the working resolution) of the local colour and texture statistics
POOL_SIZES = (5, 13, 31)
#: box sizes of the pooled first-stage probabilities (the auto-context)
CONTEXT_POOL_SIZES = (15, 45)


class GraphBuilder:
    """Collects nodes and initialisers; each op returns the name of its (single) output."""

    def __init__(self):
        self.nodes: list = []
        self.inits: list = []
        self._n = 0

    def _name(self, stem: str) -> str:
        self._n += 1
        return f"{stem}_{self._n}"

    def const(self, value, dtype=np.float32) -> str:
        name = self._name("const")
        self.inits.append(numpy_helper.from_array(np.asarray(value, dtype), name))
        return name

    def op(self, op_type: str, *inputs: str, out: str | None = None, **attrs) -> str:
        name = out or self._name(op_type.lower())
        self.nodes.append(helper.make_node(op_type, list(inputs), [name], **attrs))
        return name

    def conv(self, x: str, weight: np.ndarray, bias: np.ndarray | None = None, **attrs) -> str:
        ins = [x, self.const(weight)] + ([self.const(bias)] if bias is not None else [])
        return self.op("Conv", *ins, **attrs)

    def box(self, x: str, k: int) -> str:
        """Mean over a k x k box, separable, borders averaged over the pixels inside the image only."""
        h = self.op("AveragePool", x, kernel_shape=[1, k], pads=[0, k // 2, 0, k // 2], count_include_pad=0)
        return self.op("AveragePool", h, kernel_shape=[k, 1], pads=[k // 2, 0, k // 2, 0], count_include_pad=0)

    def coarse_box(self, x: str, k: int, step: int = 4) -> str:
        """Mean over about a k x k box, computed at 1/step of the resolution and interpolated back (cheap for
        large boxes)."""
        small = self.op("AveragePool", x, kernel_shape=[step, step], strides=[step, step], ceil_mode=1,
                        count_include_pad=0)
        box = self.box(small, max(1, k // step) | 1)
        return self.op("Resize", box, "", "", self.op("Shape", x), mode="linear",
                       coordinate_transformation_mode="half_pixel")

    def softmax(self, x: str) -> str:
        """Softmax over the channels (exp and sums: the Softmax kernel is slow on axis 1 of NCHW)."""
        e = self.op("Exp", self.op("Sub", x, self.op("ReduceMax", x, axes=[1], keepdims=1)))
        return self.op("Div", e, self.op("ReduceSum", e, self.const([1], np.int64), keepdims=1))

    def concat(self, *xs: str) -> str:
        return self.op("Concat", *xs, axis=1)

    def model(self, inputs: list, outputs: list[tuple[str, int]]):
        graph = helper.make_graph(self.nodes, "street_segmentation", inputs,
                                  [helper.make_tensor_value_info(n, TensorProto.FLOAT, [1, c, "H", "W"])
                                   for n, c in outputs], self.inits)
        m = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
        m.ir_version = 8
        return m


def image_input():
    return helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, "H", "W"])


def _grids(g: GraphBuilder, like: str) -> tuple[str, str, str, str]:
    """(row in 0..1, |column - centre| in 0..0.5, rows counted from the top 1..H, from the bottom H..1), each
    broadcast to (1,1,H,W) through ``like`` (1,1,H,W)."""
    shape = g.op("Shape", like)
    H = g.op("Cast", g.op("Gather", shape, g.const(2, np.int64), axis=0), to=TensorProto.FLOAT)
    W = g.op("Cast", g.op("Gather", shape, g.const(3, np.int64), axis=0), to=TensorProto.FLOAT)
    zero = g.op("Mul", like, g.const(0.0))
    one = g.const(1.0)
    rows = g.op("Reshape", g.op("Range", one, g.op("Add", H, one), one), g.const([1, 1, -1, 1], np.int64))
    cols = g.op("Reshape", g.op("Range", g.const(0.5), W, one), g.const([1, 1, 1, -1], np.int64))
    row = g.op("Add", zero, g.op("Div", g.op("Sub", rows, g.const(0.5)), H))
    col = g.op("Add", zero, g.op("Abs", g.op("Sub", g.op("Div", cols, W), g.const(0.5))))
    from_top = g.op("Add", zero, rows)
    from_bottom = g.op("Sub", g.op("Add", zero, g.op("Add", H, one)), rows)
    return row, col, from_top, from_bottom


def pixel_features(g: GraphBuilder, image: str) -> tuple[str, int]:
    """(1, F, H, W) per-pixel features: colour (absolute, relative to the image's mean, chromaticity), gradient
    magnitudes at two scales, their local means at POOL_SIZES, how axis-aligned the local edges are, local
    contrast, image row and column."""
    x = g.op("Mul", image, g.const(1.0 / 255.0))
    colour = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [0.299, 0.587, 0.114],
                       [1, -1, 0], [0.5, 0.5, -1]], np.float32)[:, :, None, None]
    c6 = g.conv(x, colour)
    rel = g.op("Sub", c6, g.op("GlobalAveragePool", c6))
    lum = g.conv(x, colour[3:4])
    lum_rel = g.op("Div", lum, g.op("Add", g.op("GlobalAveragePool", lum), g.const(0.05)))
    chroma = g.op("Div", x, g.op("Add", g.conv(x, np.ones((1, 3, 1, 1), np.float32)), g.const(0.03)))
    sobel = np.array([[[-1, 0, 1], [-2, 0, 2], [-1, 0, 1]], [[-1, -2, -1], [0, 0, 0], [1, 2, 1]]],
                     np.float32)[:, None] / 8.0
    grad = g.op("Abs", g.conv(lum, sobel, pads=[1, 1, 1, 1]))
    lum_blur = g.op("AveragePool", lum, kernel_shape=[3, 3], pads=[1, 1, 1, 1], count_include_pad=0)
    grad2 = g.op("Abs", g.conv(lum_blur, sobel, pads=[2, 2, 2, 2], dilations=[2, 2]))
    base = g.concat(lum, g.conv(x, colour[4:6]), grad, grad2)  # 7 channels whose neighbourhood matters
    pooled = [g.box(base, k) for k in POOL_SIZES]
    # facades are lines at 0 and 90 degrees, foliage is isotropic: the share of the gradient energy that is
    # axis-aligned rather than diagonal, over two box sizes
    diag = np.array([[[0, 1, 2], [-1, 0, 1], [-2, -1, 0]], [[-2, -1, 0], [-1, 0, 1], [0, 1, 2]]],
                    np.float32)[:, None] / 8.0
    energy_axis = g.op("ReduceSum", grad, g.const([1], np.int64), keepdims=1)
    energy_diag = g.op("ReduceSum", g.op("Abs", g.conv(lum, diag, pads=[1, 1, 1, 1])), g.const([1], np.int64),
                       keepdims=1)
    aligned = []
    for k in POOL_SIZES[1:]:
        ea, ed = g.box(energy_axis, k), g.box(energy_diag, k)
        aligned.append(g.op("Div", g.op("Sub", ea, ed), g.op("Add", g.op("Add", ea, ed), g.const(0.01))))
    # a facade's edges keep one or two orientations over a window even in perspective (its verticals, its
    # receding rows), foliage's are all directions: how dominant one orientation (doubled angle) and one pair
    # of perpendicular ones (quadrupled angle) are, over two box sizes
    gxy = g.conv(lum, sobel, pads=[1, 1, 1, 1])
    gx = g.op("Slice", gxy, g.const([0], np.int64), g.const([1], np.int64), g.const([1], np.int64))
    gy = g.op("Slice", gxy, g.const([1], np.int64), g.const([2], np.int64), g.const([1], np.int64))
    c2 = g.op("Sub", g.op("Mul", gx, gx), g.op("Mul", gy, gy))
    s2 = g.op("Mul", g.op("Mul", gx, gy), g.const(2.0))
    e2 = g.op("Add", g.op("Mul", gx, gx), g.op("Mul", gy, gy))
    c4 = g.op("Sub", g.op("Mul", c2, c2), g.op("Mul", s2, s2))
    s4 = g.op("Mul", g.op("Mul", c2, s2), g.const(2.0))
    e4 = g.op("Mul", e2, e2)
    oriented = []
    for k in POOL_SIZES[1:]:
        for c, s, e in ((c2, s2, e2), (c4, s4, e4)):
            bc, bs = g.box(c, k), g.box(s, k)
            mag = g.op("Sqrt", g.op("Add", g.op("Add", g.op("Mul", bc, bc), g.op("Mul", bs, bs)), g.const(1e-12)))
            oriented.append(g.op("Div", mag, g.op("Add", g.box(e, k), g.const(1e-6))))
    m5 = g.box(lum, 5)
    var = g.op("Sub", g.box(g.op("Mul", lum, lum), 5), g.op("Mul", m5, m5))
    contrast = g.op("Sqrt", g.op("Add", g.op("Relu", var), g.const(1e-6)))
    row, col, _, _ = _grids(g, lum)
    feats = g.concat(c6, rel, lum_rel, chroma, grad, grad2, *pooled, *aligned, *oriented, contrast, row, col)
    return feats, 6 + 6 + 1 + 3 + 2 + 2 + 7 * len(POOL_SIZES) + len(aligned) + len(oriented) + 1 + 2


def mlp(g: GraphBuilder, x: str, layers: list[tuple[np.ndarray, np.ndarray]], *, keep_hidden: bool = False):
    """1x1 convolutions with ReLU between them; layers: [(W (out,in), b (out,))].  Returns the logits (and the
    last hidden activation when keep_hidden)."""
    h = x
    hidden = None
    for i, (w, b) in enumerate(layers):
        h = g.conv(h, np.asarray(w, np.float32)[:, :, None, None], np.asarray(b, np.float32))
        if i < len(layers) - 1:
            h = hidden = g.op("Relu", h)
    return (h, hidden) if keep_hidden else h


def context_features(g: GraphBuilder, logits1: str, hidden1: str, n_classes: int, n_hidden: int) -> tuple[str, int]:
    """(1, F2, H, W) second-stage input: the first stage's logits and last hidden layer, its probabilities
    pooled in boxes of CONTEXT_POOL_SIZES, the share of each class above and below the pixel in its column
    and in its row, image row and column."""
    p = g.softmax(logits1)
    pooled = [g.coarse_box(p, k) for k in CONTEXT_POOL_SIZES]
    one_channel = g.op("ReduceMean", p, axes=[1], keepdims=1)
    row, col, from_top, from_bottom = _grids(g, one_channel)
    axis = g.const(2, np.int64)
    above = g.op("Div", g.op("CumSum", p, axis), from_top)
    below = g.op("Div", g.op("CumSum", p, axis, reverse=1), from_bottom)
    row_share = g.op("Add", g.op("Mul", p, g.const(0.0)), g.op("ReduceMean", p, axes=[3], keepdims=1))
    feats = g.concat(logits1, hidden1, *pooled, above, below, row_share, row, col)
    return feats, n_classes * (1 + len(CONTEXT_POOL_SIZES) + 3) + n_hidden + 2


def build(stage1=None, stage2=None, n_classes: int = 6):
    """The model up to where it is trained: no stage -> outputs the pixel features; stage1 only -> also the
    context features; both -> ``scores``.  stageN: [(W, b)] with the input standardisation folded in."""
    g = GraphBuilder()
    feats, nf = pixel_features(g, "image")
    if stage1 is None:
        g.op("Identity", feats, out="features")
        return g.model([image_input()], [("features", nf)])
    logits1, hidden1 = mlp(g, feats, stage1, keep_hidden=True)
    ctx, nc = context_features(g, logits1, hidden1, n_classes, len(stage1[-1][0][0]))
    if stage2 is None:
        g.op("Identity", ctx, out="context")
        return g.model([image_input()], [("context", nc)])
    g.op("Identity", mlp(g, ctx, stage2), out="scores")
    return g.model([image_input()], [("scores", n_classes)])
