"""The frame path's shortcuts give what the long way gives: the lifted samples of a render (bit for bit), the
LM Jacobian formed on first use (forward and reverse rows), the kept prior terms (per input)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from fusionloc.geometry import look_at, se3_exp
from fusionloc.matching.model_edges.config import ModelEdgesConfig
from fusionloc.matching.model_edges.cost import associate, bins_for, prior_terms
from fusionloc.matching.model_edges.edges import RenderEdges
from fusionloc.matching.model_edges.pyramid import image_pyramid
from fusionloc.render import VirtualCamera
from fusionloc.types import CameraModel

sys.path.insert(0, str(Path(__file__).parent))
from _scene import box_mesh  # noqa: E402

CANYON = [(0, 200, 8, 20, 15), (0, 200, -20, -8, 12), (220, 240, -30, 30, 25)]
CAM = CameraModel(160, 120, 120.0, 120.0, 79.5, 59.5)


def _pose(x=20.0, yaw=0.0):
    eye = np.array([x, 0.0, 2.0])
    return look_at(eye, eye + [np.cos(yaw), np.sin(yaw), 0.0])


def test_xyz_at_is_the_lifted_image_at_those_pixels():
    vc = VirtualCamera(box_mesh(CANYON))
    r = vc.render(CAM, _pose(yaw=0.3))
    rows, cols = np.nonzero(np.ones(r.hit.shape, bool))  # hits and misses (NaN) alike
    got = r.xyz_at(rows, cols)
    fresh = vc.render(CAM, _pose(yaw=0.3))
    assert np.array_equal(got, fresh.xyz[rows, cols], equal_nan=True)
    assert r.hit.any() and not r.hit.all()


def test_jacobian_formed_on_first_use_is_the_residuals_derivative():
    """Forward and reverse rows alike: r(T Exp(eps e_k)) - r(T) = eps J[:, k] where the association holds."""
    vc = VirtualCamera(box_mesh(CANYON))
    cfg = ModelEdgesConfig()
    T = _pose()
    levels = image_pyramid(vc.render(CAM, T).hit.astype(np.uint8) * 200, None, None, CAM, cfg)
    me = RenderEdges(vc.render(CAM, _pose(yaw=0.02)), cfg, CAM.width).sample()
    bins = bins_for(me.theta, cfg.n_orientation_bins)
    a = associate(T, me, levels[0], 20.0, bins, True, 0.5)
    assert a.J.shape == (len(a.r), 6) and len(a.r) > a.n_fwd  # the reverse rows are there
    eps = 1e-6
    for k in range(6):
        d = np.zeros(6)
        d[k] = eps
        b = associate(T @ se3_exp(d), me, levels[0], 20.0, bins, False, 0.5)
        same = a.valid & b.valid
        fd = (b.r - a.r)[same] / eps
        assert np.median(np.abs(fd - a.J[same, k])) < 1e-3 * max(1.0, np.median(np.abs(a.J[same, k])))
    with pytest.raises(AttributeError):
        _ = associate(T, me, levels[0], 20.0, bins, False, 0.5).J


def test_kept_prior_terms_are_those_of_their_inputs():
    cfg, wide = ModelEdgesConfig(), ModelEdgesConfig(prior_sigma_m=2 * ModelEdgesConfig().prior_sigma_m)
    T0, T = _pose(), _pose(x=21.0, yaw=0.05)
    first = prior_terms(T, T0, cfg)
    again = prior_terms(T.copy(), T0.copy(), cfg)
    assert first[2] == again[2] and np.array_equal(first[1], again[1])
    assert 0 < prior_terms(T, T0, wide)[2] < first[2]  # a wider prior: its own terms, not the kept ones
    assert prior_terms(T0, T0, cfg)[2] == 0.0
