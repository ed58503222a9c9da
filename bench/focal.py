"""The focal-length refinement against a known answer: a simulated drive whose camera.json fx, fy are scaled (as a
phone's EXIF focal would be off), run with and without the refinement; per run the focal found and the fixes'
errors against the simulator's truth.  Commands and figures: docs/focal.md.

    python bench/focal.py --out logs/bench/focal [--frames 16 --seed 3 --scales 0.95,1.05]
        [--priors reference_perturbed,causal] [--methods profile,joint] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

import numpy as np


def scaled_drive(src: Path, dst: Path, scale: float) -> Path:
    """A copy of ``src`` with fx, fy times ``scale``, its intrinsics marked as EXIF's."""
    if not dst.exists():
        shutil.copytree(src, dst)
        cam = json.loads((dst / "camera.json").read_text())
        cam["fx"], cam["fy"] = cam["fx"] * scale, cam["fy"] * scale
        cam["intrinsics_source"] = "exif"
        (dst / "camera.json").write_text(json.dumps(cam, indent=2))
    return dst


def one_run(drive: Path, prior: str, focal: dict, out: Path) -> dict:
    from fusionloc.config import load_config
    from fusionloc.pipeline import run_pipeline

    cfg = load_config(overrides={"drive": {"path": str(drive)}, "focal": focal,
                                 "run": {"lods": [3], "estimators": ["gnss"], "prior": prior, "out": str(out)},
                                 "rerun": {"save": False}, "report": {"enabled": False}})
    t0 = time.perf_counter()
    res = run_pipeline(cfg, progress=False)
    s = res.summary["lod3"]
    recs = [json.loads(line) for line in (res.run_dir / "lod3" / "frames.jsonl").read_text().splitlines()]
    err = [r["pos_error"] for r in recs if r.get("ok") and r.get("pos_error") is not None]
    fm = s.get("fix_metrics") or {}
    return {"focal": s["focal"], "fixes": s["fixes_used"], "frames": s["frames"], "h_median": fm.get("h_median"),
            "pos_median": float(np.median(err)) if err else None, "rot_median_deg": fm.get("rot_median_deg"),
            "seconds": time.perf_counter() - t0}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--scales", default="0.95,1.05")
    ap.add_argument("--priors", default="reference_perturbed,causal")
    ap.add_argument("--methods", default="profile,joint")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    from fusionloc.datasets.synthetic import simulate_drive

    base = a.out / f"canyon{a.frames}_seed{a.seed}"
    if not (base / "manifest.json").is_file():
        simulate_drive(base, preset="canyon", frames=a.frames, seed=a.seed)
    true_fx = json.loads((base / "camera.json").read_text())["fx"]
    rows = []
    for prior in a.priors.split(","):
        cases = [(1.0, "off")] + [(float(k), m) for k in a.scales.split(",") for m in ["off", *a.methods.split(",")]]
        for scale, method in cases:
            drive = base if scale == 1.0 else scaled_drive(base, a.out / f"{base.name}_f{scale:g}", scale)
            focal = {"refine": "off"} if method == "off" else {"refine": "on", "method": method}
            r = one_run(drive, prior, focal, a.out / "logs")
            f = r["focal"]
            r.update(prior=prior, scale=scale, method=method, fx_error_rel=f["fx"] / true_fx - 1.0)
            rows.append(r)
            sd = f["sigma_rel"]
            print(f"{prior:<20} fx x{scale:<5g} {method:<8} fx {f['initial_fx']:6.1f} -> {f['fx']:6.1f} px "
                  f"({100 * r['fx_error_rel']:+.2f} % of true, sigma {'-' if sd is None else f'{100 * sd:.2f} %'}, "
                  f"{f['frames_used']}/{f['frames_calibrated']} views) | fixes {r['fixes']}/{r['frames']}, "
                  f"h median {r['h_median'] or float('nan'):.2f} m, 3D {r['pos_median'] or float('nan'):.2f} m, "
                  f"rot {r['rot_median_deg'] or float('nan'):.2f} deg | {r['seconds']:.0f} s", flush=True)
    if a.json:
        a.json.write_text(json.dumps(rows, indent=1, default=float))


if __name__ == "__main__":
    main()
