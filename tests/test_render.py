"""The virtual camera and its images on a small street canyon with known geometry."""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from fusionloc.geometry import look_at
from fusionloc.render import (
    VirtualCamera,
    building_mask,
    cull_near,
    edge_image,
    normal_image,
    pixel_rays_cam,
    semantic_image,
)
from fusionloc.types import NO_HIT_CLASS, CameraModel, SemanticMesh, SurfaceClass
from fusionloc.viz.plots import CLASS_COLORS

sys.path.insert(0, str(Path(__file__).parent))
from _scene import box_mesh  # noqa: E402

# a street along +x, 16 m wide: a long block on each side, a far block across the end
CANYON = [(0, 200, 8, 20, 15), (0, 200, -20, -8, 12), (220, 240, -30, 30, 25)]
CAM = CameraModel(160, 120, 120.0, 120.0, 79.5, 59.5)


@pytest.fixture(scope="module")
def canyon():
    return VirtualCamera(box_mesh(CANYON))


def street_pose(x=20.0, height=2.0, pitch_deg=0.0):
    eye = np.array([x, 0.0, height])
    target = eye + [np.cos(np.radians(pitch_deg)), 0.0, np.sin(np.radians(pitch_deg))]
    return look_at(eye, target)


def test_xyz_is_origin_plus_t_dir_and_the_barycentric_lift(canyon):
    T = street_pose(pitch_deg=5.0)
    r = canyon.render(CAM, T)
    assert 0.3 < r.hit.mean() < 0.95
    d = pixel_rays_cam(CAM) @ T[:3, :3].T
    expect = T[:3, 3] + r.t_hit[..., None].astype(np.float64) * d
    h = r.hit
    assert np.abs(r.xyz[h] - expect[h]).max() < 1e-3
    assert np.isnan(r.xyz[~h]).all() and np.isinf(r.t_hit[~h]).all() and np.isinf(r.depth[~h]).all()
    # the barycentric lift of open3d's (u, v) gives the same point within 1 mm
    res = canyon.cast(np.broadcast_to(T[:3, 3], d.reshape(-1, 3).shape), d.reshape(-1, 3))
    lifted = canyon.lift(res["triangle_id"], res["uv"]).reshape(r.xyz.shape)
    assert np.array_equal(res["triangle_id"].reshape(h.shape), r.triangle_id)
    assert np.abs(lifted[h] - r.xyz[h]).max() < 1e-3
    # known geometry: a pixel on the left wall lies on the plane y = 8, the right wall on y = -8
    left = h & (r.building == 0) & (r.surface_class == SurfaceClass.WALL) & (np.abs(r.normal[..., 1]) > 0.99)
    right = h & (r.building == 1) & (np.abs(r.normal[..., 1]) > 0.99)
    assert left[:, :60].sum() > 200 and right[:, 100:].sum() > 200
    assert np.abs(r.xyz[left][:, 1] - 8.0).max() < 1e-3
    assert np.abs(r.xyz[right][:, 1] + 8.0).max() < 1e-3
    # depth is the camera-frame z of the hit point
    p_cam = (r.xyz[h] - T[:3, 3]) @ T[:3, :3]
    assert np.abs(p_cam[:, 2] - r.depth[h]).max() < 1e-3


def test_a_projected_point_lands_on_its_pixel_with_distortion():
    cam = CameraModel(200, 150, 150.0, 150.0, 99.5, 74.5, (-0.2, 0.05, 0.001, -0.001, 0.0))
    vc = VirtualCamera(box_mesh(CANYON))
    T = street_pose()
    r = vc.render(cam, T)
    px = np.argwhere(r.hit)[::97]
    pts = r.xyz[px[:, 0], px[:, 1]]
    Tcw = np.linalg.inv(T)
    uv, _ = cv2.projectPoints(pts, cv2.Rodrigues(Tcw[:3, :3])[0], Tcw[:3, 3], cam.K, cam.dist_array)
    assert np.abs(uv.reshape(-1, 2) - px[:, ::-1]).max() < 1e-3


def test_ids_classes_and_the_colour_images(canyon):
    r = canyon.render(CAM, street_pose(pitch_deg=10.0))
    h = r.hit
    assert set(np.unique(r.building[h])) == {0, 1, 2}
    assert (r.building[~h] == -1).all() and (r.surface_class[~h] == NO_HIT_CLASS).all()
    assert (r.triangle_id[~h] == -1).all()
    tri = r.triangle_id[h]
    assert np.array_equal(r.surface_class[h], canyon.mesh.tri_class[tri])
    assert np.array_equal(r.building[h], canyon.mesh.tri_building[tri])

    nimg = normal_image(r)
    assert nimg.dtype == np.uint8 and nimg.shape == (CAM.height, CAM.width, 3)
    assert (nimg[~h] == 0).all()
    # the street walls face +-y: green whichever way they face; the end wall faces -x: red
    walls = h & (r.building < 2)
    assert (nimg[walls & (r.surface_class == SurfaceClass.WALL)] == [0, 255, 0]).all()
    assert (nimg[h & (r.building == 2)] == [255, 0, 0]).all()

    simg = semantic_image(r)
    assert (simg[~h] == 0).all()
    assert (simg[r.surface_class == SurfaceClass.WALL] == CLASS_COLORS[SurfaceClass.WALL]).all()
    assert (simg[r.surface_class == SurfaceClass.ROOF] == CLASS_COLORS[SurfaceClass.ROOF]).all()
    assert np.array_equal(building_mask(r), h)


def test_edges_at_outlines_occlusions_and_creases_not_inside_faces(canyon):
    r = canyon.render(CAM, street_pose(pitch_deg=0.0))
    e = edge_image(r)
    assert e.dtype == bool and e.shape == r.hit.shape
    h = r.hit
    # every model pixel next to the sky is an edge pixel, and no sky pixel is one
    sky_right = np.zeros_like(h)
    sky_right[:, :-1] = h[:, :-1] & ~h[:, 1:]
    sky_below = np.zeros_like(h)
    sky_below[:-1] = h[:-1] & ~h[1:]
    assert e[sky_right | sky_below].all() and not e[~h].any()
    # the street walls are seen at grazing angles: their interior has no edges, only the few boundary lines
    interior = h & (r.building == 0)
    assert e[interior].mean() < 0.1
    # the end block seen past the street walls: an occlusion edge on the (nearer) wall side of the boundary
    rows = np.where((r.building == 2).any(axis=1))[0]
    row = rows[len(rows) // 2]
    u = np.where(r.building[row] == 2)[0]
    assert r.building[row, u.min() - 1] == 0 and r.building[row, u.max() + 1] == 1  # y = +8 is on the left
    assert e[row, u.min() - 1] and e[row, u.max() + 1]
    assert not e[row, u.min() + 1:u.max()].any()
    # a single flat wall seen head-on gives no edge inside it
    wall = VirtualCamera(box_mesh([(50, 60, -50, 50, 40)]))
    rw = wall.render(CAM, look_at(np.array([20.0, 0, 20]), np.array([50.0, 0, 20])))
    assert rw.hit[20:100, 20:140].all()
    assert not edge_image(rw)[20:100, 20:140].any()


def test_depth_edges_mark_the_nearer_surface():
    # a low wall in front of a tall one: the outline of the low wall is on the low wall's pixels
    vc = VirtualCamera(box_mesh([(30, 31, -20, 20, 3), (60, 61, -40, 40, 30)]))
    r = vc.render(CAM, look_at(np.array([0.0, 0, 1.5]), np.array([30.0, 0, 1.5])))
    e = edge_image(r)
    col = CAM.width // 2
    b = r.building[:, col]
    v = np.where(b == 0)[0].min()  # top row of the near wall in this column
    assert b[v - 1] == 1 and e[v, col] and not e[v - 1, col]


def test_cull_near_keeps_what_is_near_the_track():
    mesh = box_mesh([(0, 10, 10, 20, 10), (500, 510, 10, 20, 10), (0, 10, 400, 410, 10)])
    track = np.array([[0.0, 0, 0], [300.0, 0, 0], [600.0, 0, 0]])
    near = cull_near(mesh, track, 50.0)
    # the blocks along the track (also between the sparse fixes) stay, the one 400 m off the track goes
    assert set(near.tri_building.tolist()) == {0, 1}
    assert near.n_triangles == 20 and near.crs == mesh.crs and np.array_equal(near.origin, mesh.origin)
    assert np.abs(near.vertices[:, 1]).max() <= 20
    assert cull_near(mesh, track, 1000.0).n_triangles == mesh.n_triangles
    assert cull_near(mesh, np.zeros((0, 3)), 50.0).n_triangles == 0
    # a big triangle whose corners are all far but whose centroid is on the track is kept
    big = SemanticMesh(vertices=np.array([[-100.0, -100, 0], [200, -100, 0], [-100, 200, 0]]),
                       triangles=np.array([[0, 1, 2]], np.int32), tri_class=np.zeros(1, np.uint8),
                       tri_building=np.zeros(1, np.int32), tri_surface=np.zeros(1, np.int32),
                       tri_lod=np.zeros(1, np.uint8))
    assert cull_near(big, np.array([[0.0, 0.0, 0.0]]), 10.0).n_triangles == 1


def test_renders_are_independent_and_thread_safe(canyon):
    """The ray buffer is reused between renders: earlier Renders keep their values, threads do not mix."""
    from concurrent.futures import ThreadPoolExecutor

    poses = [street_pose(x=x, pitch_deg=p) for x, p in [(10, 0), (30, 5), (50, -5), (70, 10)]]
    seq = [canyon.render(CAM, T) for T in poses]
    first_again = canyon.render(CAM, poses[0])
    assert np.array_equal(seq[0].triangle_id, first_again.triangle_id)
    assert not np.array_equal(seq[0].triangle_id, seq[1].triangle_id)
    with ThreadPoolExecutor(4) as ex:
        par = list(ex.map(lambda T: canyon.render(CAM, T), poses * 3))
    for k, r in enumerate(par):
        s = seq[k % 4]
        assert np.array_equal(r.triangle_id, s.triangle_id)
        assert np.allclose(r.xyz, s.xyz, equal_nan=True)


def test_a_building_corner_is_a_crease_edge():
    """Two walls of one building meet at a corner: same class and building, no depth jump, only the crease."""
    vc = VirtualCamera(box_mesh([(0, 20, 0, 20, 30)]))
    # looking at the corner (0, 0) diagonally from outside, level, both walls at 45 degrees
    r = vc.render(CAM, look_at(np.array([-30.0, -30.0, 10.0]), np.array([0.0, 0.0, 10.0])))
    walls = r.hit & (r.surface_class == SurfaceClass.WALL)
    row = CAM.height // 2
    u = np.where(walls[row])[0]
    assert len(u) > 40
    inside = slice(u.min() + 2, u.max() - 1)
    e = edge_image(r)[row, inside]
    assert 1 <= e.sum() <= 2  # the corner line, one pixel wide (two where it falls between pixels)
    assert abs(np.where(e)[0].mean() + u.min() + 2 - CAM.cx) <= 1.5  # in the middle of the view
    assert not edge_image(r, crease_deg=100.0)[row, inside].any()
