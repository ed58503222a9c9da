"""Route 3 (Munich) on the real data: the drive adapter, the mount convention, renders against the masks.

Skipped with a reason when ../shared (or $FUSIONLOC_SHARED) is absent.
"""

from __future__ import annotations

import numpy as np
import pytest

from fusionloc.datasets.drive import load_drive
from fusionloc.datasets.route3 import T_body_cam, camera_model, mount_rotation, route3_drive
from fusionloc.geometry import make_T
from fusionloc.render import VirtualCamera, building_mask, cull_near, normal_image

SCALE = 0.125  # 308 x 257: enough for silhouettes, cheap on 2 cores


@pytest.fixture(scope="module")
def drive(route3, tmp_path_factory):
    return route3_drive(route3, tmp_path_factory.mktemp("route3"))


@pytest.fixture(scope="module")
def vc(drive):
    from fusionloc.citymodel import load_city_model

    mesh = load_city_model(drive.model_path(2), lod=2, source_crs=drive.crs, project_crs=drive.crs,
                           origin=drive.origin)
    return VirtualCamera(cull_near(mesh, drive.reference.positions, 250.0))


def _mask(path, shape):
    import cv2

    from fusionloc.matching.masks import read_building_mask

    m = read_building_mask(path).astype(np.float32)
    return cv2.resize(m, (shape[1], shape[0]), interpolation=cv2.INTER_AREA) > 0.5


def _iou(a, b):
    return float((a & b).sum() / max((a | b).sum(), 1))


def test_adapter_writes_a_loadable_drive_in_time_order(drive, route3):
    d = load_drive(drive.root)
    assert len(d.frames) == 16
    t = np.array([f.t for f in d.frames])
    assert t[0] == pytest.approx(296582.251) and t[-1] == pytest.approx(296589.752)
    assert np.all(np.diff(t) > 0.49) and np.all(np.diff(t) < 0.51)
    names = [f.image.name for f in d.frames]
    assert names == sorted(p.name for p in (route3 / "images").iterdir())
    assert all(f.image.is_file() and f.mask is not None and f.mask.is_file() for f in d.frames)
    assert d.crs == "EPSG:25832" and d.origin.dtype == np.float64
    assert d.models[2].is_file() and d.models[2].suffix == ".obj"
    # the reference is the GNSS/INS track: row k of the text file belongs to the k-th image
    enh = np.loadtxt(route3 / "gnss" / "9_Route3.txt")
    assert np.abs(d.reference.positions + d.origin - enh).max() < 1e-5
    assert np.abs(np.array([g.position for g in d.gnss]) + d.origin - enh).max() < 1e-5
    assert np.allclose([g.t for g in d.gnss], t)
    # heading about -21 degrees from east (east-south-east), 4.85 m slowing to 3.9 m between frames
    x_axis = d.reference.poses[:, :3, 0]
    heading = np.degrees(np.arctan2(x_axis[:, 1], x_axis[:, 0]))
    assert np.all(np.abs(heading + 20.5) < 3.5)
    step = np.linalg.norm(np.diff(enh[:, :2], axis=0), axis=1)
    assert 3.4 < step.min() and step.max() < 5.0
    # camera: c = 0.0082198514 m / 3.45 um, looking forward and about 10 degrees down (the mount angles say
    # 11.2 deg, the street's vanishing point 1.05 deg less)
    assert d.camera.fx == pytest.approx(2382.57, abs=0.01) and (d.camera.width, d.camera.height) == (2464, 2056)
    R = d.T_body_cam[:3, :3]
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-9) and np.linalg.det(R) == pytest.approx(1.0)
    axis = R[:, 2]
    assert axis[0] > 0.95 and np.degrees(np.arcsin(-axis[2])) == pytest.approx(11.2 - 1.05, abs=0.3)
    axis0 = mount_rotation("x_back", pitch_correction_deg=0.0)[:, 2]
    assert np.degrees(np.arcsin(-axis0[2])) == pytest.approx(11.2, abs=0.3)
    assert -R[2, 1] > 0.95  # image up is world up
    assert np.allclose(d.T_body_cam[:3, 3], [2.3104, -0.7484, 0.1080])


def test_render_at_the_first_position_sees_buildings_on_both_sides(drive, vc, tmp_path):
    cam = camera_model().scaled(0.25)
    T = drive.reference.poses[0] @ drive.T_body_cam  # heading from the first GNSS position to the second
    r = vc.render(cam, T)
    bm = building_mask(r)
    half = cam.width // 2
    left, right = bm[:, :half].mean(), bm[:, half:].mean()
    assert left > 0.15 and right > 0.15, (left, right)
    # the street itself (lower middle) is open, the sky above the road's vanishing point too
    assert bm[int(0.8 * cam.height):, int(0.4 * cam.width):int(0.6 * cam.width)].mean() < 0.05
    assert bm[:int(0.1 * cam.height), int(0.4 * cam.width):int(0.5 * cam.width)].mean() < 0.5
    # on the real model, xyz = origin + t * dir is within 1 mm of the exact (float64) intersection of the pixel
    # ray with the hit triangle's plane, everywhere; the barycentric lift of open3d's float32 (u, v) agrees within
    # 1 mm except at grazing incidence (< 0.6 deg), where it is itself off by a few mm
    h = r.hit
    d = (vc.camera_rays(cam) @ T[:3, :3].T).astype(np.float64)[h.ravel()]
    tri = vc.mesh.triangles[r.triangle_id[h]]
    v0, v1, v2 = (vc.mesh.vertices[tri[:, k]] for k in range(3))
    nrm = np.cross(v1 - v0, v2 - v0)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    t_exact = np.einsum("ij,ij->i", v0 - T[:3, 3], nrm) / np.einsum("ij,ij->i", d, nrm)
    exact = T[:3, 3] + t_exact[:, None] * d
    assert np.abs(r.xyz[h] - exact).max() < 1e-3
    res = vc.cast(np.broadcast_to(T[:3, 3], d.shape), d)
    lifted = vc.lift(res["triangle_id"], res["uv"])
    err = np.linalg.norm(lifted - r.xyz[h], axis=1)
    not_grazing = np.abs(np.einsum("ij,ij->i", d, nrm)) > 0.01
    assert err[not_grazing].max() < 1e-3 and err.max() < 5e-3 and np.percentile(err, 99.9) < 2e-4
    assert np.nanmax(r.depth[r.hit]) > 50.0  # the far end of the street is in view
    import matplotlib.image as mpimg

    mpimg.imsave(tmp_path / "route3_first.png", normal_image(r))


@pytest.mark.slow
def test_mount_convention_matches_the_building_masks(drive, vc):
    """The x-back reading of the mount angles overlaps the segmentation best (measured: see route3.py)."""
    cam = camera_model().scaled(SCALE)
    frames = [0, 3, 7, 12, 15]
    ious = {}
    for conv in ("x_back", "literal", "frd_photogrammetric"):
        Tbc = make_T(mount_rotation(conv), drive.T_body_cam[:3, 3])
        ious[conv] = []
        for k in frames:
            r = vc.render(cam, drive.reference.poses[k] @ Tbc)
            ious[conv].append(_iou(building_mask(r), _mask(drive.frames[k].mask, r.hit.shape)))
    best = np.array(ious["x_back"])
    assert np.allclose(drive.T_body_cam, T_body_cam("x_back"))
    assert best.min() > 0.6 and best.mean() > 0.72, ious
    for other in ("literal", "frd_photogrammetric"):
        assert best.mean() > np.mean(ious[other]) + 0.05, ious


def test_gnss_rows_are_the_trajectory_at_the_file_name_times(route3):
    """Row k is the GNSS/INS position at image k's time tag, to the millisecond: the tags alternate 0.501 / 0.499 s
    apart, and the speed from the rows' steps is smoothest with exactly these intervals (an offset or misread
    fraction of the time tags would show here; a constant offset of all tags cannot)."""
    from fusionloc.datasets.route3 import read_route3

    src = read_route3(route3)
    t, p = src["t"], src["enh"]
    dt = np.diff(t)
    assert np.allclose(dt[0::2], 0.501, atol=1e-6) and np.allclose(dt[1::2], 0.499, atol=1e-6)
    step = np.linalg.norm(np.diff(p, axis=0), axis=1)

    def roughness(intervals):
        return float(np.sqrt(np.mean(np.diff(step / intervals, 2) ** 2)))

    tags, uniform, reversed_ = roughness(dt), roughness(np.full_like(dt, 0.5)), roughness(1.0 - dt)
    # measured: 0.039, 0.082, 0.148 m/s
    assert tags < 0.6 * uniform and uniform < reversed_, (tags, uniform, reversed_)
    # GPS seconds of week: day 3 (Wednesday), 10:23 GPS, as the name's date 031121 (Wed 3 Nov 2021) says
    assert int(t[0] // 86400) == 3 and 10 * 3600 < t[0] % 86400 < 11 * 3600


@pytest.mark.slow
def test_street_vanishing_point_sits_where_the_mount_puts_it(drive):
    """The street's vanishing point (image lines only: no model, no matcher) is where the adapter's mount puts
    the driving direction; the mount angles alone put it ~44 px (1.05 deg) too high (measured on 16 frames)."""
    import cv2

    from fusionloc.datasets.route3 import street_vanishing_point

    cam = drive.camera
    off, off0 = [], []
    R0 = mount_rotation("x_back", pitch_correction_deg=0.0)
    for k in (1, 5, 9, 12):  # the road curves after frame 13
        g = cv2.cvtColor(cv2.imread(str(drive.frames[k].image)), cv2.COLOR_BGR2GRAY)
        Tb = drive.reference.poses[k]
        pred = []
        for R in (drive.T_body_cam[:3, :3], R0):
            x = cam.K @ (R.T @ np.array([1.0, 0.0, 0.0]))  # the body's forward axis (the track) in the image
            pred.append(x[:2] / x[2])
        vp, n = street_vanishing_point(g, pred[0])
        assert n >= 8, n
        off.append(vp - pred[0])
        off0.append(vp - pred[1])
    off, off0 = np.median(off, axis=0), np.median(off0, axis=0)
    assert abs(off[1]) < 15 and abs(off[0]) < 40, off
    assert 30 < off0[1] < 60, off0  # the angles alone: the vanishing point is found lower than they predict
    assert np.allclose(Tb[:3, 0] @ drive.reference.poses[0][:3, 0], 1.0, atol=1e-3)  # a straight track


def _fake_route3(root, names, rows):
    """A Route 3-shaped folder with tiny images (no real data needed)."""
    from PIL import Image

    (root / "images").mkdir(parents=True)
    (root / "gnss").mkdir()
    (root / "mesh").mkdir()
    for n in names:
        Image.fromarray(np.zeros((2056, 2464, 3), np.uint8)).save(root / "images" / n)
    np.savetxt(root / "gnss" / "9_Route3.txt", np.asarray(rows, float), fmt="%.6f")
    (root / "mesh" / "TUM_LoD2.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    return root


def test_adapter_on_a_small_fake_folder(tmp_path):
    from fusionloc.datasets.route3 import image_time

    names = [f"307t_2021_031121_{s}_9.jpg" for s in ("000010_500", "000011_000", "000009_999")]
    # row k belongs to the k-th image in sorted name order (000009_999, 000010_500, 000011_000)
    rows = [[690006.0, 5336000.0, 517.0], [690010.0, 5336000.0, 517.0], [690014.0, 5336000.0, 517.0]]
    d = route3_drive(_fake_route3(tmp_path / "r3", names, rows), tmp_path / "work")
    t = [f.t for f in d.frames]
    assert t == pytest.approx([9.999, 10.5, 11.0])  # time order, from the names
    assert image_time("x_123456_007_9.jpg") == pytest.approx(123456.007)
    assert np.allclose(d.reference.positions[:, 0] + d.origin[0], [690006.0, 690010.0, 690014.0])
    assert np.allclose(d.reference.poses[:, :3, 0], [1, 0, 0])  # heading east
    assert all(f.mask is None for f in d.frames)
    assert d.root == tmp_path / "work" / "route3-munich"


def test_adapter_refuses_bad_folders(tmp_path):
    from fusionloc.errors import InputError

    with pytest.raises(InputError, match="not a Route 3 folder"):
        route3_drive(tmp_path, tmp_path / "work")
    names = [f"307t_2021_031121_0000{i}0_000_9.jpg" for i in range(3)]
    root = _fake_route3(tmp_path / "rows", names, [[0, 0, 0], [1, 0, 0]])
    with pytest.raises(InputError, match="one 'E N h' row per image"):
        route3_drive(root, tmp_path / "work")
    root = _fake_route3(tmp_path / "names", ["a.jpg", "b.jpg"], [[0, 0, 0], [1, 0, 0]])
    with pytest.raises(InputError, match="not a Route 3 image name"):
        route3_drive(root, tmp_path / "work")
