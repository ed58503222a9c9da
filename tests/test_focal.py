"""The focal length refined across a drive against the city model (fusionloc.focal)."""

from __future__ import annotations

import json
import shutil
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))

from fusionloc.focal.frame import View, edge_terms, focal_jacobian, with_focal_scale  # noqa: E402
from fusionloc.matching.model_edges.config import ModelEdgesConfig  # noqa: E402
from fusionloc.matching.model_edges.cost import project  # noqa: E402
from fusionloc.matching.model_edges.edges import ModelEdges  # noqa: E402
from fusionloc.matching.model_edges.pyramid import image_pyramid  # noqa: E402
from fusionloc.types import CameraModel  # noqa: E402

CAM = CameraModel(320, 256, 260.0, 258.0, 161.0, 126.5, (-0.08, 0.01, 0.001, -0.0005, 0.0))


def test_focal_jacobian_matches_the_numerical_derivative():
    rng = np.random.default_rng(0)
    X = np.column_stack([rng.uniform(-4, 4, 50), rng.uniform(-3, 3, 50), rng.uniform(5, 40, 50)])
    ang = rng.uniform(0, np.pi, 50)
    nx, ny = np.cos(ang), np.sin(ang)
    e = project(X, CAM) + rng.normal(0, 2, (50, 2))

    def r(s):
        uv = project(X, with_focal_scale(CAM, np.exp(s)))
        return nx * (uv[:, 0] - e[:, 0]) + ny * (uv[:, 1] - e[:, 1])

    for s in (0.0, 0.04, -0.07):
        h = 1e-6
        num = (r(s + h) - r(s - h)) / (2 * h)
        ana = focal_jacobian(project(X, with_focal_scale(CAM, np.exp(s))), nx, ny, with_focal_scale(CAM, np.exp(s)))
        assert np.allclose(ana, num, rtol=1e-6, atol=1e-6)


def _edge_scene():
    """An image of bright rectangles and model edge samples on their outlines (3D points 10-30 m ahead)."""
    img = np.full((256, 320, 3), 40, np.uint8)
    for (u0, v0, u1, v1) in [(40, 30, 120, 200), (150, 60, 290, 140), (170, 170, 250, 240)]:
        img[v0:v1, u0:u1] = 220
    cam = CameraModel(320, 256, 260.0, 258.0, 161.0, 126.5)
    cfg = ModelEdgesConfig()
    levels = image_pyramid(img, None, None, cam, cfg)
    rng = np.random.default_rng(1)
    v_idx, u_idx = np.nonzero(levels[0].edges)
    pick = rng.choice(len(u_idx), 300, replace=False)
    uv = np.column_stack([u_idx[pick], v_idx[pick]]).astype(float) + rng.normal(0, 0.7, (300, 2))
    depth = rng.uniform(10, 30, 300)
    xyz = np.column_stack([(uv[:, 0] - cam.cx) / cam.fx * depth, (uv[:, 1] - cam.cy) / cam.fy * depth, depth])
    theta = levels[0].theta[v_idx[pick] * 320 + u_idx[pick]]
    me = ModelEdges(xyz=xyz, theta=theta, kind=np.full(300, 1, np.int8), cls=np.zeros(300, np.uint8), uv=uv,
                    spacing_px=2.0, n_edge_px=300)
    return levels, me, cfg


def test_edge_terms_jacobian_matches_the_numerical_derivative():
    """d r / d [w, v, s] of the forward and reverse chamfer terms, with the association held (a step too small to
    change any pixel's nearest edge), against central differences."""
    from fusionloc.geometry import se3_exp

    levels, me, cfg = _edge_scene()
    T = se3_exp(np.array([0.01, -0.02, 0.005, 0.1, -0.05, 0.2]))
    s0 = 0.03
    base = edge_terms(T, s0, me, levels[0], cfg, 1.0)
    assert base.valid[:base.n_forward].sum() > 100 and base.valid[base.n_forward:].sum() > 50
    h = 1e-6
    for k in range(7):
        d = np.zeros(7)
        d[k] = h
        plus = edge_terms(T @ se3_exp(d[:6]), s0 + d[6], me, levels[0], cfg, 1.0)
        minus = edge_terms(T @ se3_exp(-d[:6]), s0 - d[6], me, levels[0], cfg, 1.0)
        both = base.valid & plus.valid & minus.valid
        num = (plus.r - minus.r)[both] / (2 * h)
        ana = base.J[both, k]
        # rows whose nearest edge pixel changed within the step are the only ones allowed to differ
        agree = np.isclose(ana, num, rtol=1e-4, atol=1e-4)
        assert agree.mean() > 0.97, (k, agree.mean())


@pytest.fixture(scope="module")
def scaled_views(small_drive):
    """The small canyon drive's views with the focal scaled by 0.95, at the true poses moved by ~0.3 m / 0.3 deg."""
    from fusionloc.config import FusionlocConfig
    from fusionloc.datasets.drive import load_drive
    from fusionloc.frame_loop import frame_inputs
    from fusionloc.geometry import se3_exp
    from fusionloc.matching.model_edges.edges import RenderEdges
    from fusionloc.pipeline import _reference_at, load_run_mesh
    from fusionloc.render import VirtualCamera
    from fusionloc.segmentation.frames import frame_masks

    drive = load_drive(small_drive)
    cfg = FusionlocConfig()
    me_cfg = cfg.matching.model_edges
    Tc = _reference_at(drive, np.array([f.t for f in drive.frames])) @ drive.T_body_cam
    vc = VirtualCamera(load_run_mesh(drive, 3, cfg))
    cam = with_focal_scale(drive.camera, 0.95)
    rng = np.random.default_rng(0)
    views = []
    for k, fr in enumerate(drive.frames):
        T = Tc[k] @ se3_exp(np.r_[rng.normal(0, np.deg2rad(0.3), 3), rng.normal(0, 0.3, 3)])
        img, mask, sky = frame_inputs(fr, cam)
        mask, sky = frame_masks(img, mask, sky, cfg.matching, Counter())
        views.append(View(image_pyramid(img, mask, sky, cam, me_cfg)[:1],
                          RenderEdges(vc.render(cam, T), me_cfg, cam.width).sample(), T, cam.width))
    return views, me_cfg


@pytest.mark.slow
def test_profile_recovers_a_scaled_focal(scaled_views):
    from fusionloc.focal.profile import profile_focal

    views, me_cfg = scaled_views
    prof = profile_focal(views, me_cfg, 0.12)
    assert prof.scale == pytest.approx(1 / 0.95, rel=0.01)
    assert prof.used.sum() >= len(views) // 2
    assert 0 < prof.sigma < 0.02


@pytest.mark.slow
def test_views_that_know_the_focal_no_better_than_its_prior_leave_it(scaled_views, small_drive):
    """The same views refine the focal against the default prior sigma (3 %), and leave it, with the reason,
    where the initial focal is said to be known better than the views give it."""
    from fusionloc.config import FusionlocConfig
    from fusionloc.datasets.drive import load_drive
    from fusionloc.focal.config import FocalConfig
    from fusionloc.focal.refine import estimate

    views, me_cfg = scaled_views
    cam = with_focal_scale(load_drive(small_drive).camera, 0.95)
    idx = list(range(len(views)))
    refined = estimate(views, idx, cam, "exif", FocalConfig(), FusionlocConfig().matching.model_edges)
    assert refined.refined and refined.scale == pytest.approx(1 / 0.95, rel=0.01)
    kept = estimate(views, idx, cam, "exif", FocalConfig(prior_sigma_rel=refined.sigma_rel / 2), me_cfg)
    assert not kept.refined and kept.fx == cam.fx and "no better than the initial one" in kept.reason


def _scaled_copy(src: Path, dst: Path, scale: float, source: str | None) -> Path:
    shutil.copytree(src, dst)
    cam = json.loads((dst / "camera.json").read_text())
    cam["fx"], cam["fy"] = cam["fx"] * scale, cam["fy"] * scale
    if source is not None:
        cam["intrinsics_source"] = source
    (dst / "camera.json").write_text(json.dumps(cam))
    return dst


def _run(drive: Path, out: Path, frames: int, **focal):
    from fusionloc.config import load_config
    from fusionloc.pipeline import run_pipeline

    cfg = load_config(overrides={"drive": {"path": str(drive), "max_frames": frames},
                                 "run": {"lods": [3], "estimators": ["gnss"], "prior": "reference_perturbed",
                                         "out": str(out)},
                                 "focal": focal, "rerun": {"save": False}, "report": {"enabled": False}})
    return run_pipeline(cfg, progress=False)


@pytest.mark.slow
def test_an_exif_drive_gets_the_focal_refined_in_the_run(small_drive, tmp_path):
    drive = _scaled_copy(small_drive, tmp_path / "exif", 0.95, "exif")
    true_fx = json.loads((small_drive / "camera.json").read_text())["fx"]
    res = _run(drive, tmp_path / "logs", 10)
    focal = res.summary["lod3"]["focal"]
    assert focal["refined"] is True and focal["intrinsics_source"] == "exif"
    assert focal["fx"] == pytest.approx(true_fx, rel=0.01) and focal["initial_fx"] == pytest.approx(0.95 * true_fx)
    assert 0 < focal["sigma_rel"] < 0.02 and focal["frames_used"] >= 3
    on_disk = json.loads((res.run_dir / "summary.json").read_text())["lod3"]["focal"]
    assert on_disk["fx"] == pytest.approx(focal["fx"])


def test_the_focal_first_pass_matches_the_photo_edges_under_skyline_edges():
    """The skyline alone barely tells a longer focal from a step back, so the focal's first pass localises with
    the photo's edges; the run's own configuration and its other settings stay as they were."""
    from fusionloc.config import FusionlocConfig
    from fusionloc.focal.refine import first_pass_config

    for value in (True, "computed_masks"):
        cfg = FusionlocConfig.model_validate({"matching": {"model_edges": {"skyline_edges": value,
                                                                           "probe_m": 2.0}}})
        first = first_pass_config(cfg)
        assert first.matching.model_edges.skyline_edges is False and first.matching.model_edges.probe_m == 2.0
        assert cfg.matching.model_edges.skyline_edges == value
    plain = FusionlocConfig()
    assert first_pass_config(plain) is plain


def test_a_calibrated_drive_keeps_its_focal(small_drive, tmp_path):
    from types import SimpleNamespace

    from fusionloc.config import load_config
    from fusionloc.datasets.drive import load_drive
    from fusionloc.focal.refine import refine_run_focal
    from fusionloc.viz.summary import focal_line

    drive = load_drive(_scaled_copy(small_drive, tmp_path / "calib", 0.95, "calibration"))
    inputs = SimpleNamespace(drive=drive, frames=drive.frames, gnss=drive.gnss)
    res = refine_run_focal(None, inputs, load_config(overrides={"run": {"lods": [3]}}))
    assert res.refined is False and res.reason == "intrinsics from calibration" and res.first_pass_frames == 0
    assert inputs.drive is drive and res.fx == drive.camera.fx and res.initial_fx == drive.camera.fx
    assert "not refined: intrinsics from calibration" in focal_line({"lod3": {"focal": res.to_json()}})
    # forced off on an EXIF drive, the same
    exif = load_drive(_scaled_copy(small_drive, tmp_path / "exif", 0.95, "exif"))
    inputs = SimpleNamespace(drive=exif, frames=exif.frames, gnss=exif.gnss)
    res = refine_run_focal(None, inputs, load_config(overrides={"focal": {"refine": "off"}}))
    assert res.refined is False and res.reason == "focal.refine = off" and inputs.drive is exif


@pytest.mark.slow
def test_too_few_views_keep_the_exif_focal_with_a_counted_warning(small_drive, tmp_path):
    from fusionloc import counted

    drive = _scaled_copy(small_drive, tmp_path / "few", 1.0, "exif")
    fx = json.loads((drive / "camera.json").read_text())["fx"]
    counted.COUNTS.clear()
    res = _run(drive, tmp_path / "logs", 2, min_frames=5)
    focal = res.summary["lod3"]["focal"]
    assert focal["refined"] is False and focal["fx"] == fx and "focal.min_frames = 5" in focal["reason"]
    assert counted.COUNTS["focal length not refined"] == 1
    assert res.summary["lod3"]["frames"] == 2  # the run went on


def test_intrinsics_source_recorded_by_the_photo_importer(tmp_path):
    import cv2
    from _import_data import POINTS, TO_LATLON, noise_image, write_cube_model, write_photo

    from fusionloc.datasets.drive import load_drive
    from fusionloc.datasets.importers.photos import import_photos
    from fusionloc.focal.refine import intrinsics_source

    model = write_cube_model(tmp_path / "cube.city.json")
    (tmp_path / "p").mkdir()
    for i, (x, y, z) in enumerate(POINTS[:2]):
        lon, lat = TO_LATLON.transform(x, y)
        write_photo(tmp_path / "p" / f"IMG_{i}.jpg", noise_image(seed=i), lat=lat, lon=lon, alt=z,
                    when=f"2024:05:01 14:00:{10 * i:02d}", f35=26)
    import_photos(tmp_path / "p", model, tmp_path / "exif", max_side=0)
    assert intrinsics_source(load_drive(tmp_path / "exif")) == "exif"
    fs = cv2.FileStorage(str(tmp_path / "calib.yaml"), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 600)
    fs.write("image_height", 400)
    fs.write("camera_matrix", np.array([[500.0, 0, 300.0], [0, 500.0, 200.0], [0, 0, 1]]))
    fs.release()
    import_photos(tmp_path / "p", model, tmp_path / "cal", calibration=tmp_path / "calib.yaml", max_side=0)
    assert intrinsics_source(load_drive(tmp_path / "cal")) == "calibration"
    # a drive written before the field: the manifest's meta.focal still says the focal is uncertain
    cam = json.loads((tmp_path / "exif" / "camera.json").read_text())
    del cam["intrinsics_source"]
    (tmp_path / "exif" / "camera.json").write_text(json.dumps(cam))
    assert intrinsics_source(load_drive(tmp_path / "exif")) == "exif"

