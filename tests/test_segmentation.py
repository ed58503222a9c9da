"""fusionloc's own segmentation: the shipped model loads and segments synthetic and real street images, the
training code learns, ``fusionloc segment`` writes Cityscapes-palette PNGs."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from fusionloc.segmentation import BUILDING, CLASSES, PALETTE, SKY, StreetSegmenter, segment_image
from fusionloc.segmentation.street import MODEL_PATH

ROOT = Path(__file__).resolve().parents[1]
CITYSCAPES_SKY, CITYSCAPES_BUILDING = (70, 130, 180), (70, 70, 70)


def _rgb(path: Path) -> np.ndarray:
    return cv2.cvtColor(cv2.imread(str(path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def _iou(pred: np.ndarray, truth: np.ndarray) -> float:
    return float((pred & truth).sum() / max((pred | truth).sum(), 1))


def _is(rgb: np.ndarray, colour) -> np.ndarray:
    return np.all(np.abs(rgb.astype(int) - colour) <= 8, axis=2)


def test_shipped_model_loads_and_is_small():
    seg = StreetSegmenter()
    assert seg.classes == CLASSES
    assert MODEL_PATH.stat().st_size < 1 << 20  # the repository warns on files over 1 MiB
    out = seg(np.full((100, 120, 3), 128, np.uint8))
    assert out.labels.shape == (100, 120) and out.labels.dtype == np.uint8 and out.labels.max() < len(CLASSES)
    meta = seg.session.get_modelmeta().custom_metadata_map  # how to retrain it, and on what
    assert meta["command"].startswith("python -m fusionloc.segmentation.train --camvid ")
    assert "--seed 0" in meta["command"]
    assert meta["data"].startswith("CamVid train (367 frames")


def test_the_cnn_is_shipped_too_and_chosen_by_the_config():
    from fusionloc.matching.config import MatchingConfig
    from fusionloc.segmentation.frames import shipped_segmentation
    from fusionloc.segmentation.street import SHIPPED_MODELS

    cnn = StreetSegmenter(SHIPPED_MODELS["cnn"])
    assert cnn.classes == CLASSES and cnn.work_width == 320
    assert SHIPPED_MODELS["cnn"].stat().st_size < 1 << 20
    meta = cnn.session.get_modelmeta().custom_metadata_map
    assert meta["command"].startswith("python -m fusionloc.segmentation.train_cnn --camvid ")
    assert "--seed 0" in meta["command"]
    assert meta["data"].startswith("CamVid train (367 frames")
    assert MatchingConfig().shipped_network == "per_pixel"
    img = np.full((90, 120, 3), 128, np.uint8)
    assert shipped_segmentation(img).method == "street.onnx"
    out = shipped_segmentation(img, MatchingConfig(shipped_network="cnn").shipped_network)
    assert out.method == "street_cnn.onnx" and out.labels.shape == (90, 120)


def test_rejects_a_grey_image():
    with pytest.raises(ValueError, match="RGB"):
        segment_image(np.zeros((50, 60), np.uint8))



def test_label_prob_is_the_networks_probability_of_each_label(small_drive):
    """label_prob: one probability per label (at the labels' aspect), at least the argmax's 1/C share where
    the network's own choice stands (the grown sky may take less likely pixels)."""
    rgb = _rgb(sorted((small_drive / "images").iterdir())[0])
    seg = segment_image(rgb)
    p = seg.label_prob
    assert p is not None and p.ndim == 2
    assert abs(p.shape[1] / p.shape[0] - seg.labels.shape[1] / seg.labels.shape[0]) < 0.02
    assert np.all((p >= 0) & (p <= 1))
    assert np.mean(p >= 1.0 / len(CLASSES)) > 0.95 and np.median(p) > 0.5

@pytest.mark.slow
def test_synthetic_canyon(small_drive):
    sky, bld = [], []
    for mask in sorted((small_drive / "masks").glob("*.png")):
        truth = _rgb(mask)
        seg = segment_image(_rgb(next((small_drive / "images").glob(f"{mask.stem}.*"))))
        sky.append(_iou(seg.sky, _is(truth, CITYSCAPES_SKY)))
        bld.append(_iou(seg.building, _is(truth, CITYSCAPES_BUILDING)))
    assert np.median(sky) >= 0.9, sky  # the target for the synthetic canyon
    # a regression floor below the measured value: without the city model the target (0.8) is not reached,
    # see docs/segmentation.md
    assert np.median(bld) >= 0.55, bld


@pytest.mark.slow
def test_synthetic_canyon_refined_by_the_city_model_at_a_1m_1deg_prior(small_drive):
    from fusionloc.config import FusionlocConfig
    from fusionloc.datasets.drive import load_drive
    from fusionloc.geometry import perturb_pose
    from fusionloc.pipeline import _reference_at, load_run_mesh
    from fusionloc.render import VirtualCamera
    from fusionloc.segmentation.refine import band_from_prior, refine_with_model, render_prior

    drive = load_drive(small_drive)
    vc = VirtualCamera(load_run_mesh(drive, 2, FusionlocConfig()))
    T_ref = _reference_at(drive, np.array([f.t for f in drive.frames])) @ drive.T_body_cam
    rng = np.random.default_rng(0)
    sky, bld = [], []
    for f, T in zip(drive.frames, T_ref):
        truth = _rgb(small_drive / "masks" / f"{Path(f.image).stem}.png")
        rgb = _rgb(small_drive / f.image)  # an absolute path stays as it is
        r = render_prior(vc, drive.camera, perturb_pose(T, rng, 1.0, 1.0))
        seg = refine_with_model(rgb, segment_image(rgb), r, band_from_prior(r, 1.0, np.deg2rad(1.0)))
        sky.append(_iou(seg.sky, _is(truth, CITYSCAPES_SKY)))
        bld.append(_iou(seg.building, _is(truth, CITYSCAPES_BUILDING)))
    assert np.median(sky) >= 0.9 and np.median(bld) >= 0.8, (sky, bld)  # the synthetic canyon's targets


@pytest.mark.shared
def test_real_camvid_frames(shared):
    root = shared / "data" / "camvid" / "val"
    names = sorted((root / "images").glob("*.png"))[::25]
    sky, bld = [], []
    for img in names:
        lab = cv2.imread(str(root / "labels" / img.name), cv2.IMREAD_UNCHANGED)
        seg = segment_image(_rgb(img))
        sky.append(_iou(seg.sky, lab == 0))
        bld.append(_iou(seg.building, lab == 1))
    assert np.median(sky) >= 0.85, sky  # the target for CamVid-style frames
    assert np.median(bld) >= 0.65, bld


@pytest.mark.shared
def test_real_route3_frames(route3):
    sky, bld = [], []
    for stem in ("307t_2021_031121_296582_251_9", "307t_2021_031121_296585_752_9", "307t_2021_031121_296589_251_9"):
        rgb = cv2.resize(_rgb(route3 / "images" / f"{stem}.jpg"), (1232, 1028), interpolation=cv2.INTER_AREA)
        truth = cv2.resize(_rgb(route3 / "masks-cityscapes" / f"{stem}_seg.png"), (1232, 1028),
                           interpolation=cv2.INTER_NEAREST)
        seg = segment_image(rgb)
        sky.append(_iou(seg.sky, _is(truth, CITYSCAPES_SKY)))
        bld.append(_iou(seg.building, _is(truth, CITYSCAPES_BUILDING)))
    assert np.median(sky) >= ROUTE3_SKY_FLOOR, sky
    assert np.median(bld) >= ROUTE3_BUILDING_FLOOR, bld


#: the sky's target; a floor a regression must not cross for the building, whose target (0.75) the model alone
#: does not reach (measured values in docs/segmentation.md)
ROUTE3_SKY_FLOOR, ROUTE3_BUILDING_FLOOR = 0.85, 0.45


def test_training_learns_a_separable_problem():
    from fusionloc.segmentation.train import train_mlp

    rng = np.random.default_rng(0)
    X = rng.normal(size=(4000, 3)).astype(np.float32) * [1, 10, 100] + [0, 5, 50]
    y = (X[:, 0] > 0).astype(np.int64) + 2 * (X[:, 1] > 5)
    layers = train_mlp(X, y, [16], 4, rng, epochs=20, lr=1e-2, batch=256)
    h = np.maximum(X @ layers[0][0].T + layers[0][1], 0)
    pred = np.argmax(h @ layers[1][0].T + layers[1][1], axis=1)
    assert np.mean(pred == y) > 0.95  # the folded-in standardisation works on raw features


def test_cnn_training_crops_keep_labels_and_weights_balance():
    """The CNN's training crops: the working size, the labels only those of the frame (nearest neighbour), the
    image still 0-255; the class weights' pixel-weighted mean is 1 and rarer classes weigh more."""
    from fusionloc.segmentation.train_cnn import CROP_HW, augment, class_weights

    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (360, 480, 3), dtype=np.uint8)
    lab = np.zeros((360, 480), np.uint8)
    lab[200:] = 2
    lab[250:260, :40] = 4
    lab[:5] = 255
    for _ in range(5):
        x, y = augment(rgb, lab, rng)
        assert x.shape == (*CROP_HW, 3) and x.dtype == np.float32 and y.shape == CROP_HW
        assert set(np.unique(y)) <= {0, 2, 4, 255} and 0 <= x.min() and x.max() <= 255
    cw = class_weights([lab], 6)
    counts = np.bincount(lab[lab != 255], minlength=6)[:6]
    assert abs((cw * counts).sum() / counts.sum() - 1) < 1e-5
    assert cw[4] > cw[2] > cw[0]


def test_cnn_learns_a_toy_street_and_exports_the_shipped_interface(tmp_path):
    """A few steps of the StreetNet on images whose top is sky-blue and bottom grey learn the split; the ONNX
    file it would ship takes any image size at the working width and gives logits of that size."""
    torch = pytest.importorskip("torch", reason="PyTorch is a training-only dependency (pip install fusionloc[train])")
    import onnxruntime as ort
    from torch.nn import functional as F

    from fusionloc.segmentation.train_cnn import build_network

    rng = np.random.default_rng(0)

    def street(rows: list[int], h: int, w: int) -> np.ndarray:
        x = np.empty((len(rows), 3, h, w), np.float32)
        for i, r in enumerate(rows):
            x[i, :, :r] = np.array([120, 170, 230])[:, None, None] + rng.normal(0, 8, (3, r, w))
            x[i, :, r:] = 90 + rng.normal(0, 25, (1, h - r, w))
        return x

    torch.manual_seed(0)
    net = build_network(len(CLASSES))
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    for _ in range(40):
        rows = rng.integers(20, 44, 4).tolist()
        y = np.empty((4, 64, 96), np.int64)
        for i, r in enumerate(rows):
            y[i, :r], y[i, r:] = SKY, BUILDING
        loss = F.cross_entropy(net(torch.from_numpy(street(rows, 64, 96))), torch.from_numpy(y))
        opt.zero_grad()
        loss.backward()
        opt.step()
    net.eval()
    path = tmp_path / "toy.onnx"
    torch.onnx.export(net, (torch.zeros(1, 3, 64, 96),), str(path), input_names=["image"], output_names=["logits"],
                      dynamic_axes={"image": {2: "h", 3: "w"}, "logits": {2: "h", 3: "w"}}, opset_version=17,
                      dynamo=False)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    logits = sess.run(None, {"image": street([30], 70, 100)})[0]
    assert logits.shape == (1, len(CLASSES), 70, 100)
    pred = logits[0].argmax(0)
    assert np.mean(pred[:25] == SKY) > 0.9 and np.mean(pred[35:] == BUILDING) > 0.9, pred


def test_orientation_features_tell_a_window_grid_from_foliage():
    """The first stage's orientation coherence: high on a facade's grid of windows seen in perspective (its rows
    slanted), low on isotropic texture."""
    import onnxruntime as ort

    from fusionloc.segmentation import graph

    g = graph.build()
    sess = ort.InferenceSession(g.SerializeToString(), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:96, 0:96]
    rows = ((yy + 0.3 * xx) % 8 < 3) | (xx % 10 < 3)  # receding window rows and the verticals between them
    grid = np.where(rows, 60.0, 200.0)
    foliage = cv2.GaussianBlur(rng.uniform(0, 255, (96, 96)), (0, 0), 1.0)
    out = []
    for img in (grid, foliage):
        x = np.repeat(img[None, None].astype(np.float32), 3, axis=1)
        f = sess.run(None, {"image": x})[0][0]
        n = f.shape[0]
        out.append(f[n - 7:n - 3, 32:64, 32:64].mean(axis=(1, 2)))  # the 4 orientation features, centre
    grid_f, foliage_f = out
    # per box size (13, 31 px): the doubled angle's coherence, the quadrupled angle's
    assert np.all(grid_f > foliage_f), (grid_f, foliage_f)
    assert grid_f[[1, 3]].min() > 2 * foliage_f[[1, 3]].max(), (grid_f, foliage_f)  # a perpendicular pair


def test_cli_writes_palette_pngs(tmp_path):
    img = np.zeros((120, 160, 3), np.uint8)
    img[:40] = (150, 190, 235)  # a sky-blue band over grey
    img[40:] = (90, 90, 95)
    cv2.imwrite(str(tmp_path / "street.png"), img[..., ::-1])
    r = subprocess.run([sys.executable, "-m", "fusionloc.cli", "segment", str(tmp_path / "street.png"),
                        "--out", str(tmp_path / "masks"), "--overlay"], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    out = _rgb(tmp_path / "masks" / "street_seg.png")
    assert out.shape == img.shape
    colours = {tuple(c) for c in out.reshape(-1, 3)}
    assert colours <= {tuple(int(v) for v in c) for c in PALETTE}
    assert (tmp_path / "masks" / "street_overlay.png").is_file()
    # what the pipeline reads back as a drive's mask
    from fusionloc.matching.masks import read_building_mask, read_sky_mask

    seg = segment_image(img)
    assert np.array_equal(read_building_mask(tmp_path / "masks" / "street_seg.png"), seg.labels == BUILDING)
    assert np.array_equal(read_sky_mask(tmp_path / "masks" / "street_seg.png"), seg.labels == SKY)


def test_cli_takes_the_shipped_cnn_and_names_an_unknown_network(tmp_path):
    img = np.zeros((120, 160, 3), np.uint8)
    img[:40] = (150, 190, 235)
    img[40:] = (90, 90, 95)
    cv2.imwrite(str(tmp_path / "street.png"), img[..., ::-1])
    r = subprocess.run([sys.executable, "-m", "fusionloc.cli", "segment", str(tmp_path / "street.png"),
                        "--out", str(tmp_path / "masks"), "--network", "cnn"], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    from fusionloc.segmentation.street import SHIPPED_MODELS

    cnn = segment_image(img, model=SHIPPED_MODELS["cnn"])
    from fusionloc.matching.masks import read_sky_mask

    assert np.array_equal(read_sky_mask(tmp_path / "masks" / "street_seg.png"), cnn.labels == SKY)
    r = subprocess.run([sys.executable, "-m", "fusionloc.cli", "segment", str(tmp_path / "street.png"),
                        "--out", str(tmp_path / "m2"), "--network", "resnet"], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 2 and "resnet" in r.stderr and "Traceback" not in r.stderr


def test_cli_names_a_missing_image(tmp_path):
    r = subprocess.run([sys.executable, "-m", "fusionloc.cli", "segment", str(tmp_path / "nope.jpg"),
                        "--out", str(tmp_path)], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 2 and "nope.jpg" in r.stderr and "Traceback" not in r.stderr


def test_frame_masks_precedence_and_the_counted_warning(caplog):
    from collections import Counter

    from fusionloc.matching.config import MatchingConfig
    from fusionloc.segmentation.frames import frame_masks, warn_unsegmented

    img = np.full((60, 80, 3), 120, np.uint8)
    given = np.zeros((60, 80), bool)
    counts: Counter = Counter()
    assert frame_masks(img, given, None, MatchingConfig(), counts)[0] is given  # files first
    assert frame_masks(img, None, None, MatchingConfig(segmentation_model="user.onnx"), counts) == (None, None)
    building, sky = frame_masks(img, None, None, MatchingConfig(), counts)  # the shipped model by default
    assert building.shape == sky.shape == (60, 80) and building.dtype == bool
    assert frame_masks(img, None, None, MatchingConfig(shipped_segmentation=False), counts) == (None, None)
    assert counts == Counter(files=1, onnx_model=1, shipped=1, none=1)
    with caplog.at_level("INFO", logger="fusionloc"):
        warn_unsegmented(counts, "LoD2")
    warnings = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert len(warnings) == 1 and "1 of 4 frames went without segmentation" in warnings[0]
