"""Scale figures: frames localised per second on 1 and 2 Dask workers (an offline-prior drive in chunks).

    .venv/bin/python bench/scale.py [--frames 16 --width 320 --height 256] [--workers 1 2] [--repeat 3]
                                    [--json FILE]

A canyon drive is simulated into a temporary folder (or --drive DIR is used) and run with ``run.prior =
"offline"`` through ``fusionloc.distributed`` on a LocalCluster of N worker processes (one thread each),
LoD 2, the GNSS estimator only, so the figure is the frames' localisation (the chunks) plus the drive's
short final pass.  The cluster is started before the clock; the time is from the drive's submission to its
metrics, the fastest of --repeat runs per worker count.  Every run has a fresh run folder (no cache is
shared).  The JSON holds
``frames_per_s`` per worker count, their ratio, the metrics' largest difference between worker counts, the
load average (``os.getloadavg``) before and after, and the cores: on a shared machine the ratio is bounded
by the cores the other load leaves free, so rerun it on idle cores to see the scaling itself.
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


def _one_run(drive: Path, out: Path, n: int) -> tuple[float, int, dict]:
    """Seconds from the drive's submission to its metrics on a fresh LocalCluster of n workers."""
    from distributed import wait

    from fusionloc.config import load_config
    from fusionloc.distributed import choose_run_dir, dask_client, submit_drive

    cfg = load_config(None, {"drive": {"path": str(drive)},
                             "run": {"prior": "offline", "lods": [2], "estimators": ["gnss"], "out": str(out)},
                             "rerun": {"save": False}, "report": {"enabled": False}})
    run_dir = choose_run_dir(cfg, resume=False)
    with dask_client(workers=n) as client:
        client.wait_for_workers(n)
        t0 = time.perf_counter()
        fut = submit_drive(client, cfg, run_dir)
        wait(fut)
        res = fut.result()
        return time.perf_counter() - t0, res.frames, res.metrics


def worker_figures(drive: Path, out: Path, worker_counts: list[int], repeat: int) -> dict:
    """frames_per_s of the offline drive on each worker count (the fastest of ``repeat`` runs, the counts
    taking turns so that a change in the other load hits them alike), and how far their metrics differ."""
    fps, seconds, metrics, all_seconds = {}, {}, {}, {n: [] for n in worker_counts}
    for r in range(repeat):
        for n in worker_counts:
            s, frames, metrics[n] = _one_run(drive, out / f"workers{n}_{r}", n)
            all_seconds[n].append(s)
            print(f"{n} worker(s): {frames} frames in {s:.1f} s = {frames / s:.2f} frames/s "
                  f"(load {os.getloadavg()[0]:.1f})", flush=True)
    for n in worker_counts:
        seconds[n] = min(all_seconds[n])
        fps[n] = frames / seconds[n]
    first = worker_counts[0]
    return {"frames_per_s": {str(n): fps[n] for n in worker_counts},
            "seconds": {str(n): seconds[n] for n in worker_counts},
            "all_seconds": {str(n): all_seconds[n] for n in worker_counts},
            "speedup": {str(n): fps[n] / fps[first] for n in worker_counts},
            "metrics_max_difference": max(_max_metric_difference(metrics[n], metrics[first])
                                          for n in worker_counts)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--drive", type=Path, help="a drive folder (default: simulate a canyon drive)")
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=256)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--repeat", type=int, default=3, help="runs per worker count; the fastest counts")
    ap.add_argument("--json", type=Path, help="write the figures to this file")
    args = ap.parse_args()

    with tempfile.TemporaryDirectory(prefix="fusionloc_scale_") as tmp:
        drive = args.drive
        if drive is None:
            from fusionloc.datasets.synthetic import simulate_drive

            drive = Path(tmp) / "drive"
            simulate_drive(drive, preset="canyon", frames=args.frames, seed=args.seed, width=args.width,
                           height=args.height, rate_hz=2.0)
        load_before = os.getloadavg()
        out = {"workers": worker_figures(drive, Path(tmp) / "runs", args.workers, args.repeat)}
        out["machine"] = {"cpu_count": os.cpu_count(), "loadavg_before": load_before,
                          "loadavg_after": os.getloadavg(), "frames": args.frames,
                          "image": [args.width, args.height]}
        out["frames_per_s"] = out["workers"]["frames_per_s"]
    print(json.dumps(out, indent=2))
    if args.json:
        args.json.write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
