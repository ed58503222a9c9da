"""Batch smoother cost over drive length: solve time and peak memory at 1k, 5k, 10k frames.

    .venv/bin/python bench/fusion.py [--frames 1000 5000 10000] [--solver auto|gtsam|sparse]

Simulated drive (fusionloc.fusion.simulate): 2 Hz frames, a map fix on 80 % of them, one GNSS fix per
frame 0.1 s after it (so the graph has two states per frame; ``--gnss-offset 0``: one).  Peak memory:
tracemalloc's peak of the solve (Python + numpy allocations) and the process's max RSS (includes GTSAM's
C++ heap and the simulation)."""

from __future__ import annotations

import argparse
import resource
import time
import tracemalloc

import numpy as np

from fusionloc.fusion import FusionConfig, run_estimator
from fusionloc.fusion.simulate import errors, simulate_drive


def bench(frames: int, solver: str, gnss_offset: float = 0.1) -> dict:
    d = simulate_drive(frames=frames, seed=0, lod=2, gnss_time_offset=gnss_offset)
    cfg = FusionConfig(lm={"solver": solver})
    tracemalloc.start()
    t0, c0 = time.perf_counter(), time.process_time()
    tr = run_estimator("batch", d.frame_times, d.gnss, d.map_fixes, d.T_body_cam, d.lever_arm, cfg)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    e = errors(tr, d.reference)
    return {"frames": frames, "states": frames * (2 if gnss_offset else 1), "wall_s": wall, "cpu_s": cpu,
            "peak_traced_mb": peak / 2**20,
            "max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "h_median_m": float(np.median(e["h"])), "nees6": float(np.mean(e["nees6"]))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, nargs="+", default=[1000, 5000, 10000])
    ap.add_argument("--solver", default="auto", choices=["auto", "gtsam", "sparse"])
    ap.add_argument("--gnss-offset", type=float, default=0.1,
                    help="GNSS fix time after each frame (s); 0 = GNSS on the frame times (one state per frame)")
    a = ap.parse_args()
    print(f"{'frames':>7} {'states':>7} {'wall s':>8} {'cpu s':>8} {'traced MB':>10} {'maxRSS MB':>10} "
          f"{'h_med m':>8} {'NEES6':>6}")
    for n in a.frames:
        r = bench(n, a.solver, a.gnss_offset)
        print(f"{r['frames']:7d} {r['states']:7d} {r['wall_s']:8.2f} {r['cpu_s']:8.2f} {r['peak_traced_mb']:10.1f} "
              f"{r['max_rss_mb']:10.1f} {r['h_median_m']:8.3f} {r['nees6']:6.2f}", flush=True)


if __name__ == "__main__":
    main()
