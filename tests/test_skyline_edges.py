"""model_edges with ``skyline_edges``: the sky mask's outline as the only image edge, the model's silhouette
against the sky as the only model edge (what a LoD2 model explains when the masks are computed)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from _scene import camera, perturb, photo, street, with_road
from _scene import car_pose as true_pose

from fusionloc.geometry import pose_error
from fusionloc.matching.model_edges import KIND_CODES, ModelEdgesConfig, ModelEdgesMatcher, model_edge_maps
from fusionloc.matching.model_edges.pyramid import image_edge_level
from fusionloc.render.camera import VirtualCamera


@pytest.fixture(scope="module")
def scene():
    lod2 = street(False, seed=0)
    return {"world": VirtualCamera(with_road(street(True, seed=0))), 2: VirtualCamera(lod2)}


def _frame(scene, cam, x, seed=0):
    T = true_pose(x)
    rw = scene["world"].render(cam, T)
    return T, photo(rw, seed=seed), rw.hit & (rw.building >= 0), ~rw.hit


def test_the_image_edges_are_the_sky_outline_and_nothing_else():
    """On a textured photo under a jagged roof line the skyline level's edges are exactly the not-sky pixels
    next to the sky, with the outline's normal; the photo's edges are mostly elsewhere."""
    rng = np.random.default_rng(0)
    H, W = 120, 160
    grey = rng.integers(0, 255, (H, W)).astype(np.uint8)  # texture everywhere: Canny finds it all
    roof = (40 + 10 * np.sin(np.arange(W) / 9.0)).astype(int)
    sky = np.arange(H)[:, None] < roof[None, :]
    building = ~sky
    cam = camera(W, H)
    sky_level = image_edge_level(grey, building, cam, ModelEdgesConfig(skyline_edges=True), False, sky)
    outline = (cv2.dilate(sky.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0) & ~sky
    assert np.array_equal(sky_level.edges, outline)
    # the normals lie across the roof line: (-dy/du, 1) of y = 40 + 10 sin(u / 9)
    v, u = np.nonzero(outline)
    expected = np.arctan2(1.0, -(10.0 / 9.0) * np.cos(u / 9.0))
    got = sky_level.theta.reshape(H, W)[v, u]
    diff = np.abs(np.mod(got - expected + np.pi / 2, np.pi) - np.pi / 2)
    assert np.median(np.rad2deg(diff)) < 10.0
    photo_level = image_edge_level(grey, building, cam, ModelEdgesConfig(), False, sky)
    assert photo_level.n_edge_px > 5 * sky_level.n_edge_px


def test_the_model_edges_are_the_silhouette_without_its_foot(scene):
    """The skyline's model edges are the silhouette edges without the bottom outline, whatever edge_kinds
    says."""
    cam = camera(320, 267)
    r = scene[2].render(cam, true_pose(30.0))
    sky_kinds = model_edge_maps(r, ModelEdgesConfig(skyline_edges=True, edge_kinds=["depth", "crease"]))
    plain = model_edge_maps(r, ModelEdgesConfig(edge_kinds=["silhouette"], bottom_outlines=False))
    assert np.array_equal(sky_kinds, plain)
    assert set(np.unique(sky_kinds)) == {-1, KIND_CODES["silhouette"]}
    with_foot = model_edge_maps(r, ModelEdgesConfig(edge_kinds=["silhouette"]))
    assert (with_foot >= 0).sum() > (sky_kinds >= 0).sum()


def test_the_skyline_alone_brings_a_lod2_pose_back(scene):
    """From priors 1.5 m / 1.5 deg off the skyline edges bring the LoD2 pose within 0.6 m and 0.5 deg on a
    street whose photo has facade texture, windows and a road the LoD2 model lacks."""
    cam = camera(480, 400)
    M = ModelEdgesMatcher(ModelEdgesConfig(skyline_edges=True))
    rng = np.random.default_rng(4)
    for i in range(2):
        T, img, mask, sky = _frame(scene, cam, 24.0 + 13 * i, seed=i)
        Tp = perturb(T, rng, 1.5, 1.5)
        res = M.match(img, mask, scene[2].render(M.render_camera(cam), Tp), scene[2], sky=sky)
        assert res.T_world_cam is not None, res.info
        dp, dr = pose_error(res.T_world_cam, T)
        dp0 = pose_error(Tp, T)[0]
        assert dp < 0.6 and dp < dp0 and np.rad2deg(dr) < 0.5, (i, dp, dp0, np.rad2deg(dr))


def test_skyline_edges_follow_the_masks_origin_and_need_a_sky(scene):
    """'computed_masks' turns them on only for frames whose masks the segmentation computed; without a sky
    mask the frame is matched on the photo's edges, as with the switch off."""
    assert ModelEdgesConfig(skyline_edges="computed_masks").for_computed_masks().skyline_edges is True
    assert ModelEdgesConfig().for_computed_masks().skyline_edges is False
    cam = camera(320, 267)
    T, img, mask, _ = _frame(scene, cam, 35.0)
    Tp = perturb(T, np.random.default_rng(1), 0.8, 0.8)
    on, off = (ModelEdgesMatcher(ModelEdgesConfig(skyline_edges=s)) for s in (True, False))
    a = on.match(img, mask, scene[2].render(on.render_camera(cam), Tp), scene[2], sky=None)
    b = off.match(img, mask, scene[2].render(off.render_camera(cam), Tp), scene[2], sky=None)
    assert (a.T_world_cam is None) == (b.T_world_cam is None)
    if a.T_world_cam is not None:
        assert np.array_equal(a.T_world_cam, b.T_world_cam)
