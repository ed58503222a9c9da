"""Calibration files in: each format gives the same pinhole camera in OpenCV's pixel convention."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fusionloc.datasets.importers.calibration import read_calibration
from fusionloc.errors import InputError

# the camera every file below describes (OpenCV convention: top-left pixel centre at 0, 0)
W, H, FX, FY, CX, CY = 4000, 3000, 3100.0, 3102.0, 1999.0, 1503.5
DIST = (0.05, -0.1, 0.001, -0.002, 0.02)


def _check(cam, dist=DIST, fy=FY):
    assert (cam.width, cam.height) == (W, H)
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == pytest.approx((FX, fy, CX, CY))
    assert cam.dist == pytest.approx(dist)


def test_opencv_yaml_and_json(tmp_path):
    import cv2

    K = np.array([[FX, 0, CX], [0, FY, CY], [0, 0, 1]])
    fs = cv2.FileStorage(str(tmp_path / "cam.yml"), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", W)
    fs.write("image_height", H)
    fs.write("camera_matrix", K)
    fs.write("distortion_coefficients", np.array(DIST).reshape(1, 5))
    fs.release()
    _check(read_calibration(tmp_path / "cam.yml"))
    (tmp_path / "cam.json").write_text(json.dumps({"image_width": W, "image_height": H, "camera_matrix": K.tolist(),
                                                   "distortion_coefficients": list(DIST)}))
    _check(read_calibration(tmp_path / "cam.json"))


def test_ros_camera_info_yaml(tmp_path):
    (tmp_path / "ost.yaml").write_text(
        f"image_width: {W}\nimage_height: {H}\ncamera_name: phone\n"
        f"camera_matrix:\n  rows: 3\n  cols: 3\n  data: [{FX}, 0, {CX}, 0, {FY}, {CY}, 0, 0, 1]\n"
        "distortion_model: plumb_bob\n"
        f"distortion_coefficients:\n  rows: 1\n  cols: 5\n  data: [{', '.join(map(str, DIST))}]\n")
    _check(read_calibration(tmp_path / "ost.yaml"))


def test_colmap_cameras_txt(tmp_path):
    # COLMAP puts the top-left pixel's centre at (0.5, 0.5)
    (tmp_path / "cameras.txt").write_text(
        "# Camera list with one line of data per camera:\n"
        f"1 OPENCV {W} {H} {FX} {FY} {CX + 0.5} {CY + 0.5} {DIST[0]} {DIST[1]} {DIST[2]} {DIST[3]}\n")
    _check(read_calibration(tmp_path / "cameras.txt"), dist=DIST[:4] + (0.0,))
    (tmp_path / "cameras.txt").write_text(f"1 SIMPLE_RADIAL {W} {H} {FX} {CX + 0.5} {CY + 0.5} 0.05\n")
    _check(read_calibration(tmp_path / "cameras.txt"), dist=(0.05, 0, 0, 0, 0), fy=FX)
    (tmp_path / "cameras.txt").write_text(f"1 OPENCV_FISHEYE {W} {H} {FX} {FY} {CX} {CY} 0 0 0 0\n")
    with pytest.raises(InputError, match="cameras.txt: COLMAP model OPENCV_FISHEYE is not a pinhole"):
        read_calibration(tmp_path / "cameras.txt")


def test_alicevision_sfm_old_and_new(tmp_path):
    new = {"version": ["1", "2", "5"], "intrinsics": [{
        "intrinsicId": "1", "width": str(W), "height": str(H), "sensorWidth": "6.4", "sensorHeight": "4.8",
        "type": "radial3", "focalLength": str(FX / W * 6.4), "pixelRatio": str(FY / FX),
        "principalPoint": [str(CX - W / 2), str(CY - H / 2)],
        "distortionParams": [str(DIST[0]), str(DIST[1]), str(DIST[4])]}]}
    (tmp_path / "cameras.sfm").write_text(json.dumps(new))
    _check(read_calibration(tmp_path / "cameras.sfm"), dist=(DIST[0], DIST[1], 0, 0, DIST[4]))
    old = {"version": ["1", "0", "0"], "intrinsics": [{
        "intrinsicId": "1", "width": W, "height": H, "type": "pinhole", "pxFocalLength": FX,
        "principalPoint": [CX, CY]}]}
    (tmp_path / "old.sfm").write_text(json.dumps(old))
    _check(read_calibration(tmp_path / "old.sfm"), dist=(0,) * 5, fy=FX)


@pytest.mark.parametrize("text,match", [
    ('{"image_width": 10, "image_height": 10}', "no 3x3 camera matrix"),
    ('{"camera_matrix": [[1,0,5],[0,1,5],[0,0,1]]}', "names no image size"),
    ('{"width": 100, "height": 80, "fx": -5, "fy": 5, "cx": 50, "cy": 40}', "positive size and focal"),
    ('{"width": 100, "height": 80, "fx": 5, "fy": 5, "cx": 500, "cy": 40}', "outside the 100x80 image"),
    ('{"width": 100, "height": 80, "fx": 5, "fy": 5, "cx": 50, "cy": 40, "dist": [0,0,0,0,0,0.1,0,0]}',
     "undistort the images first"),
    ("{not json", "invalid JSON"),
])
def test_bad_calibrations_name_file_and_field(tmp_path, text, match):
    (tmp_path / "c.json").write_text(text)
    with pytest.raises(InputError, match=match) as e:
        read_calibration(tmp_path / "c.json")
    assert str(tmp_path / "c.json") in str(e.value)


def test_broken_yaml_is_one_line(tmp_path):
    (tmp_path / "c.yaml").write_text("camera_matrix: [1, 2\n  bad: : :\n")
    with pytest.raises(InputError, match="c.yaml: cannot parse YAML"):
        read_calibration(tmp_path / "c.yaml")
