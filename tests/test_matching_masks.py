"""Building masks from files (binary and Cityscapes palette) and from an ONNX segmentation model."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from fusionloc.errors import ConfigError, InputError
from fusionloc.matching.config import MatchingConfig
from fusionloc.matching.masks import read_building_mask, read_sky_mask
from fusionloc.matching.segmentation import OnnxSegmenter, segment_buildings


def _truth(h=40, w=60):
    m = np.zeros((h, w), bool)
    m[5:30, 10:25] = True
    m[12:38, 40:55] = True
    return m


def test_binary_masks(tmp_path):
    m = _truth()
    Image.fromarray(m.astype(np.uint8) * 255).save(tmp_path / "a.png")
    Image.fromarray(m.astype(np.uint8)).save(tmp_path / "b.png")  # 0/1
    Image.fromarray(np.repeat(m[..., None].astype(np.uint8) * 255, 3, axis=2)).save(tmp_path / "c.png")  # RGB grey
    Image.fromarray(m.astype(np.uint8) * 255).save(tmp_path / "d.jpg", quality=90)  # JPEG noise
    for f in "a.png", "b.png", "c.png":
        assert np.array_equal(read_building_mask(tmp_path / f), m), f
    assert np.mean(read_building_mask(tmp_path / "d.jpg") != m) < 0.01


def test_cityscapes_palette(tmp_path):
    m = _truth()
    rgb = np.zeros(m.shape + (3,), np.uint8)
    rgb[:] = (128, 64, 128)  # road
    rgb[:10] = (70, 130, 180)  # sky
    rgb[m] = (70, 70, 70)  # building
    rgb[20:25, 0:8] = (102, 102, 156)  # wall (not a building)
    Image.fromarray(rgb).save(tmp_path / "seg.png")
    assert np.array_equal(read_building_mask(tmp_path / "seg.png"), m)
    Image.fromarray(rgb).convert("P", palette=Image.ADAPTIVE).save(tmp_path / "seg_p.png")
    assert np.array_equal(read_building_mask(tmp_path / "seg_p.png"), m)
    with pytest.raises(InputError, match="60x40"):
        read_building_mask(tmp_path / "seg.png", shape=(41, 60))


def test_bad_mask_files(tmp_path):
    with pytest.raises(InputError, match="not found"):
        read_building_mask(tmp_path / "missing.png")
    (tmp_path / "junk.png").write_bytes(b"not an image")
    with pytest.raises(InputError, match="junk.png"):
        read_building_mask(tmp_path / "junk.png")
    Image.fromarray(np.arange(2400, dtype=np.uint8).reshape(40, 60) % 30).save(tmp_path / "ids.png")
    with pytest.raises(InputError, match="binary"):
        read_building_mask(tmp_path / "ids.png")


def test_route3_masks_agree(route3):
    """Route 3's binary masks and its Cityscapes masks say the same about buildings."""
    bins = sorted((route3 / "masks-buildings").glob("*.png"))
    assert bins
    for b in bins[:3]:
        a = read_building_mask(b)
        c = read_building_mask(route3 / "masks-cityscapes" / b.name)
        assert a.shape == c.shape and 0.05 < a.mean() < 0.95
        assert np.array_equal(a, c)


def _tiny_model(path, n_classes=3):
    """1x1 convolution: class 0 scores 0.5, class 1 scores 0.2, class 2 (building) scores the red channel
    (inputs scaled to 0..1): building where red > 0.5."""
    import onnx
    from onnx import TensorProto, helper

    W = np.zeros((n_classes, 3, 1, 1), np.float32)
    W[2, 0, 0, 0] = 1.0
    B = np.array([0.5, 0.2, 0.0], np.float32)
    graph = helper.make_graph(
        [helper.make_node("Conv", ["x", "W", "B"], ["y"])], "tiny_seg",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3, "h", "w"])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, n_classes, "h", "w"])],
        initializer=[helper.make_tensor("W", TensorProto.FLOAT, W.shape, W.ravel()),
                     helper.make_tensor("B", TensorProto.FLOAT, B.shape, B)])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def test_onnx_segmentation(tmp_path):
    model = _tiny_model(tmp_path / "seg.onnx")
    m = _truth()
    img = np.zeros(m.shape + (3,), np.uint8)
    img[..., 1] = 200  # green everywhere: not building
    img[m, 0] = 230  # red where buildings are
    seg = OnnxSegmenter(model, building_class=2, normalize="unit")
    assert np.array_equal(seg(img), m)
    # through the config, with the model run at half resolution and scaled back
    cfg = MatchingConfig(segmentation_model=str(model), segmentation_normalize="unit",
                         segmentation_input_size=(30, 20))
    out = segment_buildings(img, cfg)
    assert out.shape == m.shape and np.mean(out != m) < 0.08
    # ImageNet normalisation shifts the threshold: red 230 -> (0.90-0.485)/0.229 = 1.8 > 0.5 still building,
    # red 120 -> 0.35 < 0.5 not building
    img2 = img.copy()
    img2[m, 0] = 120
    assert not OnnxSegmenter(model, normalize="imagenet")(img2).any()
    assert np.array_equal(OnnxSegmenter(model, normalize="imagenet")(img), m)


def test_onnx_errors(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        OnnxSegmenter(tmp_path / "none.onnx")
    (tmp_path / "bad.onnx").write_bytes(b"garbage")
    with pytest.raises(InputError, match="bad.onnx"):
        OnnxSegmenter(tmp_path / "bad.onnx")


def test_sky_mask_from_cityscapes_palette_only(tmp_path):
    a = np.zeros((6, 8, 3), np.uint8)
    a[:2] = (70, 130, 180)  # sky
    a[2:4] = (70, 70, 70)  # building
    a[4:] = (107, 142, 35)  # vegetation
    Image.fromarray(a).save(tmp_path / "seg.png")
    sky = read_sky_mask(tmp_path / "seg.png")
    assert sky.shape == (6, 8) and sky[:2].all() and not sky[2:].any()
    # a binary building mask cannot tell the sky from trees: no sky mask
    Image.fromarray(np.where(np.arange(8) < 4, 255, 0).astype(np.uint8)[None].repeat(6, 0)).save(tmp_path / "b.png")
    assert read_sky_mask(tmp_path / "b.png") is None
    assert read_sky_mask(None) is None
    with pytest.raises(InputError, match="missing.png"):
        read_sky_mask(tmp_path / "missing.png")
