"""Batch <= iSAM2 <= EKF, with and without one of the fusion's checks (``--off``): the smoothers' GNSS gate
(``fusion.smoothers_gate_gnss``, the default) or the map fixes' course check (``fusion.map_fix.course_check``).

    .venv/bin/python bench/smoother_order.py --runs RUN_DIR... [--off course]   # pipeline runs' cached fixes
    .venv/bin/python bench/smoother_order.py --sim 0 1 2 3 4 [--frames 120] [--off course]

``--runs``: bench/fusion.py's replay of each run (its GNSS, reference and cached map fixes) with the gate off
and on.  ``--sim``: simulated fusion inputs (fusionloc.fusion.simulate, LoD2, 2 Hz) per seed, as drawn
('clean'), with 5 % GNSS outliers ('outliers'), and with the second half of the GNSS moved 40 m (an NLOS run
claiming its usual sigma, 'nlos').  Each row: the horizontal median (m) of every estimator, check off -> on, and
how many GNSS fixes the filter refused.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

from fusion import replay  # noqa: E402

from fusionloc.fusion import FusionConfig, gnss_accepted_by_filter, run_estimator  # noqa: E402
from fusionloc.fusion.simulate import errors, simulate_drive  # noqa: E402
from fusionloc.types import GnssFix  # noqa: E402

NAMES = ("ekf", "isam2", "batch")
ON = FusionConfig()
OFF_OF = {"gnss_gate": FusionConfig(smoothers_gate_gnss=False),
          "course": FusionConfig.model_validate({"map_fix": {"course_check": {"enabled": False}}})}
OFF = OFF_OF["gnss_gate"]


def _row(label: str, off: dict, on: dict, refused: str = "") -> str:
    cells = " | ".join(f"{off[n]:.2f} → {on[n]:.2f}" for n in NAMES)
    return f"| {label} | {on['gnss']:.2f} | {cells} | {refused} |"


def runs(dirs: list[Path]) -> list[str]:
    out = []
    for d in dirs:
        off, on = replay(d, OFF), replay(d, ON)
        for lod in on:
            out.append(_row(f"{d.name} {lod}", {n: v[0] for n, v in off[lod].items()},
                            {n: v[0] for n, v in on[lod].items()}))
    return out


def _nlos(d, offset_m: float = 40.0):
    mid = d.frame_times[len(d.frame_times) // 2]
    d.gnss = [GnssFix(g.t, g.position - np.array([0.0, offset_m, 0.0]) if g.t > mid else g.position, g.sigma)
              for g in d.gnss]
    return d


def sim(seeds: list[int], frames: int) -> None:
    for seed in seeds:
        for kind in ("clean", "outliers", "nlos"):
            d = simulate_drive(frames=frames, seed=seed, lod=2, gnss_outliers=0.05 if kind == "outliers" else 0.0)
            if kind == "nlos":
                d = _nlos(d)
            med = {}
            for tag, cfg in (("off", OFF), ("on", ON)):
                med[tag] = {n: float(np.median(errors(run_estimator(
                    n, d.frame_times, d.gnss, d.map_fixes, d.T_body_cam, d.lever_arm, cfg), d.reference)["h"]))
                    for n in ("gnss", *NAMES)}
            kept = gnss_accepted_by_filter(d.frame_times, d.gnss, d.map_fixes, d.T_body_cam, d.lever_arm, ON)
            print(_row(f"sim seed {seed} {kind}", med["off"], med["on"], f"{len(d.gnss) - len(kept)}"), flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=Path, nargs="*", default=[])
    ap.add_argument("--sim", type=int, nargs="*", default=[])
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--off", choices=sorted(OFF_OF), default="gnss_gate", help="the check compared off -> on")
    a = ap.parse_args()
    global OFF
    OFF = OFF_OF[a.off]
    print("| drive | GNSS | EKF off → on | iSAM2 off → on | batch off → on | GNSS refused |")
    print("| --- | --- | --- | --- | --- | --- |")
    for line in runs(a.runs):
        print(line, flush=True)
    sim(a.sim, a.frames)


if __name__ == "__main__":
    main()
