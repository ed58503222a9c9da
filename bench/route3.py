"""Route 3 (Munich, the seed paper's real drive): every figure of the README's Route 3 section.

For each city model (the OBJ mesh shipped with the paper's code, and the campus CityGML in Gauss-Krüger,
transformed to EPSG:25832) and each GNSS (the high-grade track as given, and a copy degraded by the seeded urban
error model), this script

1. makes the prior of every frame from the GNSS alone (the ``gnss`` estimator's body pose at the frame time,
   i.e. position from the fixes and heading from the track, times the mount ``T_body_cam``);
2. runs the frontend (``fusionloc.frontend.localize_frame``) with every matcher from that prior and measures the
   single-image map fix against the reference camera pose (3D position error, rotation error, failures, time);
3. fuses the best matcher's fixes with the GNSS in every estimator and evaluates the trajectories;
4. prints the tables in the paper's layout next to the reference implementation's figures
   (``../shared/docs/reference-findings.md``) and, with ``--json``, writes everything to a file.

Diagnostics that explain the figures (``--diagnose``): the OBJ's coordinate quantisation (spacing of its vertex
coordinates), the OBJ vs CityGML vertex offsets, and the mean fix-minus-reference offset in the body frame
(a systematic along-track offset points at the lever arm or the mount, a random one at the matcher).

Runs on the CPU; the frontend works at ``--scale`` of the full 2464 x 2056 images (0.25 = 616 x 514, the
matchers' working resolution).  Example::

    # the README's Route 3 tables (about 8 min, 320 CPU s on 2 busy cores)
    .venv/bin/python bench/route3.py --diagnose --calibrate --self-calibrate 5,10 --gnss-floor-given 0.05 \
        --json logs/bench/route3.json
    # the same tables again from the stored frames (fusion settings only), e.g. another map-fix model error
    .venv/bin/python bench/route3.py --calibrate --reuse logs/bench/route3.json --gnss-floor-given 0.05
    # along-track start dependence: start every fix 2.31 m behind the reference camera (fixes stay ~2.2 m behind)
    .venv/bin/python bench/route3.py --methods model_edges --models obj --priors reference --prior-shift=-2.31
    # the graph's mount self-calibration over all frames (GNSS as given, prior 5 m / 10 deg on the README mount)
    .venv/bin/python bench/route3.py --methods model_edges --priors given --self-calibrate 5,10
    # matcher-free: where along the track the model's vertical edges fit the image's (about 70 CPU s per model)
    .venv/bin/python bench/route3.py --methods '' --scan along --scan-range=-4,2,0.25
    # ... with the along_track cue (vertical silhouette/depth outlines only) or the sky outline alone
    .venv/bin/python bench/route3.py --methods '' --scan along --scan-cue outlines --scan-range=-8,6,0.25
    .venv/bin/python bench/route3.py --methods '' --scan along --scan-cue skyline --scan-range=-4,2,0.25
    # the opt-in along-track step after model_edges (fusionloc.matching.along_track), before/after and fused
    # (logs/bench/route3_along_track.md has the figures; --along-track-mode cov is the sigma-only control)
    .venv/bin/python bench/route3.py --methods model_edges --models obj --priors degraded --along-track 4 \
        --along-track-sigma 3
    # the mount angles without the adapter's vanishing-point pitch correction
    .venv/bin/python bench/route3.py --methods model_edges --calibrate --pitch-correction 0

The mount calibration (``--calibrate``) takes the median offset of the fixes from the reference camera as a
constant correction.  On Route 3 that offset is mostly the matcher's along-street drift (it depends on where the
matcher starts, see ``--prior-shift``), so the calibrated figures measure how repeatable the fixes are, not the
lever arm.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_ROUTE3 = ROOT.parent / "shared" / "data" / "route3-munich"
DEFAULT_GML = ROOT.parent / "shared" / "data" / "citymodels" / "tum-campus-lod2-gk4" / "TUM_Munich.gml"

#: the paper's code on Route 3 (../shared/docs/reference-findings.md): images 1-14, LoD2 mesh
#: method -> (ORB matches, on the model, median deviation m, worst m, failed of 14, s per image)
REFERENCE = {
    "corresponding": (23, 13, 68, 82, 7, 1.4),
    "feature_images": (38, 20, 104, 715, 1, 3.2),
    "sobel": (16, 12, 58, 177, 5, 1.8),
    "canny": (31, 17, 96, 158, 2, 1.6),
    "mask": (34, 14, 101, 457, 5, 1.6),
    "mask_sobel": (20, 12, 72, 217, 6, 1.6),
    "mask_canny": (44, 23, 42, 302, 2, 2.5),
}
METHOD_LABEL = {"corresponding": "corresponding images", "feature_images": "feature images", "sobel": "Sobel",
                "canny": "Canny", "mask": "mask", "mask_sobel": "mask + Sobel", "mask_canny": "mask + Canny",
                "model_edges": "model edges (ours)"}


# ----------------------------------------------------------------------------------------------- inputs
def load_models(drive, which: list[str], gml: Path, cull_m: float) -> dict:
    """The city models in the drive's local frame, culled to the track: name -> SemanticMesh."""
    from fusionloc.citymodel import load_city_model
    from fusionloc.render import cull_near

    out = {}
    for name in which:
        t0 = time.perf_counter()
        if name == "obj":
            mesh = load_city_model(drive.model_path(2), lod=2, source_crs=drive.crs, project_crs=drive.crs,
                                   origin=drive.origin)
        elif name == "citygml":
            if not gml.is_file():
                print(f"# CityGML {gml} not found: skipped", file=sys.stderr)
                continue
            mesh = load_city_model(gml, lod=2, project_crs=drive.crs, origin=drive.origin)
        else:
            raise SystemExit(f"unknown model {name!r} (obj, citygml)")
        out[name] = cull_near(mesh, drive.reference.positions, cull_m)
        print(f"# model {name}: {out[name].n_triangles} triangles near the track "
              f"({time.perf_counter() - t0:.1f} s)", file=sys.stderr)
    return out


def gnss_for(drive, prior: str, sigma_m: float, seed: int, vc) -> list:
    """The GNSS fed to the prior and the estimators: as given, or degraded by the urban model (seeded)."""
    if prior == "given":
        return list(drive.gnss)
    from fusionloc.datasets.synthetic.gnss import degrade_reference_gnss

    return degrade_reference_gnss(drive.reference, drive.lever_arm, sigma_m=sigma_m, seed=seed, vc=vc)


def gnss_priors(drive, times: np.ndarray, gnss: list, fusion_cfg, T_body_cam=None):
    """(N,4,4) prior T_world_cam per frame from the GNSS alone (the 'gnss' estimator: position + track heading)
    and the (N,4,4) body poses with their (N,6,6) covariances (None where the estimator gives none)."""
    from fusionloc.fusion import run_estimator

    T_bc = drive.T_body_cam if T_body_cam is None else T_body_cam
    traj = run_estimator("gnss", times, gnss, [], T_bc, drive.lever_arm, fusion_cfg)
    return traj.poses @ T_bc, traj.poses, traj.cov


# ----------------------------------------------------------------------------------------------- runs
def run_frames(drive, vc, frames, priors, T_true, method: str, scale: float, cfg, T_body_cam=None,
               prior_body=None, prior_cov=None) -> list[dict]:
    """Frontend records of one method over the frames (errors against the reference camera pose).  With the
    priors' body poses and covariances, model_edges searches as far as the prior is uncertain (as in a run)."""
    from fusionloc.frame_loop import GivenPriors, localize_frames
    from fusionloc.prior import search_for_prior

    T_bc = drive.T_body_cam if T_body_cam is None else T_body_cam
    cam = drive.camera.scaled(scale) if scale != 1.0 else drive.camera
    cfg = cfg.model_copy(update={"run": cfg.run.model_copy(update={"method": method})})
    matching = [search_for_prior(cfg, prior_body[k], prior_cov[k]) if prior_cov is not None else cfg.matching
                for k in range(len(frames))]
    records = localize_frames(frames, GivenPriors(priors, matching), vc, cam, cfg, lod=2, T_true_cam=T_true)[method]
    recs = []
    for rec_, Tt in zip(records, T_true):
        fix = rec_.fix()
        rec = rec_.to_json()
        if fix.ok:
            # the fix's offset from the reference camera in the reference *body* frame (x fwd, y left, z up)
            T_body_ref = Tt @ np.linalg.inv(T_bc)
            rec["offset_body"] = (T_body_ref[:3, :3].T @ (fix.T_world_cam[:3, 3] - Tt[:3, 3])).tolist()
            # ... and its rotation from the reference camera as a rotation vector in the camera frame (degrees)
            rec["rot_offset_cam_deg"] = np.degrees(
                Rotation.from_matrix(Tt[:3, :3].T @ fix.T_world_cam[:3, :3]).as_rotvec()).tolist()
        recs.append(rec)
    return recs


def fixes_from(records: list[dict], method: str, forward_sigma_m: float = 0.0):
    """MapFixes of the ok records; ``forward_sigma_m`` adds that std to the covariance along the camera's optical
    axis (tangent index 5 = camera z: the along-street direction the LoD2 model leaves almost free)."""
    from fusionloc.types import MapFix

    out = []
    for r in records:
        if r.get("ok") and r.get("T_world_cam") is not None:
            cov = np.array(r["cov"], float)
            cov[5, 5] += forward_sigma_m ** 2
            out.append(MapFix(t=float(r["t"]), T_world_cam=np.asarray(r["T_world_cam"]), cov=cov,
                              ok=True, method=method, lod=2, n_correspondences=int(r.get("n_correspondences", 0)),
                              n_inliers=int(r.get("n_inliers", 0)),
                              residual_rms_px=float(r.get("residual_rms_px") or np.nan)))
    return out


def summarise(records: list[dict]) -> dict:
    ok = [r for r in records if r.get("ok")]
    pe = np.array([r["pos_error"] for r in ok if r.get("pos_error") is not None])
    re = np.array([r["rot_error_deg"] for r in ok if r.get("rot_error_deg") is not None])
    off = np.array([r["offset_body"] for r in ok if r.get("offset_body")])
    rot = np.array([r["rot_offset_cam_deg"] for r in ok if r.get("rot_offset_cam_deg")])
    prior = np.array([r["prior_pos_error"] for r in records if r.get("prior_pos_error") is not None])
    sec = [r.get("seconds", {}).get("total") for r in records if r.get("seconds")]

    def med(a):
        return float(np.median(a)) if len(a) else None

    return {"frames": len(records), "failed": len(records) - len(ok),
            "matches_median": med([r.get("n_matched") or r.get("n_correspondences") or 0 for r in records]),
            "on_model_median": med([r.get("n_correspondences", 0) for r in records]),
            "pos_error_median": med(pe), "pos_error_max": float(pe.max()) if len(pe) else None,
            "rot_error_median_deg": med(re), "prior_pos_error_median": med(prior),
            "within_1m": int((pe < 1.0).sum()),
            "offset_body_mean": off.mean(axis=0).tolist() if len(off) else None,
            "offset_body_std": off.std(axis=0).tolist() if len(off) else None,
            "rot_offset_cam_mean_deg": rot.mean(axis=0).tolist() if len(rot) else None,
            "rot_offset_cam_std_deg": rot.std(axis=0).tolist() if len(rot) else None,
            "seconds_median": med(sec),
            "reasons": sorted({(r.get("reason") or "?").split(":")[0][:50] for r in records if not r.get("ok")})}


def fuse(drive, times, gnss, fixes, estimators, cfg, T_body_cam=None) -> dict:
    from fusionloc.evaluation import evaluate, per_frame_errors
    from fusionloc.fusion import run_estimator
    from fusionloc.types import Trajectory

    ref = Trajectory(times, _ref_at(drive, times), name="reference")
    T_bc = drive.T_body_cam if T_body_cam is None else T_body_cam
    out = {}
    for name in estimators:
        try:
            traj = run_estimator(name, times, gnss, fixes if name != "gnss" else [], T_bc,
                                 drive.lever_arm, cfg.fusion)
            m = evaluate(traj, ref, availability=len(fixes) / len(times) if name != "gnss" else 0.0)
            # the horizontal error split along the track and across it (signed means: which way it is off)
            err = per_frame_errors(traj, ref)
            m.update(along_mean=float(np.nanmean(err["along"])), along_median_abs=m["along_median"],
                     across_mean=float(np.nanmean(err["cross"])), across_median_abs=m["cross_median"])
        except Exception as e:  # one estimator failing must not lose the others
            m = {"error": f"{type(e).__name__}: {e}"}
        out[name] = m
    return out


def _ref_at(drive, times):
    from fusionloc.geometry import interpolate_poses

    return interpolate_poses(drive.reference.t, drive.reference.poses, times)


# ----------------------------------------------------------------------------------------------- calibration
def mount_correction(records: list[dict], T_true: np.ndarray, idx=None) -> np.ndarray:
    """T_corr (camera frame) with T_world_cam_fix ~ T_world_cam_ref @ T_corr: the median of the fixes' offsets
    from the reference camera (translation per axis, rotation vector per axis) over the frames ``idx``.

    A constant offset of every fix is a mount (lever arm / boresight) error or a bias of the matcher on this
    street; either way the calibrated mount is T_body_cam @ T_corr."""
    idx = range(len(records)) if idx is None else idx
    dt, dr = [], []
    for k in idx:
        r = records[k]
        if not r.get("ok") or r.get("T_world_cam") is None:
            continue
        D = np.linalg.inv(T_true[k]) @ np.asarray(r["T_world_cam"])
        dt.append(D[:3, 3])
        dr.append(Rotation.from_matrix(D[:3, :3]).as_rotvec())
    T = np.eye(4)
    if dt:
        T[:3, :3] = Rotation.from_rotvec(np.median(dr, axis=0)).as_matrix()
        T[:3, 3] = np.median(dt, axis=0)
    return T


def cross_validated_errors(records: list[dict], T_true: np.ndarray) -> dict:
    """Errors of each fix against the reference camera with the mount calibrated on the *other* frames
    (2-fold: even frames calibrate the odd ones and back), so no fix is judged by a calibration it made."""
    from fusionloc.geometry import pose_error

    n = len(records)
    folds = [list(range(0, n, 2)), list(range(1, n, 2))]
    pos, rot = np.full(n, np.nan), np.full(n, np.nan)
    for test, train in ((folds[0], folds[1]), (folds[1], folds[0])):
        C = mount_correction(records, T_true, train)
        for k in test:
            r = records[k]
            if r.get("ok") and r.get("T_world_cam") is not None:
                pe, re = pose_error(np.asarray(r["T_world_cam"]), T_true[k] @ C)
                pos[k], rot[k] = pe, np.degrees(re)
    ok = np.isfinite(pos)
    return {"pos_error_median": float(np.median(pos[ok])) if ok.any() else None,
            "pos_error_max": float(pos[ok].max()) if ok.any() else None,
            "rot_error_median_deg": float(np.median(rot[ok])) if ok.any() else None,
            "within_1m": int((pos[ok] < 1.0).sum()), "failed": int((~ok).sum()), "frames": n,
            "pos_error": [None if not np.isfinite(x) else float(x) for x in pos]}


def graph_mount_calibration(drive, times, gnss, fixes, fusion_cfg, sigma_m: float, sigma_deg: float) -> dict:
    """The graph's mount self-calibration (``fusionloc.fusion.calibrate_mount``: one T_body_cam shared by every
    map-fix factor, batch smoother) over all frames, with a loose prior (sigma_m, sigma_deg) on the README mount
    so that the data, not the prior, decide.  Returns the estimate as a change of the README mount: camera
    position in the body frame (x fwd, y left, z up) and the rotation (camera-frame rotation vector, and the
    optical axis' elevation / azimuth change), with 1-sigma from the marginal covariance."""
    from fusionloc.fusion import calibrate_mount

    cfg = fusion_cfg.model_copy(update={"mount_prior_sigma_m": sigma_m, "mount_prior_sigma_deg": sigma_deg})
    T0 = drive.T_body_cam
    T, cov = calibrate_mount(times, gnss, fixes, T0, drive.lever_arm, cfg)
    dR = T0[:3, :3].T @ T[:3, :3]
    sig = np.sqrt(np.clip(np.diag(cov), 0, None)) if cov is not None else np.full(6, np.nan)

    def elev_az(R):
        z = R[:, 2]
        return np.degrees(np.arcsin(z[2])), np.degrees(np.arctan2(z[1], z[0]))

    e0, a0 = elev_az(T0[:3, :3])
    e1, a1 = elev_az(T[:3, :3])
    return {"prior_sigma_m": sigma_m, "prior_sigma_deg": sigma_deg, "n_fixes": len(fixes),
            "T_body_cam": T, "translation_body_m": T[:3, 3], "readme_translation_body_m": T0[:3, 3],
            "translation_change_body_m": T[:3, 3] - T0[:3, 3],
            # the covariance's translation block is in camera axes (right perturbation): rotate its sigmas
            "translation_sigma_body_m": np.sqrt(np.diag(T[:3, :3] @ np.diag(sig[3:] ** 2) @ T[:3, :3].T)),
            "rotation_change_cam_deg": np.degrees(Rotation.from_matrix(dR).as_rotvec()),
            "rotation_sigma_cam_deg": np.degrees(sig[:3]),
            "optical_axis_elevation_deg": [e0, e1], "optical_axis_azimuth_deg": [a0, a1]}


# ----------------------------------------------------------------------------------------------- diagnostics
def obj_quantisation(path: Path) -> dict:
    """Spacing of the OBJ's absolute vertex coordinates (float32 at UTM magnitudes: 0.5 m in northing)."""
    v = np.array([[float(x) for x in ln.split()[1:4]] for ln in path.read_text().splitlines()
                  if ln.startswith("v ")])
    out = {"vertices": len(v)}
    for k, name in enumerate("ENh"):
        u = np.unique(v[:, k])
        steps = np.diff(u)
        out[name] = {"min_step_m": float(steps[steps > 0].min()), "fraction_on_0.5m_grid":
                     float(np.mean(np.isclose(np.mod(v[:, k] * 2, 1.0), 0.0, atol=1e-6)))}
        out[name]["float32_ulp_m"] = float(np.spacing(np.float32(np.abs(v[:, k]).max())))
    return out


def model_agreement(meshes: dict) -> dict | None:
    """Nearest-vertex offsets of the CityGML from the OBJ (metres, local frame) around the track."""
    if "obj" not in meshes or "citygml" not in meshes:
        return None
    from scipy.spatial import cKDTree

    a, b = meshes["obj"].vertices, meshes["citygml"].vertices
    d, i = cKDTree(a).query(b)
    near = d < 2.0
    delta = b[near] - a[i[near]]
    return {"gml_vertices": len(b), "matched_within_2m": int(near.sum()),
            "median_distance_m": float(np.median(d[near])) if near.any() else None,
            "median_offset_enu_m": np.median(delta, axis=0).tolist() if near.any() else None}


def _image_edge_dts(frame, cam, trunc: float):
    """Distance transforms (truncated, px) to the image's near-vertical and other Canny edges inside the
    dilated building mask (trees, cars and the road carry edges that no LoD2 model has)."""
    import cv2

    from fusionloc.datasets.drive import read_image
    from fusionloc.frame_loop import read_mask

    g = read_image(frame.image)
    g = cv2.cvtColor(g, cv2.COLOR_RGB2GRAY) if g.ndim == 3 else g
    g = cv2.resize(g, (cam.width, cam.height), interpolation=cv2.INTER_AREA)
    m = read_mask(frame.mask)
    m = (np.ones(g.shape, bool) if m is None else
         cv2.resize(m.astype(np.uint8), (cam.width, cam.height), interpolation=cv2.INTER_NEAREST) > 0)
    m = cv2.dilate(m.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
    e = (cv2.Canny(cv2.GaussianBlur(g, (3, 3), 0), 40, 120) > 0) & m
    gx = cv2.Sobel(g.astype(np.float32), cv2.CV_32F, 1, 0)
    gy = cv2.Sobel(g.astype(np.float32), cv2.CV_32F, 0, 1)
    vert = np.abs(gx) > 2.5 * np.abs(gy)
    return [np.minimum(cv2.distanceTransform((~sel).astype(np.uint8), cv2.DIST_L2, 5), trunc)
            for sel in (e & vert, e & ~vert)]


def edge_offset_scan(drive, vc, T_body_cam, axis: int, shifts: np.ndarray, scale: float = 0.25,
                     frames=None, trunc: float = 8.0, max_du: int = 40, max_dv: int = 24) -> dict:
    """Where along one body axis (0 along the track, 1 left, 2 up) do the model's edges fit the image's best?

    An independent check of the matcher's along-track offset: the camera is moved from the reference camera
    ``shift`` metres along the body axis (orientation as mounted), the model rendered there, and its edge
    pixels scored by the mean truncated distance to the image's edges of the same orientation class, minimised
    over an image shift (du, dv) that absorbs a small yaw/pitch error.  Along the track only the near-vertical
    edges (building corners, junctions, roof steps) count: they move apart from the vanishing point as the
    camera advances, while the long horizontal facade lines barely change.  The per-frame profiles are
    normalised to their minimum and averaged; a constant offset of every frame (lever arm, time offset) shows as
    the minimum of the mean profile (sub-step by a parabola), the matcher's random drift does not."""
    from fusionloc.matching.along_track import parabolic_minimum
    from fusionloc.matching.model_edges import edge_normal_angle
    from fusionloc.render.images import edge_image

    cam = drive.camera.scaled(scale)
    frames = range(len(drive.frames)) if frames is None else frames
    dus = np.arange(-max_du, max_du + 1)
    dvs = np.array([0]) if axis == 0 else np.arange(-max_dv, max_dv + 1, 2)
    pad = max(max_du, max_dv) + 1
    prof, per = [], []
    for k in frames:
        dts = [np.pad(d, pad, constant_values=trunc) for d in _image_edge_dts(drive.frames[k], cam, trunc)]
        Tb = drive.reference.poses[k]
        c = np.full(len(shifts), np.nan)
        for i, s in enumerate(shifts):
            T = Tb.copy()
            T[:3, 3] += s * Tb[:3, axis]
            e = edge_image(vc.render(cam, T @ T_body_cam))
            th = edge_normal_angle(e)
            vert = e & ((th < np.radians(15)) | (th > np.radians(165)))
            sets = [np.nonzero(vert)] if axis == 0 else [np.nonzero(vert), np.nonzero(e & ~vert)]
            n = sum(len(v) for v, _ in sets)
            if n < 20:
                continue
            best = np.inf
            for dv in dvs:
                for du in dus:
                    tot = sum(dt[v + dv + pad, u + du + pad].sum() for dt, (v, u) in zip(dts, sets))
                    best = min(best, tot / n)
            c[i] = best
        prof.append(c)
        per.append(float(shifts[np.nanargmin(c)]))
    raw = np.array(prof)
    mean = np.nanmean(raw - np.nanmin(raw, axis=1, keepdims=True), axis=0)
    _, s_min, _ = parabolic_minimum(shifts, mean, fit_m=0.75)
    return {"axis": ["along", "left", "up"][axis], "shifts_m": shifts.tolist(), "scale": scale,
            "frames": list(frames), "best_per_frame_m": per, "mean_profile": mean.tolist(), "best_m": s_min,
            "best_per_frame_median_m": float(np.median(per)),
            # absolute fit (mean edge distance, px at the scan's scale) at the best shift, for comparing cameras
            "raw_mean_profile": np.nanmean(raw, axis=0).tolist(),
            "raw_min_mean_px": float(np.nanmin(raw, axis=1).mean()),
            "profiles": raw.tolist()}


def outline_offset_scan(drive, vc, T_body_cam, shifts: np.ndarray, scale: float = 0.25, frames=None,
                        kinds=("silhouette", "depth"), max_du: int = 40) -> dict:
    """``along_track_costs`` at the reference camera (``fusionloc.matching.along_track``): the model's vertical
    outlines (silhouette and depth discontinuities only, no creases or party walls) against the image's vertical
    edges, moved along the reference body's x.  Per frame: argmin, curvature (px/m^2, parabola over +-0.75 m)
    and contrast (median cost minus the minimum, px)."""
    from fusionloc.datasets.drive import read_image
    from fusionloc.frame_loop import read_mask
    from fusionloc.matching.along_track import along_track_costs, image_vertical_edges, parabolic_minimum

    cam = drive.camera.scaled(scale)
    frames = range(len(drive.frames)) if frames is None else frames
    per, curv, contrast, prof = [], [], [], []
    for k in frames:
        fr = drive.frames[k]
        edges = image_vertical_edges(read_image(fr.image), cam, read_mask(fr.mask), pad=max_du + 2)
        Tb = drive.reference.poses[k]
        c, _, _ = along_track_costs(vc, cam, Tb @ T_body_cam, edges, Tb[:3, 0], shifts, max_du_px=max_du,
                                    kinds=tuple(kinds))
        i, s, cu = parabolic_minimum(shifts, c, 0.75)
        per.append(float(shifts[i]))
        curv.append(cu)
        contrast.append(float(np.nanmedian(c) - c[i]))
        prof.append(c)
    raw = np.array(prof)
    mean = np.nanmean(raw - np.nanmin(raw, axis=1, keepdims=True), axis=0)
    i, s_min, _ = parabolic_minimum(shifts, mean, 0.75)
    per_a = np.array(per)
    return {"axis": "along", "cue": "outlines " + "+".join(kinds), "shifts_m": shifts.tolist(), "scale": scale,
            "frames": list(frames), "best_per_frame_m": per, "curvature_px_per_m2": curv,
            "contrast_px": contrast, "profiles": raw.tolist(), "mean_profile": mean.tolist(), "best_m": s_min,
            "best_per_frame_median_m": float(np.median(per_a)),
            "within_1m_of_reference": int((np.abs(per_a) <= 1.0).sum()),
            "within_0.5m_of_reference": int((np.abs(per_a) <= 0.5).sum())}


def sky_offset_scan(drive, vc, T_body_cam, shifts: np.ndarray, scale: float = 0.25, frames=None,
                    cue: str = "skyline", max_du: int = 40, trunc: float = 15.0) -> dict:
    """Along-track scans against the segmentation's sky alone (no image edges, so no facade clutter), at the
    reference camera moved along the body x.  cue 'skyline': per image column, the first non-sky row (image)
    against the first model row (render), mean truncated |difference| (px), minimised over an image shift du
    and a row offset dv (+-6 px); 'skyvert': the near-vertical parts of the sky outline (roof steps, facade ends
    against the sky) of image and model, symmetric mean truncated distance (8 px), minimised over du."""
    import cv2

    from fusionloc.frame_loop import read_sky
    from fusionloc.matching.model_edges import edge_normal_angle

    cam = drive.camera.scaled(scale)
    H, W = cam.height, cam.width
    frames = range(len(drive.frames)) if frames is None else frames
    dus = np.arange(-max_du, max_du + 1)
    pad = max_du + 2
    k3 = np.ones((3, 3), np.uint8)

    def skyline(cover):
        return np.where(cover.any(axis=0), np.argmax(cover, axis=0), H).astype(float)

    def vertical_outline(sky):
        out = (cv2.dilate(sky.astype(np.uint8), k3) > 0) & ~sky  # non-sky pixels touching the sky
        th = edge_normal_angle(out)
        return out & ((th < np.radians(20)) | (th > np.radians(160)))

    def dt_of(e):
        return np.pad(np.minimum(cv2.distanceTransform((~e).astype(np.uint8), cv2.DIST_L2, 5), 8.0), pad,
                      constant_values=8.0)

    per, prof = [], []
    for k in frames:
        sky = cv2.resize(read_sky(drive.frames[k].mask).astype(np.uint8), (W, H),
                         interpolation=cv2.INTER_NEAREST) > 0
        s_img, v_img = skyline(~sky), np.nonzero(vertical_outline(sky))
        dt_img = dt_of(vertical_outline(sky))
        Tb = drive.reference.poses[k]
        c = np.full(len(shifts), np.nan)
        for i, sh in enumerate(shifts):
            T = Tb.copy()
            T[:3, 3] += sh * Tb[:3, 0]
            hit = vc.render(cam, T @ T_body_cam).hit
            if cue == "skyline":
                s_mod = skyline(hit)
                best = np.inf
                for du in dus:
                    uu = np.arange(max(0, -du), min(W, W - du))
                    d = s_img[uu] - s_mod[uu + du]
                    best = min(best, min(np.minimum(np.abs(d - dv), trunc).mean() for dv in range(-6, 7, 2)))
            else:
                mv = vertical_outline(~hit)
                v_mod, dt_mod = np.nonzero(mv), dt_of(mv)
                if len(v_mod[0]) < 10 or len(v_img[0]) < 10:
                    continue
                best = min(0.5 * (dt_img[v_mod[0] + pad, v_mod[1] + du + pad].mean()
                                  + dt_mod[v_img[0] + pad, v_img[1] - du + pad].mean()) for du in dus)
            c[i] = best
        prof.append(c)
        per.append(float(shifts[np.nanargmin(c)]) if np.isfinite(c).any() else float("nan"))
    raw = np.array(prof)
    mean = np.nanmean(raw - np.nanmin(raw, axis=1, keepdims=True), axis=0)
    per_a = np.array(per)
    return {"axis": "along", "cue": cue, "shifts_m": shifts.tolist(), "scale": scale, "frames": list(frames),
            "best_per_frame_m": per, "profiles": raw.tolist(), "mean_profile": mean.tolist(),
            "best_m": float(shifts[int(np.nanargmin(mean))]), "best_per_frame_median_m": float(np.nanmedian(per_a)),
            "within_1m_of_reference": int((np.abs(per_a) <= 1.0).sum()),
            "at_range_end": int(np.isin(per_a, [shifts[0], shifts[-1]]).sum())}


def apply_along_track(drive, vc, frames, records: list[dict], T_true, T_bc, scale: float, cfg, range_m: float,
                      mode: str, sigma_m: float) -> list[dict]:
    """The opt-in along-track step after model_edges (``fusionloc.matching.along_track.along_track_search``):
    each ok fix is slid along its body's horizontal x (the track) to where the model's vertical outlines fit the
    image's vertical edges best.  mode 'shift': that pose is the fix, its along-track variance set to sigma_m^2;
    'rerun': model_edges runs again from it with a tight prior (no region search, no along-street starts);
    'cov' (the control): every fix stays where it is, only its along-track variance is set to sigma_m^2.
    Returns new records (errors against the reference camera); frames whose search is not ok keep the fix."""
    from fusionloc.datasets.drive import read_image
    from fusionloc.frame_loop import frame_inputs, read_mask
    from fusionloc.frontend import localize_frame
    from fusionloc.geometry import pose_error
    from fusionloc.matching.along_track import along_track_search, image_vertical_edges, set_along_track_variance

    cam = drive.camera.scaled(scale)
    me = cfg.matching.model_edges.model_copy(update={"search_m": 0.0, "region_search": False})
    tight = cfg.matching.model_copy(update={"model_edges": me})
    out = []
    for k, (frame, r) in enumerate(zip(frames, records)):
        r = dict(r)
        if not r.get("ok") or r.get("T_world_cam") is None:
            out.append(r)
            continue
        t0 = time.process_time()
        Tf = np.asarray(r["T_world_cam"], float)
        d = (Tf @ np.linalg.inv(T_bc))[:3, 0].copy()
        d[2] = 0.0
        d /= np.linalg.norm(d)
        at = None
        if mode != "cov":  # the control needs no search
            edges = image_vertical_edges(read_image(frame.image), cam, read_mask(frame.mask))
            at = along_track_search(vc, cam, Tf, edges, direction=d, range_m=range_m)
            r["along_track"] = {"shift_m": at.shift_m, "ok": at.ok, "reason": at.reason, "curvature": at.curvature,
                                "contrast_px": at.contrast, "du_px": at.du_px, "cost": at.cost.tolist()}
        else:
            r["along_track"] = {"shift_m": 0.0, "ok": True, "reason": "control: not searched"}
        if at is None or at.ok:
            T_new, cov = (Tf if at is None else at.T_world_cam), np.array(r["cov"], float)
            if mode == "rerun":
                img, mask, sky = frame_inputs(frame, cam)
                fix, _ = localize_frame(img, mask, vc, cam, T_new, t=frame.t, lod=2, method="model_edges",
                                           matching_cfg=tight, resection_cfg=cfg.resection,
                                           T_world_cam_true=T_true[k], sky=sky)
                if fix.ok:
                    T_new, cov = fix.T_world_cam, np.asarray(fix.cov, float)
            # the along-track variance: the cue's scatter, not the edge fit's
            cov = set_along_track_variance(T_new, cov, d, sigma_m)
            pe, re = pose_error(T_new, T_true[k])
            T_body_ref = T_true[k] @ np.linalg.inv(T_bc)
            r.update(T_world_cam=T_new.tolist(), cov=cov.tolist(), pos_error=float(pe),
                     rot_error_deg=float(np.degrees(re)),
                     offset_body=(T_body_ref[:3, :3].T @ (T_new[:3, 3] - T_true[k][:3, 3])).tolist(),
                     rot_offset_cam_deg=np.degrees(Rotation.from_matrix(T_true[k][:3, :3].T @ T_new[:3, :3])
                                                   .as_rotvec()).tolist())
        r["along_track"]["cpu_s"] = time.process_time() - t0
        out.append(r)
    return out


# ----------------------------------------------------------------------------------------------- tables
def _f(x, fmt="{:.2f}"):
    return "—" if x is None else fmt.format(x)


def frames_table(res: dict) -> str:
    lines = []
    for model, c in res.get("calibration", {}).items():
        lines.append(f"\nMount calibration ({model}, from the {c['method']} fixes with the GNSS as given): camera "
                     "offset in the body frame (x fwd, y left, z up) "
                     f"{np.round(c['translation_body_m'], 2).tolist()} m,"
                     f" rotation (camera frame) {np.round(c['rotation_cam_deg'], 2).tolist()}°")
    for key, per in res["single"].items():
        model, prior = key.split("/")
        mount = "calibrated mount" if res.get("calibrate") and prior != "given" else "mount as given"
        lines.append(f"\n### Single-image map fixes — model {model}, GNSS prior {prior}, {mount} "
                     f"(median prior error {_f(next(iter(per.values()))['prior_pos_error_median'])} m)\n")
        adapter = {m: st.get("pos_error_median_adapter_mount") for m, st in per.items()
                   if st.get("pos_error_median_adapter_mount") is not None}
        if adapter:
            lines.append("Errors below are against the reference camera moved by the calibration (in-sample: the "
                         "calibration came from this drive's fixes); against the adapter's reference camera the "
                         "median is " + "; ".join(f"{METHOD_LABEL.get(m, m)}: {_f(v)} m" for m, v in adapter.items())
                         + "\n")
        cv = res.get("single_cv", {}).get(key)
        if cv:
            lines.append("Calibrated mount, 2-fold cross-validated (even frames calibrate the odd ones and back): "
                         + "; ".join(f"{METHOD_LABEL.get(m, m)}: median {_f(c['pos_error_median'])} m, worst "
                                     f"{_f(c['pos_error_max'])} m, rot. {_f(c['rot_error_median_deg'])}°, within 1 m "
                                     f"{c['within_1m']} of {c['frames']}"
                                     for m, c in cv.items() if c["pos_error_median"] is not None) + "\n")
        lines.append("| method | matches (median) | on the model | median 3D error | worst | median rot. error "
                     "| within 1 m | failed of N | s per image | reference: median / worst / failed of 14 / s |")
        lines.append("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
        for m, s in per.items():
            ref = REFERENCE.get(m)
            rs = f"{ref[2]} m / {ref[3]} m / {ref[4]} / {ref[5]}" if ref else "—"
            lines.append(f"| {METHOD_LABEL.get(m, m)} | {_f(s['matches_median'], '{:.0f}')} | "
                         f"{_f(s['on_model_median'], '{:.0f}')} | {_f(s['pos_error_median'])} m | "
                         f"{_f(s['pos_error_max'])} m | {_f(s['rot_error_median_deg'])}° | {s['within_1m']} | "
                         f"{s['failed']} of {s['frames']} | {_f(s['seconds_median'])} | {rs} |")
    return "\n".join(lines)


def per_frame_table(res: dict) -> str:
    """The best matcher's fixes frame by frame (and those after the along-track step, where it ran): prior error,
    fix error and its offset in the body frame."""
    lines = []
    for key, per in res["records"].items():
        for m in [res["best_method"]] + (["model_edges+along"] if "model_edges+along" in per else []):
            if per.get(m):
                lines += _per_frame_rows(res, key, m, per[m])
    return "\n".join(lines)


def _per_frame_rows(res: dict, key: str, m: str, recs: list[dict]) -> list[str]:
    cv = (res.get("single_cv", {}).get(key) or {}).get(m)
    at = any(r.get("along_track") for r in recs)
    lines = [f"\n### {METHOD_LABEL.get(m, m)} frame by frame — {key}\n",
             "| frame | prior error | fix 3D error | along | across (left) | up | rot. error |"
             + (" calibrated (2-fold) |" if cv else "") + (" along-track shift |" if at else "") + " reason |",
             "| --- | --- | --- | --- | --- | --- | --- |" + (" --- |" if cv else "") + (" --- |" if at else "")
             + " --- |"]
    for k, r in enumerate(recs):
        off = r.get("offset_body") or [None] * 3
        row = (f"| {r.get('frame')} | {_f(r.get('prior_pos_error'))} m | {_f(r.get('pos_error'))} m | "
               f"{_f(off[0])} | {_f(off[1])} | {_f(off[2])} | {_f(r.get('rot_error_deg'))}° |")
        if cv:
            row += f" {_f(cv['pos_error'][k])} m |"
        if at:
            a = r.get("along_track") or {}
            row += (f" {_f(a.get('shift_m'))} m{'' if a.get('ok') else ' (not used: ' + a.get('reason', '') + ')'} |"
                    if a else " — |")
        lines.append(row + f" {r.get('reason') or ''} |")
    return lines


def fused_table(res: dict) -> str:
    lines = []
    for key, per in res["fused"].items():
        model, prior = key.split("/")
        mount = "calibrated mount" if res.get("calibrate") else "mount as given"
        lines.append(f"\n### Fused trajectories — model {model}, GNSS {prior}, map fixes of {res['best_method']}, "
                     f"{mount}\n")
        lines.append("| estimator | h median | h RMSE | v median | rot. median | recall 0.5 m/1° | NEES | availability "
                     "| along: mean / median abs | across (left): mean / median abs |")
        lines.append("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
        for name, m in per.items():
            if "error" in m:
                lines.append(f"| {name} | {m['error']} | | | | | | | | |")
                continue
            rec = (m.get("recall") or {}).get("0.5m_1deg")
            lines.append(f"| {name} | {_f(m.get('h_median'))} m | {_f(m.get('h_rmse'))} m | {_f(m.get('v_median'))} m"
                         f" | {_f(m.get('rot_median_deg'))}° | {_f(None if rec is None else 100 * rec, '{:.0f}')}% | "
                         f"{_f(m.get('nees_mean'))} | {_f(100 * (m.get('availability') or 0), '{:.0f}')}% | "
                         f"{_f(m.get('along_mean'), '{:+.2f}')} / {_f(m.get('along_median_abs'))} m | "
                         f"{_f(m.get('across_mean'), '{:+.2f}')} / {_f(m.get('across_median_abs'))} m |")
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------- main
def main(argv=None) -> dict:
    from fusionloc.config import load_config
    from fusionloc.datasets.route3 import route3_drive
    from fusionloc.matching import PAPER_METHODS
    from fusionloc.render import VirtualCamera

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--route3", type=Path, default=DEFAULT_ROUTE3)
    ap.add_argument("--gml", type=Path, default=DEFAULT_GML)
    ap.add_argument("--config", type=Path, default=ROOT / "configs" / "route3.toml")
    ap.add_argument("--work", type=Path, default=ROOT / "logs" / "drives")
    ap.add_argument("--methods", default=",".join(("model_edges",) + PAPER_METHODS))
    ap.add_argument("--models", default="obj,citygml")
    ap.add_argument("--priors", default="given,degraded", help="given, degraded, reference (diagnosis: the prior "
                    "is the reference camera pose itself)")
    ap.add_argument("--frames", type=int, default=None, help="first N frames only")
    ap.add_argument("--scale", type=float, default=0.25, help="image scale for the frontend (0.25 = 616x514)")
    ap.add_argument("--sigma", type=float, default=5.0, help="degraded GNSS: multipath sigma with the sky hidden (m)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--calibrate", action="store_true", help="calibrate the mount (a constant camera offset) "
                    "from the best matcher's fixes with the GNSS as given; the given-prior table adds 2-fold "
                    "cross-validated errors, the later priors and all fusion use the calibrated mount")
    ap.add_argument("--map-fix-error", default=None, help="'M,DEG': the LoD2 map-fix model error added to each "
                    "fix's covariance in the fusion (config default: fusion.map_fix.model_error['2'])")
    ap.add_argument("--gnss-floor-given", type=float, default=None, help="fusion.gnss.sigma_floor_m for the GNSS "
                    "as given (the config's floor, 1 m by default, is meant for urban receivers, not the 5 cm track)")
    ap.add_argument("--forward-sigma", type=float, default=0.0, help="fusion: add this std (m) to each map "
                    "fix's covariance along the camera's optical axis (the along-street direction)")
    ap.add_argument("--prior-shift", type=float, default=0.0, help="diagnosis: move every prior this far along "
                    "the track (m, body x); e.g. -4.62 = the lever arm read in the x-back frame of the mount angles")
    ap.add_argument("--reuse", type=Path, default=None, help="a JSON of an earlier run: take its per-frame records "
                    "(same model/prior/method) instead of running the frontend again (fusion settings only)")
    ap.add_argument("--diagnose", action="store_true", help="OBJ quantisation and OBJ vs CityGML offsets")
    ap.add_argument("--scan", default="", help="edge-offset scans (edge_offset_scan) along these body axes of the "
                    "reference camera, e.g. 'along,left': where the model's edges fit the image's best, "
                    "independent of the matcher; with --methods '' only the scans run")
    ap.add_argument("--self-calibrate", default=None, metavar="M,DEG", help="the graph's mount self-calibration "
                    "(one T_body_cam for all frames) from the best matcher's fixes with the GNSS as given, prior "
                    "sigmas M metres and DEG degrees on the README mount (e.g. 5,5)")
    ap.add_argument("--pitch-correction", type=float, default=None, help="the adapter's optical-axis pitch "
                    "correction in degrees (default: the measured PITCH_CORRECTION_DEG; 0 = the mount angles alone)")
    ap.add_argument("--scan-range", default="-7,3,0.25", help="scan shifts 'FROM,TO,STEP' (m)")
    ap.add_argument("--scan-cue", default="vertical", choices=("vertical", "outlines", "outlines-crease",
                                                                "skyline", "skyvert"),
                    help="the edge-offset scan's cue: 'vertical' (edge_offset_scan: every vertical model edge, "
                    "creases and party walls included), 'outlines' (along_track: vertical silhouette and depth "
                    "outlines only), 'outlines-crease' (the same with creases), 'skyline' / 'skyvert' "
                    "(sky_offset_scan: the segmentation's sky outline alone)")
    ap.add_argument("--along-track", type=float, default=0.0, metavar="RANGE_M", help="after model_edges, slide "
                    "each fix along the track within +-RANGE_M to where the model's vertical outlines fit best "
                    "(fusionloc.matching.along_track); adds the method 'model_edges+along' and its fusion")
    ap.add_argument("--along-track-mode", default="shift", choices=("shift", "rerun", "cov"), help="'shift': "
                    "the shifted pose is the fix; 'rerun': model_edges again from it with a tight prior; 'cov' (the "
                    "control): the fix unmoved, only its along-track variance set to --along-track-sigma^2")
    ap.add_argument("--along-track-sigma", type=float, default=1.0, help="the along-track std (m) given to the "
                    "shifted fixes in the fusion")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)

    if not (a.route3 / "images").is_dir():
        raise SystemExit(f"Route 3 data not found at {a.route3}")
    cfg = load_config(a.config)
    cfg_given = cfg
    if a.map_fix_error:
        pm, pd = (float(x) for x in a.map_fix_error.split(","))
        cfg = load_config(a.config, {"fusion": {"map_fix": {"model_error": {"2": {"position_m": pm,
                                                                                 "rotation_deg": pd}}}}})
        cfg_given = cfg
    if a.gnss_floor_given is not None:
        cfg_given = cfg.model_copy(deep=True)
        cfg_given.fusion.gnss.sigma_floor_m = a.gnss_floor_given
    drive = (route3_drive(a.route3, a.work) if a.pitch_correction is None else
             route3_drive(a.route3, a.work, pitch_correction_deg=a.pitch_correction))
    frames = drive.frames[: a.frames] if a.frames else drive.frames
    times = np.array([f.t for f in frames])
    T_true = _ref_at(drive, times) @ drive.T_body_cam
    methods = [m for m in a.methods.split(",") if m]
    meshes = load_models(drive, [m for m in a.models.split(",") if m], a.gml, cfg.run.cull_radius_m)
    res: dict = {"command": "bench/route3.py " + " ".join(argv if argv is not None else sys.argv[1:]),
                 "scale": a.scale, "frames": len(frames), "seed": a.seed, "sigma_m": a.sigma,
                 "single": {}, "fused": {}, "best_method": None, "records": {},
                 "calibrate": a.calibrate, "calibration": {}, "single_cv": {}, "forward_sigma_m": a.forward_sigma,
                 "prior_shift_m": a.prior_shift,
                 "map_fix_model_error_lod2": cfg.fusion.map_fix.error_for(2).model_dump(),
                 "gnss_sigma_floor_m": {"given": cfg_given.fusion.gnss.sigma_floor_m,
                                        "degraded": cfg.fusion.gnss.sigma_floor_m}}
    if a.diagnose:
        res["obj_quantisation"] = obj_quantisation(drive.model_path(2))
        res["model_agreement"] = model_agreement(meshes)
    if a.scan:
        lo, hi, st = (float(x) for x in a.scan_range.split(","))
        shifts = np.round(np.arange(lo, hi + st / 2, st), 6)
        res["offset_scan"] = {}
        for model, mesh in meshes.items():
            vc = VirtualCamera(mesh)
            res["offset_scan"][model] = {}
            for ax in [x for x in a.scan.split(",") if x]:
                t0 = time.process_time()
                if a.scan_cue == "vertical":
                    sc = edge_offset_scan(drive, vc, drive.T_body_cam, ["along", "left", "up"].index(ax), shifts,
                                          frames=range(len(frames)))
                elif ax != "along":
                    raise SystemExit("--scan-cue outlines scans along the track only (--scan along)")
                elif a.scan_cue in ("skyline", "skyvert"):
                    sc = sky_offset_scan(drive, vc, drive.T_body_cam, shifts, scale=a.scale,
                                         frames=range(len(frames)), cue=a.scan_cue)
                else:
                    kinds = ("silhouette", "depth") + (("crease",) if a.scan_cue == "outlines-crease" else ())
                    sc = outline_offset_scan(drive, vc, drive.T_body_cam, shifts, scale=a.scale,
                                             frames=range(len(frames)), kinds=kinds)
                sc["cpu_s"] = time.process_time() - t0
                res["offset_scan"][model][ax] = sc
                print(f"# scan {model} {ax}: mean-profile minimum {sc['best_m']:+.2f} m, per-frame median "
                      f"{sc['best_per_frame_median_m']:+.2f} m, per frame {sc['best_per_frame_m']} "
                      f"({sc['cpu_s']:.0f} CPU s)", file=sys.stderr)
        if not methods:
            if a.json:
                from fusionloc.types import to_jsonable

                a.json.parent.mkdir(parents=True, exist_ok=True)
                a.json.write_text(json.dumps(to_jsonable(res), indent=1))
            return res
    old = json.loads(a.reuse.read_text())["records"] if a.reuse else {}
    prior_modes = [p for p in a.priors.split(",") if p]
    if a.calibrate and prior_modes[0] != "given":
        raise SystemExit("--calibrate needs 'given' as the first prior (the fixes that calibrate the mount)")
    # one degraded GNSS for every model: the hidden sky from the most complete model (the OBJ has both sides of
    # the street; the campus CityGML only the north side), so that the models are compared on the same GNSS
    sky_vc = VirtualCamera(meshes["obj"] if "obj" in meshes else next(iter(meshes.values())))
    for model, mesh in meshes.items():
        vc = VirtualCamera(mesh)
        C = np.eye(4)  # mount correction (camera frame): identity until calibrated
        for prior in prior_modes:
            T_bc = drive.T_body_cam @ C
            T_ref_cam = T_true @ C
            gnss = gnss_for(drive, "given" if prior == "reference" else prior, a.sigma, a.seed, sky_vc)
            prior_body = prior_cov = None
            if prior == "reference":
                priors = T_ref_cam.copy()
            else:
                priors, prior_body, prior_cov = gnss_priors(drive, times, gnss, cfg.fusion, T_body_cam=T_bc)
            if a.prior_shift:  # start the matcher this far along the track (body x) from the prior
                T_ref_body = T_ref_cam @ np.linalg.inv(T_bc)
                priors[:, :3, 3] += a.prior_shift * T_ref_body[:, :3, 0]
            key = f"{model}/{prior}"
            res["single"][key], res["records"][key] = {}, {}
            for m in methods:
                t0 = time.perf_counter()
                recs = old.get(key, {}).get(m)
                if recs is None:
                    recs = run_frames(drive, vc, frames, priors, T_ref_cam, m, a.scale, cfg, T_body_cam=T_bc,
                                      prior_body=prior_body, prior_cov=prior_cov)
                s = summarise(recs)
                if not np.allclose(C, np.eye(4)):
                    # the same fixes against the adapter's reference camera: the calibration came from this
                    # drive's fixes (in-sample) and moves the reference camera it is judged against
                    pe = [float(np.linalg.norm(np.asarray(r["T_world_cam"])[:3, 3] - T_true[k][:3, 3]))
                          for k, r in enumerate(recs) if r.get("ok") and r.get("T_world_cam") is not None]
                    s["pos_error_median_adapter_mount"] = float(np.median(pe)) if pe else None
                res["single"][key][m], res["records"][key][m] = s, recs
                print(f"# {key} {m}: median {_f(s['pos_error_median'])} m, failed {s['failed']}/{s['frames']} "
                      f"({time.perf_counter() - t0:.0f} s)", file=sys.stderr)
                if m == "model_edges" and a.along_track > 0:
                    t0 = time.process_time()
                    at = apply_along_track(drive, vc, frames, recs, T_ref_cam, T_bc, a.scale, cfg, a.along_track,
                                           a.along_track_mode, a.along_track_sigma)
                    sa = summarise(at)
                    sa["along_track_cpu_s_per_frame"] = (time.process_time() - t0) / max(1, len(at))
                    sa["along_track_ok"] = sum(1 for r in at if (r.get("along_track") or {}).get("ok"))
                    res["single"][key]["model_edges+along"], res["records"][key]["model_edges+along"] = sa, at
                    print(f"# {key} model_edges+along ({a.along_track_mode}): median {_f(sa['pos_error_median'])} m,"
                          f" along-track ok {sa['along_track_ok']}/{len(at)} "
                          f"({sa['along_track_cpu_s_per_frame']:.1f} CPU s per frame)", file=sys.stderr)
            # the best matcher: fewest failures, then the smallest median error
            best = min(methods, key=lambda m: (res["single"][key][m]["failed"] > 1,
                                               res["single"][key][m]["pos_error_median"] or 1e9))
            res["best_method"] = res["best_method"] or best
            if a.calibrate and prior == "given":
                C = mount_correction(res["records"][key][best], T_true)
                T_bc = drive.T_body_cam @ C
                res["calibration"][model] = {
                    "method": best, "T_corr_cam": C, "translation_cam_m": C[:3, 3],
                    "translation_body_m": drive.T_body_cam[:3, :3] @ C[:3, 3],
                    "rotation_cam_deg": np.degrees(Rotation.from_matrix(C[:3, :3]).as_rotvec()),
                    "T_body_cam": T_bc}
                res["single_cv"][key] = {m: cross_validated_errors(res["records"][key][m], T_true)
                                         for m in methods}
            if a.self_calibrate and prior == "given":
                sm, sd = (float(x) for x in a.self_calibrate.split(","))
                sc = graph_mount_calibration(drive, times, gnss, fixes_from(res["records"][key][best], best),
                                             cfg_given.fusion, sm, sd)
                res.setdefault("self_calibration", {})[model] = sc
                print(f"# graph mount self-calibration {model} ({best}, prior {sm} m / {sd} deg): camera in body "
                      f"{np.round(sc['translation_body_m'], 2).tolist()} m (README "
                      f"{np.round(sc['readme_translation_body_m'], 2).tolist()}, +-"
                      f"{np.round(sc['translation_sigma_body_m'], 2).tolist()}), rotation change (camera) "
                      f"{np.round(sc['rotation_change_cam_deg'], 2).tolist()} deg, optical axis elevation "
                      f"{np.round(sc['optical_axis_elevation_deg'], 2).tolist()} deg", file=sys.stderr)
            res["fused"][key] = fuse(drive, times, gnss, fixes_from(res["records"][key][best], best, a.forward_sigma),
                                     cfg.run.estimators, cfg_given if prior != "degraded" else cfg,
                                     T_body_cam=T_bc)
            if "model_edges+along" in res["records"][key]:
                res["fused"][key + "+along"] = fuse(
                    drive, times, gnss, fixes_from(res["records"][key]["model_edges+along"], "model_edges",
                                                   a.forward_sigma),
                    cfg.run.estimators, cfg_given if prior != "degraded" else cfg, T_body_cam=T_bc)
    print(frames_table(res))
    print(per_frame_table(res))
    print(fused_table(res))
    if a.diagnose:
        print("\nOBJ quantisation:", json.dumps(res["obj_quantisation"]))
        print("OBJ vs CityGML:", json.dumps(res["model_agreement"]))
    if a.json:
        from fusionloc.types import to_jsonable

        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(to_jsonable(res), indent=1))
    return res


if __name__ == "__main__":
    main()
