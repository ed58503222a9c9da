"""Batch <= iSAM2 <= EKF, with and without one of the fusion's checks (``--off``): the smoothers' GNSS gate
(``fusion.smoothers_gate_gnss``, the default) or the map fixes' course check (``fusion.map_fix.course_check``).

    .venv/bin/python bench/smoother_order.py --runs RUN_DIR... [--off course]   # pipeline runs' cached fixes
    .venv/bin/python bench/smoother_order.py --sim 0 1 2 3 4 [--frames 120] [--off course]
    .venv/bin/python bench/smoother_order.py --honest 30 --runs RUN_DIR...        # the fixes made honest

``--runs``: bench/fusion.py's replay of each run (its GNSS, reference and cached map fixes) with the gate off
and on.  ``--sim``: simulated fusion inputs (fusionloc.fusion.simulate, LoD2, 2 Hz) per seed, as drawn
('clean'), with 5 % GNSS outliers ('outliers'), and with the second half of the GNSS moved 40 m (an NLOS run
claiming its usual sigma, 'nlos').  Each row: the horizontal median (m) of every estimator, check off -> on, and
how many GNSS fixes the filter refused.  ``--honest N``: each run's estimators on its own fixes, on its GNSS
less the fixes before the first map fix (where the causal iSAM2 starts), on its fixes less their along-street
error, and on N sets of fixes drawn around the reference from each fix's own stated covariance (what the
fusion's model assumes): is the order a property of one drive, or of the smoothers?
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

from fusion import replay, replay_inputs  # noqa: E402

from fusionloc.fusion import FusionConfig, gnss_accepted_by_filter, run_estimator  # noqa: E402
from fusionloc.fusion.simulate import errors, simulate_drive  # noqa: E402
from fusionloc.geometry import se3_exp  # noqa: E402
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


def _h_medians(drive, gnss, ref, fixes) -> dict:
    return {n: float(np.median(errors(run_estimator(n, ref.t, gnss, fixes, drive.T_body_cam, drive.lever_arm, ON),
                                      ref)["h"])) for n in ("gnss", *NAMES)}


def _reference_body(ref, t: float) -> np.ndarray:
    """The reference body pose at a fix's time (the fixes are at the reference's frame times)."""
    return ref.poses[int(np.argmin(np.abs(ref.t - t)))]


def honest_fixes(fixes, ref, T_body_cam, rng):
    """Each fix moved to the reference camera pose, then off it by a draw from its own covariance
    (T_true = T_fix Exp(xi), xi ~ N(0, cov): the convention of fusionloc.types)."""
    out = []
    for f in fixes:
        xi = rng.multivariate_normal(np.zeros(6), f.cov)
        out.append(dataclasses.replace(f, T_world_cam=_reference_body(ref, f.t) @ T_body_cam @ se3_exp(-xi)))
    return out


def without_along_error(fixes, ref, T_body_cam):
    """Each fix's position error less its part along the reference body's horizontal heading."""
    out = []
    for f in fixes:
        T_body = _reference_body(ref, f.t)
        fwd = np.r_[T_body[:2, 0], 0.0] / np.linalg.norm(T_body[:2, 0])
        e = f.T_world_cam[:3, 3] - (T_body @ T_body_cam)[:3, 3]
        T = f.T_world_cam.copy()
        T[:3, 3] -= (e @ fwd) * fwd
        out.append(dataclasses.replace(f, T_world_cam=T))
    return out


def _honest_row(drive: str, label: str, m: dict, tail: str = " | | ") -> None:
    print(f"| {drive} | {label} | {m['gnss']:.2f} | {m['ekf']:.2f} | {m['isam2']:.2f} | {m['batch']:.2f} | {tail} |",
          flush=True)


def honest(dirs: list[Path], draws: int) -> None:
    print("| drive | fixes | GNSS | EKF | iSAM2 | batch | batch <= iSAM2 | iSAM2 <= EKF | batch - iSAM2 m: quartiles |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for d in dirs:
        drive, gnss, ref, fixes_by_lod = replay_inputs(d)
        for lod, fixes in fixes_by_lod.items():
            name = f"{d.name} {lod}"
            _honest_row(name, "as run", _h_medians(drive, gnss, ref, fixes))
            if fixes:
                late = [g for g in gnss if g.t >= min(f.t for f in fixes) - 1e-6]
                _honest_row(name, "as run, GNSS from the first map fix on", _h_medians(drive, late, ref, fixes))
                _honest_row(name, "as run less their along-street error",
                            _h_medians(drive, gnss, ref, without_along_error(fixes, ref, drive.T_body_cam)))
            rng = np.random.default_rng(0)
            rows = [_h_medians(drive, gnss, ref, honest_fixes(fixes, ref, drive.T_body_cam, rng))
                    for _ in range(draws)]
            mean = {n: float(np.mean([r[n] for r in rows])) for n in rows[0]}
            diff = np.array([r["batch"] - r["isam2"] for r in rows])
            q = " / ".join(f"{v:+.3f}" for v in np.percentile(diff, [25, 50, 75]))
            ordered = sum(r["isam2"] <= r["ekf"] for r in rows)
            _honest_row(name, f"drawn from their covariance, mean of {draws}", mean,
                        f"{int(np.sum(diff <= 0))} of {draws} | {ordered} of {draws} | {q}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=Path, nargs="*", default=[])
    ap.add_argument("--sim", type=int, nargs="*", default=[])
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--off", choices=sorted(OFF_OF), default="gnss_gate", help="the check compared off -> on")
    ap.add_argument("--honest", type=int, default=0, metavar="N",
                    help="with --runs: the order on the fixes as run and on N draws of honest fixes")
    a = ap.parse_args()
    if a.honest:
        honest(a.runs, a.honest)
        return
    global OFF
    OFF = OFF_OF[a.off]
    print("| drive | GNSS | EKF off → on | iSAM2 off → on | batch off → on | GNSS refused |")
    print("| --- | --- | --- | --- | --- | --- |")
    for line in runs(a.runs):
        print(line, flush=True)
    sim(a.sim, a.frames)


if __name__ == "__main__":
    main()
