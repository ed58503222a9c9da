"""Camera calibration files in: OpenCV YAML/JSON (also ROS camera_info YAML), COLMAP cameras.txt, AliceVision
cameras.sfm and the drive's own camera.json, all to one pinhole camera with OpenCV distortion (k1, k2, p1, p2, k3).

Pixel convention of the result: OpenCV's, the centre of the top-left pixel at (0, 0).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from fusionloc.errors import InputError
from fusionloc.types import CameraModel

_K_KEYS = ("camera_matrix", "cameraMatrix", "K", "intrinsic_matrix", "intrinsics", "mtx")
_DIST_KEYS = ("distortion_coefficients", "dist_coeffs", "distCoeffs", "dist", "D", "distortion")
_WIDTH_KEYS = ("image_width", "width", "imageWidth")
_HEIGHT_KEYS = ("image_height", "height", "imageHeight")


def opencv_dist(coeffs, path, what: str = "distortion") -> tuple[float, float, float, float, float]:
    """(k1, k2, p1, p2, k3) from an OpenCV coefficient list; refuses models the drive format cannot hold."""
    c = [float(x) for x in np.asarray(coeffs if coeffs is not None else [], float).ravel()]
    if len(c) > 5 and any(abs(x) > 0 for x in c[5:]):
        raise InputError(path, f"{what} has {len(c)} coefficients (rational/thin-prism); the drive format holds "
                               "OpenCV's 5 (k1, k2, p1, p2, k3): undistort the images first")
    if len(c) not in (0, 4, 5, 8, 12, 14):
        raise InputError(path, f"{what} needs 4, 5 or more OpenCV coefficients, not {len(c)}")
    return tuple((c + [0.0] * 5)[:5])  # type: ignore[return-value]


def _camera(path, w, h, fx, fy, cx, cy, dist=(0.0,) * 5) -> CameraModel:
    vals = np.array([w, h, fx, fy, cx, cy], float)
    if not np.all(np.isfinite(vals)) or w < 1 or h < 1 or fx <= 0 or fy <= 0:
        raise InputError(path, f"calibration needs a positive size and focal length (got width {w}, height {h}, "
                               f"fx {fx}, fy {fy})")
    if not (0 <= cx < w and 0 <= cy < h):
        raise InputError(path, f"principal point ({cx:.1f}, {cy:.1f}) lies outside the {int(w)}x{int(h)} image")
    return CameraModel(int(w), int(h), float(fx), float(fy), float(cx), float(cy), tuple(map(float, dist)))


def _first(d: dict, keys):
    for k in keys:
        if k in d:
            return d[k]
    return None


def _matrix(v):
    """A matrix given as nested lists, a flat list or an OpenCV/ROS {'rows', 'cols', 'data'} map."""
    if isinstance(v, dict):
        v = v.get("data", v.get("values"))
    return None if v is None else np.asarray(v, float)


def _from_mapping(d: dict, path) -> CameraModel:
    if all(k in d for k in ("fx", "fy", "cx", "cy")):  # the drive's camera.json
        w, h = _first(d, _WIDTH_KEYS), _first(d, _HEIGHT_KEYS)
        K = np.array([[d["fx"], 0, d["cx"]], [0, d["fy"], d["cy"]], [0, 0, 1]], float)
    else:
        Kv = _matrix(_first(d, _K_KEYS))
        w, h = _first(d, _WIDTH_KEYS), _first(d, _HEIGHT_KEYS)
        if Kv is None or Kv.size != 9:
            raise InputError(path, f"no 3x3 camera matrix (one of {', '.join(_K_KEYS)})")
        K = Kv.reshape(3, 3)
    if w is None or h is None:
        raise InputError(path, "calibration names no image size (image_width / image_height)")
    dist = opencv_dist(_matrix(_first(d, _DIST_KEYS)), path)
    return _camera(path, float(w), float(h), K[0, 0], K[1, 1], K[0, 2], K[1, 2], dist)


def _read_opencv_yaml(path: Path) -> CameraModel:
    import cv2

    text = path.read_text(errors="replace")
    if not text.lstrip().startswith("%YAML"):
        text = "%YAML:1.0\n" + text  # ROS camera_info YAML has no directive; OpenCV's reader wants one
    try:
        fs = cv2.FileStorage(text, cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)
    except (cv2.error, SystemError) as e:  # OpenCV's parser error surfaces as SystemError in its bindings
        raise InputError(path, f"cannot parse YAML ({str(e).strip().splitlines()[-1][:120]})") from None
    d: dict = {}
    root = fs.root()
    for key in root.keys():
        node = root.getNode(key)
        if node.isMap():
            if not node.getNode("dt").empty():  # !!opencv-matrix
                d[key] = node.mat()
            elif node.getNode("data").isSeq():  # ROS camera_info: {rows, cols, data: [...]}
                seq = node.getNode("data")
                d[key] = np.array([seq.at(i).real() for i in range(seq.size())])
        elif node.isSeq():
            d[key] = [node.at(i).real() for i in range(node.size())]
        elif node.isReal() or node.isInt():
            d[key] = node.real()
    fs.release()
    return _from_mapping(d, path)


def _read_colmap(path: Path) -> CameraModel:
    rows = [ln.split() for ln in path.read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    if not rows:
        raise InputError(path, "no camera line (CAMERA_ID MODEL WIDTH HEIGHT PARAMS...)")
    if len(rows) > 1:
        raise InputError(path, f"{len(rows)} cameras; the drive format holds one (keep its line only)")
    try:
        model, w, h, p = rows[0][1], int(rows[0][2]), int(rows[0][3]), [float(x) for x in rows[0][4:]]
    except (IndexError, ValueError):
        raise InputError(path, "bad camera line (CAMERA_ID MODEL WIDTH HEIGHT PARAMS...)") from None
    layouts = {"SIMPLE_PINHOLE": 3, "PINHOLE": 4, "SIMPLE_RADIAL": 4, "RADIAL": 5, "OPENCV": 8, "FULL_OPENCV": 12}
    if model not in layouts:
        raise InputError(path, f"COLMAP model {model} is not a pinhole/OpenCV model; use one of "
                               f"{', '.join(layouts)} or undistort the images first")
    if len(p) != layouts[model]:
        raise InputError(path, f"COLMAP {model} takes {layouts[model]} parameters, not {len(p)}")
    if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
        fx = fy = p[0]
        cx, cy = p[1], p[2]
        dist = [p[3] if len(p) > 3 else 0.0, p[4] if len(p) > 4 else 0.0, 0.0, 0.0, 0.0]
    else:
        fx, fy, cx, cy = p[:4]
        dist = opencv_dist(p[4:], path, f"COLMAP {model}") if len(p) > 4 else [0.0] * 5
    # COLMAP puts the top-left pixel's centre at (0.5, 0.5)
    return _camera(path, w, h, fx, fy, cx - 0.5, cy - 0.5, dist)


def _version(v) -> tuple[int, ...]:
    try:
        return tuple(int(x) for x in v)
    except (TypeError, ValueError):
        return (1, 0, 0)


def _read_alicevision(path: Path, d: dict) -> CameraModel:
    intr = d.get("intrinsics") or []
    if len(intr) != 1:
        raise InputError(path, f"{len(intr)} intrinsics; the drive format holds one camera")
    it, ver = intr[0], _version(d.get("version", ["1", "0", "0"]))
    kind = str(it.get("type", "pinhole"))
    try:
        w, h = float(it["width"]), float(it["height"])
        params = [float(x) for x in it.get("distortionParams", [])]
        pp = [float(x) for x in it.get("principalPoint", [w / 2, h / 2])]
        if ver < (1, 2, 1):
            pp = [pp[0] - w / 2, pp[1] - h / 2]
        if ver < (1, 2, 0):
            fx = fy = float(it["pxFocalLength"])
        elif ver < (1, 2, 2):
            fx, fy = (float(x) for x in it["pxFocalLength"])
        else:
            fx = float(it["focalLength"]) / float(it["sensorWidth"]) * w
            ratio = float(it.get("pixelRatio", 1.0))
            fy = fx / ratio if ver < (1, 2, 5) else fx * ratio
    except (KeyError, TypeError, ValueError) as e:
        raise InputError(path, f"intrinsic misses or has a bad field ({e!r})") from None
    if kind == "pinhole":
        dist = [0.0] * 5
    elif kind in ("radial1", "radial3"):
        k = (params + [0.0] * 3)[:3]
        dist = [k[0], k[1], 0.0, 0.0, k[2]]
    else:
        raise InputError(path, f"AliceVision intrinsic type '{kind}' is not pinhole/radial1/radial3; "
                               "undistort the images first")
    return _camera(path, w, h, fx, fy, w / 2 + pp[0], h / 2 + pp[1], dist)


def read_calibration(path: str | Path) -> CameraModel:
    """The camera of a calibration file (format chosen by name and content); InputError naming file and field."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "calibration file not found")
    name = path.name.lower()
    if name.endswith(".txt"):
        return _read_colmap(path)
    if name.endswith((".yaml", ".yml")):
        return _read_opencv_yaml(path)
    if name.endswith((".json", ".sfm")):
        try:
            d = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise InputError(path, f"invalid JSON ({e})") from None
        if not isinstance(d, dict):
            raise InputError(path, "calibration JSON must be an object")
        if "intrinsics" in d and isinstance(d["intrinsics"], list):
            return _read_alicevision(path, d)
        return _from_mapping(d, path)
    raise InputError(path, "unknown calibration format (OpenCV .yaml/.yml/.json, COLMAP cameras.txt, "
                           "AliceVision .sfm)")
