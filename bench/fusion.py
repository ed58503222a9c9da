"""Batch smoother cost over drive length: solve time and peak memory at 1k, 5k, 10k frames.

    .venv/bin/python bench/fusion.py [--frames 1000 5000 10000] [--solver auto|gtsam|sparse]
    .venv/bin/python bench/fusion.py --replay RUN_DIR... [--fusion JSON]
    .venv/bin/python bench/fusion.py --factor-cost 20000
    .venv/bin/python bench/fusion.py --frames 300 --compare sparse compiled gtsam
    .venv/bin/python bench/fusion.py --phases 10000
    .venv/bin/python bench/fusion.py --isam2 300 1000
    .venv/bin/python bench/fusion.py --frames 1000 --seed 4 --outliers 0.05 --no-traced --save-trajectory DIR
    .venv/bin/python bench/fusion.py --frames 1000 --seed 4 --outliers 0.05 --no-traced --against DIR

``--factor-cost N``: one linearisation of N motion factors, our Python CustomFactor against GTSAM's
compiled ConstantVelocityFactor (NavState) and BetweenFactorPose3 on the same chain: what moving the hot
path onto compiled factors would gain per Gauss-Newton step.

``--isam2 N...``: iSAM2 on Python custom factors (with the GNSS bias chain, the default, and without it)
against iSAM2 on the compiled factors (``isam2.solver = "compiled"``, white GNSS), the compiled batch beside
them, on one simulated drive of each length: CPU seconds, h median, NEES.

``--replay``: the estimators again on the map fixes a pipeline run cached (``lodN/cache/*.json``), with its
GNSS (gnss.csv) and reference (reference.tum), so a fusion change is measured on a real frontend's fixes in
seconds; ``--fusion`` overrides FusionConfig fields (JSON, e.g. '{"lm": {"variance_components": 0}}').

Simulated drive (fusionloc.fusion.simulate): 2 Hz frames, a map fix on 80 % of them, one GNSS fix per
frame 0.1 s after it (so the graph has two states per frame; ``--gnss-offset 0``: one).  Peak memory:
tracemalloc's peak of the solve (Python + numpy allocations) and the process's max RSS (includes GTSAM's
C++ heap and the simulation)."""

from __future__ import annotations

import argparse
import json
import resource
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

from fusionloc.fusion import FusionConfig, run_estimator
from fusionloc.fusion.simulate import errors, simulate_drive


def bench(frames: int, solver: str, gnss_offset: float = 0.1, traced: bool = True, gate_gnss: bool = True,
          seed: int = 0, outliers: float = 0.0, trajectory_out: Path | None = None) -> dict:
    """``gate_gnss``: fusion.smoothers_gate_gnss (with it, the batch runs the causal filter first);
    ``outliers``: the share of outliers in both sensors; ``trajectory_out``: the poses and covariances go
    there (.npz)."""
    d = simulate_drive(frames=frames, seed=seed, lod=2, gnss_time_offset=gnss_offset, gnss_outliers=outliers,
                       fix_outliers=outliers)
    cfg = FusionConfig(lm={"solver": solver}, smoothers_gate_gnss=gate_gnss)
    t0, c0 = time.perf_counter(), time.process_time()
    tr = run_estimator("batch", d.frame_times, d.gnss, d.map_fixes, d.T_body_cam, d.lever_arm, cfg)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    peak = None
    if traced:  # memory in a second solve: tracemalloc slows Python down several times, so it must not be timed
        tracemalloc.start()
        run_estimator("batch", d.frame_times, d.gnss, d.map_fixes, d.T_body_cam, d.lever_arm, cfg)
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
    e = errors(tr, d.reference)
    if trajectory_out is not None:
        np.savez(trajectory_out, poses=tr.poses, cov=tr.cov)
    return {"frames": frames, "states": frames * (2 if gnss_offset else 1), "wall_s": wall, "cpu_s": cpu,
            "peak_traced_mb": None if peak is None else peak / 2**20,
            "max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "h_median_m": float(np.median(e["h"])), "nees6": float(np.mean(e["nees6"]))}


def compare_solvers(frames: int, solvers: list[str], seed: int = 0) -> list[dict]:
    """Each batch solver on the same simulated drive: accuracy against the truth, CPU seconds, and the
    largest and median position difference of each to the first."""
    d = simulate_drive(frames=frames, seed=seed, lod=2, gnss_time_offset=0.1)
    rows, first = [], None
    for solver in solvers:
        c0 = time.process_time()
        tr = run_estimator("batch", d.frame_times, d.gnss, d.map_fixes, d.T_body_cam, d.lever_arm,
                           FusionConfig(lm={"solver": solver}))
        cpu = time.process_time() - c0
        e = errors(tr, d.reference)
        first = tr if first is None else first
        dp = np.linalg.norm(tr.poses[:, :3, 3] - first.poses[:, :3, 3], axis=1)
        rows.append({"solver": solver, "cpu_s": cpu, "h_median_m": float(np.median(e["h"])),
                     "h_p95_m": float(np.percentile(e["h"], 95)), "rot_median_deg": float(np.median(e["rot_deg"])),
                     "nees6": float(np.mean(e["nees6"])), "to_first_median_m": float(np.median(dp)),
                     "to_first_max_m": float(dp.max())})
    return rows


ISAM2_VARIANTS = [("isam2 custom", "isam2", {}),
                  ("isam2 custom white", "isam2", {"gnss": {"bias": {"estimators": ["batch"]}}}),
                  ("isam2 compiled", "isam2", {"isam2": {"solver": "compiled"}}),
                  ("batch compiled", "batch", {"lm": {"solver": "compiled"}})]


def compare_isam2(frames: int, seed: int = 0) -> list[dict]:
    """The ISAM2_VARIANTS on one simulated drive: CPU seconds, h median and the 6-dof NEES."""
    d = simulate_drive(frames=frames, seed=seed, lod=2, gnss_time_offset=0.1)
    rows = []
    for label, estimator, fields in ISAM2_VARIANTS:
        c0 = time.process_time()
        tr = run_estimator(estimator, d.frame_times, d.gnss, d.map_fixes, d.T_body_cam, d.lever_arm,
                           FusionConfig.model_validate(fields))
        cpu = time.process_time() - c0
        e = errors(tr, d.reference)
        rows.append({"variant": label, "cpu_s": cpu, "h_median_m": float(np.median(e["h"])),
                     "nees6": float(np.mean(e["nees6"]))})
    return rows


def phases(frames: int) -> dict:
    """CPU seconds of each phase of one ``run_estimator("batch")`` with the compiled solver (the functions
    timed where they are called), summed per phase; each call is also printed as it ends, with the process's
    peak RSS then and, for the solves, their Levenberg-Marquardt iterations."""
    import fusionloc.fusion as fusion
    import fusionloc.fusion.compiled as compiled
    import fusionloc.fusion.screening as screening

    d = simulate_drive(frames=frames, seed=0, lod=2, gnss_time_offset=0.1)
    out: dict[str, float] = {}

    def rss_mb() -> float:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

    def timed(owner, name, label, note=None):
        f = getattr(owner, name)

        def wrapper(*args, **kwargs):
            c0 = time.process_time()
            r = f(*args, **kwargs)
            sec = time.process_time() - c0
            out[label] = out.get(label, 0.0) + sec
            print(f"  {label:<32} {sec:9.2f}  max RSS {rss_mb():6.0f} MB {note(r) if note else ''}", flush=True)
            return r
        setattr(owner, name, wrapper)

    def iters(r):
        return f"iterations {r[1]}"

    for owner, name, label, note in [
            (fusion, "gnss_accepted_by_filter", "GNSS screen (all of it)", None),
            (screening, "run_ekf", "GNSS screen: the causal filter", None),
            (fusion, "build_measurements", "map-fix check and measurements", None),
            (fusion, "timeline_for", "timeline", None), (compiled, "initial_states", "initial guess", None),
            (compiled.CompiledBatch, "__init__", "chain factors (with the guess)", None),
            (compiled.CompiledBatch, "graph", "GNSS and map-fix factors", None),
            (compiled, "_warm_start", "LM: Huber warm start", iters), (compiled, "_lm", "LM: Cauchy solves", iters),
            (compiled.gtsam, "Marginals", "marginals (the Bayes tree)", None),
            (compiled.CompiledBatch, "_marginals", "marginals and the per-state covariances", None),
            (compiled, "_states", "reading the states", None),
            (fusion, "rescale_by_residuals", "variance components", None)]:
        timed(owner, name, label, note)
    c0 = time.process_time()
    run_estimator("batch", d.frame_times, d.gnss, d.map_fixes, d.T_body_cam, d.lever_arm,
                  FusionConfig(lm={"solver": "compiled"}))
    out["total"] = time.process_time() - c0
    out["max_rss_mb"] = rss_mb()
    return out


def factor_cost(n: int) -> dict:
    """Seconds for one graph.linearize of n motion factors of each sort (same chain of states)."""
    import gtsam
    from gtsam.symbol_shorthand import N, V, W, X

    from fusionloc.measurements import ConstantVelocity, StateKeys
    from fusionloc.measurements.config import MotionModelConfig

    dt, speed = 0.5, 10.0
    cv = ConstantVelocity(dt, MotionModelConfig())
    noise6 = gtsam.noiseModel.Isotropic.Sigma(6, 0.1)
    noise9 = gtsam.noiseModel.Isotropic.Sigma(9, 0.1)
    values = gtsam.Values()
    graphs = {k: gtsam.NonlinearFactorGraph() for k in ("custom", "ConstantVelocityFactor", "BetweenFactorPose3")}
    step = gtsam.Pose3(gtsam.Rot3.Yaw(0.01), np.array([speed * dt, 0.0, 0.0]))
    pose = gtsam.Pose3()
    for k in range(n + 1):
        values.insert(X(k), pose)
        values.insert(V(k), np.array([speed, 0.0, 0.0]))
        values.insert(W(k), np.array([0.0, 0.0, 0.02]))
        values.insert(N(k), gtsam.NavState(pose.rotation(), pose.translation(), pose.rotation().rotate(
            np.array([speed, 0.0, 0.0]))))
        if k:
            for f in cv.factors(StateKeys(X(k - 1), V(k - 1), W(k - 1)), StateKeys(X(k), V(k), W(k))):
                graphs["custom"].add(f)
            graphs["ConstantVelocityFactor"].add(gtsam.ConstantVelocityFactor(N(k - 1), N(k), dt, noise9))
            graphs["BetweenFactorPose3"].add(gtsam.BetweenFactorPose3(X(k - 1), X(k), step, noise6))
        pose = pose.compose(step)
    out = {}
    for name, g in graphs.items():
        t0 = time.perf_counter()
        g.linearize(values)
        out[name] = time.perf_counter() - t0
    return out


def _cached_fix(entry: dict, read_record_entry):
    """The map fix of a frame-cache entry: its own "fix" where the entry keeps one, else the record's."""
    from fusionloc.types import MapFix

    f = entry.get("fix")
    if isinstance(f, dict):
        return MapFix(**{**f, "T_world_cam": np.asarray(f["T_world_cam"], float), "cov": np.asarray(f["cov"], float)})
    return read_record_entry(entry).fix()


def replay_inputs(run_dir: Path):
    """What a pipeline run's fusion read: (drive, GNSS fixes, reference, {lod: the usable cached map fixes})."""
    import tomllib

    from fusionloc.config import FusionlocConfig, load_config
    from fusionloc.datasets.tum import read_tum
    from fusionloc.pipeline import prepare_drive
    from fusionloc.runs import read_record_entry
    from fusionloc.types import GnssFix

    try:
        run_cfg = load_config(run_dir / "config.toml")
    except Exception:  # a run written by another version: the drive is what is needed here, not its fusion keys
        data = tomllib.loads((run_dir / "config.toml").read_text())
        data.pop("fusion", None)
        run_cfg = FusionlocConfig.model_validate(data)
    drive = prepare_drive(run_cfg, Path(run_cfg.run.out) / "drives", progress=False)
    g = np.loadtxt(run_dir / "gnss.csv", delimiter=",", skiprows=1, ndmin=2)
    gnss = [GnssFix(t=r[0], position=r[1:4], sigma=r[4:7]) for r in g]
    ref = read_tum(run_dir / "reference.tum")
    fixes_by_lod = {}
    for lod_dir in sorted(run_dir.glob("lod*")):
        files = sorted((lod_dir / "cache").glob("*.json"))
        try:
            fixes = [_cached_fix(json.loads(f.read_text()), read_record_entry) for f in files]
        except (KeyError, TypeError, ValueError):
            raise SystemExit(f"{lod_dir}: cache entries of an older version (no FrameRecord): rerun it") from None
        fixes_by_lod[lod_dir.name] = [f for f in fixes if f.ok]
    return drive, gnss, ref, fixes_by_lod


def replay(run_dir: Path, cfg: FusionConfig) -> dict:
    """{lod: {estimator: (h_median, nees_mean)}} on a pipeline run's cached fixes."""
    from fusionloc.evaluation import evaluate
    from fusionloc.types import Trajectory

    drive, gnss, ref, fixes_by_lod = replay_inputs(run_dir)
    out = {}
    for lod, ok in fixes_by_lod.items():
        row = {}
        for name in ("gnss", "ekf", "isam2", "batch"):
            tr = run_estimator(name, ref.t, gnss, ok, drive.T_body_cam, drive.lever_arm, cfg)
            m = evaluate(tr, Trajectory(ref.t, ref.poses), availability=len(ok) / len(ref.t))
            row[name] = (m["h_median"], m["nees_mean"])
        out[lod] = row
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, nargs="+", default=[1000, 5000, 10000])
    ap.add_argument("--solver", default="auto", choices=["auto", "gtsam", "compiled", "sparse"])
    ap.add_argument("--no-traced", action="store_true", help="skip the second, tracemalloc'd solve (long drives)")
    ap.add_argument("--gnss-offset", type=float, default=0.1,
                    help="GNSS fix time after each frame (s); 0 = GNSS on the frame times (one state per frame)")
    ap.add_argument("--seed", type=int, default=0, help="the simulated drive's seed")
    ap.add_argument("--outliers", type=float, default=0.0, help="share of outliers in GNSS and in the map fixes")
    ap.add_argument("--no-gnss-screen", action="store_true", help="fusion.smoothers_gate_gnss = false")
    ap.add_argument("--save-trajectory", type=Path, metavar="DIR", help="write each drive's trajectory here")
    ap.add_argument("--against", type=Path, metavar="DIR",
                    help="the position difference to the trajectories --save-trajectory wrote there")
    ap.add_argument("--replay", type=Path, nargs="+", help="pipeline run folders (see above)")
    ap.add_argument("--fusion", default="{}", help="FusionConfig overrides as JSON (with --replay)")
    ap.add_argument("--factor-cost", type=int, metavar="N", help="time one linearisation of N motion factors")
    ap.add_argument("--compare", nargs="+", metavar="SOLVER", help="these solvers on one drive of --frames[0]")
    ap.add_argument("--phases", type=int, metavar="N", help="CPU seconds per phase of the compiled batch, N frames")
    ap.add_argument("--isam2", type=int, nargs="+", metavar="N", help="iSAM2 custom vs compiled on N-frame drives")
    a = ap.parse_args()
    if a.isam2:
        print(f"{'frames':>7} {'variant':<20} {'cpu s':>7} {'h_med m':>8} {'NEES6':>6}")
        for n in a.isam2:
            for r in compare_isam2(n):
                print(f"{n:7d} {r['variant']:<20} {r['cpu_s']:7.2f} {r['h_median_m']:8.3f} {r['nees6']:6.2f}",
                      flush=True)
        return
    if a.phases:
        for label, sec in phases(a.phases).items():
            print(f"{label:<32} {sec:9.2f}", flush=True)
        return
    if a.compare:
        print(f"{'solver':<9} {'cpu s':>7} {'h_med m':>8} {'h_p95 m':>8} {'rot deg':>8} {'NEES6':>6} "
              f"{'to first: median / max m':>25}")
        for r in compare_solvers(a.frames[0], a.compare):
            print(f"{r['solver']:<9} {r['cpu_s']:7.1f} {r['h_median_m']:8.3f} {r['h_p95_m']:8.3f} "
                  f"{r['rot_median_deg']:8.3f} {r['nees6']:6.2f} {r['to_first_median_m']:12.4f} / "
                  f"{r['to_first_max_m']:.4f}", flush=True)
        return
    if a.factor_cost:
        cost = factor_cost(a.factor_cost)
        for name, sec in cost.items():
            print(f"{name:<24} {sec:8.3f} s  {1e6 * sec / a.factor_cost:8.1f} us/factor  "
                  f"x{sec / cost['custom']:.4f} of custom")
        return
    if a.replay:
        cfg = FusionConfig.model_validate(json.loads(a.fusion))
        print(f"{'run':<40} {'lod':<5}" + "".join(f"{n + ' h/NEES':>17}" for n in ("gnss", "ekf", "isam2", "batch"))
              + "  order  batch-h  NEES")
        c0 = time.process_time()
        for run in a.replay:
            for lod, row in replay(run, cfg).items():
                h = {k: v[0] for k, v in row.items()}
                order = h["batch"] <= h["isam2"] <= h["ekf"] < h["gnss"]  # the target order
                # issue #5: batch under 0.2 m (LoD3) / 0.4 m (LoD2); NEES (6-dof mean) within 0.5-2 x 6
                limit = 0.2 if lod == "lod3" else 0.4
                nees = row["batch"][1]
                band = nees is not None and 3.0 <= nees <= 12.0
                print(f"{str(run)[-40:]:<40} {lod:<5}" + "".join(f"{hh:9.3f} /{n:6.1f}" for hh, n in row.values())
                      + f"  {'ok' if order else 'no':<5}  {'ok' if h['batch'] < limit else 'no':<7}  "
                      f"{'ok' if band else 'no'}", flush=True)
        print(f"({time.process_time() - c0:.1f} s CPU)")
        return
    print(f"{'frames':>7} {'states':>7} {'wall s':>8} {'cpu s':>8} {'traced MB':>10} {'maxRSS MB':>10} "
          f"{'h_med m':>8} {'NEES6':>6}")
    for n in a.frames:
        name = f"batch_{n}_seed{a.seed}_outliers{a.outliers:g}.npz"
        out = None
        if a.save_trajectory or a.against:
            out = (a.save_trajectory or Path(tempfile.mkdtemp())) / name
            out.parent.mkdir(parents=True, exist_ok=True)
        r = bench(n, a.solver, a.gnss_offset, traced=not a.no_traced, gate_gnss=not a.no_gnss_screen, seed=a.seed,
                  outliers=a.outliers, trajectory_out=out)
        traced = r["peak_traced_mb"] or 0.0
        line = (f"{r['frames']:7d} {r['states']:7d} {r['wall_s']:8.2f} {r['cpu_s']:8.2f} {traced:10.1f} "
                f"{r['max_rss_mb']:10.1f} {r['h_median_m']:8.4f} {r['nees6']:6.3f}")
        if a.against and out is not None:
            ref, now = np.load(a.against / name), np.load(out)
            dp = np.linalg.norm(ref["poses"][:, :3, 3] - now["poses"][:, :3, 3], axis=1)
            line += f"  to {a.against}: median {1e3 * np.median(dp):.3f} mm, max {1e3 * dp.max():.3f} mm"
        print(line, flush=True)


if __name__ == "__main__":
    main()
