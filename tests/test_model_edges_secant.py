"""model_edges: the secant floor on the variance along the probes (frames with computed masks)."""

from __future__ import annotations

import numpy as np
import pytest
from _scene import camera, photo, street, with_road
from _scene import car_pose as true_pose

from fusionloc.geometry import se3_exp
from fusionloc.matching.model_edges import ModelEdgesConfig, ModelEdgesMatcher
from fusionloc.matching.model_edges.matcher import secant_floor
from fusionloc.matching.model_edges.search import Candidate
from fusionloc.render.camera import VirtualCamera


def _at(x: float, cost: float) -> Candidate:
    T = np.eye(4)
    T[0, 3] = x
    return Candidate(cost, T)


def test_a_flat_probe_puts_itself_at_one_sigma_and_a_steep_one_changes_nothing():
    """A probe 1.5 m along x at the best's cost raises sigma_x to 1.5 m (cost floored at half a unit); one
    4.5 units above raises it to the secant's 1.5^2 / 9; one far costlier, one back in the best's basin and
    a covariance already wider along x leave it; nothing across x changes."""
    cov = np.diag([1e-4] * 3 + [0.01] * 3)
    best = Candidate(100.0, np.eye(4))
    flat = secant_floor(cov, best, [_at(1.5, 100.0)], cost_scale=50.0, floor_units=0.5)
    np.testing.assert_allclose(flat[3, 3], 2.25, rtol=1e-9)
    assert np.allclose(np.delete(np.delete(flat, 3, 0), 3, 1), np.delete(np.delete(cov, 3, 0), 3, 1))
    curved = secant_floor(cov, best, [_at(-1.5, 100.0 + 4.5 * 50.0)], cost_scale=50.0, floor_units=0.5)
    np.testing.assert_allclose(curved[3, 3], 0.25, rtol=1e-9)
    steep = secant_floor(cov, best, [_at(1.5, 100.0 + 500 * 50.0)], cost_scale=50.0, floor_units=0.5)
    back = secant_floor(cov, best, [_at(0.1, 100.0)], cost_scale=50.0, floor_units=0.5)
    wide = secant_floor(np.diag([1e-4] * 3 + [9.0, 0.01, 0.01]), best, [_at(1.5, 100.0)], 50.0, 0.5)
    assert np.array_equal(steep, cov) and np.array_equal(back, cov) and wide[3, 3] == 9.0


def test_the_floor_is_opt_in_and_can_be_for_computed_masks_only():
    """Default off; 'computed_masks': off where the drive gives its masks, on where the segmentation computed
    them."""
    assert ModelEdgesConfig().for_computed_masks().probe_secant_floor is False
    cfg = ModelEdgesConfig(probe_secant_floor="computed_masks")
    assert cfg.probe_secant_floor == "computed_masks" and cfg.for_computed_masks().probe_secant_floor is True
    assert ModelEdgesConfig(probe_secant_floor=False).for_computed_masks().probe_secant_floor is False


@pytest.mark.slow
def test_lod2_street_frame_sigma_along_the_street_is_at_least_the_probes_secant():
    """A LoD2 street frame (5 m / 3 deg prior along the street, no region search): with the floor the fix is
    the same pose, its sigma along the street is no smaller and covers each probe in a basin of its own at
    its secant."""
    from fusionloc.render import DeferredRender

    lod2, world = VirtualCamera(street(False, seed=0)), VirtualCamera(with_road(street(True, seed=0)))
    cam = camera(320, 256)
    T = true_pose(30.0, y=-1.5)
    rw = world.render(cam, T)
    img, mask = photo(rw, seed=2), rw.hit & (rw.building >= 0)
    Tp = T @ se3_exp(np.r_[0.0, 0.03, 0.0, 0.3, 0.0, 1.0])
    fixes = {}
    for floor in (False, True):
        M = ModelEdgesMatcher(ModelEdgesConfig(probe_secant_floor=floor, region_search=False))
        fixes[floor] = M.match(img, mask, DeferredRender(lod2, M.render_camera(cam), Tp), lod2)
        assert fixes[floor].T_world_cam is not None, fixes[floor].reason
    np.testing.assert_allclose(fixes[True].T_world_cam, fixes[False].T_world_cam, atol=1e-9)
    fwd = np.r_[0.0, 0.0, 1.0]  # the camera's forward axis: along the street
    along = {k: float(fwd @ f.cov[3:, 3:] @ fwd) for k, f in fixes.items()}
    assert along[True] > 1.2 * along[False]  # this frame's probes are flat: the mixture alone keeps it small
    own = [(d, du) for d, du in fixes[True].info["probes"] if d > 0.2]
    if own:  # the probes ran along the street: the widest secant bounds sigma along it (rotation aside)
        need = max(d * d / (2 * max(du, 0.5)) for d, du in own)
        assert along[True] >= 0.8 * need
