"""Benchmark: fusionloc's resection vs OpenCV solvePnPRansac + solvePnPRefineLM on the same correspondences.

    .venv/bin/python bench/resection.py [--trials 30] [--points 200] [--nees 1000]

Synthetic problems (fusionloc.resection.simulate.make_problem: 616x514 camera with distortion, points at
5-60 m, Gaussian pixel noise, outliers uniform over the image, prior 5 m / 5 deg off) at several noise and
outlier levels.  Both get the same threshold (4 sigma, at least 4 px) and confidence (0.999); ours gets
sigma_px = the noise; OpenCV gets the camera's
distortion coefficients and refines on its RANSAC inliers.  Errors against the truth; medians over trials.
Timings are wall-clock on this machine (inflated if it is shared).
"""

from __future__ import annotations

import argparse
import time

import cv2
import numpy as np

from fusionloc.geometry import inv_T, make_T, pose_error, se3_log
from fusionloc.resection import ResectionConfig, resect_detailed
from fusionloc.resection.simulate import make_problem


def opencv_resect(pb, cfg: ResectionConfig):
    """solvePnPRansac (default solver) then solvePnPRefineLM on its inliers; (T_world_cam or None, inlier mask)."""
    cam = pb.camera
    xyz, uv = pb.corr.xyz, pb.corr.uv
    ok, r, t, inl = cv2.solvePnPRansac(xyz, uv, cam.K, cam.dist_array, iterationsCount=cfg.ransac_max_iterations,
                                       reprojectionError=cfg.ransac_threshold_px, confidence=cfg.ransac_confidence)
    mask = np.zeros(len(uv), bool)
    if not ok or inl is None or len(inl) < 4:
        return None, mask
    mask[inl.ravel()] = True
    r, t = cv2.solvePnPRefineLM(xyz[mask], uv[mask], cam.K, cam.dist_array, r, t)
    R, _ = cv2.Rodrigues(r)
    return inv_T(make_T(R, t.ravel())), mask


def run(trials: int, points: int, levels):
    rows = []
    for noise, frac in levels:
        # the user's part: sigma_px set to the image noise, the threshold at 4 sigma (at least 4 px)
        cfg = ResectionConfig(sigma_px=noise, ransac_threshold_px=max(4.0, 4.0 * noise))
        stats = {"fusionloc": [], "opencv": []}
        for k in range(trials):
            pb = make_problem(n=points, noise_px=noise, outlier_fraction=frac, seed=1000 * k + 7, prior_m=5.0,
                              prior_deg=5.0)
            t0 = time.perf_counter()
            res = resect_detailed(pb.corr, pb.camera, pb.T_prior, cfg)
            dt = time.perf_counter() - t0
            T, inl = (res.fix.T_world_cam, res.inliers) if res.fix.ok else (None, res.inliers)
            nees = float("nan")
            if T is not None:
                e = se3_log(inv_T(T) @ pb.T_world_cam)
                nees = float(e @ np.linalg.solve(res.fix.cov, e))
            stats["fusionloc"].append(_one(pb, T, inl, dt, nees))
            t0 = time.perf_counter()
            T, inl = opencv_resect(pb, cfg)
            dt = time.perf_counter() - t0
            stats["opencv"].append(_one(pb, T, inl, dt, float("nan")))
        for name, s in stats.items():
            a = np.array(s, float)
            okm = np.isfinite(a[:, 0])
            rows.append((noise, frac, name, int((~okm).sum()), np.median(a[okm, 0]) * 100 if okm.any() else np.nan,
                         np.median(a[okm, 1]) if okm.any() else np.nan, np.mean(a[okm, 2]) * 100,
                         np.sum(a[okm, 3]) / max(okm.sum(), 1), np.nanmean(a[:, 5]) if name == "fusionloc" else np.nan,
                         np.median(a[:, 4]) * 1000))
    return rows


def _one(pb, T, inl, dt, nees):
    if T is None:
        return [np.nan, np.nan, 0.0, 0.0, dt, nees]
    dp, dr = pose_error(T, pb.T_world_cam)
    rec = np.sum(inl & pb.is_inlier) / pb.is_inlier.sum()
    return [dp, np.rad2deg(dr), rec, float(np.sum(inl & ~pb.is_inlier)), dt, nees]


def nees_check(trials: int, points: int = 20):
    """The consistency figure of tests/test_resection.py: NEES over many trials (1 px, 30 % outliers)."""
    from scipy import stats as st
    nees, kept, total, fails = [], 0, 0, 0
    for k in range(trials):
        pb = make_problem(n=points, noise_px=1.0, outlier_fraction=0.3, seed=10_000 + k, prior_m=2.0, prior_deg=3.0)
        res = resect_detailed(pb.corr, pb.camera, pb.T_prior)
        if not res.fix.ok:
            fails += 1
            continue
        e = se3_log(inv_T(res.fix.T_world_cam) @ pb.T_world_cam)
        nees.append(e @ np.linalg.solve(res.fix.cov, e))
        kept, total = kept + np.sum(res.inliers & pb.is_inlier), total + pb.is_inlier.sum()
    nees = np.array(nees)
    half = 1.96 * np.sqrt(12 / len(nees))
    print(f"NEES over {len(nees)} trials ({points} points, 1 px, 30 % outliers, {fails} failed): "
          f"mean {nees.mean():.3f} "
          f"(95 % band of the mean of chi2(6): {6 - half:.3f}..{6 + half:.3f}); share below chi2_0.95(6) "
          f"{np.mean(nees < st.chi2.ppf(0.95, 6)):.3f}; inlier recall {kept / total:.4f}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=50)
    ap.add_argument("--points", type=int, default=200)
    ap.add_argument("--nees", type=int, default=0, help="also run the NEES consistency check with this many trials")
    args = ap.parse_args()
    if args.nees:
        nees_check(args.nees)
    levels = [(0.5, 0.0), (1.0, 0.0), (1.0, 0.3), (1.0, 0.5), (2.0, 0.3), (1.0, 0.7)]
    rows = run(args.trials, args.points, levels)
    print(f"{args.trials} trials x {args.points} points per level; medians over trials, NEES = mean over trials "
          f"(recall = kept true inliers, false = accepted outliers per trial)")
    hdr = (f"{'noise px':>8} {'outl':>5} {'method':>10} {'fail':>4} {'pos cm':>8} {'rot deg':>8} {'recall %':>8} "
           f"{'false':>6} {'NEES':>6} {'ms':>7}")
    print(hdr)
    print("-" * len(hdr))
    for noise, frac, name, fail, pos, rot, rec, false, nees, ms in rows:
        print(f"{noise:8.1f} {frac:5.1f} {name:>10} {fail:4d} {pos:8.2f} {rot:8.4f} {rec:8.2f} {false:6.2f} "
              f"{'' if np.isnan(nees) else f'{nees:.2f}':>6} {ms:7.2f}")


if __name__ == "__main__":
    main()
