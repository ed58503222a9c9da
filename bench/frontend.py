"""Benchmark + accuracy check of the ``model_edges`` frontend (render + match) on a synthetic canyon drive.

    .venv/bin/python bench/frontend.py [--drive DIR | --street | --frames 12 --seed 3] [--lods 3 2] [--scales 1 2]
                                       [--offset-m 5 --offset-deg 5] [--json FILE] [--overlay DIR]

Without --drive a canyon drive (616x514) is simulated into a temporary folder (fusionloc.datasets.synthetic).
For every frame the prior is the true camera pose moved by --offset-m in a random direction and rotated by
--offset-deg about a random axis (seeded; the pipeline's ``reference_perturbed`` prior).  The frames go through
the run's frame loop (``fusionloc.frame_loop.localize_frames``): the render at the prior is handed over
deferred (cast only where ``model_edges`` reads it; its time is then part of the match), and ``model_edges``
aligns the model.  Per LoD and image size it prints the median / 90 % position and rotation error, the fraction
under 0.3 m, failures, the mean NEES of the 6-DoF covariance (6 if honest) and per-stage
seconds (render, image edges, model edges, optimisation, re-render, total).  --scales 2 upsamples the
drive's images, masks and camera to 1232x1028, which measures the time at that size (the accuracy is that
of the 616 px content).  Wall-clock times on a shared 2-core machine are inflated by the other load; the
process CPU seconds (all threads) are printed too: on two free cores the wall time is at most that.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from _settings import add_set_option, bench_config  # noqa: E402

from fusionloc.errors import ConfigError  # noqa: E402
from fusionloc.geometry import interpolate_poses, inv_T, perturb_pose, pose_error, se3_log  # noqa: E402


def draw_overlay(path: Path, image, vc, camera, cfg, poses_colours):
    from fusionloc.matching.model_edges import RenderEdges, project

    out = image.copy()
    for T, col in poses_colours:
        me = RenderEdges(vc.render(camera, T), cfg, camera.width).sample(max_points=4000)
        uv = project((me.xyz - T[:3, 3]) @ T[:3, :3], camera)
        for u, v in np.rint(uv).astype(int):
            if 0 <= u < camera.width and 0 <= v < camera.height:
                cv2.circle(out, (int(u), int(v)), 1, col, -1)
    cv2.imwrite(str(path), out[..., ::-1])


def run(drive_dir: Path, lods, scales, off_m, off_deg, max_frames, overlay_dir, seed, run_cfg) -> dict:
    from fusionloc.citymodel import load_city_model
    from fusionloc.datasets.drive import load_drive
    from fusionloc.frame_loop import GivenPriors, frame_inputs, localize_frames
    from fusionloc.render import VirtualCamera, cull_near

    drive = load_drive(drive_dir)
    frames = drive.frames[:max_frames] if max_frames else drive.frames
    ref = drive.reference
    T_cam = interpolate_poses(ref.t, ref.poses, np.array([f.t for f in frames])) @ drive.T_body_cam
    cfg = run_cfg.matching.model_edges
    results: dict = {}
    for lod in lods:
        mesh = load_city_model(drive.model_path(lod), lod=lod, origin=drive.origin)
        mesh = cull_near(mesh, T_cam[:, :3, 3], 200.0)
        vc = VirtualCamera(mesh)
        for scale in scales:
            cam = drive.camera if scale == 1 else drive.camera.scaled(scale)
            rng = np.random.default_rng(seed)
            priors = [perturb_pose(T, rng, off_m, off_deg) for T in T_cam]
            cpu = []
            clock = [time.process_time()]

            def tick(frame, record, prior, image, cpu=cpu, clock=clock):
                now = time.process_time()
                cpu.append(now - clock[0])
                clock[0] = now

            records = localize_frames(frames, GivenPriors(priors, run_cfg.matching), vc, cam, run_cfg, lod=lod,
                                      T_true_cam=T_cam, on_frame=tick)["model_edges"]
            rows = []
            for i, rec in enumerate(records):
                sec = {k: round(float(v), 4) for k, v in rec.match_info.get("seconds", {}).items()}
                row = {"frame": i, "render": rec.seconds.get("render"), "total": rec.seconds.get("total"),
                       "cpu": cpu[i], "prior_render_cast": rec.prior_render_cast,
                       **{f"t_{k}": v for k, v in sec.items()}, "ok": rec.ok, "reason": rec.reason}
                if rec.ok:
                    T, Tf, cov = T_cam[i], rec.T_world_cam, rec.cov
                    xi = se3_log(inv_T(Tf) @ T)
                    row.update(pos_error=rec.pos_error, rot_error_deg=rec.rot_error_deg,
                               err_cam=((Tf[:3, 3] - T[:3, 3]) @ T[:3, :3]).tolist(),
                               nees=float(xi @ np.linalg.solve(cov, xi)) if cov is not None else float("nan"),
                               sigma_pos=np.sqrt(np.diag(cov)[3:]).tolist() if cov is not None else None,
                               residual_px=rec.match_info.get("final_residual_px"),
                               probes=rec.match_info.get("probes"), rival_sigmas=rec.match_info.get("rival_sigmas"),
                               **{k: rec.match_info.get(k) for k in ("inlier_fraction", "region_cost",
                                                                      "region_cost_prior", "jump_m", "rivals",
                                                                      "cov_before_rivals", "rival_offsets",
                                                                      "T_local", "local_cost_ratios")},
                               xi_true=xi.tolist(), T_fix=np.asarray(Tf).tolist(), T_true=np.asarray(T).tolist(),
                               T_region=rec.match_info.get("T_region"))
                rows.append(row)
                if overlay_dir is not None and i < 3 and scale == 1:
                    overlay_dir.mkdir(parents=True, exist_ok=True)
                    img = frame_inputs(frames[i], cam)[0]
                    sol = [(rec.T_world_cam, (0, 255, 0))] if rec.ok else []
                    draw_overlay(overlay_dir / f"lod{lod}_frame{i:02d}.png", img, vc, cam, cfg,
                                 [(priors[i], (255, 0, 0))] + sol)
            key = f"LoD{lod}@{cam.width}x{cam.height}"
            results[key] = {"summary": _summary(rows), "rows": rows}
            _print(key, results[key]["summary"])
    return results


def run_street(lods, scales, n, off_m, off_deg, overlay_dir, seed, run_cfg) -> dict:
    """The same on the tests' synthetic street (tests/_scene.py): exact LoD3 geometry, a
    shaded photo with road, texture and noise, the building mask from the true render."""
    sys.path.insert(0, str(ROOT / "tests"))
    from _scene import camera, photo, street, with_road
    from _scene import car_pose as true_pose

    from fusionloc.matching.model_edges import ModelEdgesMatcher
    from fusionloc.render import DeferredRender, VirtualCamera

    lod3 = street(True, seed=0)
    vcw = VirtualCamera(with_road(lod3))
    cfg = run_cfg.matching.model_edges
    M = ModelEdgesMatcher(cfg)
    results = {}
    for lod in lods:
        vc = VirtualCamera(lod3 if lod == 3 else street(False, seed=0))
        for scale in scales:
            cam = camera(int(616 * scale), int(514 * scale))
            rng = np.random.default_rng(seed)
            rows = []
            for i in range(n):
                T = true_pose(20.0 + 7 * i, y=-1.5 + rng.uniform(-1, 1), yaw_deg=rng.uniform(-5, 5))
                rw = vcw.render(cam, T)
                img, mask = photo(rw, seed=i), rw.hit & (rw.building >= 0)
                Tp = perturb_pose(T, rng, off_m, off_deg)
                t0, c0 = time.perf_counter(), time.process_time()
                render = DeferredRender(vc, M.render_camera(cam), Tp)
                t_render = time.perf_counter() - t0
                res = M.match(img, mask, render, vc)
                row = {"frame": i, "render": t_render, "total": time.perf_counter() - t0,
                       "cpu": time.process_time() - c0, "ok": res.T_world_cam is not None,
                       "reason": res.reason,
                       **{f"t_{k}": float(v) for k, v in res.info.get("seconds", {}).items()}}
                if res.T_world_cam is not None:
                    dp, dr = pose_error(res.T_world_cam, T)
                    xi = se3_log(inv_T(res.T_world_cam) @ T)
                    row.update(pos_error=dp, rot_error_deg=float(np.rad2deg(dr)),
                               nees=float(xi @ np.linalg.solve(res.cov, xi)))
                rows.append(row)
                if overlay_dir is not None and i < 2 and scale == 1:
                    overlay_dir.mkdir(parents=True, exist_ok=True)
                    sol = [(res.T_world_cam, (0, 255, 0))] if res.T_world_cam is not None else []
                    draw_overlay(overlay_dir / f"street_lod{lod}_frame{i:02d}.png", img, vc, cam, cfg,
                                 [(Tp, (255, 0, 0))] + sol)
            key = f"street LoD{lod}@{cam.width}x{cam.height}"
            results[key] = {"summary": _summary(rows), "rows": rows}
            _print(key, results[key]["summary"])
    return results


def _summary(rows) -> dict:
    ok = [r for r in rows if r["ok"]]
    pe = np.array([r["pos_error"] for r in ok] + [np.inf] * (len(rows) - len(ok)))
    re = np.array([r["rot_error_deg"] for r in ok] + [np.inf] * (len(rows) - len(ok)))

    def med(k):
        v = [r[k] for r in rows if k in r]
        return float(np.median(v)) if v else float("nan")

    return {
        "frames": len(rows), "failures": len(rows) - len(ok),
        "pos_error_median": float(np.median(pe)), "pos_error_p90": float(np.percentile(pe, 90, method="nearest")),
        "rot_error_median_deg": float(np.median(re)), "frac_below_0.3m": float(np.mean(pe < 0.3)),
        "err_cam_abs_median": (np.median(np.abs([r["err_cam"] for r in ok]), axis=0).tolist()
                               if ok and "err_cam" in ok[0] else None),
        "nees_mean": float(np.mean([r["nees"] for r in ok])) if ok else float("nan"),
        "nees_median": float(np.median([r["nees"] for r in ok])) if ok else float("nan"),
        "seconds_median": {k: med(k) for k in ("render", "t_image_edges", "t_region", "t_model_edges", "t_optimise",
                                               "t_rerender", "total", "cpu")},
        "reasons": sorted({r["reason"] for r in rows if not r["ok"]}),
    }


def _print(key, summ):
    s = summ["seconds_median"]
    print(f"{key}: pos median {summ['pos_error_median']:.3f} m  p90 {summ['pos_error_p90']:.3f} m  "
          f"rot median {summ['rot_error_median_deg']:.3f} deg  <0.3 m {summ['frac_below_0.3m']:.0%}  "
          f"failed {summ['failures']}/{summ['frames']}  NEES mean {summ['nees_mean']:.1f} "
          f"median {summ['nees_median']:.1f}")
    if summ.get("err_cam_abs_median"):
        print("    |error| median in the camera frame x/y/z (right/down/forward) m: "
              + " ".join(f"{e:.3f}" for e in summ["err_cam_abs_median"]))
    print(f"    seconds (median): render {s['render']:.3f}  image edges {s.get('t_image_edges', 0):.3f}  "
          f"region {s.get('t_region', 0):.3f}  "
          f"model edges {s.get('t_model_edges', 0):.3f}  optimise {s.get('t_optimise', 0):.3f}  "
          f"re-render {s.get('t_rerender', 0):.3f}  total {s['total']:.3f}  (process CPU {s['cpu']:.3f})",
          flush=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--drive", type=Path, default=None)
    ap.add_argument("--frames", type=int, default=12, help="frames to simulate / use")
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--lods", type=int, nargs="+", default=[3, 2])
    ap.add_argument("--scales", type=float, nargs="+", default=[1, 2])
    ap.add_argument("--offset-m", type=float, default=5.0)
    ap.add_argument("--offset-deg", type=float, default=5.0)
    ap.add_argument("--overlay", type=Path, default=None, help="write overlay PNGs of the first frames here")
    ap.add_argument("--cfg", type=str, default="{}", help="ModelEdgesConfig overrides as JSON")
    add_set_option(ap)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--street", action="store_true", help="use the tests' synthetic street instead of a drive")
    a = ap.parse_args(argv)
    scales = [int(s) if float(s).is_integer() else s for s in a.scales]
    try:  # --cfg's model_edges keys, then --set's settings; the method stays model_edges
        run_cfg = bench_config(a.settings, {"matching": {"model_edges": json.loads(a.cfg)}})
        run_cfg = run_cfg.model_copy(update={"run": run_cfg.run.model_copy(update={"method": "model_edges"})})
    except (ConfigError, json.JSONDecodeError) as e:
        ap.error(f"--cfg / --set: {e}")
    if a.street:
        res = run_street(a.lods, scales, a.frames, a.offset_m, a.offset_deg, a.overlay, a.seed, run_cfg)
        if a.json:
            a.json.write_text(json.dumps(res, indent=1, default=float))
        return
    with tempfile.TemporaryDirectory() as tmp:
        drive = a.drive
        if drive is None:
            from fusionloc.datasets.synthetic import simulate_drive

            drive = simulate_drive(Path(tmp) / "canyon", preset="canyon", frames=a.frames, seed=a.seed,
                                   width=616, height=514, rate_hz=1.0, workers=1)
        res = run(drive, a.lods, scales, a.offset_m,
                  a.offset_deg, a.frames, a.overlay, a.seed, run_cfg)
    if a.json:
        a.json.write_text(json.dumps(res, indent=1, default=float))


if __name__ == "__main__":
    main()
