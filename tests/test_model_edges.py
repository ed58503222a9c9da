"""model_edges: the model-edge alignment matcher on a synthetic street with known poses."""

from __future__ import annotations

import numpy as np
import pytest
from _scene import camera, perturb, photo, street, with_road
from _scene import car_pose as true_pose
from pydantic import ValidationError

from fusionloc.geometry import inv_T, pose_error, se3_exp, se3_log
from fusionloc.matching.model_edges import (
    KIND_CODES,
    ModelEdgesConfig,
    ModelEdgesMatcher,
    jacobian_uv,
    model_edge_maps,
    project,
)
from fusionloc.render.camera import VirtualCamera
from fusionloc.types import CameraModel


@pytest.fixture(scope="module")
def scene():
    lod3 = street(True, seed=0)
    lod2 = street(False, seed=0)
    return {"world": VirtualCamera(with_road(lod3)), 3: VirtualCamera(lod3), 2: VirtualCamera(lod2)}


def _frame(scene, cam, x, y=-1.5, yaw=0.0, seed=0):
    T = true_pose(x, y=y, yaw_deg=yaw)
    rw = scene["world"].render(cam, T)
    return T, photo(rw, seed=seed), rw.hit & (rw.building >= 0)


def test_config_is_strict():
    with pytest.raises(ValidationError):
        ModelEdgesConfig(canny_hi=3)
    with pytest.raises(ValidationError):
        ModelEdgesConfig(edge_kinds=["silhouette", "windows"])
    assert ModelEdgesConfig().edge_kinds == ["silhouette", "depth", "crease", "openings"]


def test_projection_jacobian_matches_numerical_derivative():
    cam = CameraModel(640, 480, 500.0, 510.0, 320.0, 240.0)
    rng = np.random.default_rng(0)
    T = se3_exp(rng.normal(size=6) * 0.3)
    X = (T[:3, :3] @ (rng.normal(size=(20, 3)) + [0, 0, 8]).T).T + T[:3, 3]
    Xc = (X - T[:3, 3]) @ T[:3, :3]
    Ju, Jv = jacobian_uv(Xc, cam)
    num = np.zeros((20, 2, 6))
    for k in range(6):
        d = np.zeros(6)
        d[k] = 1e-6
        T2 = T @ se3_exp(d)
        num[:, :, k] = (project((X - T2[:3, 3]) @ T2[:3, :3], cam) - project(Xc, cam)) / 1e-6
    np.testing.assert_allclose(Ju, num[:, 0], atol=1e-3 * np.abs(Ju).max())
    np.testing.assert_allclose(Jv, num[:, 1], atol=1e-3 * np.abs(Jv).max())


def test_model_edge_kinds(scene):
    cam = camera(320, 267)
    T = true_pose(30.0)
    cfg = ModelEdgesConfig()
    r3 = scene[3].render(cam, T)
    k3 = model_edge_maps(r3, cfg)
    counts3 = {name: int((k3 == code).sum()) for name, code in KIND_CODES.items()}
    assert all(c > 50 for c in counts3.values()), counts3
    # edges lie on the model, silhouettes next to a pixel that hit nothing
    assert r3.hit[k3 >= 0].all()
    v, u = np.nonzero(k3 == KIND_CODES["silhouette"])
    nb = np.zeros(len(u), bool)
    for dv, du in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        vv, uu = np.clip(v + dv, 0, cam.height - 1), np.clip(u + du, 0, cam.width - 1)
        nb |= ~r3.hit[vv, uu]
    assert nb.all()
    # LoD2 has no openings
    k2 = model_edge_maps(scene[2].render(cam, T), cfg)
    assert (k2 == KIND_CODES["openings"]).sum() == 0
    assert (k2 == KIND_CODES["silhouette"]).sum() > 50


@pytest.mark.parametrize("lod,trials,tol_m", [(3, 3, 0.3), (2, 2, 0.6)])
def test_converges_from_5m_5deg_prior(scene, lod, trials, tol_m):
    """From priors 5 m and 5 deg off (random directions) the pose comes back within 0.3 m (LoD3; LoD2 0.6 m,
    the issue's targets) and 0.5 deg."""
    cam = camera(480, 400)
    M = ModelEdgesMatcher(ModelEdgesConfig())
    rng = np.random.default_rng(lod)
    for i in range(trials):
        T, img, mask = _frame(scene, cam, 22.0 + 11 * i, y=-1.5 + rng.uniform(-1, 1), yaw=rng.uniform(-5, 5), seed=i)
        Tp = perturb(T, rng, 5.0, 5.0)
        res = M.match(img, mask, scene[lod].render(M.render_camera(cam), Tp), scene[lod])
        assert res.T_world_cam is not None, res.info
        dp, dr = pose_error(res.T_world_cam, T)
        assert dp < tol_m and np.rad2deg(dr) < 0.5, (i, dp, np.rad2deg(dr), res.info)
        # the result carries what the frontend needs
        assert res.cov.shape == (6, 6) and np.all(np.linalg.eigvalsh(res.cov) > 0)
        c = res.correspondences
        assert len(c) >= 100 and c.method == "model_edges"
        assert np.isfinite(c.xyz).all()
        # observed pixels sit on the projected model edges at the solution (point-to-line: within ~2 px)
        Tw = res.T_world_cam
        uv = project((c.xyz - Tw[:3, 3]) @ Tw[:3, :3], cam)
        assert np.median(np.linalg.norm(uv - c.uv, axis=1)) < 2.0
        for key in ("n_model_edge_px", "n_image_edge_px", "iterations", "final_residual_px", "seconds"):
            assert key in res.info


def test_without_mask_still_converges_from_a_moderate_prior(scene):
    cam = camera(480, 400)
    M = ModelEdgesMatcher(ModelEdgesConfig())
    T, img, _ = _frame(scene, cam, 40.0, seed=3)
    Tp = T @ se3_exp(np.r_[np.deg2rad([1.0, -1.5, 0.5]), 0.8, 0.3, -1.0])
    res = M.match(img, None, scene[3].render(cam, Tp), scene[3])
    assert res.T_world_cam is not None, res.info
    assert pose_error(res.T_world_cam, T)[0] < 0.3


def test_a_refused_frame_says_where_its_search_ended(scene):
    """A gate that refuses a right pose must be visible: the record keeps the pose the gates judged."""
    cam = camera(480, 400)
    M = ModelEdgesMatcher(ModelEdgesConfig(max_jump_m=0.05))
    T, img, _ = _frame(scene, cam, 40.0, seed=3)
    Tp = T @ se3_exp(np.r_[np.deg2rad([1.0, -1.5, 0.5]), 0.8, 0.3, -1.0])
    res = M.match(img, None, scene[3].render(cam, Tp), scene[3])
    assert res.T_world_cam is None and res.reason == "jump beyond the gates"
    T_candidate = np.array(res.info["T_candidate"])
    assert pose_error(T_candidate, T)[0] < 0.3
    assert res.info["jump_m"] == pytest.approx(np.linalg.norm(T_candidate[:3, 3] - Tp[:3, 3]))


def test_blank_image_fails_with_a_reason(scene):
    cam = camera(320, 267)
    M = ModelEdgesMatcher()
    T = true_pose(30.0)
    img = np.full((cam.height, cam.width, 3), 128, np.uint8)
    res = M.match(img, None, scene[3].render(cam, T), scene[3])
    assert res.T_world_cam is None and res.cov is None and len(res.correspondences) == 0
    assert res.reason == "too few image edges" and not res.ok


def test_image_of_another_place_is_not_a_fix(scene):
    """An image of open sky and road (no buildings) must fail, not return a confident wrong pose."""
    cam = camera(320, 267)
    M = ModelEdgesMatcher()
    T = true_pose(30.0)
    far = true_pose(500.0)  # beyond the street: only road and sky
    img = photo(scene["world"].render(cam, far))
    res = M.match(img, None, scene[3].render(cam, T), scene[3])
    assert res.T_world_cam is None, res.info
    assert res.reason


def test_registered_and_config_from_matching_config():
    from fusionloc.matching import matcher_names
    from fusionloc.matching.registry import MATCHERS

    assert "model_edges" in matcher_names()
    cfg = ModelEdgesConfig(max_points=300)

    class Holder:
        model_edges = cfg

    assert MATCHERS["model_edges"](Holder()).cfg.max_points == 300
    cam = CameraModel(1232, 1028, 980.0, 980.0, 615.5, 513.5)
    rc = ModelEdgesMatcher().render_camera(cam)
    assert rc.width == 640


def test_covariance_consistency_over_frames(scene):
    """NEES of the 6-DoF pose over several frames stays in a plausible band (mean 6 if honest)."""
    cam = camera(480, 400)
    M = ModelEdgesMatcher()
    rng = np.random.default_rng(11)
    nees = []
    for i in range(4):
        T, img, mask = _frame(scene, cam, 18.0 + 13 * i, y=-1.5 + rng.uniform(-1, 1), yaw=rng.uniform(-4, 4), seed=i)
        Tp = perturb(T, rng, 5.0, 5.0)
        res = M.match(img, mask, scene[3].render(M.render_camera(cam), Tp), scene[3])
        assert res.T_world_cam is not None
        xi = se3_log(inv_T(res.T_world_cam) @ T)
        nees.append(float(xi @ np.linalg.solve(res.cov, xi)))
    assert 0.3 < np.mean(nees) < 40.0, nees


@pytest.mark.slow
def test_small_drive_through_the_frontend(small_drive):
    """On the simulator's canyon drive (photo-like images with cars, trees, balconies; 320x256), through
    ``localize_frame``: from priors 1 m / 1 deg off the LoD3 fixes stay near the truth (a regression bound:
    median 0.8-1.1 m measured, i.e. this resolution does not beat such a prior yet), and a failed frame is a
    failed MapFix with a reason."""
    import cv2

    from fusionloc.citymodel import load_city_model
    from fusionloc.datasets.drive import load_drive
    from fusionloc.frontend import localize_frame
    from fusionloc.geometry import interpolate_poses
    from fusionloc.matching.masks import read_building_mask

    drive = load_drive(small_drive)
    frames = drive.frames
    T_cam = interpolate_poses(drive.reference.t, drive.reference.poses, np.array([f.t for f in frames])) \
        @ drive.T_body_cam
    vc = VirtualCamera(load_city_model(drive.model_path(3), lod=3, origin=drive.origin))
    rng = np.random.default_rng(0)
    errs = []
    for i, fr in enumerate(frames):
        img = cv2.cvtColor(cv2.imread(str(fr.image)), cv2.COLOR_BGR2RGB)
        mask = read_building_mask(fr.mask) if fr.mask else None
        Tp = perturb(T_cam[i], rng, 1.0, 1.0)
        fix, rec = localize_frame(img, mask, vc, drive.camera, Tp, t=fr.t, lod=3, method="model_edges",
                                  T_world_cam_true=T_cam[i])
        if fix.ok:
            assert np.all(np.isfinite(fix.cov)) and rec.sigma_pos is not None
            errs.append(rec.pos_error)
        else:
            assert fix.reason and rec.reason == fix.reason
            errs.append(np.inf)
    print("small_drive LoD3 errors from 1 m / 1 deg priors:", np.round(errs, 2))
    assert np.median(errs) < 1.5, errs


def test_occlusion_gate_drops_samples_hidden_by_a_non_building():
    """A model edge inside a region the mask calls non-building (a tree in front of the facade) is an
    outlier with the occlusion gate, even when the occluder's own texture edges lie right next to it."""
    from fusionloc.matching.model_edges import EdgeLevel, ModelEdges, associate, bins_for, image_edge_level

    cam = CameraModel(200, 160, 150.0, 150.0, 99.5, 79.5)
    img = np.full((160, 200), 90, np.uint8)
    img[:, 100:] = 200  # a vertical facade edge at u = 100 ...
    mask = np.ones((160, 200), bool)
    mask[:, 100:] = False  # ... the right half is a tree (non-building)
    T = np.eye(4)
    # two vertical model edges at depth 10 m: one at u ~ 60 (facade), one at u ~ 101 (on the tree's edge)
    u = np.array([60.0, 101.0])
    xyz = np.column_stack([(u - cam.cx) / cam.fx * 10, np.zeros(2), np.full(2, 10.0)])
    img[:, 59:61] = 30  # an image edge under the facade sample
    me = ModelEdges(xyz=xyz, theta=np.zeros(2), kind=np.array([KIND_CODES["crease"]] * 2, np.int8),
                    cls=np.zeros(2, np.uint8), uv=np.column_stack([u, [80, 80]]), spacing_px=1.0, n_edge_px=2)
    cfg_on = ModelEdgesConfig(occlusion_gate=True, occlusion_dilate_px=0, use_building_mask=False)
    cfg_off = ModelEdgesConfig(occlusion_gate=False, use_building_mask=False)
    lv_on: EdgeLevel = image_edge_level(img, mask, cam, cfg_on, False)
    lv_off = image_edge_level(img, mask, cam, cfg_off, False)
    bins = bins_for(me.theta, cfg_on.n_orientation_bins)
    a_on = associate(T, me, lv_on, 20.0, bins, False)
    a_off = associate(T, me, lv_off, 20.0, bins, False)
    assert a_off.valid.tolist() == [True, True]
    assert a_on.valid.tolist() == [True, False]


def test_basin_hops_are_counted_and_can_be_switched_off(scene):
    cam = camera(320, 267)
    T, img, mask = _frame(scene, cam, 30.0, seed=1)
    Tp = T @ se3_exp(np.r_[np.deg2rad([0.3, -0.3, 0.2]), 0.3, 0.1, -0.4])
    # hops and the along-street multi-start are the search without a region search (which the mask enables)
    on = ModelEdgesMatcher(ModelEdgesConfig(search_m=0, region_search=False)).match(
        img, mask, scene[3].render(cam, Tp), scene[3])
    off = ModelEdgesMatcher(ModelEdgesConfig(search_m=0, hop_m=0, region_search=False)).match(
        img, mask, scene[3].render(cam, Tp), scene[3])
    assert on.info["hops"] >= 6 and off.info["hops"] == 0
    assert on.T_world_cam is not None and pose_error(on.T_world_cam, T)[0] < 0.3
    regional = ModelEdgesMatcher(ModelEdgesConfig()).match(img, mask, scene[3].render(cam, Tp), scene[3])
    assert regional.info["hops"] == 0 and regional.info["starts"] == 1


def test_region_alignment_recovers_a_pose_from_the_segmentation(scene):
    """The coarse region search alone brings a 5 m / 5 deg prior back to within a metre and a degree or so on
    an exact building mask (it only has to put the edges' basin within reach)."""
    from fusionloc.matching.region_align import region_align

    cam = camera(480, 400)
    rng = np.random.default_rng(7)
    T = true_pose(33.0, y=-1.2)
    rw = scene["world"].render(cam, T)
    building = rw.hit & (rw.building >= 0)
    sky = ~rw.hit  # the test world has road and buildings: what is not hit is sky
    Tp = perturb(T, rng, 5.0, 5.0)
    ra = region_align(scene[3], cam, building, sky, Tp, sigma_m=5.0, sigma_deg=5.0)
    dp, dr = pose_error(ra.T_world_cam, T)
    assert ra.cost < 0.5 * ra.cost_prior
    assert dp < 1.5 and np.rad2deg(dr) < 1.5, (dp, np.rad2deg(dr))
    # deterministic
    again = region_align(scene[3], cam, building, sky, Tp, sigma_m=5.0, sigma_deg=5.0)
    np.testing.assert_array_equal(again.T_world_cam, ra.T_world_cam)
    # casting only the unsettled pixels finds the pose that casting every pixel finds, with fewer rays; the
    # returned costs are full ones
    every = region_align(scene[3], cam, building, sky, Tp, sigma_m=5.0, sigma_deg=5.0, settled_margin_px=None)
    assert ra.rays < 0.8 * every.rays, (ra.rays, every.rays)
    assert pose_error(ra.T_world_cam, every.T_world_cam)[0] < 0.05
    assert ra.cost_prior == every.cost_prior and abs(ra.cost - every.cost) <= 0.02 * every.cost_prior


def test_region_costs_count_missed_building_and_covered_sky(scene):
    """region_costs against a hand count: at the true pose rendered masks cost nothing; moved, the cost is the
    building pixels no longer covered plus the sky pixels now covered (occluders weigh occluder_weight)."""
    from fusionloc.matching.region_align import region_costs

    cam = camera(64, 53)
    T = true_pose(33.0, y=-1.2)
    rays = scene[3].camera_rays(cam)
    rw = scene[3].render(cam, T)
    building = rw.hit.ravel().astype(np.float32)
    sky = 1.0 - building
    Tm = T @ se3_exp(np.r_[0, np.deg2rad(4.0), 0, 0, 0, 0])
    hit_m = scene[3].render(cam, Tm).hit.ravel()
    R = np.stack([T[:3, :3], Tm[:3, :3]])
    t = np.stack([T[:3, 3], Tm[:3, 3]])
    c = region_costs(scene[3].scene, rays, R, t, building, sky, occluder_weight=0.1)
    assert c[0] == 0.0
    assert c[1] == np.sum(~hit_m & rw.hit.ravel()) + np.sum(hit_m & ~rw.hit.ravel()) > 0


def test_region_search_stays_within_its_bound_of_the_prior(scene):
    """A prior that claims 0.2 m / 0.2 deg keeps the search within 3 spreads of it, even where the
    segmentation pulls 3 m along the street (the search must not drift beyond what the prior allows)."""
    from fusionloc.geometry import inv_T, se3_log
    from fusionloc.matching.region_align import region_align

    cam = camera(480, 400)
    T = true_pose(33.0, y=-1.2)
    rw = scene["world"].render(cam, T)
    building, sky = rw.hit & (rw.building >= 0), ~rw.hit
    Tp = T @ se3_exp(np.r_[0, 0, 0, 0, 0, 3.0])  # 3 m along the optical axis
    ra = region_align(scene[3], cam, building, sky, Tp, sigma_m=0.2, sigma_deg=0.2)
    step = ra.T_world_cam[:3, 3] - Tp[:3, 3]
    assert np.all(np.abs(step) <= 3 * 0.2 + 1e-9), step  # per world axis
    assert np.all(np.abs(np.rad2deg(se3_log(inv_T(Tp) @ ra.T_world_cam)[:3])) <= 3 * 0.2 + 1e-6)
    # with room to move it does go towards the truth
    wide = region_align(scene[3], cam, building, sky, Tp, sigma_m=2.0, sigma_deg=1.0)
    assert pose_error(wide.T_world_cam, T)[0] < pose_error(Tp, T)[0] - 1.0


def test_probes_in_a_basin_of_their_own_widen_the_covariance_along_them():
    """A probe 1 m along x at the best's cost (a flat cost or a second minimum) is an even mixture: sigma
    along x grows to about half a metre; a probe far costlier and one back in the best's basin leave the
    covariance as it is."""
    from fusionloc.matching.model_edges.matcher import widen_towards_probes
    from fusionloc.matching.model_edges.search import Candidate

    cov = np.diag([1e-4] * 3 + [0.01] * 3)
    best = Candidate(100.0, np.eye(4))
    T_probe = np.eye(4)
    T_probe[0, 3] = 1.0
    flat, n = widen_towards_probes(cov, best, [Candidate(100.0, T_probe)], cost_scale=50.0)
    assert n == 1
    np.testing.assert_allclose(flat[3, 3], 0.01 + 0.5, rtol=1e-9)
    assert np.allclose(flat[4:, 4:], cov[4:, 4:]) and np.allclose(flat[:3, :3], cov[:3, :3])
    steep, n = widen_towards_probes(cov, best, [Candidate(100.0 + 50.0 * 20, T_probe)], cost_scale=50.0)
    assert n == 0 and np.allclose(steep, cov, atol=1e-8)
    T_back = np.eye(4)
    T_back[0, 3] = 0.1
    same, n = widen_towards_probes(cov, best, [Candidate(100.0, T_back)], cost_scale=50.0)
    assert n == 0 and np.array_equal(same, cov)


def test_probes_along_one_flat_direction_share_the_mixture_weight():
    """Four probes at the best's cost at -3, -1.5, 1.5 and 3 m along x are a mixture of five equal poses:
    sigma_x^2 grows by (9 + 2.25 + 2.25 + 9) / 5; two probes that ended in one basin count once."""
    from fusionloc.matching.model_edges.matcher import widen_towards_probes
    from fusionloc.matching.model_edges.search import Candidate

    cov = np.diag([1e-4] * 3 + [0.01] * 3)
    best = Candidate(100.0, np.eye(4))

    def at(x):
        T = np.eye(4)
        T[0, 3] = x
        return Candidate(100.0, T)

    wide, n = widen_towards_probes(cov, best, [at(-3.0), at(-1.5), at(1.5), at(3.0)], cost_scale=50.0)
    assert n == 4
    np.testing.assert_allclose(wide[3, 3], 0.01 + 22.5 / 5, rtol=1e-9)
    twice, n = widen_towards_probes(cov, best, [at(3.0), at(3.1)], cost_scale=50.0)
    assert n == 1
    np.testing.assert_allclose(twice[3, 3], 0.01 + 9.0 / 2, rtol=1e-9)


def test_probe_steps_reach_further_along_the_street(scene):
    """probe_steps = 3 probes at about 1.5, 3 and 4.5 m each way: the pose does not change, the covariance
    along the street does not shrink."""
    from fusionloc.render import DeferredRender

    cam = camera(320, 256)
    T = true_pose(30.0, y=-1.0)
    rw = scene["world"].render(cam, T)
    img, mask = photo(rw, seed=1), rw.hit & (rw.building >= 0)
    Tp = T @ se3_exp(np.r_[0.01, -0.01, 0.0, 0.3, 0.0, 0.5])
    fixes = {}
    for steps in (1, 3):
        M = ModelEdgesMatcher(ModelEdgesConfig(probe_steps=steps))
        fixes[steps] = M.match(img, mask, DeferredRender(scene[2], M.render_camera(cam), Tp), scene[2])
        assert fixes[steps].T_world_cam is not None
    assert len(fixes[1].info["probes"]) == 2 and len(fixes[3].info["probes"]) == 6
    assert max(d for d, _ in fixes[3].info["probes"]) > 3.0  # each probe refined: about its offset
    np.testing.assert_allclose(fixes[3].T_world_cam, fixes[1].T_world_cam, atol=1e-9)
    fwd = T[:3, 2] * np.r_[1, 1, 0] / np.linalg.norm(T[:3, 2] * np.r_[1, 1, 0])
    along = {k: float(fwd @ f.cov[3:, 3:] @ fwd) for k, f in fixes.items()}
    assert along[3] >= along[1] * 0.999


def test_the_pyramid_from_gradients_made_ahead_is_the_pyramid_made_at_once():
    """image_pyramid on image_gradients made beforehand gives every level bit for bit as it gives alone;
    gradients made with other settings are not taken."""
    from fusionloc.matching.model_edges.pyramid import image_gradients, image_pyramid
    from fusionloc.types import CameraModel

    rng = np.random.default_rng(3)
    img = (rng.random((180, 240, 3)) * 60).astype(np.uint8)
    img[40:120, 30:200] += 150  # a bright facade with a window grid
    img[60:100:12, 40:190:15] = 20
    mask = np.zeros(img.shape[:2], bool)
    mask[40:120, 30:200] = True
    sky = np.zeros_like(mask)
    sky[:40] = True
    cam = CameraModel(240, 180, 200.0, 200.0, 119.5, 89.5)
    cfg = ModelEdgesConfig(work_width=240, pyramid_levels=3)
    alone = image_pyramid(img, mask, sky, cam, cfg)
    ahead = image_pyramid(img, mask, sky, cam, cfg, image_gradients(img, cam, cfg))
    assert len(alone) == len(ahead) == 3
    for a, b in zip(alone, ahead):
        assert a.camera == b.camera and a.n_edge_px == b.n_edge_px > 0
        for name in ("dist", "nearest", "nx", "ny", "edges", "theta", "edge_idx", "support"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), name
    # made for another Canny threshold: not used (the pyramid would otherwise show the other edges)
    other = image_gradients(img, cam, cfg.model_copy(update={"canny_low": 5, "canny_high": 10}))
    assert not np.array_equal(other.levels[0].edges, image_gradients(img, cam, cfg).levels[0].edges)
    again = image_pyramid(img, mask, sky, cam, cfg, other)
    assert all(np.array_equal(a.edges, b.edges) for a, b in zip(alone, again))
