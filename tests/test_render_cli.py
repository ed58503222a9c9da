"""``fusionloc render``: images and per-pixel arrays from a model file, a camera file and a pose."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from fusionloc.cli import app
from fusionloc.errors import InputError
from fusionloc.render.commands import parse_pose

E0, N0, H0 = 690000.0, 5336000.0, 500.0


def write_box_obj(path, x0, x1, y0, y1, h):
    """One box in absolute UTM coordinates: walls (usemtl WallSurface) and a roof, quads."""
    c = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
    lines = ["o building_1"]
    for x, y in c:
        lines.append(f"v {E0 + x} {N0 + y} {H0}")
    for x, y in c:
        lines.append(f"v {E0 + x} {N0 + y} {H0 + h}")
    lines.append("usemtl WallSurface")
    for i in range(4):
        j = (i + 1) % 4
        lines.append(f"f {i + 1} {j + 1} {j + 5} {i + 5}")
    lines += ["usemtl RoofSurface", "f 5 6 7 8"]
    path.write_text("\n".join(lines) + "\n")


def test_render_command_writes_images_and_arrays(tmp_path):
    obj = tmp_path / "box_lod2.obj"
    write_box_obj(obj, 40, 60, -30, 30, 20)  # a wall facing -x at x = 40 (local)
    cam = {"width": 64, "height": 48, "fx": 50.0, "fy": 50.0, "cx": 31.5, "cy": 23.5, "dist": [0, 0, 0, 0, 0]}
    (tmp_path / "camera.json").write_text(json.dumps(cam))
    out = tmp_path / "out"
    from PIL import Image

    Image.fromarray(np.full((96, 128, 3), 100, np.uint8)).save(tmp_path / "photo.png")
    # camera 2 m above the ground at local x = 10, looking east (yaw 0), level
    res = CliRunner().invoke(app, ["render", str(obj), "--camera", str(tmp_path / "camera.json"), "--pose",
                                   f"{E0 + 10} {N0} {H0 + 2} 0 0 0", "--out", str(out),
                                   "--source-crs", "EPSG:25832", "--overlay", str(tmp_path / "photo.png")])
    assert res.exit_code == 0, res.output
    for name in ("normal.png", "semantic.png", "edges.png", "building_mask.png", "render.npz", "overlay.png"):
        assert (out / name).is_file()
    z = np.load(out / "render.npz")
    assert z["hit"].shape == (48, 64) and z["xyz"].shape == (48, 64, 3)
    # the centre pixel sees the wall 30 m ahead at the camera's height
    centre = z["xyz"][24, 32] + z["origin"]
    assert centre == pytest.approx([E0 + 40, N0, H0 + 2], abs=0.5)
    assert z["depth"][24, 32] == pytest.approx(30.0, abs=0.1)
    assert abs(z["normal"][24, 32][0]) == pytest.approx(1.0)
    normal = np.asarray(Image.open(out / "normal.png"))
    assert tuple(normal[24, 32]) == (255, 0, 0)
    assert (normal[~z["hit"]] == 0).all()
    ov = np.asarray(Image.open(out / "overlay.png"))
    assert ov.shape == (48, 64, 3)
    edges = np.asarray(Image.open(out / "edges.png")) > 0
    assert edges.any() and (ov[edges] == [0, 255, 255]).all() and (ov[~z["hit"]] == 100).all()


def test_parse_pose_forms_and_errors(tmp_path):
    T = parse_pose("10 20 30 90 -10 0")  # looking north, 10 degrees down
    assert np.allclose(T[:3, 3], [10, 20, 30])
    view = T[:3, 2]
    assert view == pytest.approx([0, np.cos(np.radians(10)), -np.sin(np.radians(10))], abs=1e-9)
    assert T[:3, 0] == pytest.approx([1, 0, 0], abs=1e-9)  # image right = east
    f = tmp_path / "pose.txt"
    np.savetxt(f, T)
    assert np.allclose(parse_pose(str(f)), T)
    with pytest.raises(InputError, match="x y z yaw pitch roll"):
        parse_pose("1 2 3")
    bad = T.copy()
    bad[:3, :3] *= 2
    np.savetxt(f, bad)
    with pytest.raises(InputError, match="rigid"):
        parse_pose(str(f))
