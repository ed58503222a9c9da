"""computed_masks_refined_at 'both': the prior's order first, the region pose's fix only where the two agree."""

from __future__ import annotations

import numpy as np
import pytest
from _scene import camera, street, with_road
from _scene import car_pose as true_pose

from fusionloc.matching.model_edges import ModelEdgesConfig
from fusionloc.matching.model_edges.matcher import orders_sigma
from fusionloc.render.camera import VirtualCamera


def _info(T, cov, rivals=()):
    return {"T_candidate": np.asarray(T).tolist(), "cov_before_rivals": np.asarray(cov).tolist(),
            "rival_offsets": [np.asarray(r).tolist() for r in rivals]}


def test_orders_sigma_is_the_position_distance_under_both_covariances():
    """Two poses 1 m apart with 0.1 m sigma each lie 1 / sqrt(0.02) = 7.07 sigma apart, in world axes
    whatever the camera's rotation; a rival of the prior order along the difference brings them within 1
    sigma; a prior order that ended before its covariance gives no answer."""
    cov = np.diag([1e-4] * 3 + [0.01] * 3)
    Ta = np.eye(4)
    Ta[:3, :3] = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]], float)  # turned 90 deg about z
    Tb = Ta.copy()
    Tb[:3, 3] = [1.0, 0.0, 0.0]
    d = orders_sigma(_info(Ta, cov), _info(Tb, cov), cov)
    assert d == pytest.approx(1 / np.sqrt(0.02), rel=1e-6)
    # the world x offset is the camera's -y (Ta's rotation): a rival there widens the prior order's cov
    rival = np.r_[0, 0, 0, 0.0, -1.0, 0.0]
    assert orders_sigma(_info(Ta, cov, [rival]), _info(Tb, cov), cov) < 1.0
    assert orders_sigma({"T_candidate": Ta.tolist()}, _info(Tb, cov), cov) is None


def test_both_is_a_choice_and_defaults_to_the_prior():
    assert ModelEdgesConfig().computed_masks_refined_at == "prior"
    assert ModelEdgesConfig(computed_masks_refined_at="both").orders_agree_sigmas == 3.0


@pytest.fixture(scope="module")
def scene():
    lod3 = street(True, seed=0)
    return {"world": VirtualCamera(with_road(lod3)), "model": VirtualCamera(lod3)}


@pytest.mark.slow
def test_both_orders_run_and_the_record_says_which_gave_the_fix(scene):
    """With masks that show the street the prior's order gives the fix (mask_order 'prior', the other
    order's outcome kept); where every rival refuses, neither order's fix passes and the frame is refused
    with the prior order's reason."""
    from _scene import perturb, photo

    from fusionloc.matching.model_edges import ModelEdgesMatcher

    cam = camera(480, 400)
    T = true_pose(30.0, y=-1.5)
    rw = scene["world"].render(cam, T)
    img, mask = photo(rw, seed=1), rw.hit & (rw.building >= 0)
    sky = ~rw.hit
    asked = []

    def refine(T_world_cam, prior_band=False):
        asked.append(prior_band)
        return mask, sky

    Tp = perturb(T, np.random.default_rng(4), 2.0, 2.0)
    cfg = ModelEdgesConfig(computed_masks_refined_at="both").for_computed_masks()
    M = ModelEdgesMatcher(cfg)
    res = M.match(img, mask, scene["model"].render(M.render_camera(cam), Tp), scene["model"], sky=sky,
                  refine_masks=refine)
    assert asked == [False, True]  # the region pose's cut, then the prior's own band
    assert res.T_world_cam is not None, res.reason
    assert res.info["mask_order"] == "prior" and "reason" in res.info["other_order"]
    assert np.linalg.norm(res.T_world_cam[:3, 3] - T[:3, 3]) < 0.5
    strict = cfg.model_copy(update={"rival_cost_ratio": 100.0, "ambiguity_sigmas": 1e-3})
    M = ModelEdgesMatcher(strict)
    res = M.match(img, mask, scene["model"].render(M.render_camera(cam), Tp), scene["model"], sky=sky,
                  refine_masks=refine)
    assert res.T_world_cam is None and res.reason.startswith("ambiguous fix"), (res.reason, res.info)
    assert "other_order" in res.info
