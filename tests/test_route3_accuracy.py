"""Route 3 (Munich) accuracy on the real images: single-image map fixes and their fusion against the GNSS/INS.

What a user checks: from the GNSS prior, the best matcher (model_edges) gives a fix on every frame, metre-level
against the reference camera pose (the seed paper's code: 42-104 m median), with an orientation within a few
degrees; fused with the GNSS the trajectory stays on the reference.  The figures asserted are the measured ones
with a margin (bench/route3.py makes the full tables); the README explains the gap to issue 7's 1 m target.

Runs at 616 x 514 (the matcher's working resolution) on 5 of the 16 frames; skipped without ../shared.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.slow  # every test shares the module fixture that matches the frames

FRAMES = [0, 3, 6, 11, 14]  # spread over the drive (frames 4, 8, 9 are the matcher's hardest)
SCALE = 0.25


@pytest.fixture(scope="module")
def setup(route3, tmp_path_factory):
    from fusionloc.citymodel import load_city_model
    from fusionloc.config import load_config
    from fusionloc.datasets.route3 import route3_drive
    from fusionloc.render import VirtualCamera, cull_near

    drive = route3_drive(route3, tmp_path_factory.mktemp("route3acc"))
    mesh = load_city_model(drive.model_path(2), lod=2, source_crs=drive.crs, project_crs=drive.crs,
                           origin=drive.origin)
    vc = VirtualCamera(cull_near(mesh, drive.reference.positions, 250.0))
    # the matcher as configs/route3.toml sets it up for these photos; the rest (fusion) at the defaults
    cfg = load_config()
    route3_cfg = load_config(Path(__file__).parents[1] / "configs" / "route3.toml")
    cfg = cfg.model_copy(update={"matching": route3_cfg.matching})
    return drive, vc, cfg


@pytest.fixture(scope="module")
def fixes(setup):
    """model_edges from the GNSS-only prior (as given) on FRAMES: (records, MapFixes, reference cameras)."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(
        "bench_route3", Path(__file__).resolve().parents[1] / "bench" / "route3.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)

    drive, vc, cfg = setup
    frames = [drive.frames[k] for k in FRAMES]
    times = np.array([f.t for f in frames])
    all_t = np.array([f.t for f in drive.frames])
    priors_all, body_all, cov_all = bench.gnss_priors(drive, all_t, list(drive.gnss), cfg.fusion)
    priors = priors_all[FRAMES]
    T_true = bench._ref_at(drive, times) @ drive.T_body_cam
    recs = bench.run_frames(drive, vc, frames, priors, T_true, "model_edges", SCALE, cfg,
                            prior_body=body_all[FRAMES], prior_cov=cov_all[FRAMES])
    return recs, bench.fixes_from(recs, "model_edges"), T_true, priors


def test_gnss_prior_is_the_reference_camera(fixes):
    _, _, T_true, priors = fixes
    err = np.linalg.norm(priors[:, :3, 3] - T_true[:, :3, 3], axis=1)
    assert err.max() < 0.3, err  # the high-grade track as given: the prior sits on the reference


def test_model_edges_fixes_every_frame_metre_level(fixes):
    recs, mfixes, _, _ = fixes
    assert all(r["ok"] for r in recs), [r["reason"] for r in recs]
    pos = np.array([r["pos_error"] for r in recs])
    rot = np.array([r["rot_error_deg"] for r in recs])
    # measured (2 cores, 616x514, 20:40 UTC tree with the vanishing-point pitch): median 0.29 m, max 1.62 m,
    # rotation median 0.87 deg (max 1.2); 15:35 UTC code: median 2.6 m; the paper's code: 42-104 m median.  From
    # the GNSS as given the prior is the reference camera, and the matcher keeps its along-track position
    # (bench/route3.py --priors reference --prior-shift 2.31: the fixes stay 1.7 m ahead), so this checks that
    # the matcher does not spoil a good prior, not that it finds the position
    assert np.median(pos) < 4.0 and pos.max() < 6.0, pos
    assert np.median(rot) < 3.5 and rot.max() < 5.0, rot
    # the stated sigma is far below the error (0.05-0.26 m vs 2-5 m): see the README, fusion must not trust it
    sig = np.array([r["sigma_pos"] for r in recs])
    assert np.all(np.isfinite(sig))
    # the covariance is a real 6x6 one (the fusion weights the fix by it)
    for f in mfixes:
        assert np.all(np.isfinite(f.cov)) and np.all(np.linalg.eigvalsh(f.cov) > 0)


def test_fix_offset_is_along_the_track(fixes):
    """The error is mostly along the street (the LoD2 canyon's weak direction): across and up stay small."""
    recs, _, _, _ = fixes
    off = np.abs(np.array([r["offset_body"] for r in recs]))
    med = np.median(off, axis=0)
    assert med[0] >= med[1] - 0.05 and med[0] >= med[2] - 0.05, off
    assert med[2] < 0.6 and med[1] < 1.0, off
    assert off[:, 1].max() < 2.0 and off[:, 2].max() < 1.5, off


def test_fused_with_given_gnss_stays_on_the_reference(setup, fixes):
    """GNSS (5 cm) + the map fixes in the batch smoother: the metre-level fixes must not pull the track far off.

    Measured 0.64 m: the fixes' covariance is too small for their ~3 m along-track offset (NEES ~50), so even
    the 5 cm GNSS gives way; the bound is the measured figure with a margin, not the goal (0.05 m)."""
    from fusionloc.evaluation import evaluate
    from fusionloc.fusion import run_estimator
    from fusionloc.types import Trajectory

    drive, _, cfg = setup
    _, mfixes, _, _ = fixes
    times = np.array([f.t for f in drive.frames])
    ref = Trajectory(times, drive.reference.poses, name="reference")
    traj = run_estimator("batch", times, list(drive.gnss), mfixes, drive.T_body_cam, drive.lever_arm, cfg.fusion)
    m = evaluate(traj, ref, availability=len(mfixes) / len(times))
    assert m["h_median"] < 1.0, m["h_median"]


def test_along_track_position_is_weakly_observed_by_the_lod2_model(setup):
    """Why the fixes err along the street: sliding the camera 3-6 m along Arcisstraße barely changes the overlap
    of the LoD2 buildings with the building masks (measured < 0.005 IoU per metre), sliding it across changes it
    several times faster (measured ~0.02 per metre).  Silhouettes and LoD2 edges of a straight canyon pin the
    lateral position and the height, not the position along the street."""
    import cv2

    from fusionloc.matching.masks import read_building_mask
    from fusionloc.render import building_mask

    drive, vc, _ = setup
    cam = drive.camera.scaled(0.125)
    along, across = [], []
    for k in (0, 6, 11):
        m = cv2.resize(read_building_mask(drive.frames[k].mask).astype(np.float32), (cam.width, cam.height),
                       interpolation=cv2.INTER_AREA) > 0.5
        Tb = drive.reference.poses[k]

        def iou(axis, s, Tb=Tb, m=m):
            T = Tb.copy()
            T[:3, 3] += s * Tb[:3, axis]  # body axes: x along the track, y across
            bm = building_mask(vc.render(cam, T @ drive.T_body_cam))
            return (bm & m).sum() / (bm | m).sum()

        i0 = iou(0, 0.0)
        along.append(max(abs(iou(0, s) - i0) / abs(s) for s in (-6.0, -3.0)))
        across.append((i0 - min(iou(1, -1.5), iou(1, 1.5))) / 1.5)
        assert i0 > 0.65  # the mount and the model line up with the masks at the reference
    assert np.mean(along) < 0.005, along
    assert np.mean(across) > 3 * np.mean(along), (along, across)
