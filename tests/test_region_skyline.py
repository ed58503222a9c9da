"""The skyline region cost (computed masks: only the sky is trusted) and the refusal of weak fixes."""

from __future__ import annotations

import numpy as np
import pytest
from _scene import camera, street, with_road
from _scene import car_pose as true_pose

from fusionloc.geometry import se3_exp
from fusionloc.matching.model_edges import ModelEdgesConfig
from fusionloc.matching.model_edges.matcher import rival_sigmas, weakness
from fusionloc.matching.region_align import hit_costs, region_hits, sky_costs
from fusionloc.render.camera import VirtualCamera


@pytest.fixture(scope="module")
def scene():
    lod3 = street(True, seed=0)
    return {"world": VirtualCamera(with_road(lod3)), "model": VirtualCamera(lod3)}


def _poses(T):
    """The truth and the truth moved: up / down 1 m, pitched +-3 deg, 2 m along the optical axis."""
    moves = [np.zeros(6)] + [np.r_[0, 0, 0, 0, s * 1.0, 0] for s in (-1, 1)] + \
        [np.r_[s * np.deg2rad(3.0), 0, 0, 0, 0, 0] for s in (-1, 1)] + [np.r_[0, 0, 0, 0, 0, s * 2.0] for s in (-1, 1)]
    return [T @ se3_exp(m) for m in moves]


def test_skyline_cost_is_least_at_the_truth_where_pavement_is_labelled_building(scene):
    """A segmentation that calls the road building (the shipped one does) pulls the building/sky cost's
    minimum off the truth; the skyline cost, which trusts only the sky, is least (zero) at the truth."""
    cam = camera(64, 53)
    T = true_pose(33.0, y=-1.2)
    rw = scene["world"].render(cam, T)
    building = rw.hit.ravel().astype(np.float32)  # buildings and the pavement: all "building"
    sky = (~rw.hit).ravel().astype(np.float32)
    poses = _poses(T)
    rays = scene["model"].camera_rays(cam)
    R = np.stack([P[:3, :3] for P in poses])
    t = np.stack([P[:3, 3] for P in poses])
    hit = region_hits(scene["model"].scene, rays, R, t)
    old = hit_costs(hit, building, sky, occluder_weight=0.1)
    assert old.min() < old[0], old  # misled: a wrong pose explains the mislabelled road better
    up = (R[:, 2, :] @ rays.T) > 0
    new = sky_costs(hit, sky, cam.height, cam.width, up)
    assert new[0] == 0.0 and np.all(new[1:] > 0), new


def test_skyline_cost_counts_covered_sky_and_sky_missing_above_the_roof():
    """A hand count on a 4x3 grid: covered sky costs 1, a not-sky pixel above the model's top costs
    miss_weight (only where it looks above the horizon)."""
    sky = np.array([[1, 1, 0], [0, 1, 0], [0, 0, 0], [0, 0, 0]], np.float32).ravel()
    hit = np.array([[0, 1, 0], [1, 0, 0], [1, 0, 0], [1, 0, 1]], bool).ravel()[None]
    # column 0: exact; column 1: covers one sky pixel (what lies below the model's top is free); column 2:
    # three not-sky pixels above the model's top, two of them above the horizon
    up = np.array([[1, 1, 1], [1, 1, 1], [0, 0, 0], [0, 0, 0]], bool).ravel()[None]
    assert sky_costs(hit, sky, 4, 3, up, miss_weight=0.5)[0] == pytest.approx(1.0 + 0.5 * 2)
    assert sky_costs(hit, sky, 4, 3, None, miss_weight=0.5)[0] == pytest.approx(1.0 + 0.5 * 3)


def test_weak_fixes_are_named_and_refused_only_on_computed_masks():
    """A rival 10 sigma away or a probe that costs no more than the fix makes it weak (a reason a record
    counts); a close rival and a steep probe do not.  Given masks inflate, computed ones refuse."""
    cfg = ModelEdgesConfig()
    cov = np.diag([1e-4] * 3 + [0.01] * 3)
    far = np.r_[0, 0, 0, 1.0, 0, 0]  # 1 m at sigma 0.1 m: 10 sigma
    sig = rival_sigmas(cov, [far, 0.1 * far])
    np.testing.assert_allclose(sig, [10.0, 1.0])
    assert "rival" in weakness(sig, [], cfg)
    assert weakness([1.0], [[1.5, 30.0]], cfg) is None
    assert weakness([], [[1.5, 0.5]], cfg) is None  # a flat probe widens the covariance ...
    flat = cfg.model_copy(update={"flat_probe_units": 2.0})
    assert "flat" in weakness([], [[1.5, 0.5]], flat)  # ... or, asked to, refuses the fix
    assert weakness([], [[0.1, 0.0]], flat) is None  # back in the fix's own basin
    assert cfg.ambiguous_fix == "given_masks" and cfg.for_computed_masks().ambiguous_fix == "refuse"
    assert cfg.for_computed_masks().region_local_candidates == "rivals"


@pytest.mark.slow
def test_a_fix_with_a_distant_rival_is_refused_with_its_reason_or_inflated(scene):
    """Through the matcher: the prior's local candidate, kept as a rival (computed-mask settings), beyond
    ambiguity_sigmas refuses the fix with the 'ambiguous fix' reason; with 'inflate' the same frame is a fix
    whose covariance the rivals widened."""
    from _scene import perturb, photo

    from fusionloc.matching.model_edges import ModelEdgesMatcher

    cam = camera(480, 400)
    T = true_pose(30.0, y=-1.5)
    rw = scene["world"].render(cam, T)
    img, mask = photo(rw, seed=1), rw.hit & (rw.building >= 0)
    Tp = perturb(T, np.random.default_rng(4), 3.0, 3.0)
    # every distinct candidate is a rival, and any rival is too far: the refusal must fire
    base = ModelEdgesConfig(rival_cost_ratio=100.0, ambiguity_sigmas=1e-3).for_computed_masks()
    M = ModelEdgesMatcher(base)
    res = M.match(img, mask, scene["model"].render(M.render_camera(cam), Tp), scene["model"])
    assert res.T_world_cam is None and res.reason.startswith("ambiguous fix"), (res.reason, res.info)
    assert res.info["rival_sigmas"] and max(res.info["rival_sigmas"]) > 1e-3
    M = ModelEdgesMatcher(base.model_copy(update={"ambiguous_fix": "inflate"}))
    res = M.match(img, mask, scene["model"].render(M.render_camera(cam), Tp), scene["model"])
    assert res.T_world_cam is not None, res.info
    assert res.info["rival_sigmas"] and np.all(np.linalg.eigvalsh(res.cov) > 0)
