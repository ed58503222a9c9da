"""The causal prior: the GNSS-track fit uses the past only and shrugs off a burst of outliers; the search is
sized from the prior's covariance; a burst of 100 m GNSS outliers early in a drive does not throw the EKF off."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from fusionloc.prior import align_heading, fit_track
from fusionloc.types import GnssFix

YAW_TRUE = np.deg2rad(30.0)


def _straight_track(seed: int = 0, speed: float = 8.0, sigma: float = 1.0, rate: float = 5.0, duration: float = 8.0,
                    burst=(1.0, 2.0), burst_m: float = 100.0) -> list[GnssFix]:
    rng = np.random.default_rng(seed)
    out = []
    for t in np.arange(0.0, duration + 1e-9, 1.0 / rate):
        p = np.array([np.cos(YAW_TRUE), np.sin(YAW_TRUE), 0.0]) * speed * t + rng.normal(0, sigma, 3)
        if burst[0] <= t < burst[1]:
            p[0] += burst_m
        out.append(GnssFix(float(t), p, np.array([sigma, sigma, 2 * sigma])))
    return out


def _angle(a: float, b: float) -> float:
    return abs((a - b + np.pi) % (2 * np.pi) - np.pi)


@pytest.mark.parametrize("t", [1.4, 2.0, 3.0, 5.0])
def test_track_heading_survives_a_burst_of_outliers(t):
    """A 1 s burst of fixes 100 m off inside the window: the fitted heading stays within 3 of its sigmas of
    the truth (and within 5 deg once a second of clean track follows the burst), the burst's fixes left out."""
    fit = fit_track(_straight_track(), t, t - 5.0)
    assert fit is not None
    err = _angle(fit.yaw, YAW_TRUE)
    assert err < 3.0 * fit.yaw_sigma and fit.yaw_sigma < np.deg2rad(25.0)
    if t >= 3.0:
        assert np.rad2deg(err) < 5.0
        assert fit.speed == pytest.approx(8.0, rel=0.15)
    in_burst = (fit.times >= 1.0) & (fit.times < 2.0)
    assert not fit.inliers[in_burst].any()


def test_track_fit_uses_the_past_only():
    """Fixes after t, however wrong, do not change the fit at t."""
    clean = _straight_track(burst=(0, 0))
    future_bad = [g if g.t <= 3.0 else GnssFix(g.t, g.position + [500.0, -300.0, 0.0], g.sigma) for g in clean]
    a, b = fit_track(clean, 3.0, -2.0), fit_track(future_bad, 3.0, -2.0)
    assert np.allclose(a.velocity, b.velocity) and np.allclose(a.position, b.position)


def test_initial_alignment_before_the_burst_is_not_turned_by_it():
    """At t = 0.8 (before a burst at 1-2 s) the alignment takes the heading of the fixes so far; the burst
    that follows cannot reach back."""
    gnss = _straight_track()
    T = align_heading(np.eye(4), [g for g in gnss if g.t <= 0.8 + 1e-9], 0.8, np.zeros(3), 5.0)
    assert np.rad2deg(_angle(np.arctan2(T[1, 0], T[0, 0]), YAW_TRUE)) < 20.0


@pytest.mark.parametrize("t", [0.4, 1.0, 2.0])
def test_the_aligned_heading_states_the_track_fits_sigma(t):
    """Before the predictor knows its heading the prior takes the track's: its yaw sigma is then the fit's
    (no longer the 180 deg of the heading it replaced), the true heading within 3 of it, roll and pitch the
    upright sigmas of the level attitude; with honest_aligned_cov off (the default) the old 180 deg stays."""
    from fusionloc.config import load_config

    p = _prior({"honest_aligned_cov": True}).at(t)
    sigma_deg = np.rad2deg(np.sqrt(np.diag(p.cov)[:3]))
    yaw = np.arctan2(p.T_world_body[1, 0], p.T_world_body[0, 0])
    assert "track heading" in p.source
    assert sigma_deg[2] < 30.0 and _angle(yaw, YAW_TRUE) < 3.0 * np.deg2rad(sigma_deg[2])
    assert sigma_deg[:2] == pytest.approx(load_config(None).fusion.motion.upright_sigma_deg)
    assert np.all(np.linalg.eigvalsh(p.cov) > 0)
    old = _prior({}).at(t)
    assert np.allclose(old.T_world_body, p.T_world_body)
    assert np.rad2deg(np.sqrt(old.cov[2, 2])) == pytest.approx(180.0)


def test_the_region_search_is_sized_from_the_prior_with_a_floor():
    """model_edges' search follows the causal prior's sigma: the region search spreads twice the horizontal
    sigma, never less than run.region_sigma_floor_m nor more than its configured spread; a confident prior
    gets no region search at all."""
    from fusionloc.config import FusionlocConfig
    from fusionloc.prior import search_for_prior

    def sized(sigma_m: float, sigma_deg: float, **run):
        cfg = FusionlocConfig.model_validate({"run": {"method": "model_edges", **run}})
        cov = np.diag([np.deg2rad(sigma_deg) ** 2] * 3 + [sigma_m**2] * 3)
        return search_for_prior(cfg, np.eye(4), cov).model_edges

    me = sized(0.8, 1.0)
    assert me.region_search and me.region_sigma_m == 1.6
    assert sized(0.2, 2.0).region_sigma_m == 1.0  # the floor
    assert sized(0.2, 2.0, region_sigma_floor_m=0.1).region_sigma_m == pytest.approx(0.4)
    assert sized(20.0, 1.0).region_sigma_m == 5.0  # the configured spread
    assert not sized(0.2, 0.5).region_search


def _with_burst(drive: Path, out: Path, start: float = 1.0, length: float = 1.0, offset_m: float = 100.0) -> Path:
    """A copy of the drive whose GNSS fixes in [start, start + length) s after the first are offset_m east."""
    shutil.copytree(drive, out)
    lines = (drive / "gnss.csv").read_text().splitlines()
    t0 = float(lines[1].split(",")[0])
    rows = [lines[0]]
    for ln in lines[1:]:
        v = [float(x) for x in ln.split(",")]
        if start <= v[0] - t0 < start + length:
            v[1] += offset_m
        rows.append(",".join(f"{x:.6f}" for x in v))
    (out / "gnss.csv").write_text("\n".join(rows) + "\n")
    return out


@pytest.mark.slow
def test_a_gnss_burst_does_not_throw_the_ekf_off(tmp_path):
    """8 frames; a 1 s burst of GNSS fixes 100 m off at t = 1 s: the EKF stays within twice its clean error."""
    from fusionloc.config import load_config
    from fusionloc.datasets.synthetic import simulate_drive
    from fusionloc.pipeline import run_pipeline

    drive = simulate_drive(tmp_path / "drive", preset="canyon", frames=8, seed=1, width=320, height=256,
                           rate_hz=2.0)
    burst = _with_burst(drive, tmp_path / "drive_burst")
    errors = {}
    for name, d in (("clean", drive), ("burst", burst)):
        cfg = load_config(None, {"drive": {"path": str(d)}, "run": {"out": str(tmp_path / f"logs_{name}"),
                                 "lods": [3], "estimators": ["ekf"]}, "rerun": {"save": False},
                                 "report": {"enabled": False}})
        res = run_pipeline(cfg, progress=False, resume=False)
        errors[name] = res.metrics["lod3"]["ekf"]
        recs = [json.loads(x) for x in (res.run_dir / "lod3" / "frames.jsonl").read_text().splitlines()]
        errors[name + "_fixes"] = sum(r["ok"] for r in recs)
        for r in recs:  # frames.jsonl holds each fix's pose, covariance and its errors against the reference
            if r["ok"]:
                assert np.shape(r["T_world_cam"]) == (4, 4) and np.shape(r["cov"]) == (6, 6)
                assert r["h_error"] == pytest.approx(np.hypot(r["along_error"], r["cross_error"]), abs=1e-9)
    for key in ("h_median", "h_rmse"):
        assert errors["burst"][key] <= 2.0 * max(errors["clean"][key], 0.1), (key, errors)


def _prior(run: dict, gnss=None, T_body_cam=None):
    from fusionloc.config import load_config
    from fusionloc.prior import CausalPrior

    cfg = load_config(None, {"run": run})
    T_bc = np.eye(4) if T_body_cam is None else T_body_cam
    return CausalPrior(gnss or _straight_track(burst=(0, 0)), T_bc, np.array([0.0, 0.0, 1.5]), cfg, lod=3)


def test_the_handheld_platform_drops_the_car_constraints_and_the_track_heading():
    from fusionloc.config import load_config

    cfg = load_config(None, {"run": {"platform": "handheld"}})
    assert cfg.fusion.motion.nonholonomic_sigma == 0 and cfg.fusion.motion.upright_sigma_deg[0] == 0
    assert cfg.run.prior_attitude == "unknown"
    # the user's own settings win over the platform's
    cfg = load_config(None, {"run": {"platform": "handheld", "prior_attitude": "given", "prior_heading_deg": 10.0}})
    assert cfg.run.prior_attitude == "given"
    assert load_config(None).fusion.motion.nonholonomic_sigma > 0  # vehicle: as before


def test_a_given_heading_sets_the_attitude_and_keeps_the_gnss_position():
    """Compass heading 0 = grid north: the body x axis points north; the antenna stays where GNSS put it."""
    p = _prior({"prior_attitude": "given", "prior_heading_deg": 0.0}).at(5.0)
    assert np.allclose(p.T_world_body[:3, 0], [0.0, 1.0, 0.0], atol=1e-9)
    antenna = p.T_world_body[:3, 3] + p.T_world_body[:3, :3] @ np.array([0.0, 0.0, 1.5])
    truth = np.array([np.cos(YAW_TRUE), np.sin(YAW_TRUE)]) * 8.0 * 5.0
    assert np.linalg.norm(antenna[:2] - truth) < 3.0
    assert p.heading_known and np.sqrt(p.cov[2, 2]) == pytest.approx(np.deg2rad(5.0))


def test_the_reference_attitude_perturbed_by_n_degrees():
    """prior_attitude = reference_perturbed turns the reference camera by exactly prior_offset_deg; the
    position still comes from GNSS."""
    from fusionloc.geometry import pose_error

    T_true = np.eye(4)
    T_true[:3, :3] = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # camera looking east
    T_true[:3, 3] = [40 * np.cos(YAW_TRUE), 40 * np.sin(YAW_TRUE), 0.0]
    p = _prior({"prior_attitude": "reference_perturbed", "prior_offset_deg": 5.0}).at(5.0, T_true)
    _, rot = pose_error(p.T_world_cam, T_true)
    assert np.rad2deg(rot) == pytest.approx(5.0, abs=1e-6)
    assert np.linalg.norm(p.T_world_cam[:2, 3] - T_true[:2, 3]) < 3.0


def test_an_unknown_attitude_asks_for_a_heading_search():
    p = _prior({"prior_attitude": "unknown"}).at(5.0)
    assert not p.heading_known and p.matching.model_edges.region_search


def test_a_track_prior_without_a_heading_yet_asks_for_a_heading_search():
    """The vehicle's track attitude on the drive's first frames: one GNSS fix (no track) leaves the prior's
    heading an arbitrary one, so the frontend searches it all round; later the heading is known (the track's,
    then the predictor's), within twice its sigma."""
    from fusionloc.prior import NO_HEADING_YET

    p = _prior({})
    first = p.at(0.0)
    assert not first.heading_known and first.heading_sigma_deg == pytest.approx(180.0)
    assert first.source.endswith(NO_HEADING_YET)
    later = p.at(3.0)
    assert later.heading_known and not later.source.endswith(NO_HEADING_YET)
    yaw = np.arctan2(later.T_world_body[1, 0], later.T_world_body[0, 0])
    assert _angle(yaw, YAW_TRUE) < 2 * np.sqrt(later.cov[2, 2])


def test_a_compass_heading_sets_the_attitude_and_a_search_around_it():
    """prior_attitude = compass: the photo's heading (grid north 90 = east) with its sigma; a frame
    whose photo has none is searched all round."""
    from fusionloc.config import load_config
    from fusionloc.prior import CausalPrior

    cfg = load_config(None, {"run": {"platform": "handheld", "prior_attitude": "compass"},
                             "fusion": {"compass": {"sigma_deg": 12.0}}})
    p = CausalPrior(_straight_track(burst=(0, 0)), np.eye(4), np.zeros(3), cfg, lod=2,
                    compass=(np.array([5.0, 6.0]), np.array([90.0, np.nan])))
    at5 = p.at(5.0)
    assert np.allclose(at5.T_world_body[:3, 0], [1.0, 0.0, 0.0], atol=1e-9)  # heading 90: the body x east
    assert at5.heading_sigma_deg == 12.0 and not at5.heading_known
    assert np.sqrt(at5.cov[2, 2]) == pytest.approx(np.deg2rad(12.0))
    assert p.at(6.0).heading_sigma_deg == 180.0 and "unknown" in p.at(6.0).source
    assert p.at(7.0).heading_sigma_deg == 180.0  # no photo at that time
    # a camera looking out of the body's left side: the optical axis, not the body x, follows the compass
    T_left = np.eye(4)
    T_left[:3, :3] = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # columns: image x, y, axis
    side = CausalPrior(_straight_track(burst=(0, 0)), T_left, np.zeros(3), cfg, lod=2,
                       compass=(np.array([5.0]), np.array([90.0])))
    assert np.allclose(side.at(5.0).T_world_cam[:3, 2], [1.0, 0.0, 0.0], atol=1e-9)


@pytest.mark.slow
def test_the_heading_search_finds_the_camera_from_a_heading_20_degrees_off(small_drive):
    """Unknown heading: of 8 headings 45 deg apart, none within 20 deg of the truth, the fix with the most
    inliers is decimetres from the reference camera."""
    from scipy.spatial.transform import Rotation

    from fusionloc.config import load_config
    from fusionloc.datasets.drive import load_drive
    from fusionloc.frame_loop import best_of, frame_inputs, heading_starts, wide_heading_search
    from fusionloc.frontend import localize_frame
    from fusionloc.geometry import interpolate_poses
    from fusionloc.pipeline import load_run_mesh
    from fusionloc.render import VirtualCamera

    d = load_drive(small_drive)
    cfg = load_config(None, {"drive": {"path": str(small_drive)}})
    vc = VirtualCamera(load_run_mesh(d, 3, cfg))
    fr = d.frames[3]
    T = interpolate_poses(d.reference.t, d.reference.poses, np.array([fr.t]))[0] @ d.T_body_cam
    T0 = T.copy()
    T0[:3, :3] = Rotation.from_euler("z", np.radians(20)).as_matrix() @ T[:3, :3]
    T0[:3, 3] += [1.0, -1.0, 0.0]
    img, mask, sky = frame_inputs(fr, d.camera)
    matching = wide_heading_search(cfg.matching, 8)
    recs = [localize_frame(img, mask, vc, d.camera, Ts, t=fr.t, lod=3, method="model_edges", matching_cfg=matching,
                           T_world_cam_true=T, sky=sky)[1] for Ts in heading_starts(T0, 8)]
    best = best_of(recs)
    assert best.ok and best.pos_error < 0.6 and best.rot_error_deg < 1.5, [(r.ok, r.pos_error) for r in recs]
    assert best.match_info["heading_starts"] == 8


@pytest.mark.slow
def test_a_drive_heading_west_gets_its_first_fixes_right(tmp_path):
    """A canyon turned to 150 deg (the causal prior's default heading, east, is 150 deg off): the first two
    frames search the heading and fix the camera within a few degrees and metres, with the truth masks (taken as
    a known heading, the first fix kept one 150 deg off, or none)."""
    from fusionloc.config import load_config
    from fusionloc.datasets.drive import load_drive
    from fusionloc.datasets.synthetic import simulate_drive
    from fusionloc.frame_loop import localize_frames
    from fusionloc.geometry import interpolate_poses
    from fusionloc.pipeline import load_run_mesh
    from fusionloc.prior import make_prior
    from fusionloc.render import VirtualCamera

    path = simulate_drive(tmp_path / "west", preset="canyon", frames=3, seed=1, width=320, height=256,
                          heading_deg=150.0)
    d = load_drive(path)
    cfg = load_config(None, {"drive": {"path": str(path)}, "run": {"lods": [3]}})
    frames = d.frames[:2]
    times = np.array([f.t for f in frames])
    T_cam = interpolate_poses(d.reference.t, d.reference.poses, times) @ d.T_body_cam
    priors = make_prior(d.gnss, d.T_body_cam, d.lever_arm, cfg, 3, times)
    assert not priors.at(frames[0].t).heading_known
    priors = make_prior(d.gnss, d.T_body_cam, d.lever_arm, cfg, 3, times)  # afresh: at() took in the GNSS
    recs = localize_frames(frames, priors, VirtualCamera(load_run_mesh(d, 3, cfg)), d.camera, cfg, lod=3,
                           T_true_cam=T_cam)["model_edges"]
    assert recs[0].match_info.get("heading_starts") == cfg.run.heading_starts
    for r in recs:
        assert r.ok and r.rot_error_deg < 3.0 and r.pos_error < 3.0, (r.reason, r.rot_error_deg, r.pos_error)
