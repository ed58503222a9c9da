"""Model-guided refinement: the city model rendered at a prior pose repairs a segmentation that calls facades
vegetation and pale sky building; the band is as wide as the prior's sigma projected into the image."""

from __future__ import annotations

from collections import Counter

import numpy as np
from _scene import box_mesh, car_pose, street, with_road

from fusionloc.geometry import look_at, perturb_pose
from fusionloc.render import VirtualCamera
from fusionloc.segmentation.labels import BUILDING, GROUND, SKY, VEGETATION
from fusionloc.segmentation.refine import band_from_prior, refine_with_model, render_prior, render_regions
from fusionloc.segmentation.street import Segmentation
from fusionloc.types import CameraModel


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / (a | b).sum())


def _scene(seed: int = 0):
    """A true world (LoD2 street and road), its photo (blue sky, one colour per facade, grey road), the true
    labels and the city model (the street without the road)."""
    model = street(lod3=False, seed=seed)
    cam = CameraModel(480, 360, 380.0, 380.0, 239.5, 179.5)
    T = car_pose(20.0)
    world = VirtualCamera(with_road(model)).render(cam, T)
    rng = np.random.default_rng(seed)
    colours = rng.uniform(90, 220, (int(world.building.max()) + 2, 3))
    img = np.where(world.building[..., None] >= 0, colours[np.clip(world.building, 0, None)], 0.0)
    img = np.where((world.hit & (world.building < 0))[..., None], (110, 110, 115), img)
    rows = np.linspace(0, 1, cam.height)[:, None] * np.ones((1, cam.width))
    sky = np.stack([80 + 120 * rows, 140 + 80 * rows, np.full_like(rows, 235)], axis=2)  # paler to the horizon
    img = np.where(~world.hit[..., None], sky, img)
    img = np.clip(img + rng.normal(0, 4, img.shape), 0, 255).astype(np.uint8)
    truth = np.where(~world.hit, SKY, np.where(world.building >= 0, BUILDING, GROUND)).astype(np.uint8)
    return img, truth, VirtualCamera(model), cam, T


def _corrupted(truth: np.ndarray) -> np.ndarray:
    """The shipped model's failures: half of the facades called vegetation, the sky's lower third building."""
    bad = truth.copy()
    H, W = truth.shape
    cols = np.arange(W)[None, :] < W // 2
    bad[(truth == BUILDING) & cols] = VEGETATION
    sky_rows = np.nonzero((truth == SKY).any(axis=1))[0]
    low = np.arange(H)[:, None] > sky_rows.max() - (sky_rows.max() - sky_rows.min()) // 3
    bad[(truth == SKY) & low] = BUILDING
    return bad


def network_says(monkeypatch, labels: np.ndarray) -> None:
    """The shipped network, as frame_masks calls it, answers ``labels``: the tests of the refinement's plumbing
    then see the failures they are about, not what a network makes of a flat-coloured toy street."""
    import fusionloc.segmentation.street as street_module

    monkeypatch.setattr(street_module, "segment_image", lambda image, **kw: Segmentation(labels.copy()))


def test_refinement_repairs_facades_and_sky_from_1m_1deg_priors():
    img, truth, vc, cam, T = _scene()
    bad = Segmentation(_corrupted(truth))
    before = (_iou(bad.sky, truth == SKY), _iou(bad.building, truth == BUILDING))
    after = []
    for seed in (3, 4, 5):  # three priors 1 m / 1 deg off
        r = render_prior(vc, cam, perturb_pose(T, np.random.default_rng(seed), 1.0, 1.0))
        seg = refine_with_model(img, bad, r, band_from_prior(r, 1.0, np.deg2rad(1.0)))
        assert seg.labels.shape == truth.shape and seg.method.endswith("+model")
        after.append((_iou(seg.sky, truth == SKY), _iou(seg.building, truth == BUILDING)))
    sky, building = np.array(after).T
    assert before[1] < 0.6 and before[0] < 0.9, before
    assert sky.min() > 0.88 and np.median(sky) > 0.9 and building.min() > 0.75 and np.median(building) > 0.9, after


def test_band_width_is_the_prior_sigma_projected():
    """A wall 20 m ahead: its vertical edge's band is f*(sqrt(sigma^2 + model^2)/20 + sigma_rot) wide."""
    vc = VirtualCamera(box_mesh([(20.0, 30.0, -5.0, 5.0, 30.0)]))
    cam = CameraModel(240, 240, 200.0, 200.0, 119.5, 119.5)
    T = look_at(np.array([0.0, 0.0, 1.5]), np.array([20.0, 0.0, 1.5]))
    r = render_prior(vc, cam, T)
    regions = render_regions(r)
    row = 60  # above the horizon: left of the wall is open sky
    wall = np.nonzero(regions[row] == 0)[0]
    assert len(wall) and wall[0] > 40
    for sig_pos, sig_rot in ((0.2, 0.0), (2.0, np.deg2rad(2.0))):
        band = band_from_prior(r, sig_pos, sig_rot)
        expected = 200.0 * (np.hypot(sig_pos, 0.5) / 20.0 + sig_rot)
        inside = np.nonzero(band[row])[0]
        left = wall[0] - inside[inside <= wall[0]].min()
        assert abs(left - expected) <= 1.5, (sig_pos, left, expected)


def test_frame_masks_refines_with_the_prior_view(monkeypatch):
    from fusionloc.matching.config import MatchingConfig
    from fusionloc.segmentation.frames import PriorView, frame_masks, sigmas_from_cov

    img, truth, vc, cam, T = _scene(1)
    network_says(monkeypatch, _corrupted(truth))
    counts: Counter = Counter()
    cov = np.diag([np.deg2rad(1.0) ** 2] * 3 + [1.0] * 3)
    view = PriorView(vc, cam, T, *sigmas_from_cov(cov))
    assert np.allclose((view.sigma_pos_m, view.sigma_rot_rad), (1.0, np.deg2rad(1.0)))
    building, sky = frame_masks(img, None, None, MatchingConfig(), counts, prior_view=view)
    plain, _ = frame_masks(img, None, None, MatchingConfig(), counts)
    assert counts == Counter({"shipped+model": 1, "shipped": 1})
    assert _iou(building, truth == BUILDING) > max(0.8, _iou(plain, truth == BUILDING))


def test_band_follows_each_axis_of_the_prior_rotation():
    """A yaw error slides the wall's vertical edge sideways but leaves the horizon; a pitch error moves the
    horizon and barely the vertical edge (the band from the per-axis covariance, world axes)."""
    vc = VirtualCamera(box_mesh([(20.0, 30.0, -5.0, 5.0, 30.0)]))
    cam = CameraModel(240, 240, 200.0, 200.0, 119.5, 119.5)
    T = look_at(np.array([0.0, 0.0, 1.5]), np.array([20.0, 0.0, 1.5]))
    r = render_prior(vc, cam, T)
    wall = np.nonzero(render_regions(r)[60] == 0)[0]
    sigma = np.deg2rad(2.0)
    pos_px = 200.0 * np.hypot(0.2, 0.5) / 20.0
    x = (wall[0] - 119.5) / 200.0
    for axis, edge_expected, horizon_half in ((2, pos_px + 200.0 * sigma * (1 + x * x), 0.0),
                                              (1, pos_px, 200.0 * np.tan(sigma))):
        cov = np.zeros((3, 3))
        cov[axis, axis] = sigma**2
        band = band_from_prior(r, 0.2, 0.0, cov_rot_world=cov)
        inside = np.nonzero(band[60])[0]
        left = wall[0] - inside[inside <= wall[0]].min()
        assert abs(left - edge_expected) <= 1.5, (axis, left, edge_expected)
        column = np.nonzero(band[:, 5])[0]  # open sky and ground left of the wall: only the horizon's band
        assert abs((column.max() - column.min()) / 2 - horizon_half) <= 1.5, (axis, column)


def test_the_frame_loop_hands_the_per_axis_covariance_only_when_asked():
    from fusionloc.config import FusionlocConfig
    from fusionloc.frame_loop import prior_view
    from fusionloc.matching.config import MatchingConfig
    from fusionloc.prior import Prior

    T_body = look_at(np.zeros(3), np.array([0.0, 1.0, 0.0]))  # any rotation
    cov = np.diag(np.r_[np.deg2rad([1.0, 2.0, 10.0]) ** 2, [1.0] * 3])
    for band, expected in (("largest_axis", None), ("per_axis", T_body[:3, :3] @ cov[:3, :3] @ T_body[:3, :3].T)):
        prior = Prior(T_body, T_body, cov, MatchingConfig(refine_band=band), "test")
        view = prior_view(None, None, prior, FusionlocConfig())
        assert np.isclose(view.sigma_rot_rad, np.deg2rad(10.0))
        if expected is None:
            assert view.cov_rot_world is None
        else:
            np.testing.assert_allclose(view.cov_rot_world, expected)


def test_a_prior_too_poor_for_the_model_leaves_the_labels_as_they_are():
    """With matching.refine_max_band_share below 1, a band covering most of the image (σ 3 m / 15°): the render
    vouches for too little, the labels come back unchanged and frame_masks counts the frame as the network's
    alone."""
    from fusionloc.matching.config import MatchingConfig
    from fusionloc.segmentation.frames import PriorView, frame_masks

    MAX_BAND_SHARE = 0.5

    img, truth, vc, cam, T = _scene()
    bad = Segmentation(_corrupted(truth))
    r = render_prior(vc, cam, T)
    wide, narrow = band_from_prior(r, 3.0, np.deg2rad(15.0)), band_from_prior(r, 1.0, np.deg2rad(1.0))
    assert wide.mean() > MAX_BAND_SHARE > narrow.mean()
    seg = refine_with_model(img, bad, r, wide, max_band_share=MAX_BAND_SHARE)
    assert seg is bad and not seg.method.endswith("+model")
    assert refine_with_model(img, bad, r, narrow, max_band_share=MAX_BAND_SHARE).method.endswith("+model")
    assert refine_with_model(img, bad, r, wide).method.endswith("+model")  # the default refines at any band
    counts: Counter = Counter()
    building, sky = frame_masks(img, None, None, MatchingConfig(refine_max_band_share=MAX_BAND_SHARE), counts,
                                prior_view=PriorView(vc, cam, T, 3.0, np.deg2rad(15.0)))
    plain_building, plain_sky = frame_masks(img, None, None, MatchingConfig(), Counter())
    assert counts == Counter({"shipped (band too wide)": 1})
    assert np.array_equal(building, plain_building) and np.array_equal(sky, plain_sky)


def test_sure_labels_inside_the_band_stay_when_asked():
    """keep_sure_labels: where the network is sure (label_prob >= SURE_PROBABILITY) inside the band, its sky
    or not-sky stands; without it the colours may change them."""
    import cv2

    from fusionloc.segmentation.refine import SURE_PROBABILITY

    img, truth, vc, cam, T = _scene()
    labels = _corrupted(truth)
    prob = np.where(np.arange(truth.shape[1])[None, :] % 2 == 0, 0.99, 0.5) * np.ones(truth.shape)
    bad = Segmentation(labels, label_prob=prob.astype(np.float32))
    r = render_prior(vc, cam, perturb_pose(T, np.random.default_rng(3), 1.0, 1.0))
    band = band_from_prior(r, 1.0, np.deg2rad(1.0))
    band_full = cv2.resize(band.astype(np.uint8), truth.shape[::-1], interpolation=cv2.INTER_NEAREST) > 0
    sure = band_full & (prob >= SURE_PROBABILITY)
    kept = refine_with_model(img, bad, r, band, keep_sure_labels=True)
    free = refine_with_model(img, bad, r, band)
    # the band's edge pixels at the render's size stand for a few full-size ones: away from them, exact
    core = sure & (cv2.erode(band_full.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0)
    assert core.sum() > 1000
    assert np.mean(kept.sky[core] == bad.sky[core]) > 0.99
    assert np.mean(free.sky[core] == bad.sky[core]) < np.mean(kept.sky[core] == bad.sky[core])


def test_only_open_sky_adds_no_sky_where_the_photo_is_cluttered():
    """only_open_sky: inside the band the cut adds sky only where the photo is smooth all around (as the sky
    is); a window grid painted over the corrupted 'building' sky stays out of the sky."""
    import cv2

    from fusionloc.segmentation.sky import open_sky_at

    img, truth, vc, cam, T = _scene()
    labels = _corrupted(truth)
    grid = (labels == BUILDING) & (truth == SKY) & ((np.arange(truth.shape[1])[None, :] // 4) % 2 == 0)
    img = img.copy()
    img[grid] = (40, 40, 40)  # dark window columns in what the labels call building
    r = render_prior(vc, cam, perturb_pose(T, np.random.default_rng(3), 1.0, 1.0))
    band = band_from_prior(r, 1.0, np.deg2rad(1.0))
    out = refine_with_model(img, Segmentation(labels), r, band, only_open_sky=True)
    h, w = band.shape
    cluttered = band & ~open_sky_at(img, (w, h))
    cluttered_full = cv2.resize(cv2.erode(cluttered.astype(np.uint8), np.ones((3, 3), np.uint8)),
                                truth.shape[::-1], interpolation=cv2.INTER_NEAREST) > 0
    assert cluttered_full.sum() > 500
    added = out.sky & ~(labels == SKY)
    assert added[cluttered_full].mean() < 0.01


def test_vegetation_on_a_rendered_wall_becomes_building_at_a_wide_band(monkeypatch):
    """refine_vegetation_on_wall: at a band covering most of the image (σ 3 m / 15°) the labels' vegetation
    where the render shows a wall is probable building, so the facades the labels call foliage come back;
    without it the labels' vote keeps them out."""
    from fusionloc.matching.config import MatchingConfig
    from fusionloc.segmentation.frames import PriorView, frame_masks

    img, truth, vc, cam, T = _scene()
    bad = Segmentation(_corrupted(truth))
    Tp = perturb_pose(T, np.random.default_rng(3), 1.0, 1.0)
    r = render_prior(vc, cam, Tp)
    wide = band_from_prior(r, 3.0, np.deg2rad(15.0))
    assert wide.mean() > 0.9
    plain = _iou(refine_with_model(img, bad, r, wide).building, truth == BUILDING)
    on_wall = _iou(refine_with_model(img, bad, r, wide, vegetation_on_wall=True).building, truth == BUILDING)
    assert plain < 0.7 < on_wall
    network_says(monkeypatch, bad.labels)
    view = PriorView(vc, cam, Tp, 3.0, np.deg2rad(15.0))
    building, _ = frame_masks(img, None, None, MatchingConfig(refine_vegetation_on_wall=True), Counter(),
                              prior_view=view)
    assert _iou(building, truth == BUILDING) > 0.7


def test_open_sky_only_applies_where_the_band_is_wide():
    """refine_open_sky_band_share: only_open_sky where the band covers more of the image than the share (a
    poor prior), the plain refinement below it."""
    img, truth, vc, cam, T = _scene()
    bad = Segmentation(_corrupted(truth))
    r = render_prior(vc, cam, perturb_pose(T, np.random.default_rng(3), 1.0, 1.0))
    wide, narrow = band_from_prior(r, 3.0, np.deg2rad(15.0)), band_from_prior(r, 1.0, np.deg2rad(1.0))
    assert wide.mean() > 0.5 > narrow.mean()
    for band, like in ((wide, {"only_open_sky": True}), (narrow, {})):
        got = refine_with_model(img, bad, r, band, open_sky_above_share=0.5)
        assert np.array_equal(got.labels, refine_with_model(img, bad, r, band, **like).labels)
    assert not np.array_equal(refine_with_model(img, bad, r, wide, only_open_sky=True).labels,
                              refine_with_model(img, bad, r, wide).labels)
