"""Route 3 (Munich) on the real data: the drive adapter, the mount convention, renders against the masks.

Skipped with a reason when ../shared (or $FUSIONLOC_SHARED) is absent.
"""

from __future__ import annotations

import numpy as np
import pytest

from fusionloc.datasets.drive import load_drive
from fusionloc.datasets.route3 import camera_model, mount_rotation, route3_drive, T_body_cam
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
    # camera: c = 0.0082198514 m / 3.45 um, looking forward and about 11 degrees down
    assert d.camera.fx == pytest.approx(2382.57, abs=0.01) and (d.camera.width, d.camera.height) == (2464, 2056)
    R = d.T_body_cam[:3, :3]
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-9) and np.linalg.det(R) == pytest.approx(1.0)
    axis = R[:, 2]
    assert axis[0] > 0.95 and np.degrees(np.arcsin(-axis[2])) == pytest.approx(11.2, abs=0.3)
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
    import matplotlib.image as mpimg

    mpimg.imsave(tmp_path / "route3_first.png", normal_image(r))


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
