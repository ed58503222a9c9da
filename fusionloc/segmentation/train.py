"""Train the shipped street segmentation (``fusionloc/segmentation/street.onnx``) on CamVid's training split.

    python -m fusionloc.segmentation.train --camvid ../shared/data/camvid/train --out fusionloc/segmentation/street.onnx

Needs ``onnx`` (``pip install fusionloc[train]``); the trained file runs with onnxruntime alone.  The data: CamVid
(Brostow et al. 2009, the 11-class SegNet release), 367 frames 480x360, labels 0 sky, 1 building, 2 pole, 3 road,
4 pavement, 5 tree, 6 sign, 7 fence, 8 car, 9 pedestrian, 10 bicyclist, 11 unlabelled.  Two stages of per-pixel
MLPs (numpy, Adam, class-weighted cross-entropy on sampled pixels): the first on fixed filter features
(fusionloc.segmentation.graph), the second on those plus the first stage's probabilities pooled over the image
(auto-context).  Each frame is used in ``--variants`` random crops, flips and colour changes, so that the model
does not learn CamVid's camera height, pitch or white balance.  Deterministic for a seed; a few minutes on 2 cores.
"""

from __future__ import annotations

import os

if __name__ == "__main__":  # run as the training script, before numpy loads BLAS; never where it is imported
    # BLAS threads that wait for each other on a busy machine make the small matrix products many times slower
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from fusionloc.segmentation.labels import CLASSES, WORK_WIDTH  # noqa: E402

log = logging.getLogger("fusionloc.segmentation.train")

#: CamVid 11-class index -> fusionloc class index (255: not scored)
CAMVID_TO_CLASS = np.array([0, 1, 5, 2, 2, 3, 5, 5, 4, 5, 5, 255] + [255] * 244, np.uint8)


def load_camvid(folder: Path) -> list[tuple[np.ndarray, np.ndarray, str]]:
    """[(RGB uint8, fusionloc labels uint8, name)] of a CamVid split folder (images/, labels/)."""
    out = []
    for img_path in sorted((folder / "images").glob("*.png")):
        bgr = cv2.imread(str(img_path), cv2.IMREAD_COLOR)
        lab = cv2.imread(str(folder / "labels" / img_path.name), cv2.IMREAD_UNCHANGED)
        if bgr is None or lab is None:
            raise SystemExit(f"{img_path}: cannot read the image or its label file")
        out.append((cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), CAMVID_TO_CLASS[lab], img_path.stem))
    if not out:
        raise SystemExit(f"{folder}: no images/*.png")
    return out


def augment(rgb: np.ndarray, lab: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A random crop (65-100 % of each side, so the horizon moves and the scale changes), a flip, a colour
    mix near identity (white balance and hue), a saturation, gain and gamma, resized to the working width."""
    H, W = lab.shape
    h = int(H * rng.uniform(0.65, 1.0))
    w = int(min(W, h * W / H * rng.uniform(0.85, 1.15)))
    y0, x0 = rng.integers(0, H - h + 1), rng.integers(0, W - w + 1)
    rgb, lab = rgb[y0:y0 + h, x0:x0 + w], lab[y0:y0 + h, x0:x0 + w]
    if rng.random() < 0.5:
        rgb, lab = rgb[:, ::-1], lab[:, ::-1]
    x = rgb.astype(np.float32) / 255.0
    mix = np.eye(3) * rng.uniform(0.75, 1.25, 3) + rng.uniform(-0.08, 0.08, (3, 3))  # white balance, hue
    x = x @ mix.T.astype(np.float32)
    grey = x.mean(2, keepdims=True)
    x = grey + (x - grey) * rng.uniform(0.5, 1.4)  # saturation
    # the gamma log-uniform and wide: CamVid's winter frames are darker than most cameras' exposure
    x = np.clip(x * rng.uniform(0.75, 1.3), 0, 1) ** np.exp(rng.uniform(np.log(0.55), np.log(1.6)))
    return to_work(x * 255.0, lab)


def to_work(rgb: np.ndarray, lab: np.ndarray | None = None):
    """Resize to the working width (area for the image, nearest for the labels)."""
    H, W = rgb.shape[:2]
    size = (WORK_WIDTH, max(8, round(H * WORK_WIDTH / W)))
    img = cv2.resize(np.ascontiguousarray(rgb, np.float32), size, interpolation=cv2.INTER_AREA)
    if lab is None:
        return img
    return img, cv2.resize(np.ascontiguousarray(lab), size, interpolation=cv2.INTER_NEAREST)


def _session(model):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    return ort.InferenceSession(model.SerializeToString(), opts, providers=["CPUExecutionProvider"])


def sample_features(model, frames, n_per_frame: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(N,F) features and (N,) labels of random labelled pixels of every working-resolution frame."""
    sess = _session(model)
    xs, ys = [], []
    for img, lab in frames:
        f = sess.run(None, {"image": img.transpose(2, 0, 1)[None]})[0][0]
        idx = np.flatnonzero(lab.ravel() != 255)
        idx = rng.choice(idx, min(n_per_frame, len(idx)), replace=False)
        xs.append(f.reshape(f.shape[0], -1)[:, idx].T)
        ys.append(lab.ravel()[idx])
    return np.concatenate(xs).astype(np.float32), np.concatenate(ys).astype(np.int64)


def class_weights(counts: np.ndarray) -> np.ndarray:
    """Per-class loss weights from pixel counts: the square root of inverse frequency (between no weighting and
    full balancing, so rare classes count without drowning the sky and the facades), normalised to a
    pixel-weighted mean of 1."""
    cw = (counts.sum() / np.maximum(counts, 1)) ** 0.5
    return (cw / (cw * counts).sum() * counts.sum()).astype(np.float32)


def write_model(model, out: Path, record: dict) -> None:
    """``model`` with ``record`` added to its metadata (how to retrain it, and on what), checked and saved."""
    import onnx

    props = {p.key: p.value for p in model.metadata_props}
    props.update({k: v if isinstance(v, str) else json.dumps(v) for k, v in record.items()})
    onnx.helper.set_model_props(model, props)
    onnx.checker.check_model(model)
    out.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(model, str(out))
    log.info("wrote %s (%d bytes) in %.0f s", out, out.stat().st_size, record["train_seconds"])


def train_mlp(X: np.ndarray, y: np.ndarray, hidden: list[int], n_classes: int, rng: np.random.Generator, *,
              epochs: int, lr: float = 3e-3, batch: int = 2048, weight_decay: float = 1e-4):
    """A ReLU MLP by Adam on class-weighted softmax cross-entropy.  Returns [(W (out,in), b)] with the input
    standardisation folded into the first layer, so it applies to raw features."""
    mean, std = X.mean(0), X.std(0) + 1e-6
    Z = (X - mean) / std
    counts = np.bincount(y, minlength=n_classes).astype(float)
    cw = class_weights(counts)
    sizes = [X.shape[1], *hidden, n_classes]
    params = []
    for a, b in zip(sizes[:-1], sizes[1:]):
        params += [rng.normal(0, np.sqrt(2.0 / a), (a, b)).astype(np.float32), np.zeros(b, np.float32)]
    m = [np.zeros_like(p) for p in params]
    v = [np.zeros_like(p) for p in params]
    step = 0
    n_layers = len(sizes) - 1
    for epoch in range(epochs):
        order = rng.permutation(len(Z))
        lr_e = lr * 0.5 * (1 + np.cos(np.pi * epoch / epochs))
        total = 0.0
        for s in range(0, len(order), batch):
            ib = order[s:s + batch]
            acts = [Z[ib]]
            for k in range(n_layers):
                h = acts[-1] @ params[2 * k] + params[2 * k + 1]
                acts.append(np.maximum(h, 0) if k < n_layers - 1 else h)
            logits = acts[-1] - acts[-1].max(1, keepdims=True)
            p = np.exp(logits)
            p /= p.sum(1, keepdims=True)
            yb = y[ib]
            w = cw[yb]
            total += float(-(w * np.log(p[np.arange(len(ib)), yb] + 1e-9)).sum())
            g = p
            g[np.arange(len(ib)), yb] -= 1
            g *= (w / w.sum())[:, None]
            grads = [None] * len(params)
            for k in range(n_layers - 1, -1, -1):
                grads[2 * k] = acts[k].T @ g + weight_decay * params[2 * k]
                grads[2 * k + 1] = g.sum(0)
                if k:
                    g = (g @ params[2 * k].T) * (acts[k] > 0)
            step += 1
            for i, gr in enumerate(grads):
                m[i] = 0.9 * m[i] + 0.1 * gr
                v[i] = 0.999 * v[i] + 0.001 * gr * gr
                params[i] -= lr_e * (m[i] / (1 - 0.9 ** step)) / (np.sqrt(v[i] / (1 - 0.999 ** step)) + 1e-8)
        log.info("  epoch %d/%d: weighted loss %.4f", epoch + 1, epochs, total / len(Z))
    layers = []
    for k in range(n_layers):
        W, b = params[2 * k].T.astype(np.float64), params[2 * k + 1].astype(np.float64)
        if k == 0:
            b = b - W @ (mean / std)
            W = W / std
        layers.append((W.astype(np.float32), b.astype(np.float32)))
    return layers


def train(camvid: Path, out: Path, *, variants: int = 3, pixels: int = 1200, epochs: int = 8, seed: int = 0,
          hidden: int = 32) -> dict:

    from fusionloc.segmentation import graph

    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    data = load_camvid(camvid)
    frames = [augment(rgb, lab, rng) for rgb, lab, _ in data for _ in range(variants)]
    log.info("%d frames of %s in %d variants at width %d", len(data), camvid, variants, WORK_WIDTH)
    n = len(CLASSES)
    X, y = sample_features(graph.build(n_classes=n), frames, pixels, rng)
    log.info("stage 1: %d pixels x %d features; class shares %s", *X.shape,
             np.round(np.bincount(y, minlength=n) / len(y), 3).tolist())
    stage1 = train_mlp(X, y, [hidden, hidden], n, rng, epochs=epochs)
    X2, y2 = sample_features(graph.build(stage1, n_classes=n), frames, pixels, rng)
    log.info("stage 2: %d pixels x %d features", *X2.shape)
    stage2 = train_mlp(X2, y2, [hidden], n, rng, epochs=epochs)
    model = graph.build(stage1, stage2, n_classes=n)
    record = {"classes": list(CLASSES), "work_width": WORK_WIDTH, "normalize": "none",
              "data": f"CamVid train ({len(data)} frames: {data[0][2]} .. {data[-1][2]})",
              # the data path relative to the folder it ran in, so the record names no machine's layout
              "command": f"python -m fusionloc.segmentation.train --camvid {os.path.relpath(camvid)} "
                         f"--variants {variants} "
                         f"--pixels {pixels} --epochs {epochs} --seed {seed} --hidden {hidden}",
              "train_seconds": round(time.perf_counter() - t0, 1)}
    write_model(model, out, record)
    return record


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--camvid", type=Path, required=True, help="CamVid split folder with images/ and labels/")
    ap.add_argument("--out", type=Path, default=Path(__file__).with_name("street.onnx"))
    ap.add_argument("--variants", type=int, default=3, help="random crops / colour changes per frame")
    ap.add_argument("--pixels", type=int, default=1200, help="sampled pixels per variant")
    ap.add_argument("--epochs", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--hidden", type=int, default=32, help="width of the MLPs' hidden layers")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    train(a.camvid, a.out, variants=a.variants, pixels=a.pixels, epochs=a.epochs, seed=a.seed, hidden=a.hidden)


if __name__ == "__main__":
    main()
