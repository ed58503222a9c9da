"""The along-track 1-D search (fusionloc.matching.along_track) on synthetic streets with a known answer."""

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from _scene import box, camera, real_image, street_mesh, true_pose  # noqa: E402

from fusionloc.matching.along_track import (  # noqa: E402
    along_track_direction,
    along_track_search,
    image_vertical_edges,
    set_along_track_variance,
)
from fusionloc.render.camera import VirtualCamera  # noqa: E402
from fusionloc.types import SemanticMesh, SurfaceClass  # noqa: E402


@pytest.fixture(scope="module")
def street():
    """The 'photo' world has window boxes (clutter the model lacks); the model is its LoD2 (the boxes alone)."""
    lod3 = street_mesh()
    lod2 = lod3.select(lod3.tri_class != SurfaceClass.WINDOW)
    cam = camera(320, 256)
    T_true = true_pose(5.0)
    photo = real_image(VirtualCamera(lod3).render(cam, T_true))
    return VirtualCamera(lod2), cam, T_true, photo, lod3


@pytest.mark.parametrize("offset_m", [-2.5, 1.75])
def test_finds_the_along_track_position_from_a_start_metres_off(street, offset_m):
    vc, cam, T_true, photo, lod3 = street
    mask = VirtualCamera(lod3).render(cam, T_true).hit  # the building mask of the photo
    edges = image_vertical_edges(photo, cam, mask)
    d = along_track_direction(T_true)
    assert np.allclose(d, [1, 0, 0], atol=1e-9)  # the street runs along +x
    T0 = T_true.copy()
    T0[:3, 3] += offset_m * d
    res = along_track_search(vc, cam, T0, edges, range_m=4.0, step_m=0.25)
    assert res.ok, res.reason
    assert res.shift_m == pytest.approx(-offset_m, abs=0.3)
    assert np.linalg.norm(res.T_world_cam[:3, 3] - T_true[:3, 3]) < 0.3
    assert np.allclose(res.T_world_cam[:3, :3], T0[:3, :3])  # orientation kept
    assert res.curvature > 0 and res.contrast > 0.1
    assert len(res.cost) == len(res.shifts_m) == 33


def test_a_street_without_along_track_structure_leaves_the_pose_unmoved(street):
    """Two facades far longer than the view (no corners, no roof steps in range): nothing to slide against."""
    _, cam, T_true, photo, _ = street
    parts = [box((-300, 8, 0), (400, 18, 15), 0), box((-300, -18, 0), (400, -8, 12), 1)]
    verts = np.concatenate([p[0] for p in parts])
    tris = np.concatenate([parts[0][1], parts[1][1] + 8]).astype(np.int32)
    n = len(tris)
    mesh = SemanticMesh(vertices=verts, triangles=tris, tri_class=np.concatenate([p[2] for p in parts]),
                        tri_building=np.repeat([0, 1], 12).astype(np.int32), tri_surface=np.arange(n, dtype=np.int32),
                        tri_lod=np.full(n, 2, np.uint8), building_ids=("a", "b"),
                        surface_ids=tuple(f"s{i}" for i in range(n)))
    vc = VirtualCamera(mesh)
    edges = image_vertical_edges(photo, cam, vc.render(cam, T_true).hit)
    T0 = T_true.copy()
    T0[:3, 3] += [2.0, 0, 0]
    res = along_track_search(vc, cam, T0, edges, range_m=3.0)
    assert not res.ok
    assert np.array_equal(res.T_world_cam, T0)


def test_camera_looking_straight_down_has_no_along_track_direction():
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # optical axis (camera z) along world -z
    with pytest.raises(ValueError):
        along_track_direction(T)


def test_along_track_variance_replaces_only_the_along_track_part():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(6, 6))
    cov = A @ A.T * 1e-3
    T = true_pose(5.0)
    d = np.array([1.0, 0.0, 0.0])  # the street
    out = set_along_track_variance(T, cov, d, 3.0)
    R = T[:3, :3]
    dc = R.T @ d
    P = np.eye(3) - np.outer(dc, dc)
    assert dc @ out[3:, 3:] @ dc == pytest.approx(9.0)
    assert np.allclose(P @ out[3:, 3:] @ P, P @ cov[3:, 3:] @ P)  # across the street: unchanged
    assert np.allclose(out[:3, :3], cov[:3, :3])  # rotation: unchanged
    assert np.allclose(dc @ out[3:, :3], 0.0)  # along-track uncorrelated with the rotation
    assert np.all(np.linalg.eigvalsh(out) > 0)
