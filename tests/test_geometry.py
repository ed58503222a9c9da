"""geometry: the batched SE(3) maps against known answers and their scalar forms."""

from __future__ import annotations

import numpy as np

from fusionloc.geometry import se3_exp, se3_log, skew, so3_exp, so3_log


def test_se3_exp_of_a_quarter_turn_with_translation():
    # a quarter turn about z while moving 1 m along x traces a quarter circle of radius 2/pi
    T = se3_exp(np.array([0.0, 0.0, np.pi / 2, 1.0, 0.0, 0.0]))
    np.testing.assert_allclose(T[:3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], [2 / np.pi, 2 / np.pi, 0.0], atol=1e-12)
    np.testing.assert_allclose(T[3], [0, 0, 0, 1])


def test_batched_maps_equal_the_single_ones_and_invert_each_other():
    rng = np.random.default_rng(0)
    xi = rng.normal(size=(4, 5, 6)) * 0.5
    xi[0, 0, :3] = 0.0  # no rotation: the small-angle branch
    T = se3_exp(xi)
    assert T.shape == (4, 5, 4, 4)
    for idx in np.ndindex(4, 5):
        np.testing.assert_allclose(T[idx], se3_exp(xi[idx]), atol=1e-14)
    np.testing.assert_allclose(se3_log(T), xi, atol=1e-10)
    np.testing.assert_allclose(so3_log(so3_exp(xi[..., :3])), xi[..., :3], atol=1e-10)
    w, v = xi[1, 2, :3], xi[1, 2, 3:]
    np.testing.assert_allclose(skew(w) @ v, np.cross(w, v), atol=1e-14)
    assert skew(xi[..., :3]).shape == (4, 5, 3, 3)
