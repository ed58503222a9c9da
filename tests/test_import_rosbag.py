"""`fusionloc import rosbag`: drive folders from small ROS 1 and ROS 2 bags that the tests write with rosbags."""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from pyproj import Transformer

sys.path.insert(0, str(Path(__file__).parent))
from _import_data import POINTS, TO_LATLON, write_cube_model  # noqa: E402

from fusionloc.datasets.drive import load_drive
from fusionloc.datasets.importers.rosbag import import_rosbag
from fusionloc.errors import InputError

W, H = 64, 48
K = np.array([[50.0, 0, 31.5], [0, 51.0, 23.5], [0, 0, 1]])
T0_NS = 1_700_000_000 * 10**9


def _typestore(ros1: bool):
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)


def _header(ts, ns: int, ros1: bool):
    Time, Header = ts.types["builtin_interfaces/msg/Time"], ts.types["std_msgs/msg/Header"]
    stamp = Time(sec=ns // 10**9, nanosec=ns % 10**9)
    return Header(seq=0, stamp=stamp, frame_id="cam") if ros1 else Header(stamp=stamp, frame_id="cam")


def _rgb(k: int) -> np.ndarray:
    img = np.zeros((H, W, 3), np.uint8)
    img[:, :, 0] = 40 * k % 255
    img[10:20, 5:15] = (0, 255, 0)
    return img


def write_bag(path: Path, *, ros1: bool, compressed: bool = False, frames: int = 3, gnss: bool = True,
              info: bool = True, distortion=("plumb_bob", [0.01, 0.0, 0.0, 0.0, 0.0]), covariance_type: int = 2,
              second_camera: bool = False):
    """A bag with /cam/image (Image rgb8 or CompressedImage JPEG), /gps/fix (NavSatFix at 2 Hz over POINTS'
    first two) and /cam/info (CameraInfo once)."""
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import Writer as Writer2

    ts = _typestore(ros1)
    m = ts.types
    serialize = ts.serialize_ros1 if ros1 else ts.serialize_cdr
    writer = Writer1(path) if ros1 else Writer2(path, version=8)
    with writer:
        img_type = "sensor_msgs/msg/CompressedImage" if compressed else "sensor_msgs/msg/Image"
        c_img = writer.add_connection("/cam/image", img_type, typestore=ts)
        c_img2 = writer.add_connection("/cam2/image", img_type, typestore=ts) if second_camera else None
        c_gps = writer.add_connection("/gps/fix", "sensor_msgs/msg/NavSatFix", typestore=ts) if gnss else None
        c_inf = writer.add_connection("/cam/info", "sensor_msgs/msg/CameraInfo", typestore=ts) if info else None
        msgs = []
        if info:
            roi = m["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
            kw = dict(header=_header(ts, T0_NS, ros1), height=H, width=W, distortion_model=distortion[0],
                      binning_x=0, binning_y=0, roi=roi)
            arrays = dict(d=np.array(distortion[1], float), k=K.ravel(), r=np.eye(3).ravel(),
                          p=np.c_[K, np.zeros(3)].ravel())
            kw.update({(k.upper() if ros1 else k): v for k, v in arrays.items()})
            msgs.append((c_inf, T0_NS, m["sensor_msgs/msg/CameraInfo"](**kw)))
        for k in range(frames):
            ns = T0_NS + k * 500_000_000
            if compressed:
                ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(_rgb(k), cv2.COLOR_RGB2BGR))
                msg = m[img_type](header=_header(ts, ns, ros1), format="jpeg", data=jpg.ravel())
            else:
                msg = m[img_type](header=_header(ts, ns, ros1), height=H, width=W, encoding="rgb8",
                                  is_bigendian=0, step=W * 3, data=_rgb(k).ravel())
            msgs.append((c_img, ns, msg))
            if c_img2 is not None:
                msgs.append((c_img2, ns + 1, msg))
        if gnss:
            status = m["sensor_msgs/msg/NavSatStatus"](status=0, service=1)
            for j in range(2 * frames):
                ns = T0_NS + j * 250_000_000
                x, y, z = POINTS[0] + (POINTS[1] - POINTS[0]) * j / (2 * frames)
                lon, lat = TO_LATLON.transform(x, y)
                cov = np.diag([1.5**2, 2.0**2, 4.0**2]).ravel()
                msgs.append((c_gps, ns, m["sensor_msgs/msg/NavSatFix"](
                    header=_header(ts, ns, ros1), status=status, latitude=lat, longitude=lon, altitude=z,
                    position_covariance=cov, position_covariance_type=covariance_type)))
        for conn, ns, msg in sorted(msgs, key=lambda r: r[1]):
            writer.write(conn, ns, serialize(msg, conn.msgtype))
    return path


@pytest.mark.parametrize("ros1,compressed", [(True, False), (False, True), (False, False)])
def test_bag_becomes_a_drive(tmp_path, ros1, compressed):
    model = write_cube_model(tmp_path / "cube.city.json")
    bag = write_bag(tmp_path / ("in.bag" if ros1 else "in_bag"), ros1=ros1, compressed=compressed)
    res = import_rosbag(bag, tmp_path / "drive", model=model)
    drive = load_drive(tmp_path / "drive")
    assert res.frames == 3 and len(drive.frames) == 3 and len(drive.gnss) == 6
    assert np.allclose([f.t for f in drive.frames], [0.0, 0.5, 1.0])
    assert np.allclose([g.t for g in drive.gnss], np.arange(6) * 0.25)
    c = drive.camera
    assert (c.width, c.height, c.fx, c.fy, c.cx, c.cy) == (W, H, 50.0, 51.0, 31.5, 23.5)
    assert c.dist[0] == pytest.approx(0.01)
    to_utm = Transformer.from_crs("EPSG:4326", "EPSG:25832", always_xy=True)
    lon, lat = TO_LATLON.transform(*POINTS[0, :2])
    assert np.allclose(drive.gnss[0].position[:2] + drive.origin[:2], to_utm.transform(lon, lat), atol=0.01)
    assert np.allclose(drive.gnss[0].sigma, [1.5, 2.0, 4.0])
    img = cv2.cvtColor(cv2.imread(str(drive.frames[1].image)), cv2.COLOR_BGR2RGB)
    assert np.abs(img.astype(int) - _rgb(1)).mean() < 6  # JPEG written: close, not exact
    assert drive.meta["topics"] == {"image": "/cam/image", "gnss": "/gps/fix", "camera_info": "/cam/info"}


def test_fisheye_and_rational_are_undistorted_unknown_models_refused(tmp_path):
    bag = write_bag(tmp_path / "fish.bag", ros1=True, distortion=("equidistant", [0.1, 0.01, 0.0, 0.0]))
    import_rosbag(bag, tmp_path / "d")
    drive = load_drive(tmp_path / "d")
    assert drive.camera.dist == (0.0,) * 5 and drive.meta["undistorted"] is True
    assert drive.crs == "EPSG:32632" and drive.models == {}  # no --model: the UTM zone of the first fix
    rat = write_bag(tmp_path / "rat_bag", ros1=False, distortion=("rational_polynomial", [0.1, 0, 0, 0, 0, 0.2, 0, 0]))
    import_rosbag(rat, tmp_path / "d3")
    assert load_drive(tmp_path / "d3").camera.dist == (0.0,) * 5
    plain = write_bag(tmp_path / "plain_bag", ros1=False, distortion=("rational_polynomial", [0.1] + [0] * 7))
    import_rosbag(plain, tmp_path / "d4")
    assert load_drive(tmp_path / "d4").camera.dist[0] == pytest.approx(0.1)  # k4..k6 zero: kept as OpenCV's five
    bad = write_bag(tmp_path / "odd.bag", ros1=True, distortion=("kannala", [0.1]))
    with pytest.raises(InputError, match="distortion_model 'kannala' is not supported"):
        import_rosbag(bad, tmp_path / "d2")


def test_missing_topics_name_the_bag_and_list_its_topics(tmp_path):
    bag = write_bag(tmp_path / "nogps.bag", ros1=True, gnss=False)
    with pytest.raises(InputError, match=r"nogps.bag: no GNSS topic .*the bag has: /cam/image \(sensor"):
        import_rosbag(bag, tmp_path / "d")
    with pytest.raises(InputError, match=r"no topic '/other'; the bag has: /cam/image"):
        import_rosbag(write_bag(tmp_path / "b.bag", ros1=True), tmp_path / "d", image_topic="/other")
    with pytest.raises(InputError, match="no CameraInfo topic: give --calibration"):
        import_rosbag(write_bag(tmp_path / "noinfo.bag", ros1=True, info=False), tmp_path / "d")
    (tmp_path / "junk.bag").write_bytes(b"garbage")
    with pytest.raises(InputError, match="junk.bag: cannot read the bag"):
        import_rosbag(tmp_path / "junk.bag", tmp_path / "d")


def test_unknown_covariance_gets_the_default_sigma(tmp_path):
    from fusionloc.datasets.importers.rosbag import DEFAULT_SIGMA_H_M, DEFAULT_SIGMA_V_M

    res = import_rosbag(write_bag(tmp_path / "c.bag", ros1=True, covariance_type=0), tmp_path / "d")
    drive = load_drive(tmp_path / "d")
    assert np.allclose(drive.gnss[0].sigma, [DEFAULT_SIGMA_H_M, DEFAULT_SIGMA_H_M, DEFAULT_SIGMA_V_M])
    assert "6 GNSS covariance unknown" in res.warnings


def test_two_cameras_need_a_topic_and_every_thins_the_frames(tmp_path):
    bag = write_bag(tmp_path / "two.bag", ros1=True, second_camera=True, frames=5)
    with pytest.raises(InputError, match=r"2 image topics \(/cam/image, /cam2/image\): choose one with --image-topic"):
        import_rosbag(bag, tmp_path / "d")
    res = import_rosbag(bag, tmp_path / "d", image_topic="/cam2/image", every=2)
    drive = load_drive(tmp_path / "d")
    assert res.frames == 3 and np.allclose([f.t for f in drive.frames], [0.0, 1.0, 2.0], atol=1e-6)

