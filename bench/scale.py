"""Scale figures in one run: Dask workers, the batch smoother's growth, city tiles, the virtual camera.

    .venv/bin/python bench/scale.py [--parts workers batch tiles render] [--json FILE]
        [--frames 16 --width 320 --height 256] [--workers 1 2] [--repeat 3]
        [--batch-frames 1000 10000 100000] [--batch-timeout 900] [--batch-solver auto]
        [--batch-no-gnss-screen]

``batch``: bench/fusion.py's simulated drive (two states a frame) through ``run_estimator("batch")`` at each
size in a fresh process: ``batch_s`` (wall, from the records to the trajectory: the map-fix check, the
smoother and its variance-components re-solve), ``batch_cpu_s`` and ``batch_rss_mb`` (the process's peak
RSS, the simulation included) and ``batch_load`` (the load average before and after); a size that runs past
--batch-timeout is recorded as null with the reason.
``tiles``: bench/tiles.py's tiled grid city, the 5 km drive's corridor: ``tiles_load_s`` and ``tiles_rss_mb``
(CityGML and CityJSON).  ``render``: bench/render.py on Route 3 (needs ../shared): ``render_ratio_to_open3d``
per resolution.  ``workers``: as follows.

Workers:

A canyon drive is simulated into a temporary folder (or --drive DIR is used) and run with ``run.prior =
"offline"`` through ``fusionloc.distributed`` on a LocalCluster of N worker processes (one thread each),
LoD 2, the GNSS estimator only, so the figure is the frames' localisation (the chunks) plus the drive's
short final pass.  The cluster is started, and its workers have imported the pipeline, before the clock;
the time is from the drive's submission to its metrics, the fastest of --repeat runs per worker count.
Every run has a fresh run folder (no cache is shared).  The JSON holds ``frames_per_s`` per worker count,
their ratio, the workers' CPU seconds a frame (``cpu_s_per_frame``, summed over the workers), the metrics'
largest difference between worker counts, the load average (``os.getloadavg``) before and after, and the
cores: on a shared machine the ratio is bounded by the cores the other load leaves free, so rerun it on
idle cores to see the scaling itself.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _max_metric_difference(a: dict, b: dict) -> float:
    diffs = [abs(a[lod][est][k] - b[lod][est][k]) for lod in a for est in a[lod] for k in a[lod][est]
             if isinstance(a[lod][est][k], float) and isinstance(b[lod][est].get(k), float)]
    return max(diffs, default=0.0)


def _worker_usage() -> tuple[float, int, str | None, int]:
    """(CPU seconds of this process, its threads, its OMP_NUM_THREADS, OpenCV's threads): run on each worker."""
    import cv2

    return (time.process_time(), len(os.listdir("/proc/self/task")), os.environ.get("OMP_NUM_THREADS"),
            cv2.getNumThreads())


def _import_the_pipeline() -> None:
    """Run on each worker before the clock: a worker's first task would otherwise pay the imports (open3d,
    GTSAM, OpenCV), a cost a long drive pays once per worker, not per frame."""
    import fusionloc.pipeline  # noqa: F401
    import fusionloc.render  # noqa: F401


def _offline_config(drive: Path, out: Path):
    from fusionloc.config import load_config

    return load_config(None, {"drive": {"path": str(drive)},
                              "run": {"prior": "offline", "lods": [2], "estimators": ["gnss"], "out": str(out)},
                              "rerun": {"save": False}, "report": {"enabled": False}})


def fixed_costs(drive: Path, out: Path) -> dict:
    """Seconds of what a run pays apart from its frames, in this process: a chunk's setup (the drive read,
    the offline prior, the corridor mesh and its scene) and the final pass over a run folder whose frames are
    all cached (the fusion); ``out`` holds a finished run of the drive."""
    from fusionloc.pipeline import load_run_mesh, prepare_inputs, run_pipeline
    from fusionloc.prior import make_prior
    from fusionloc.render import VirtualCamera

    cfg = _offline_config(drive, out)
    load_run_mesh(prepare_inputs(cfg, progress=False).drive, 2, cfg)  # the imports, which a worker pays once
    t0 = time.perf_counter()
    inputs = prepare_inputs(cfg, progress=False)
    t1 = time.perf_counter()
    make_prior(inputs.gnss, inputs.drive.T_body_cam, inputs.drive.lever_arm, cfg, 2, inputs.times)
    t2 = time.perf_counter()
    VirtualCamera(load_run_mesh(inputs.drive, 2, cfg))
    t3 = time.perf_counter()
    run_dir = next(p.parent for p in sorted(out.rglob("config.toml")) if "drives" not in p.parts)
    run_pipeline(cfg, run_dir=run_dir, progress=False)
    t4 = time.perf_counter()
    return {"read_drive_s": t1 - t0, "offline_prior_s": t2 - t1, "mesh_and_scene_s": t3 - t2,
            "final_pass_s": t4 - t3}


def _one_run(drive: Path, out: Path, n: int) -> tuple[float, int, dict, dict]:
    """Seconds from the drive's submission to its metrics on a fresh LocalCluster of n workers, and the
    workers' CPU seconds, threads and OMP_NUM_THREADS over the run."""
    from distributed import wait

    from fusionloc.distributed import choose_run_dir, dask_client, submit_drive

    cfg = _offline_config(drive, out)
    run_dir = choose_run_dir(cfg, resume=False)
    with dask_client(workers=n) as client:
        client.wait_for_workers(n)
        client.run(_import_the_pipeline)
        before = client.run(_worker_usage)
        t0 = time.perf_counter()
        fut = submit_drive(client, cfg, run_dir)
        wait(fut)
        res = fut.result()
        wall = time.perf_counter() - t0
        after = client.run(_worker_usage)
        usage = {"cpu_s": sum(after[w][0] - before[w][0] for w in after),
                 "threads": max(a[1] for a in after.values()), "omp_num_threads": next(iter(after.values()))[2],
                 "cv2_threads": next(iter(after.values()))[3]}
        return wall, res.frames, res.metrics, usage


def worker_figures(drive: Path, out: Path, worker_counts: list[int], repeat: int) -> dict:
    """frames_per_s of the offline drive on each worker count (the fastest of ``repeat`` runs, the counts
    taking turns so that a change in the other load hits them alike), and how far their metrics differ."""
    fps, seconds, metrics, all_seconds = {}, {}, {}, {n: [] for n in worker_counts}
    cpu, usage = {n: [] for n in worker_counts}, {}
    for r in range(repeat):
        for n in worker_counts:
            s, frames, metrics[n], usage[n] = _one_run(drive, out / f"workers{n}_{r}", n)
            all_seconds[n].append(s)
            cpu[n].append(usage[n]["cpu_s"])
            print(f"{n} worker(s): {frames} frames in {s:.1f} s = {frames / s:.2f} frames/s, "
                  f"{usage[n]['cpu_s'] / frames:.2f} CPU s a frame, {usage[n]['threads']} threads a worker "
                  f"(load {os.getloadavg()[0]:.1f})", flush=True)
    for n in worker_counts:
        seconds[n] = min(all_seconds[n])
        fps[n] = frames / seconds[n]
    first = worker_counts[0]
    fixed = fixed_costs(drive, out / f"workers{first}_0")
    print("fixed costs (s): " + ", ".join(f"{k} {v:.2f}" for k, v in fixed.items()), flush=True)
    return {"fixed_costs_s": fixed, "frames_per_s": {str(n): fps[n] for n in worker_counts},
            "seconds": {str(n): seconds[n] for n in worker_counts},
            "all_seconds": {str(n): all_seconds[n] for n in worker_counts},
            "speedup": {str(n): fps[n] / fps[first] for n in worker_counts},
            # CPU seconds a frame summed over the workers: what the scaling costs in work, whatever the load
            "cpu_s_per_frame": {str(n): min(cpu[n]) / frames for n in worker_counts},
            "worker_threads": {str(n): usage[n]["threads"] for n in worker_counts},
            "worker_omp_num_threads": {str(n): usage[n]["omp_num_threads"] for n in worker_counts},
            "worker_cv2_threads": {str(n): usage[n]["cv2_threads"] for n in worker_counts},
            "metrics_max_difference": max(_max_metric_difference(metrics[n], metrics[first])
                                          for n in worker_counts)}


_BATCH_CHILD = """
import json, runpy, sys
bench = runpy.run_path(sys.argv[1])["bench"]
print(json.dumps(bench(int(sys.argv[2]), sys.argv[3], traced=False, gate_gnss=sys.argv[4] == "1")))
"""


def _python(args: list[str], timeout: float) -> tuple[dict | None, str]:
    """Run this interpreter on args; (its last stdout line as JSON, '') or (None, why)."""
    import subprocess

    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    try:
        r = subprocess.run([sys.executable, *args], capture_output=True, text=True, env=env, cwd=ROOT,
                           timeout=timeout)
    except subprocess.TimeoutExpired:
        return None, f"ran past {timeout:g} s"
    if r.returncode:
        return None, (r.stderr.strip().splitlines() or [f"exit {r.returncode}"])[-1]
    return r.stdout, ""


def batch_figures(sizes: list[int], timeout: float, solver: str = "auto", gate_gnss: bool = True) -> dict:
    """batch_s (wall), batch_cpu_s and batch_rss_mb per drive length, each in a fresh process (so the RSS is
    that size's), with the solver ``fusion.lm.solver`` picks; ``gate_gnss``: fusion.smoothers_gate_gnss."""
    out: dict = {"batch_s": {}, "batch_cpu_s": {}, "batch_rss_mb": {}, "batch_h_median_m": {}, "batch_nees6": {},
                 "batch_solver": solver, "batch_gate_gnss": gate_gnss, "batch_notes": {}, "batch_load": {}}
    for n in sizes:
        load_before = os.getloadavg()[0]
        text, why = _python(["-c", _BATCH_CHILD, str(ROOT / "bench" / "fusion.py"), str(n), solver,
                                 "1" if gate_gnss else "0"], timeout)
        r = json.loads(text.strip().splitlines()[-1]) if text else None
        for key, field in (("batch_s", "wall_s"), ("batch_cpu_s", "cpu_s"), ("batch_rss_mb", "max_rss_mb"),
                           ("batch_h_median_m", "h_median_m"), ("batch_nees6", "nees6")):
            out[key][str(n)] = None if r is None else r[field]
        if why:
            out["batch_notes"][str(n)] = why
        # the 1-minute load average before and after the size: on shared cores it says how loaded the run was
        out["batch_load"][str(n)] = [load_before, os.getloadavg()[0]]
        print(f"batch {n} frames: {out['batch_s'][str(n)]} s, {out['batch_cpu_s'][str(n)]} CPU s, "
              f"{out['batch_rss_mb'][str(n)]} MB (load {load_before:.1f} to {os.getloadavg()[0]:.1f}) {why}",
              flush=True)
    return out


def tiles_figures(tmp: Path, timeout: float) -> dict:
    """The 5 km drive's corridor load from bench/tiles.py's city (CityGML and CityJSON tiles)."""
    path = tmp / "tiles.json"
    _, why = _python([str(ROOT / "bench" / "tiles.py"), "--out", str(tmp / "city"), "--json", str(path)], timeout)
    if why:
        return {"tiles_load_s": None, "tiles_rss_mb": None, "tiles_notes": why}
    runs = [r for r in json.loads(path.read_text())["runs"] if r["mode"] == "corridor" and r["length_m"] == 5000.0]
    return {"tiles_load_s": {r["format"]: r["load_s"] for r in runs},
            "tiles_rss_mb": {r["format"]: r["load_peak_mb"] for r in runs},
            "tiles_loaded": {r["format"]: r["tiles"] for r in runs}}


def render_figures(timeout: float) -> dict:
    """Our render's speed as a share of open3d's bare cast on the same rays (bench/render.py, Route 3)."""
    text, why = _python([str(ROOT / "bench" / "render.py"), "--json"], timeout)
    if why:
        return {"render_ratio_to_open3d": None, "render_notes": why}
    res = json.loads(text)
    return {"render_ratio_to_open3d": {f"{r['width']}x{r['height']}": r["render_ratio_to_open3d"]
                                       for r in res["render"]},
            "render_all_fields_ratio_to_open3d": {f"{r['width']}x{r['height']}":
                                                  r["open3d_cast_s"] / r["render_all_fields_s"]
                                                  for r in res["render"]}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--parts", nargs="+", default=["workers", "batch", "tiles", "render"],
                    choices=["workers", "batch", "tiles", "render"])
    ap.add_argument("--batch-frames", type=int, nargs="+", default=[1000, 10000, 100000])
    ap.add_argument("--batch-timeout", type=float, default=900.0, help="seconds per batch size")
    ap.add_argument("--batch-solver", default="auto", choices=["auto", "gtsam", "compiled", "sparse"],
                    help="fusion.lm.solver of the batch figures")
    ap.add_argument("--batch-no-gnss-screen", action="store_true",
                    help="fusion.smoothers_gate_gnss = false: the batch alone, without the filter's GNSS screen")
    ap.add_argument("--drive", type=Path, help="a drive folder (default: simulate a canyon drive)")
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=256)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--repeat", type=int, default=3, help="runs per worker count; the fastest counts")
    ap.add_argument("--json", type=Path, help="write the figures to this file")
    args = ap.parse_args()

    load_before = os.getloadavg()
    out: dict = {}
    with tempfile.TemporaryDirectory(prefix="fusionloc_scale_") as tmp:
        if "render" in args.parts:
            out.update(render_figures(600.0))
        if "tiles" in args.parts:
            out.update(tiles_figures(Path(tmp), 1800.0))
        if "batch" in args.parts:
            out.update(batch_figures(args.batch_frames, args.batch_timeout, args.batch_solver,
                                     not args.batch_no_gnss_screen))
        if "workers" in args.parts:
            drive = args.drive
            if drive is None:
                from fusionloc.datasets.synthetic import simulate_drive

                drive = Path(tmp) / "drive"
                simulate_drive(drive, preset="canyon", frames=args.frames, seed=args.seed, width=args.width,
                               height=args.height, rate_hz=2.0)
            out["workers"] = worker_figures(drive, Path(tmp) / "runs", args.workers, args.repeat)
            out["frames_per_s"] = out["workers"]["frames_per_s"]
        out["machine"] = {"cpu_count": os.cpu_count(), "loadavg_before": load_before,
                          "loadavg_after": os.getloadavg(), "frames": args.frames,
                          "image": [args.width, args.height]}
    print(json.dumps(out, indent=2))
    if args.json:
        args.json.write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
