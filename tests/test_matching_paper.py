"""The paper's seven matchers on a synthetic street whose truth is known."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from _scene import camera, real_image, street_mesh, true_pose  # noqa: E402

from fusionloc.errors import ConfigError
from fusionloc.geometry import inv_T, se3_exp
from fusionloc.matching import PAPER_METHODS, MatchResult, get_matcher, matcher_names
from fusionloc.matching.config import MatchingConfig
from fusionloc.render.camera import VirtualCamera
from fusionloc.render.images import building_mask


@pytest.fixture(scope="module")
def scene():
    mesh = street_mesh()
    vc = VirtualCamera(mesh)
    cam = camera()
    T = true_pose()
    r_true = vc.render(cam, T)
    img = real_image(r_true)
    mask = building_mask(r_true)
    T_prior = T @ se3_exp(np.array([0.01, -0.02, 0.015, 0.5, -0.3, 0.8]))
    return dict(mesh=mesh, vc=vc, cam=cam, T=T, img=img, mask=mask, render=vc.render(cam, T_prior))


def _reproj_err(T_world_cam, cam, xyz, uv):
    Tcw = inv_T(T_world_cam)
    pc = xyz @ Tcw[:3, :3].T + Tcw[:3, 3]
    uvp = pc[:, :2] / pc[:, 2:] * [cam.fx, cam.fy] + [cam.cx, cam.cy]
    return np.linalg.norm(uvp - uv, axis=1)


def test_all_seven_registered():
    assert set(PAPER_METHODS) <= set(matcher_names())
    with pytest.raises(ConfigError):
        get_matcher("no_such_method")


@pytest.mark.parametrize("method", PAPER_METHODS)
def test_method_finds_true_correspondences(scene, method):
    res = get_matcher(method).match(scene["img"], scene["mask"], scene["render"], scene["vc"])
    assert isinstance(res, MatchResult) and res.T_world_cam is None
    c = res.correspondences
    assert c.method == method
    assert len(c) >= 15, res.info
    assert c.n_matched == len(c) + c.n_off_model
    assert c.uv.shape == (len(c), 2) and c.xyz.shape == (len(c), 3) and c.uv_virtual.shape == (len(c), 2)
    # every world point lies on the model: the ray from the prior through its virtual pixel hits it there
    vc, T_prior = scene["vc"], scene["render"].T_world_cam
    d = c.xyz - T_prior[:3, 3]
    dist = np.linalg.norm(d, axis=1)
    hit = vc.cast(np.broadcast_to(T_prior[:3, 3], d.shape), d / dist[:, None])
    assert np.all(np.abs(hit["t_hit"] - dist) < 1e-3 * np.maximum(dist, 1))
    # the observations are the real image's pixels: they reproject from the *true* pose
    err = _reproj_err(scene["T"], scene["cam"], c.xyz, c.uv)
    # feature images match constellations of discs, not image content: the weakest of the seven
    med, frac = (6.0, 0.35) if method == "feature_images" else (3.0, 0.5)
    assert np.median(err) < med
    assert np.mean(err < 4.0) > frac


def test_roles_not_swapped(scene):
    """The virtual pixels fit the prior pose, the observations the true pose (reference defect 2)."""
    c = get_matcher("sobel").match(scene["img"], scene["mask"], scene["render"], scene["vc"]).correspondences
    cam = scene["cam"]
    e_virtual_prior = _reproj_err(scene["render"].T_world_cam, cam, c.xyz, c.uv_virtual)
    e_obs_prior = _reproj_err(scene["render"].T_world_cam, cam, c.xyz, c.uv)
    assert np.median(e_virtual_prior) < 0.2
    assert np.median(e_obs_prior) > 5 * np.median(_reproj_err(scene["T"], cam, c.xyz, c.uv))


def test_mask_methods_need_a_mask(scene):
    res = get_matcher("mask_canny").match(scene["img"], None, scene["render"], scene["vc"])
    assert len(res.correspondences) == 0 and "mask" in res.reason


def test_verification_removes_wrong_matches(scene):
    """RANSAC on the 2D-2D matches keeps fewer but cleaner matches than none (the paper)."""
    args = (scene["img"], scene["mask"], scene["render"], scene["vc"])
    plain = get_matcher("corresponding", MatchingConfig(verification={"enabled": False})).match(*args).correspondences
    ver = get_matcher("corresponding").match(*args).correspondences
    assert plain.n_matched >= ver.n_matched
    e_p = _reproj_err(scene["T"], scene["cam"], plain.xyz, plain.uv)
    e_v = _reproj_err(scene["T"], scene["cam"], ver.xyz, ver.uv)
    assert np.mean(e_v < 4) >= np.mean(e_p < 4)


def test_drop_classes_and_black_image(scene):
    cfg = MatchingConfig(drop_classes=[7])
    c = get_matcher("canny", cfg).match(scene["img"], scene["mask"], scene["render"], scene["vc"]).correspondences
    assert len(c) > 0 and not np.any(c.surface_class == 7)
    black = np.zeros_like(scene["img"])
    res = get_matcher("corresponding").match(black, None, scene["render"], scene["vc"])
    assert len(res.correspondences) == 0 and res.reason


def test_lift_without_vc_uses_render_pixels(scene):
    from fusionloc.matching.features import lift_pixels

    r = scene["render"]
    ys, xs = np.nonzero(r.hit)
    uv = np.column_stack([xs[:50:5], ys[:50:5]]).astype(float)
    a = lift_pixels(uv, r, None)
    b = lift_pixels(uv, r, scene["vc"])
    assert a.on_model.all() and b.on_model.all()
    assert np.allclose(a.xyz, b.xyz, atol=1e-3)
    ys, xs = np.nonzero(~r.hit)  # the sky
    off = lift_pixels(np.array([[xs[0], ys[0]]], float), r, scene["vc"])
    assert not off.on_model[0] and np.isnan(off.xyz[0]).all()


def test_guided_matching_stays_near_the_prior(scene):
    """With max_pixel_distance every match pairs keypoints at most that far apart, and still finds the truth."""
    cfg = MatchingConfig(descriptor={"max_pixel_distance": 25.0})
    c = get_matcher("sobel", cfg).match(scene["img"], scene["mask"], scene["render"], scene["vc"]).correspondences
    assert len(c) >= 15
    assert np.all(np.linalg.norm(c.uv - c.uv_virtual, axis=1) <= 25.0 + 1e-9)
    assert np.median(_reproj_err(scene["T"], scene["cam"], c.xyz, c.uv)) < 3.0


def test_paper_preset():
    p = MatchingConfig.preset("paper")
    assert not p.verification.enabled and p.rerender_rounds == 0 and p.openings_shade == 1.0
    assert MatchingConfig().verification.enabled
    with pytest.raises(ConfigError):
        MatchingConfig.preset("nope")


def test_openings_shade_darkens_only_windows(scene):
    r = scene["render"]
    plain = get_matcher("corresponding", MatchingConfig(openings_shade=1.0)).virtual_image(r)
    shaded = get_matcher("corresponding").virtual_image(r)
    win = r.surface_class == 7
    assert win.any()
    assert np.array_equal(plain[~win], shaded[~win])
    assert shaded[win].mean() < 0.5 * plain[win].mean()


def test_lift_with_distortion_matches_the_render(scene):
    """Sub-pixel lifting undistorts like the renderer: at pixel centres both give the same world point."""
    from dataclasses import replace

    from fusionloc.matching.features import lift_pixels

    cam = replace(scene["cam"], dist=(-0.2, 0.05, 0.001, -0.001, 0.0))
    r = scene["vc"].render(cam, scene["render"].T_world_cam)
    ys, xs = np.nonzero(r.hit)
    sel = np.linspace(0, len(xs) - 1, 40).astype(int)
    uv = np.column_stack([xs[sel], ys[sel]]).astype(float)
    got = lift_pixels(uv, r, scene["vc"])
    assert got.on_model.all()
    assert np.allclose(got.xyz, r.xyz[ys[sel], xs[sel]], atol=2e-3)
