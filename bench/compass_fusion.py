"""The photos' compass in the fusion, on the map fixes a run already made: each estimator over the same GNSS and
fixes with the compass headings (``fusion.compass``) and without, against the drive's reference.

    python bench/compass_fusion.py RUN_DIR [RUN_DIR ...] [--lod 2] [--json FILE]

A run folder holds its configuration (config.toml) and its frames (lodN/frames.jsonl); the drive it names must
carry photos with GPSImgDirection (``fusionloc import photos``).  Per run and estimator: horizontal and rotation
medians without / with the compass.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def replay(run_dir: Path, lod: int) -> dict:
    from fusionloc.config import load_config
    from fusionloc.datasets.compass import compass_fixes
    from fusionloc.evaluation import evaluate
    from fusionloc.fusion import run_estimator
    from fusionloc.pipeline import prepare_inputs
    from fusionloc.types import FrameRecord

    cfg = load_config(run_dir / "config.toml")
    inputs = prepare_inputs(cfg, progress=False)
    records = [FrameRecord.from_json(json.loads(line))
               for line in (run_dir / f"lod{lod}" / "frames.jsonl").read_text().splitlines() if line.strip()]
    fixes = [r.fix() for r in records if r.ok]
    compass = compass_fixes(inputs.drive, inputs.frames)
    out: dict = {"fixes": len(fixes), "frames": len(records), "headings": len(compass)}
    for name in cfg.run.estimators:
        for label, c in (("without", []), ("with", compass)):
            traj = run_estimator(name, inputs.times, inputs.gnss, fixes, inputs.drive.T_body_cam,
                                 inputs.drive.lever_arm, cfg.fusion, c)
            m = evaluate(traj, inputs.reference, availability=0.0)
            out[f"{name} {label}"] = {"h_median": m["h_median"], "rot_median_deg": m["rot_median_deg"]}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--lod", type=int, default=2)
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    results = {}
    for run_dir in a.runs:
        r = results[str(run_dir)] = replay(run_dir, a.lod)
        cells = [f"{name}: {r[f'{name} without']['h_median']:.2f} / {r[f'{name} with']['h_median']:.2f} m, "
                 f"{r[f'{name} without']['rot_median_deg']:.1f} / {r[f'{name} with']['rot_median_deg']:.1f} deg"
                 for name in ("gnss", "ekf", "isam2", "batch") if f"{name} with" in r]
        print(f"{run_dir.name}: {r['fixes']}/{r['frames']} fixes, {r['headings']} headings | " + " | ".join(cells))
    if a.json:
        a.json.write_text(json.dumps(results, indent=2, default=float))


if __name__ == "__main__":
    np.set_printoptions(precision=3)
    main()
