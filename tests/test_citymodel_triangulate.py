"""Polygon triangulation: holes subtracted, winding kept, degenerate polygons refused."""

import numpy as np
import pytest

from fusionloc.citymodel.triangulate import polygon_area, triangulate_polygon, triangulated_area


def _rot(axis_angle):
    from scipy.spatial.transform import Rotation
    return Rotation.from_rotvec(axis_angle).as_matrix()


def _wall_with_windows():
    """A 10 m x 6 m wall with two 1.2 x 1.5 windows, rotated into a tilted 3D plane at UTM-size coordinates."""
    ext = np.array([[0, 0], [10, 0], [10, 6], [0, 6], [0, 0]], float)
    w1 = np.array([[2, 2], [2, 3.5], [3.2, 3.5], [3.2, 2], [2, 2]], float)   # holes run clockwise
    w2 = np.array([[6, 1], [6, 2.5], [7.2, 2.5], [7.2, 1]], float)
    R = _rot([0.3, -1.1, 0.4])
    off = np.array([690000.0, 5336000.0, 520.0])
    def lift(r):
        return np.column_stack([r, np.zeros(len(r))]) @ R.T + off
    return lift(ext), [lift(w1), lift(w2)], R


def test_area_with_holes_equals_polygon_minus_holes():
    ext, holes, R = _wall_with_windows()
    v, t = triangulate_polygon(ext, holes)
    expected = 60.0 - 2 * 1.2 * 1.5
    assert abs(polygon_area(ext, holes) - expected) < 1e-6 * expected
    assert abs(triangulated_area(v, t) - expected) < 1e-6 * expected
    # winding follows the exterior ring (normal = R's z axis, the exterior is CCW in the wall plane)
    tv = v[t]
    n = np.cross(tv[:, 1] - tv[:, 0], tv[:, 2] - tv[:, 0])
    assert np.all(n @ R[:, 2] > 0)
    # no triangle centroid falls inside a window
    c = (tv.mean(axis=1) - np.array([690000.0, 5336000.0, 520.0])) @ R
    inside1 = (c[:, 0] > 2) & (c[:, 0] < 3.2) & (c[:, 1] > 2) & (c[:, 1] < 3.5)
    assert not inside1.any()


def test_non_planar_polygon_uses_best_fit_plane():
    # a roof quad whose fourth corner is 2 cm off the plane of the other three
    ext = np.array([[0, 0, 0], [8, 0, 0], [8, 5, 3], [0, 5, 3.02]], float)
    res = triangulate_polygon(ext)
    assert res is not None
    v, t = res
    assert len(t) == 2
    assert abs(triangulated_area(v, t) - 8 * np.hypot(5, 3)) < 0.05


def test_degenerate_polygons_are_refused():
    assert triangulate_polygon(np.array([[0, 0, 0], [1, 0, 0], [0, 0, 0]], float)) is None   # 2 points
    assert triangulate_polygon(np.array([[0, 0, 0], [1, 1, 1], [2, 2, 2], [0, 0, 0]], float)) is None  # a line
    assert triangulate_polygon(np.zeros((0, 3))) is None


@pytest.mark.parametrize("ring", [
    [[0, 0, 0], [4, 0, 0], [4, 3, 0], [0, 3, 0]],        # convex
    [[0, 0, 0], [4, 0, 0], [1, 1, 0], [0, 4, 0]],        # concave at corner 2: the 1-3 diagonal
    [[1, 1, 0], [0, 4, 0], [0, 0, 0], [4, 0, 0]],        # concave at corner 0
    [[0, 0, 0], [5, 0, 0], [5, 0, 9], [0, 0, 9]],        # a wall
])
def test_quad_split_keeps_area_and_facing(ring):
    from fusionloc.citymodel.raw import _quad
    from fusionloc.citymodel.triangulate import newell_normal, polygon_area, triangulated_area

    r = np.asarray(ring, float)
    v, t = _quad(r)
    assert triangulated_area(v, t) == pytest.approx(polygon_area(r))
    n = newell_normal(r)
    tv = v[t]
    assert np.all(np.cross(tv[:, 1] - tv[:, 0], tv[:, 2] - tv[:, 0]) @ n > 0)


def test_quad_degenerate_is_left_to_the_general_path():
    from fusionloc.citymodel.raw import _quad

    assert _quad(np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]], float)) is None
