"""Route 3 (Arcisstraße, Munich): the seed paper's own mobile-mapping drive as a fusionloc drive folder.

The source folder (``route3-munich``) holds 16 images ``307t_2021_031121_<SSSSSS>_<mmm>_9.jpg`` (time tag
SSSSSS.mmm s, GPS seconds of week), ``gnss/9_Route3.txt`` (one ``E N h`` row per image in sorted file-name order,
EPSG:25832, from a high-grade GNSS/INS), building masks and the LoD2 mesh ``mesh/TUM_LoD2.obj`` (absolute UTM).

Frames (body = the GNSS/INS reference point, x forward along the track, y left, z up):
- reference T_world_body: the GNSS/INS position, yaw and pitch from the track (central differences), roll 0
  (the file has positions only);
- T_body_cam: the mount angles are given in a vehicle frame with x pointing backwards, so
  ``R_body_cam = Rz(180°) · Rz(yaw) Ry(pitch) Rx(roll) · Rx(PITCH_CORRECTION_DEG)`` with an OpenCV camera, the last
  factor from the street's vanishing point (``street_vanishing_point``); the translation is the lever arm read as
  an x-forward body vector (camera 2.31 m ahead of and 0.75 m right of the reference point);
- the GNSS table is the reference positions themselves with a stated sigma, so lever_arm (antenna in body) = 0.

The reference's distortion terms have no stated model or units and are not applied (dist = 0); the principal
point is the image centre.  The measurements behind each choice, with their commands: docs/route3.md.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from fusionloc.datasets.drive import Drive, load_drive, write_drive_tables
from fusionloc.errors import InputError
from fusionloc.geometry import body_pose_from_heading, make_T
from fusionloc.types import CameraModel, GnssFix, Trajectory

CRS = "EPSG:25832"
WIDTH, HEIGHT = 2464, 2056
PRINCIPAL_DISTANCE_M = 0.0082198514
PIXEL_SIZE_M = 3.45e-6
LEVER_ARM_M = np.array([2.3104, -0.7484, 0.1080])  # camera vs GNSS/INS point, vehicle frame
MOUNT_DEG = {"roll": -101.2307, "pitch": -0.0849, "yaw": 85.3330}
GNSS_SIGMA_M = np.array([0.05, 0.05, 0.10])  # stated for the high-grade GNSS/INS (E, N, U)
#: the camera looks this much higher than the mount angles on a level body say (street vanishing point, measured
#: on all 16 frames by ``street_vanishing_point``: 43.7 px lower than predicted at c = 2382.6 px)
PITCH_CORRECTION_DEG = 1.05

_NAME = re.compile(r"_(\d{6})_(\d{3})_\d+\.(?:jpe?g|png)$", re.IGNORECASE)


def mount_rotation(convention: str = "x_back", pitch_correction_deg: float = PITCH_CORRECTION_DEG) -> np.ndarray:
    """R_body_cam (body x forward, y left, z up; OpenCV camera) from the mount angles, the optical axis turned up
    by ``pitch_correction_deg`` (the measured vanishing point; 0 = the angles alone).

    convention "x_back" (what the data supports): the ZYX angles live in a vehicle frame with x backwards,
    i.e. Rz(180°) · R_ZYX.  "literal": R_ZYX in the x-forward body frame (looks backwards).  "frd_photogrammetric":
    x forward, y right, z down vehicle frame and a camera with z backwards (y up).
    """
    m = MOUNT_DEG
    R = Rotation.from_euler("ZYX", [m["yaw"], m["pitch"], m["roll"]], degrees=True).as_matrix()
    if convention == "x_back":
        R = np.diag([-1.0, -1.0, 1.0]) @ R
    elif convention == "frd_photogrammetric":
        F = np.diag([1.0, -1.0, -1.0])
        R = F @ R @ F
    elif convention != "literal":
        raise ValueError(f"unknown mount convention {convention!r}")
    return R @ Rotation.from_euler("x", pitch_correction_deg, degrees=True).as_matrix()


def T_body_cam(convention: str = "x_back", pitch_correction_deg: float = PITCH_CORRECTION_DEG) -> np.ndarray:
    return make_T(mount_rotation(convention, pitch_correction_deg), LEVER_ARM_M)


def street_vanishing_point(grey: np.ndarray, guess_uv: np.ndarray, *, min_length_px: float = 80.0,
                           radius_px: float = 400.0, tol_px: float = 3.0, seed: int = 0) -> tuple[np.ndarray, int]:
    """(u, v) of the vanishing point the most line length runs through near ``guess_uv``, and its inlier count.

    Why: the street's vanishing point is the camera's orientation relative to the driving direction, without
    the city model, the matcher or the lever arm.  LSD segments longer than ``min_length_px`` (neither near
    vertical nor near horizontal: lane markings, kerbs, facade lines), RANSAC over pairs within ``radius_px`` of
    the guess, scored by the length of the segments whose lines pass within ``tol_px``, then least squares."""
    import cv2

    seg = cv2.createLineSegmentDetector().detect(grey)[0]
    if seg is None or len(seg) < 2:
        return np.full(2, np.nan), 0
    seg = seg.reshape(-1, 4).astype(np.float64)
    length = np.hypot(seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1])
    ang = np.degrees(np.arctan2(seg[:, 3] - seg[:, 1], seg[:, 2] - seg[:, 0])) % 180.0
    keep = (length > min_length_px) & (np.abs(ang - 90.0) > 12.0) & (np.minimum(ang, 180.0 - ang) > 4.0)
    seg, length = seg[keep], length[keep]
    if len(seg) < 2:
        return np.full(2, np.nan), 0
    lines = np.cross(np.c_[seg[:, :2], np.ones(len(seg))], np.c_[seg[:, 2:], np.ones(len(seg))])
    lines /= np.linalg.norm(lines[:, :2], axis=1, keepdims=True)
    rng = np.random.default_rng(seed)
    best, best_score = None, -1.0
    for _ in range(2000):
        i, j = rng.choice(len(lines), 2, replace=False)
        x = np.cross(lines[i], lines[j])
        if abs(x[2]) < 1e-12:
            continue
        x = x[:2] / x[2]
        if np.linalg.norm(x - guess_uv) > radius_px:
            continue
        score = float(length[np.abs(lines[:, :2] @ x + lines[:, 2]) < tol_px].sum())
        if score > best_score:
            best, best_score = x, score
    if best is None:
        return np.full(2, np.nan), 0
    for _ in range(3):
        w = length * (np.abs(lines[:, :2] @ best + lines[:, 2]) < tol_px)
        best = np.linalg.lstsq(lines[:, :2] * w[:, None], -lines[:, 2] * w, rcond=None)[0]
    return best, int((np.abs(lines[:, :2] @ best + lines[:, 2]) < tol_px).sum())


def camera_model() -> CameraModel:
    """The full-resolution pinhole camera: c = principal distance / pixel size, principal point at the centre."""
    f = PRINCIPAL_DISTANCE_M / PIXEL_SIZE_M
    return CameraModel(WIDTH, HEIGHT, f, f, (WIDTH - 1) / 2.0, (HEIGHT - 1) / 2.0)


def image_time(path: str | Path) -> float:
    """Seconds from a Route 3 file name (``..._<SSSSSS>_<mmm>_9.jpg`` -> SSSSSS.mmm)."""
    m = _NAME.search(Path(path).name)
    if not m:
        raise InputError(path, "not a Route 3 image name (expected ..._<SSSSSS>_<mmm>_<cam>.jpg)")
    return int(m.group(1)) + int(m.group(2)) / 1000.0


def track_poses(positions: np.ndarray) -> np.ndarray:
    """(N,4,4) T_world_body along a track of positions: yaw and pitch from central differences, roll 0."""
    p = np.asarray(positions, float)
    if len(p) < 2:
        raise ValueError("a track needs at least two positions for its heading")
    d = np.gradient(p, axis=0)
    yaw = np.arctan2(d[:, 1], d[:, 0])
    # body_pose_from_heading's pitch is about the body y axis (left): nose up is a negative rotation
    pitch = -np.arctan2(d[:, 2], np.hypot(d[:, 0], d[:, 1]))
    return np.stack([body_pose_from_heading(q, y, pt) for q, y, pt in zip(p, yaw, pitch)])


def read_route3(route3_dir: str | Path) -> dict:
    """The Route 3 files in time order: images, masks, times and the E N h rows (absolute, EPSG:25832)."""
    root = Path(route3_dir)
    img_dir, gpath = root / "images", root / "gnss" / "9_Route3.txt"
    if not img_dir.is_dir() or not gpath.is_file():
        raise InputError(root, "not a Route 3 folder (needs images/ and gnss/9_Route3.txt)")
    images = sorted(p for p in img_dir.iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png"))
    if len(images) < 2:
        raise InputError(img_dir, f"needs at least 2 images, found {len(images)}")
    try:
        enh = np.loadtxt(gpath, ndmin=2)
    except ValueError as e:
        raise InputError(gpath, f"bad GNSS rows ({e}); expected 'E N h' per line") from None
    if enh.shape != (len(images), 3):
        raise InputError(gpath, f"{enh.shape[0]} rows of {enh.shape[1]} values for {len(images)} images; "
                                "expected one 'E N h' row per image")
    times = np.array([image_time(p) for p in images])  # row k belongs to the k-th image in sorted name order
    order = np.argsort(times, kind="stable")
    if np.any(np.diff(times[order]) <= 0):
        raise InputError(img_dir, "two images have the same time tag")
    masks = []
    for p in images:
        # the Cityscapes masks carry the sky too (model_edges' region search uses it); the binary ones do not
        m = next((q for q in (root / d / (p.stem + "_seg.png") for d in ("masks-cityscapes", "masks-buildings"))
                  if q.is_file()), None)
        masks.append(m)
    return {"images": [images[i] for i in order], "masks": [masks[i] for i in order], "t": times[order],
            "enh": enh[order], "mesh": root / "mesh" / "TUM_LoD2.obj"}


def route3_drive(route3_dir: str | Path, work_dir: str | Path, *, mount: str = "x_back",
                 pitch_correction_deg: float = PITCH_CORRECTION_DEG, gnss_sigma_m: np.ndarray = GNSS_SIGMA_M) -> Drive:
    """Write the Route 3 drive folder under ``work_dir/route3-munich`` and load it.

    Images, masks and the OBJ are referenced by absolute path (not copied).  The local origin is the first
    GNSS position rounded down to whole metres (float64); the reference is the GNSS/INS track.
    """
    src = read_route3(route3_dir)
    if not src["mesh"].is_file():
        raise InputError(src["mesh"], "Route 3 LoD2 mesh not found")
    origin = np.floor(src["enh"][0])
    pos = src["enh"] - origin
    t = src["t"]
    poses = track_poses(pos)
    reference = Trajectory(t=t, poses=poses, name="reference")
    gnss = [GnssFix(float(ti), p.copy(), np.asarray(gnss_sigma_m, float).copy()) for ti, p in zip(t, pos)]
    frames = [(float(ti), str(img.resolve()), str(m.resolve()) if m else "")
              for ti, img, m in zip(t, src["images"], src["masks"])]
    out = Path(work_dir) / "route3-munich"
    meta = {"source": str(Path(route3_dir).resolve()), "mount_convention": mount,
            "pitch_correction_deg": float(pitch_correction_deg),
            "mount_deg": MOUNT_DEG, "lever_arm_vehicle_m": LEVER_ARM_M.tolist(),
            "body": "GNSS/INS reference point; x forward along the track, y left, z up; roll 0 (positions only)",
            "gnss": f"the reference positions with sigma {list(map(float, gnss_sigma_m))} m (E, N, U)",
            "distortion": "reference terms A1, A2, B1, B2 not applied (no stated model)"}
    write_drive_tables(out, name="route3-munich", crs=CRS, origin=origin, camera=camera_model(),
                       T_body_cam=T_body_cam(mount, pitch_correction_deg), lever_arm=np.zeros(3), frames=frames,
                       gnss=gnss,
                       reference=reference, models={2: str(src["mesh"].resolve())}, seed=None, meta=meta)
    return load_drive(out)
