"""``fusionloc import rosbag``: a drive folder from a ROS 1 or ROS 2 bag (read with the ``rosbags`` library).

Topics: sensor_msgs Image or CompressedImage (the frames), NavSatFix (GNSS, its ENU covariance as the sigmas),
CameraInfo (K and distortion).  plumb_bob distortion goes into camera.json as it is; rational_polynomial (with
k4..k6) and equidistant (fisheye) images are undistorted to a pinhole with the same K, as the drive holds only
OpenCV's five coefficients.  Times are header stamps (the bag's receive time where a stamp is zero).
"""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fusionloc.datasets.importers.common import (
    DEFAULT_MAX_SIDE_PX,
    T_BODY_CAM_VIEW,
    WarningCounter,
    check_inside_model,
    load_model_context,
    log,
    mark_intrinsics_source,
    resize_rgb,
    scaled_size,
    write_rgb,
)
from fusionloc.errors import FusionlocError, InputError
from fusionloc.types import CameraModel, GnssFix

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
GNSS_TYPE, INFO_TYPE = "sensor_msgs/msg/NavSatFix", "sensor_msgs/msg/CameraInfo"
# NavSatFix altitude is above the WGS 84 ellipsoid (REP 145 / the message definition)
NAVSAT_CRS = "EPSG:4979"
# a fix whose covariance is unknown (type 0): a standalone receiver's typical street error
DEFAULT_SIGMA_H_M, DEFAULT_SIGMA_V_M = 3.0, 5.0
_BAYER = {"bayer_rggb8": "BayerBG2RGB", "bayer_bggr8": "BayerRG2RGB", "bayer_gbrg8": "BayerGR2RGB",
          "bayer_grbg8": "BayerGB2RGB"}


@dataclass
class RosbagSummary:
    out: Path
    frames: int
    gnss: int
    topics: dict
    warnings: str
    camera: CameraModel
    crs: str

    def text(self) -> str:
        c = self.camera
        return (f"{self.frames} frames and {self.gnss} GNSS fixes written to {self.out} (warnings: {self.warnings})"
                f"\ntopics {self.topics}; camera {c.width}x{c.height} fx {c.fx:.1f} px; CRS {self.crs}")


def _stamp(msg, bag_ns: int) -> float:
    st = msg.header.stamp
    ns = int(st.sec) * 1_000_000_000 + int(getattr(st, "nanosec", getattr(st, "nsec", 0)))
    return (ns if ns > 0 else bag_ns) * 1e-9


def _field(msg, name: str):
    return getattr(msg, name, getattr(msg, name.upper(), None))  # ROS 1 spells K, D; ROS 2 k, d


def decode_image(msg, msgtype: str, topic: str) -> np.ndarray:
    """An Image or CompressedImage message as (H,W,3) uint8 RGB; InputError naming the topic otherwise."""
    import cv2

    if msgtype.endswith("CompressedImage"):
        bgr = cv2.imdecode(np.frombuffer(bytes(msg.data), np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            raise InputError(topic, f"CompressedImage ({msg.format}) cannot be decoded")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    enc, h, w, step = str(msg.encoding).lower(), int(msg.height), int(msg.width), int(msg.step)
    channels = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8uc1": 1, "8uc3": 3, "mono16": 2,
                "16uc1": 2, **dict.fromkeys(_BAYER, 1)}
    if enc not in channels:
        raise InputError(topic, f"image encoding '{msg.encoding}' is not supported (rgb8, bgr8, rgba8, bgra8, "
                                "mono8, mono16, bayer_*8)")
    buf = np.frombuffer(bytes(msg.data), np.uint8)
    if buf.size < h * step or step < w * channels[enc]:
        raise InputError(topic, f"image data ({buf.size} bytes) is smaller than height x step ({h} x {step})")
    rows = buf[: h * step].reshape(h, step)[:, : w * channels[enc]]
    if enc in ("mono16", "16uc1"):
        big = bool(msg.is_bigendian)
        px = rows.copy().view(">u2" if big else "<u2").reshape(h, w)
        return np.repeat((px >> 8).astype(np.uint8)[..., None], 3, axis=2)
    a = rows.reshape(h, w, channels[enc])
    if enc in _BAYER:
        return cv2.cvtColor(a[..., 0], getattr(cv2, "COLOR_" + _BAYER[enc]))
    if channels[enc] == 1:
        return np.repeat(a, 3, axis=2)
    if enc.startswith("bgr") or enc == "8uc3":
        a = a[..., 2::-1] if enc != "8uc3" else a[..., ::-1]
    return np.ascontiguousarray(a[..., :3])


def _camera_from_info(msg, topic: str) -> tuple[CameraModel, str, np.ndarray]:
    """The camera of a CameraInfo message, its distortion model and coefficients."""
    from fusionloc.datasets.importers.calibration import opencv_dist

    K = np.asarray(_field(msg, "k"), float).reshape(3, 3)
    D = np.asarray(_field(msg, "d"), float).ravel()
    model = str(msg.distortion_model or "plumb_bob").lower()
    w, h = int(msg.width), int(msg.height)
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(topic, "CameraInfo K has no focal length (uncalibrated camera): give --calibration")
    if int(msg.binning_x) > 1 or int(msg.binning_y) > 1:
        raise InputError(topic, "CameraInfo with binning is not supported: give --calibration")
    if model in ("plumb_bob", "rational_polynomial"):
        try:
            dist = opencv_dist(D, topic, "CameraInfo D")
            return CameraModel(w, h, K[0, 0], K[1, 1], K[0, 2], K[1, 2], dist), "none", D
        except InputError:
            return CameraModel(w, h, K[0, 0], K[1, 1], K[0, 2], K[1, 2]), "opencv", D
    if model in ("equidistant", "fisheye"):
        return CameraModel(w, h, K[0, 0], K[1, 1], K[0, 2], K[1, 2]), "fisheye", D
    raise InputError(topic, f"CameraInfo distortion_model '{msg.distortion_model}' is not supported "
                            "(plumb_bob, rational_polynomial, equidistant)")


def _undistorter(camera: CameraModel, kind: str, D: np.ndarray):
    """A function that undistorts an image to the pinhole ``camera`` (same K), or None when none is needed."""
    import cv2

    if kind == "none":
        return None
    size = (camera.width, camera.height)
    if kind == "fisheye":
        m1, m2 = cv2.fisheye.initUndistortRectifyMap(camera.K, D[:4].reshape(4, 1), np.eye(3), camera.K, size,
                                                     cv2.CV_32FC1)
    else:
        m1, m2 = cv2.initUndistortRectifyMap(camera.K, D, np.eye(3), camera.K, size, cv2.CV_32FC1)
    return lambda img: cv2.remap(img, m1, m2, cv2.INTER_LINEAR)


def _pick_topic(conns, wanted: str | None, types: tuple[str, ...], what: str, bag: Path, required: bool = True):
    listing = ", ".join(f"{c.topic} ({c.msgtype})" for c in sorted(conns, key=lambda c: c.topic)) or "none"
    if wanted:
        hit = [c for c in conns if c.topic == wanted]
        if not hit:
            raise InputError(bag, f"no topic '{wanted}'; the bag has: {listing}")
        if hit[0].msgtype not in types:
            raise InputError(bag, f"topic '{wanted}' is {hit[0].msgtype}, not {' or '.join(types)}")
        return wanted
    found = sorted({c.topic for c in conns if c.msgtype in types})
    if len(found) == 1:
        return found[0]
    if not found and not required:
        return None
    flag = {"image": "--image-topic", "GNSS": "--gnss-topic", "camera info": "--camera-info-topic"}[what]
    if not found:
        raise InputError(bag, f"no {what} topic ({' or '.join(types)}); the bag has: {listing}")
    raise InputError(bag, f"{len(found)} {what} topics ({', '.join(found)}): choose one with {flag}")


def _open_reader(bag: Path):
    from rosbags.highlevel import AnyReader

    if not bag.exists():
        raise InputError(bag, "bag not found")
    path = bag.parent if bag.is_file() and bag.suffix in (".db3", ".mcap") else bag
    try:
        reader = AnyReader([path])
        reader.open()
    except Exception as e:  # rosbags raises its own error classes per format
        raise InputError(bag, f"cannot read the bag ({type(e).__name__}: {e})") from None
    return reader


def _first_pass(reader, conns, t_gnss: str, t_info: str | None, warn: WarningCounter):
    """GNSS fixes (t, lon, lat, h, sigma) and the first CameraInfo's camera of the bag (None without one)."""
    camera, kind, D, fixes = None, "none", None, []
    for conn, bag_ns, raw in reader.messages(connections=[c for c in conns if c.topic in (t_gnss, t_info)]):
        msg = reader.deserialize(raw, conn.msgtype)
        if conn.topic == t_info:
            if camera is None:
                camera, kind, D = _camera_from_info(msg, t_info)
            continue
        t = _stamp(msg, bag_ns)
        if int(msg.status.status) < 0 or not np.isfinite([msg.latitude, msg.longitude, msg.altitude]).all():
            warn.warn("GNSS without fix", f"{t_gnss}: fix at {t:.3f} s has no position (status NO_FIX or NaN); "
                                          "skipped")
            continue
        cov = np.asarray(msg.position_covariance, float).reshape(3, 3)
        ok = int(msg.position_covariance_type) > 0 and np.all(np.diag(cov) > 0)
        if not ok:
            warn.warn("GNSS covariance unknown", f"{t_gnss}: no covariance; sigma {DEFAULT_SIGMA_H_M} m "
                                                 f"horizontal, {DEFAULT_SIGMA_V_M} m vertical assumed")
        sig = np.sqrt(np.diag(cov)) if ok else np.array([DEFAULT_SIGMA_H_M, DEFAULT_SIGMA_H_M, DEFAULT_SIGMA_V_M])
        fixes.append((t, msg.longitude, msg.latitude, msg.altitude, sig))
    fixes.sort(key=lambda r: r[0])
    return fixes, camera, kind, D


def _fixes_in_crs(fixes, model, bag: Path, source_crs: str | None = None):
    """(N,3) local-frame fix positions, the CRS name, origin, model context (or None) and manifest models."""
    from fusionloc.geo import crs_name, parse_srs, transformer, utm_crs_for

    ll = np.array([f[1:4] for f in fixes], float)
    if model is not None:
        ctx = load_model_context(model, source_crs)
        dst, origin, models = parse_srs(ctx.crs, model), ctx.origin, ctx.drive_models()
    else:
        ctx, dst, models = None, utm_crs_for(ll[0, 0], ll[0, 1]), {}
        log.warning("no --model: the drive's CRS is %s (ellipsoidal heights) and it lists no city model",
                    crs_name(dst))
    x, y, z = transformer(parse_srs(NAVSAT_CRS), dst).transform(ll[:, 0], ll[:, 1], ll[:, 2])
    xyz = np.column_stack([x, y, z])
    if not np.all(np.isfinite(xyz)):
        raise InputError(bag, f"GNSS fixes cannot be transformed into {crs_name(dst)}")
    if dst.is_compound and np.allclose(xyz[:, 2], ll[:, 2], atol=1e-6):
        log.warning("no geoid grid for ellipsoidal to %s heights: GNSS heights stay ellipsoidal (tens of metres "
                    "from the model's); install the PROJ grid or check the heights", crs_name(dst))
    if ctx is None:
        origin = np.floor(xyz.min(axis=0))
    xyz = xyz - origin
    if ctx is not None:
        check_inside_model(ctx, xyz, str(bag))
    return xyz, (ctx.crs if ctx is not None else crs_name(dst)), origin, models


def import_rosbag(bag: str | Path, out: str | Path, *, model: str | Path | None = None, image_topic: str | None = None,
                  gnss_topic: str | None = None, camera_info_topic: str | None = None,
                  calibration: str | Path | None = None, max_side: int | None = DEFAULT_MAX_SIDE_PX, every: int = 1,
                  platform: str = "vehicle", force: bool = False, source_crs: str | None = None) -> RosbagSummary:
    """Write a drive folder at ``out`` from a ROS bag; the camera from CameraInfo or ``calibration``.

    Two passes over the bag (GNSS and camera first, then the images, written as they are read), so that a bag of
    any length needs memory for one image.
    """
    from fusionloc.datasets.drive import write_drive_tables
    from fusionloc.datasets.importers.calibration import read_calibration

    bag, out = Path(bag), Path(out)
    if platform not in ("vehicle", "handheld"):
        raise FusionlocError(f"--platform must be vehicle or handheld, not '{platform}'")
    if (out / "manifest.json").exists() and not force:
        raise InputError(out, "a drive folder is already there (give --force to overwrite it)")
    warn = WarningCounter()
    reader = _open_reader(bag)
    try:
        conns = reader.connections
        t_img = _pick_topic(conns, image_topic, IMAGE_TYPES, "image", bag)
        t_gnss = _pick_topic(conns, gnss_topic, (GNSS_TYPE,), "GNSS", bag)
        t_info = None if calibration else _pick_topic(conns, camera_info_topic, (INFO_TYPE,), "camera info", bag,
                                                      required=False)
        if calibration is None and t_info is None:
            raise InputError(bag, "no CameraInfo topic: give --calibration (the bag has: "
                                  + ", ".join(sorted({c.topic for c in conns})) + ")")
        fixes, camera, kind, D = _first_pass(reader, conns, t_gnss, t_info, warn)
        if calibration:
            camera, kind, D = read_calibration(calibration), "none", None
        if not fixes:
            raise InputError(bag, f"topic {t_gnss} holds no GNSS fix with a position")
        if camera is None:
            raise InputError(bag, f"topic {t_info} holds no CameraInfo message")
        xyz, crs, origin, models = _fixes_in_crs(fixes, model, bag, source_crs)

        undistort = _undistorter(camera, kind, D)
        factor = scaled_size(camera.width, camera.height, max_side)
        out.mkdir(parents=True, exist_ok=True)
        frames, cam_out, n_seen = [], camera, 0
        for conn, bag_ns, raw in reader.messages(connections=[c for c in conns if c.topic == t_img]):
            n_seen += 1
            if (n_seen - 1) % every:
                continue
            msg = reader.deserialize(raw, conn.msgtype)
            t = _stamp(msg, bag_ns)
            rgb = decode_image(msg, conn.msgtype, t_img)
            if rgb.shape[:2] != (camera.height, camera.width):
                warn.warn("image size", f"{t_img}: image at {t:.3f} s is {rgb.shape[1]}x{rgb.shape[0]}, the "
                                        f"camera {camera.width}x{camera.height}; skipped")
                continue
            if undistort is not None:
                rgb = undistort(rgb)
            rgb, cam_out = resize_rgb(rgb, camera, factor)
            name = f"images/{len(frames):06d}.jpg"
            write_rgb(out / name, rgb)
            frames.append((t, name, ""))
    finally:
        reader.close()
    if not n_seen:
        raise InputError(bag, f"topic {t_img} holds no image")
    if not frames:
        raise InputError(bag, f"no image on {t_img} matches the camera's size {camera.width}x{camera.height}")
    frames.sort(key=lambda r: r[0])
    t0 = min(frames[0][0], fixes[0][0])  # every time of the drive from 0
    frames = [(t - t0, name, mask) for t, name, mask in frames]
    gnss, last = [], None
    for (t, *_rest, sig), p in zip(fixes, xyz):
        if last is not None and t <= last:
            warn.warn("GNSS time repeated", f"{t_gnss}: fix at {t:.3f} s repeats a time; skipped")
            continue
        gnss.append(GnssFix(t - t0, p.copy(), np.asarray(sig, float)))
        last = t
    meta = {"generator": "fusionloc import rosbag", "platform": platform, "source": str(bag.resolve()),
            "topics": {"image": t_img, "gnss": t_gnss, "camera_info": t_info},
            "t0_utc": dt.datetime.fromtimestamp(t0, dt.timezone.utc).isoformat(), "gnss_crs": NAVSAT_CRS,
            "undistorted": kind != "none", "working_max_side_px": max_side, "scale": factor,
            "warnings": dict(warn.counts)}
    write_drive_tables(out, name=bag.stem, crs=crs, origin=origin, camera=cam_out, T_body_cam=T_BODY_CAM_VIEW,
                       lever_arm=np.zeros(3), frames=frames, gnss=gnss, reference=None, models=models, meta=meta)
    mark_intrinsics_source(out, "calibration" if calibration is not None else "camera_info")
    return RosbagSummary(out, len(frames), len(gnss), meta["topics"], warn.summary(), cam_out, crs)
