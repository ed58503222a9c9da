"""The causal iterated EKF's cost a frame, and its output against a saved reference.

    .venv/bin/python bench/ekf.py [--frames 1000 10000] [--save out/ekf_ref] [--check out/ekf_ref]
    .venv/bin/python bench/ekf.py --frames 1000 --profile 25
    .venv/bin/python bench/ekf.py --frames 1000 --repeat 5

On the simulated drive of bench/fusion.py (2 Hz frames, map fixes on 80 % of them, a GNSS fix 0.1 s after
each frame: two states a frame), ``run_ekf`` over the prepared timeline (the measurements and the timeline
are built outside the timing).  ``--save DIR`` writes every state (T, v, w), the 6x6 pose covariances and
the times of the refused measurements; ``--check DIR`` compares against them: the largest absolute
difference of each, and whether the refusals are the same.  ``--profile N``: cProfile's top N by own
time.  ``--repeat N``: the least CPU time of N runs (the machine's other load only ever adds).
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import time
from pathlib import Path

import numpy as np

from fusionloc.fusion import FusionConfig
from fusionloc.fusion.common import build_measurements, timeline_for
from fusionloc.fusion.ekf import run_ekf
from fusionloc.fusion.simulate import simulate_drive


def _timeline(frames: int, cfg: FusionConfig):
    d = simulate_drive(frames=frames, seed=0, lod=2, gnss_time_offset=0.1)
    meas = build_measurements(d.gnss, [f for f in d.map_fixes if f.ok], d.T_body_cam, d.lever_arm, cfg,
                              cfg.map_fix.corroboration.ekf_lookahead_s)
    return timeline_for(np.asarray(d.frame_times, float), meas, cfg)


def _arrays(states, cov, refused) -> dict[str, np.ndarray]:
    return {"T": np.array([s.T for s in states]), "v": np.array([s.v for s in states]),
            "w": np.array([s.w for s in states]), "cov": np.asarray(cov),
            "refused": np.array([f"{m.kind} {m.t!r}" for m in refused], str)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, nargs="+", default=[1000, 10000])
    ap.add_argument("--save", type=Path, help="write the outputs here (one .npz per length)")
    ap.add_argument("--check", type=Path, help="compare the outputs with those saved here")
    ap.add_argument("--profile", type=int, default=0, help="print cProfile's top N (own time)")
    ap.add_argument("--repeat", type=int, default=1, help="report the least CPU time of this many runs")
    args = ap.parse_args()
    cfg = FusionConfig()
    for n in args.frames:
        tl = _timeline(n, cfg)
        prof = cProfile.Profile() if args.profile else None
        cpu = np.inf
        for _ in range(max(args.repeat, 1)):
            refused: list = []
            t0 = time.process_time()
            if prof:
                prof.enable()
            states, cov = run_ekf(tl, cfg, refused)
            if prof:
                prof.disable()
            cpu = min(cpu, time.process_time() - t0)
        print(f"{n} frames, {len(tl.times)} states: {cpu:.2f} s CPU, {1e3 * cpu / n:.3f} ms a frame, "
              f"{len(refused)} refused")
        out = _arrays(states, cov, refused)
        if args.save:
            args.save.mkdir(parents=True, exist_ok=True)
            np.savez(args.save / f"ekf_{n}.npz", **out)
        if args.check:
            ref = np.load(args.check / f"ekf_{n}.npz")
            diffs = {k: float(np.max(np.abs(out[k] - ref[k]))) if out[k].shape == ref[k].shape else np.inf
                     for k in ("T", "v", "w", "cov")}
            same = out["refused"].shape == ref["refused"].shape and np.array_equal(out["refused"], ref["refused"])
            print("  max |difference| to the reference: "
                  + ", ".join(f"{k} {v:.3g}" for k, v in diffs.items()) + f"; same refusals: {same}")
        if prof:
            pstats.Stats(prof).sort_stats("tottime").print_stats(args.profile)


if __name__ == "__main__":
    main()
