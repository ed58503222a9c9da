"""Hostile inputs: each ends in one line naming the file and the field, or in a counted warning."""

from __future__ import annotations

import json
import shutil
import struct
import zlib

import numpy as np
import pytest

from fusionloc.errors import ConfigError, InputError


# ------------------------------------------------------------------------------------------------- CityJSON
def _cube(x0, y0, base):
    """Vertex indices (offset ``base``) of one cube's 6 faces, and its 8 corners as integers (mm)."""
    c = [(x0, y0, 0), (x0 + 10000, y0, 0), (x0 + 10000, y0 + 10000, 0), (x0, y0 + 10000, 0)]
    verts = c + [(x, y, 10000) for x, y, _ in c]
    faces = [[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]]
    return [[[i + base for i in f]] for f in faces], verts


def _cityjson(path, offsets=((0, 0), (20000, 0), (40000, 0), (0, 20000)), **edit):
    objs, verts = {}, []
    for k, (x, y) in enumerate(offsets):
        faces, v = _cube(x, y, len(verts))
        verts += v
        objs[f"b{k}"] = {"type": "Building", "geometry": [{"type": "MultiSurface", "lod": "2", "boundaries": faces}]}
    d = {"type": "CityJSON", "version": "2.0", "transform": {"scale": [0.001] * 3, "translate": [691000, 5336000, 500]},
         "metadata": {"referenceSystem": "https://www.opengis.net/def/crs/EPSG/0/25832"},
         "CityObjects": objs, "vertices": verts}
    d.update(edit)
    path.write_text(json.dumps(d))
    return path, d


def test_cityjson_negative_vertex_index(tmp_path):
    from fusionloc.citymodel import load_city_model

    p, d = _cityjson(tmp_path / "neg.city.json")
    d["CityObjects"]["b1"]["geometry"][0]["boundaries"][0][0][0] = -1
    p.write_text(json.dumps(d))
    with pytest.raises(InputError, match=r"neg.city.json \[b1\]: a boundary refers to a vertex that does not exist"):
        load_city_model(p)


@pytest.mark.parametrize("transform, what", [({"scale": [0.001] * 3}, "needs both 'scale' and 'translate'"),
                                             ({"translate": [0, 0, 0]}, "needs both"),
                                             ({"scale": [0.001, 0.001], "translate": [0, 0, 0]}, "transform.scale")])
def test_cityjson_incomplete_transform(tmp_path, transform, what):
    from fusionloc.citymodel import load_city_model

    p, _ = _cityjson(tmp_path / "t.city.json", transform=transform)
    with pytest.raises(InputError, match=what):
        load_city_model(p)


def test_cityjson_unknown_version(tmp_path):
    from fusionloc.citymodel import load_city_model

    p, _ = _cityjson(tmp_path / "v3.city.json", version="3.0")
    with pytest.raises(InputError, match=r"'version' '3.0' is not a CityJSON version"):
        load_city_model(p)


def test_cityjson_building_far_from_the_rest_is_dropped_and_counted(tmp_path):
    from fusionloc.citymodel import model_stats

    p, _ = _cityjson(tmp_path / "far.city.json", offsets=((0, 0), (20000, 0), (40000, 0), (10**9, 0)))
    mesh, s = model_stats(p)
    assert s.buildings == 3
    assert any("from the rest of the model dropped (b3)" in k for k in s.warnings)
    assert mesh.vertices[:, 0].max() < 100.0  # the origin and the extent are the city's, not 1000 km wide


def test_citygml_mixed_srsname_is_counted(tmp_path):
    from fusionloc.citymodel import model_stats
    from tests.test_citymodel_crs import _box_citygml

    p = _box_citygml(tmp_path / "mixed.gml", "EPSG:25832", 691000.0, 5336000.0, 500.0, n=4)
    text = p.read_text().replace('<bldg:Building gml:id="B3">', '<bldg:Building gml:id="B3" srsName="EPSG:3857">')
    p.write_text(text)
    _, s = model_stats(p)
    assert any("different CRS" in k for k in s.warnings)
    assert any("dropped (B3)" in k for k in s.warnings) and s.buildings == 3


# ------------------------------------------------------------------------------------------------- the drive
@pytest.fixture()
def drive(small_drive, tmp_path):
    out = tmp_path / "d"
    shutil.copytree(small_drive, out)
    return out


def _edit_json(path, **kw):
    d = json.loads(path.read_text())
    for k, v in kw.items():
        d[k] = v
    path.write_text(json.dumps(d))


@pytest.mark.parametrize("field, value, message", [
    ("fx", 0.0, "'fx' = 0: the focal length"),
    ("fx", -300.0, "'fx' = -300"),
    ("fy", float("nan"), "'fy' is not a finite number"),
    ("T_body_cam", [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, -1, 0], [0, 0, 0, 1]], "mirrored"),
    ("T_body_cam", [[1, 0.2, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], "not orthonormal"),
])
def test_camera_json_checked(drive, field, value, message):
    from fusionloc.datasets.drive import load_drive

    _edit_json(drive / "camera.json", **{field: value})
    with pytest.raises(InputError, match=message) as e:
        load_drive(drive)
    assert str(e.value).startswith(str(drive / "camera.json"))


@pytest.mark.parametrize("edit, message", [({"version": 2}, "'version' 2 is not 1"),
                                           ({"version": None}, "'version' None"),
                                           ({"origin": "691000 5336000 500"}, "'origin' must be 3"),
                                           ({"origin": [0, float("nan"), 0]}, "'origin' must be 3 finite")])
def test_manifest_checked(drive, edit, message):
    from fusionloc.datasets.drive import load_drive

    _edit_json(drive / "manifest.json", **edit)
    with pytest.raises(InputError, match=message):
        load_drive(drive)


def _edit_row(path, row, col, value, header=1):
    lines = path.read_text().splitlines()
    sep = "," if path.suffix == ".csv" else " "
    cells = lines[row + header].split(sep)
    cells[col] = value
    lines[row + header] = sep.join(cells)
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize("col, value, message", [(1, "nan", "row 5: 'x' = nan is not a finite"),
                                                 (2, "1e308", "row 5: 'y' = 1e\\+308 m is no position"),
                                                 (5, "-1.0", "row 5: 'sigma_y' = -1: a standard deviation")])
def test_gnss_values_checked(drive, col, value, message):
    from fusionloc.datasets.drive import load_drive

    _edit_row(drive / "gnss.csv", 3, col, value)
    with pytest.raises(InputError, match=message):
        load_drive(drive)


def test_gnss_duplicates(drive):
    from fusionloc.counted import COUNTS
    from fusionloc.datasets.drive import load_drive

    g = drive / "gnss.csv"
    lines = g.read_text().splitlines()
    n = len(lines) - 1
    g.write_text("\n".join(lines + [lines[3]]) + "\n")  # the same row twice: dropped, counted
    before = sum(v for k, v in COUNTS.items() if "repeated GNSS rows" in k)
    assert len(load_drive(drive).gnss) == n
    assert sum(v for k, v in COUNTS.items() if "repeated GNSS rows" in k) == before + 1
    cells = lines[3].split(",")
    cells[1] = str(float(cells[1]) + 5.0)
    g.write_text("\n".join(lines + [",".join(cells)]) + "\n")  # same time, another position
    with pytest.raises(InputError, match=r"rows 4 and \d+: 't' = .* twice with different positions"):
        load_drive(drive)


def test_gnss_zero_sigma_is_counted(drive):
    from fusionloc.counted import COUNTS
    from fusionloc.datasets.drive import load_drive

    _edit_row(drive / "gnss.csv", 2, 4, "0")
    load_drive(drive)
    assert any("sigma 0" in k for k in COUNTS)


@pytest.mark.parametrize("col, value, message", [(1, "nan", "pose 3: 'tx' = nan"),
                                                 (0, "0.0", "pose 3: 't' = 0.000000 does not come after"),
                                                 (None, None, "pose 3: the quaternion 'qx qy qz qw' is zero")])
def test_reference_checked(drive, col, value, message):
    from fusionloc.datasets.drive import load_drive

    ref = drive / "reference.tum"
    lines = ref.read_text().splitlines()
    cells = lines[3].split()
    if col is None:
        cells[4:8] = ["0", "0", "0", "0"]
    else:
        cells[col] = value
    lines[3] = " ".join(cells)
    ref.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError, match=message) as e:
        load_drive(drive)
    assert str(e.value).startswith(str(ref))


def test_frames_outside_the_reference_are_left_out_and_counted(drive):
    from fusionloc.counted import COUNTS
    from fusionloc.datasets.drive import load_drive

    f = drive / "frames.csv"
    lines = f.read_text().splitlines()
    cells = lines[-1].split(",")
    cells[0] = "1000.0"  # far after the GNSS and the reference end
    lines[-1] = ",".join(cells)
    f.write_text("\n".join(lines) + "\n")
    d = load_drive(drive)
    assert len(d.frames) == len(lines) - 2 and max(fr.t for fr in d.frames) < 1000.0
    assert any("outside the GNSS and reference time span" in k for k in COUNTS)


def test_images_of_the_wrong_size(drive):
    import cv2

    from fusionloc.datasets.drive import load_drive

    img = drive / "images" / "000000.png"
    cv2.imwrite(str(img), np.zeros((100, 160, 3), np.uint8))
    with pytest.raises(InputError, match=r"000000.png: the image is 160 x 100 pixels but camera.json says"):
        load_drive(drive)


def test_config_inf_is_refused(tmp_path):
    from fusionloc.config import load_config

    p = tmp_path / "c.toml"
    p.write_text("[fusion.gnss]\nsigma_floor_m = inf\n")
    with pytest.raises(ConfigError, match=r"c.toml: fusion.gnss.sigma_floor_m = inf: must be a finite number"):
        load_config(p)


# ------------------------------------------------------------------------------------------ library warnings
def test_libpng_and_numpy_warnings_are_counted(tmp_path, capfd):
    import warnings

    import cv2

    from fusionloc.counted import COUNTS, capture_library_warnings
    from fusionloc.datasets.drive import read_image

    ok = tmp_path / "ok.png"
    cv2.imwrite(str(ok), np.zeros((8, 8, 3), np.uint8))
    b = ok.read_bytes()
    data = b"Comment\x00x"
    bad_crc = struct.pack(">I", len(data)) + b"tEXt" + data + struct.pack(">I", zlib.crc32(b"tEXt" + data) ^ 1)
    png = tmp_path / "crc.png"
    png.write_bytes(b[:33] + bad_crc + b[33:])  # an ancillary chunk with a bad CRC: libpng warns, reads on
    assert read_image(png).shape == (8, 8, 3)
    assert "libpng" not in capfd.readouterr().err
    assert any("libpng warning" in k for k in COUNTS)
    saved = warnings.showwarning
    try:
        capture_library_warnings()
        with warnings.catch_warnings():
            warnings.showwarning = __import__("fusionloc.counted", fromlist=["x"])._showwarning
            warnings.simplefilter("default")
            np.log(np.zeros(2))
        assert any("RuntimeWarning: divide by zero" in k for k in COUNTS)
    finally:
        warnings.showwarning = saved


def test_cli_counts_library_warnings_instead_of_printing_them(tmp_path):
    """`fusionloc` installs the capture: OpenCV's own logger is quieted and the tally is printed once."""
    import subprocess
    import sys

    code = ("import sys, warnings; sys.argv = ['fusionloc', 'model', 'info', sys.argv[1]]\n"
            "import numpy as np, cv2\n"
            "from fusionloc import cli\n"
            "from fusionloc.counted import capture_library_warnings\n"
            "capture_library_warnings(); np.log(np.zeros(3)); np.log(np.zeros(3))\n"
            "assert cv2.utils.logging.getLogLevel() == cv2.utils.logging.LOG_LEVEL_ERROR\n"
            "cli.main()\n")
    from tests.test_citymodel_crs import _box_citygml

    p = _box_citygml(tmp_path / "m.gml", "EPSG:25832", 691000.0, 5336000.0, 500.0)
    r = subprocess.run([sys.executable, "-c", code, str(p)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stderr.count("divide by zero") == 2  # logged once, then in the tally (not once per occurrence)
    assert "fusionloc: warnings: 2 x RuntimeWarning: divide by zero" in r.stderr
