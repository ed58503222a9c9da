"""Train the shipped CNN street segmentation (``street_cnn.onnx``, ``matching.shipped_network = "cnn"``) on CamVid's
training split.

    python -m fusionloc.segmentation.train_cnn --camvid ../shared/data/camvid/train \
        --out fusionloc/segmentation/street_cnn.onnx

Needs PyTorch and onnx (``pip install fusionloc[train]``); the file it writes runs with onnxruntime alone and
has the interface of ``fusionloc.segmentation.train``'s: input ``image`` (1, 3, h, w) RGB 0-255 at the working
width in its metadata, output (1, C, h, w) class logits.  Why a network of its own and not the per-pixel MLP of
``train``: a facade and a tree crown differ in what surrounds them (window rows, the street's perspective)
more than in any pixel's filters, and a few downsampling stages see that context.

The network normalises each image by its own channel means and spreads first, so that an exposure or a white
balance CamVid does not have (its frames are darker than most cameras') does not shift its inputs.  Training
frames are random crops (scale and horizon), flips and colour, gamma, blur and noise changes of each frame,
drawn anew every epoch; class-weighted cross-entropy (CamVid's unlabelled pixels not scored), AdamW with a
one-cycle schedule.  Deterministic for a seed and a thread count.
"""

from __future__ import annotations

import argparse
import logging
import os
import time
from pathlib import Path

import cv2
import numpy as np

from fusionloc.segmentation.labels import CLASSES
from fusionloc.segmentation.train import class_weights as train_class_weights
from fusionloc.segmentation.train import load_camvid, write_model

log = logging.getLogger("fusionloc.segmentation.train_cnn")

#: width (px) the network sees: a facade's window rows stay a few pixels apart at 1232 px photos / 4
CNN_WORK_WIDTH = 320
#: the training crops' size at the working width (CamVid's 4:3)
CROP_HW = (240, 320)


def augment(rgb: np.ndarray, lab: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A random crop of 55-100 % of the frame's height (the horizon and the scale move), a flip, then a colour
    mix near identity, saturation, gain and a wide gamma, sometimes a blur, grey or sensor noise; resized to
    CROP_HW.  Returns float32 RGB 0-255 and uint8 labels."""
    H, W = lab.shape
    h = int(H * rng.uniform(0.55, 1.0))
    w = int(min(W, h * W / H * rng.uniform(0.9, 1.1)))
    y0, x0 = rng.integers(0, H - h + 1), rng.integers(0, W - w + 1)
    rgb, lab = rgb[y0:y0 + h, x0:x0 + w], lab[y0:y0 + h, x0:x0 + w]
    if rng.random() < 0.5:
        rgb, lab = rgb[:, ::-1], lab[:, ::-1]
    size = (CROP_HW[1], CROP_HW[0])
    x = cv2.resize(np.ascontiguousarray(rgb), size, interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
    lab = cv2.resize(np.ascontiguousarray(lab), size, interpolation=cv2.INTER_NEAREST)
    mix = np.eye(3) * rng.uniform(0.75, 1.25, 3) + rng.uniform(-0.1, 0.1, (3, 3))  # white balance, hue
    x = x @ mix.T.astype(np.float32)
    grey = x.mean(2, keepdims=True)
    x = grey + (x - grey) * (0.0 if rng.random() < 0.1 else rng.uniform(0.4, 1.5))  # saturation, sometimes grey
    x = np.clip(x * rng.uniform(0.7, 1.4), 0, 1) ** np.exp(rng.uniform(np.log(0.5), np.log(1.7)))
    if rng.random() < 0.3:
        x = cv2.GaussianBlur(x, (0, 0), rng.uniform(0.3, 1.2))
    if rng.random() < 0.3:
        x = x + rng.normal(0, rng.uniform(0.005, 0.03), x.shape).astype(np.float32)
    return np.clip(x * 255.0, 0, 255).astype(np.float32), lab


def build_network(n_classes: int):
    """An encoder at 1/2 .. 1/16 of the input with dilated depthwise-separable blocks and an image-wide pooled
    context, a decoder that joins the 1/4 and 1/8 features, logits upsampled to the input's size."""
    import torch
    from torch import nn
    from torch.nn import functional as F

    def conv_bn(cin, cout, stride=1):
        return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU())

    class Separable(nn.Module):
        def __init__(self, cin, cout, stride=1, dilation=1):
            super().__init__()
            self.dw = nn.Sequential(nn.Conv2d(cin, cin, 3, stride, dilation, dilation, groups=cin, bias=False),
                                    nn.BatchNorm2d(cin), nn.ReLU())
            self.pw = nn.Sequential(nn.Conv2d(cin, cout, 1, bias=False), nn.BatchNorm2d(cout))
            self.skip = stride == 1 and cin == cout

        def forward(self, x):
            y = self.pw(self.dw(x))
            return F.relu(y + x if self.skip else y)

    class StreetNet(nn.Module):
        def __init__(self):
            super().__init__()
            self.stem = nn.Sequential(conv_bn(3, 16, 2), conv_bn(16, 24))                       # 1/2
            self.down4 = nn.Sequential(Separable(24, 40, 2), Separable(40, 40))                   # 1/4
            self.down8 = nn.Sequential(Separable(40, 64, 2), Separable(64, 64), Separable(64, 64, dilation=2))
            self.down16 = nn.Sequential(Separable(64, 96, 2), Separable(96, 96, dilation=2),
                                        Separable(96, 96, dilation=4), Separable(96, 96, dilation=8))
            self.context = nn.Sequential(nn.Conv2d(96, 32, 1), nn.ReLU())
            self.up8 = nn.Sequential(nn.Conv2d(96 + 32 + 64, 64, 1, bias=False), nn.BatchNorm2d(64), nn.ReLU(),
                                     Separable(64, 64))
            self.up4 = nn.Sequential(nn.Conv2d(64 + 40, 48, 1, bias=False), nn.BatchNorm2d(48), nn.ReLU(),
                                     Separable(48, 48))
            self.head = nn.Conv2d(48, n_classes, 1)

        def forward(self, image):
            # each image by its own channel statistics: exposure and white balance do not move the inputs
            mean = image.mean(dim=(2, 3), keepdim=True)
            std = image.std(dim=(2, 3), keepdim=True) + 1.0
            x = (image - mean) / std
            s2 = self.stem(x)
            s4 = self.down4(s2)
            s8 = self.down8(s4)
            s16 = self.down16(s8)
            ctx = self.context(s16.mean(dim=(2, 3), keepdim=True)).expand(-1, -1, s16.shape[2], s16.shape[3])
            d8 = torch.cat([F.interpolate(torch.cat([s16, ctx], 1), size=s8.shape[2:], mode="bilinear",
                                          align_corners=False), s8], 1)
            d8 = self.up8(d8)
            d4 = self.up4(torch.cat([F.interpolate(d8, size=s4.shape[2:], mode="bilinear", align_corners=False),
                                     s4], 1))
            return F.interpolate(self.head(d4), size=image.shape[2:], mode="bilinear", align_corners=False)

    return StreetNet()


def class_weights(labels: list[np.ndarray], n_classes: int) -> np.ndarray:
    """``train.class_weights`` of the labelled pixels (255: not scored) of ``labels``."""
    counts = np.zeros(n_classes)
    for lab in labels:
        counts += np.bincount(lab[lab != 255].ravel(), minlength=n_classes)[:n_classes]
    return train_class_weights(counts)


def train(camvid: Path, out: Path, *, epochs: int = 40, batch: int = 8, lr: float = 3e-3, seed: int = 0,
          threads: int = 2) -> dict:
    import onnx
    import torch
    from torch.nn import functional as F

    t0 = time.perf_counter()
    torch.manual_seed(seed)
    torch.set_num_threads(threads)
    torch.use_deterministic_algorithms(True)
    rng = np.random.default_rng(seed)
    data = load_camvid(camvid)
    n = len(CLASSES)
    cw = torch.from_numpy(class_weights([lab for _, lab, _ in data], n))
    net = build_network(n)
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    steps_per_epoch = (len(data) + batch - 1) // batch
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=epochs * steps_per_epoch,
                                                pct_start=0.1)
    log.info("%d frames of %s; %d parameters; %d epochs of %d steps", len(data), camvid,
             sum(p.numel() for p in net.parameters()), epochs, steps_per_epoch)
    for epoch in range(epochs):
        net.train()
        order = rng.permutation(len(data))
        total, seen = 0.0, 0
        for s in range(0, len(order), batch):
            pairs = [augment(data[i][0], data[i][1], rng) for i in order[s:s + batch]]
            x = torch.from_numpy(np.stack([p[0].transpose(2, 0, 1) for p in pairs]))
            y = torch.from_numpy(np.stack([p[1] for p in pairs]).astype(np.int64))
            loss = F.cross_entropy(net(x), y, weight=cw, ignore_index=255)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            total += loss.item() * len(pairs)
            seen += len(pairs)
        log.info("  epoch %d/%d: weighted loss %.4f (%.0f s)", epoch + 1, epochs, total / seen,
                 time.perf_counter() - t0)
    net.eval()
    out.parent.mkdir(parents=True, exist_ok=True)
    example = torch.zeros(1, 3, 267, CNN_WORK_WIDTH)
    torch.onnx.export(net, (example,), str(out), input_names=["image"], output_names=["logits"],
                      dynamic_axes={"image": {2: "h", 3: "w"}, "logits": {2: "h", 3: "w"}}, opset_version=17,
                      dynamo=False)
    model = onnx.load(str(out))
    record = {"classes": list(CLASSES), "work_width": CNN_WORK_WIDTH, "normalize": "per image",
              "architecture": "StreetNet (fusionloc.segmentation.train_cnn)",
              "data": f"CamVid train ({len(data)} frames: {data[0][2]} .. {data[-1][2]})",
              # the data path relative to the folder it ran in, so the record names no machine's layout
              "command": f"python -m fusionloc.segmentation.train_cnn --camvid {os.path.relpath(camvid)} "
                         f"--epochs {epochs} --batch {batch} --lr {lr} --seed {seed} --threads {threads}",
              "torch": torch.__version__,
              "train_seconds": round(time.perf_counter() - t0, 1)}
    write_model(model, out, record)
    return record


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--camvid", type=Path, required=True, help="CamVid split folder with images/ and labels/")
    ap.add_argument("--out", type=Path, default=Path(__file__).with_name("street_cnn.onnx"))
    ap.add_argument("--epochs", type=int, default=40)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--lr", type=float, default=3e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2, help="PyTorch's CPU threads")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    train(a.camvid, a.out, epochs=a.epochs, batch=a.batch, lr=a.lr, seed=a.seed, threads=a.threads)


if __name__ == "__main__":
    main()
