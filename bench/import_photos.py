"""Accuracy check of ``fusionloc import photos`` + ``fusionloc run`` on a simulated drive turned into phone photos.

    .venv/bin/python bench/import_photos.py [--frames 16 --seed 0 --noise-m 3] [--lod 2] [--keep DIR]
                                            [--calibration DIR/sim/camera.json]

A canyon drive (616x514) is simulated, its frames written as geotagged JPEGs (fusionloc.datasets.importers.
geotag.drive_as_photos: EXIF GPS at the true camera position plus --noise-m white noise per horizontal axis, the
35 mm focal length rounded as EXIF stores it), imported with ``import photos`` (body frame = the view, lever arm
zero, no reference) and run.  Printed: the horizontal position error against the simulated truth of the GNSS
input and of every estimator (median, RMS), the map fixes accepted, and the import's focal length against the
simulation's.  Wall-clock times on a shared machine are inflated by the other load.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fusionloc.datasets.drive import load_drive  # noqa: E402
from fusionloc.datasets.importers.geotag import drive_as_photos  # noqa: E402
from fusionloc.datasets.importers.photos import import_photos  # noqa: E402
from fusionloc.datasets.synthetic import simulate_drive  # noqa: E402
from fusionloc.datasets.tum import read_tum  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--noise-m", type=float, default=3.0)
    ap.add_argument("--lod", type=int, default=2)
    ap.add_argument("--calibration", type=Path, help="give import photos this calibration (the simulation's "
                                                     "camera.json: its true focal length)")
    ap.add_argument("--keep", type=Path, help="work in this folder (kept) instead of a temporary one")
    a = ap.parse_args()
    work = a.keep or Path(tempfile.mkdtemp(prefix="bench_import_"))
    sim_dir = work / "sim"
    if not (sim_dir / "manifest.json").exists():
        simulate_drive(sim_dir, preset="canyon", frames=a.frames, seed=a.seed)
    drive_as_photos(sim_dir, work / "photos", noise_m=a.noise_m, h_error=max(a.noise_m, 0.5), seed=a.seed)
    res = import_photos(work / "photos", sim_dir / "models" / f"lod{a.lod}.gml", work / "walk", force=True,
                        calibration=a.calibration)
    print(res.text())
    subprocess.run([sys.executable, "-m", "fusionloc.cli", "-q", "run", str((work / "walk").resolve()), "--out",
                    str((work / "runs").resolve()), "--lod", str(a.lod), "--no-progress", "--fresh"], check=True,
                   env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"}, cwd=ROOT)
    run = sorted(p for p in (work / "runs").iterdir() if p.is_dir() and p.name != "latest")[-1]
    sim, walk = load_drive(sim_dir), load_drive(work / "walk")
    cams = read_tum(sim_dir / sim.meta["camera_reference"], name="camera")
    t_sim = np.array([f.t for f in sim.frames])
    truth = np.array([cams.positions[np.argmin(np.abs(cams.t - t))] for t in t_sim]) + sim.origin
    out = {"frames": len(walk.frames), "focal_import_px": walk.camera.fx, "focal_sim_px": sim.camera.fx}
    for tum in sorted((run / f"lod{a.lod}" / "trajectories").glob("*.tum")):
        traj = read_tum(tum, name=tum.stem)
        p = traj.positions + walk.origin
        err = np.hypot(*(p[:, :2] - truth[: len(p), :2]).T)
        out[tum.stem] = {"h_median_m": float(np.median(err)), "h_rms_m": float(np.sqrt(np.mean(err**2)))}
    fixes = [json.loads(ln) for ln in (run / f"lod{a.lod}" / "frames.jsonl").read_text().splitlines() if ln]
    out["fixes_ok"] = f"{sum(bool(f.get('ok')) for f in fixes)}/{len(fixes)}"
    out["run"] = str(run)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
