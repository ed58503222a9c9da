"""Drives with and without their masks, run as a user runs them: the README's no-mask tables.

    .venv/bin/python bench/nomask.py route3 --seeds 0,1,2 --out logs/bench/nomask
    .venv/bin/python bench/nomask.py canyon --seeds 0 --out logs/bench/nomask
    .venv/bin/python bench/nomask.py route3 --seeds 0,1,2 --out logs/bench/nomask --table-only

route3: ``configs/route3_degraded.toml`` (the GNSS degraded by the urban error model with seed S), once on the
drive folder the Route 3 adapter writes (with the paper's Cityscapes masks) and once on a copy whose frames.csv
names no masks (the shipped segmentation runs instead).  canyon: the demo's drive (``fusionloc simulate``, seed
S, LoD2 and LoD3) and its copy without masks.  Each is one ``fusionloc run`` into OUT/<drive>_<masks>_s<S>/; the
table gives, per run and LoD, the single fixes' horizontal median with its along / cross-track split and NEES
median, and the fused horizontal median of every estimator beside the GNSS alone.
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ESTIMATORS = ("gnss", "ekf", "isam2", "batch")


def without_masks(src: Path, dst: Path) -> Path:
    """A copy of drive folder ``src`` whose frames.csv names no masks (made once)."""
    if not (dst / "manifest.json").exists():
        shutil.copytree(src, dst, ignore=shutil.ignore_patterns("masks"))
        rows = list(csv.DictReader(open(src / "frames.csv")))
        with open(dst / "frames.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["t", "image"])
            w.writerows([r["t"], r["image"]] for r in rows)
    return dst


def route3_drive(out: Path) -> Path:
    """The drive folder of the Route 3 adapter (absolute paths to ../shared's images, masks and mesh)."""
    from fusionloc.datasets.route3 import route3_drive as write
    from fusionloc.pipeline import resolve_data_path

    d = out / "route3-munich"
    if not (d / "manifest.json").exists():
        write(resolve_data_path("../shared/data/route3-munich"), out)
    return d


def canyon_drive(out: Path, seed: int, heading_deg: float = 0.0) -> Path:
    d = out / (f"canyon-s{seed}" + (f"-h{heading_deg:g}" if heading_deg else ""))
    if not (d / "manifest.json").exists():
        subprocess.run([sys.executable, "-m", "fusionloc.cli", "-q", "simulate", "--preset", "canyon", "--seed",
                        str(seed), "--heading-deg", str(heading_deg), "--out", str(d.resolve())], check=True, cwd=ROOT)
    return d


def config_for(which: str, drive: Path, seed: int, run_dir: Path) -> Path:
    """The run's config: configs/route3_degraded.toml with its GNSS seed, or the demo's settings (the defaults,
    LoD2 and LoD3), on ``drive``."""
    if which == "route3":
        text = (ROOT / "configs" / "route3_degraded.toml").read_text().replace("seed = 0", f"seed = {seed}")
    else:
        text = "[run]\nlods = [2, 3]\n"
    text += f'\n[drive]\npath = "{drive}"\nadapter = "folder"\n'
    path = run_dir.with_suffix(".toml")
    path.write_text(text)
    return path


def run(which: str, seeds: list[int], out: Path, only: str | None = None, extra_toml: str = "",
        heading_deg: float = 0.0) -> None:
    out.mkdir(parents=True, exist_ok=True)
    for seed in seeds:
        base = route3_drive(out) if which == "route3" else canyon_drive(out, seed, heading_deg)
        bare = without_masks(base, out / f"{base.name}-nomask")
        for masks, drive in (("masks", base), ("nomask", bare)):
            run_dir = out / f"{which}_{masks}_s{seed}"
            if (run_dir / "DONE").exists() or (only and masks != only):
                continue
            cfg = config_for(which, drive.resolve(), seed, run_dir)
            if extra_toml:
                cfg.write_text(cfg.read_text() + "\n" + extra_toml.replace("\\n", "\n") + "\n")
            # from ROOT: `python -m` imports the current directory's fusionloc first, and the runs must use
            # this bench's tree (PYTHONPATH=<tree> .venv/bin/python <tree>/bench/nomask.py from anywhere)
            subprocess.run([sys.executable, "-m", "fusionloc.cli", "run", str(cfg), "--run-dir", str(run_dir),
                            "--no-progress"], check=True, cwd=ROOT)


def table(which: str, seeds: list[int], out: Path) -> str:
    lines = ["| seed | masks | LoD | fixes used | fix h median | along / cross | fix NEES median (rot / pos) | "
             + " | ".join(ESTIMATORS) + " |", "| --- " * (7 + len(ESTIMATORS)) + "|"]
    for seed in seeds:
        for masks in ("masks", "nomask"):
            run_dir = out / f"{which}_{masks}_s{seed}"
            if not (run_dir / "metrics.json").exists():
                continue
            metrics = json.loads((run_dir / "metrics.json").read_text())
            summary = json.loads((run_dir / "summary.json").read_text())
            for lod_key, per in metrics.items():
                s = summary.get(lod_key, {})
                fm = s.get("fix_metrics") or {}

                def m(x):
                    return "—" if x is None else f"{x:.2f}"

                fused = " | ".join(m(per.get(e, {}).get("h_median")) for e in ESTIMATORS)
                lines.append(f"| {seed} | {'yes' if masks == 'masks' else 'no'} | {lod_key[3:]} | "
                             f"{s.get('fixes_used')} / {s.get('frames')} | {m(fm.get('h_median'))} | "
                             f"{m(fm.get('along_median'))} / {m(fm.get('cross_median'))} | "
                             f"{m(fm.get('nees_median'))} ({m(fm.get('nees_rot_median'))} / "
                             f"{m(fm.get('nees_pos_median'))}) | {fused} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("which", choices=("route3", "canyon"))
    ap.add_argument("--seeds", default="0")
    ap.add_argument("--out", type=Path, default=ROOT / "logs" / "bench" / "nomask")
    ap.add_argument("--table-only", action="store_true")
    ap.add_argument("--only", choices=("masks", "nomask"), default=None, help="run only the drive with / without "
                    "its masks")
    ap.add_argument("--extra-toml", default="", help="TOML appended to every run's config (\\n for a new line), "
                    "e.g. '[matching]\\nrefine_band = \"per_axis\"'; use its own --out")
    ap.add_argument("--heading-deg", type=float, default=0.0, help="canyon: the drive's heading at its start "
                    "(fusionloc simulate --heading-deg; the demo's is 0, east); use its own --out")
    a = ap.parse_args()
    seeds = [int(s) for s in a.seeds.split(",")]
    if not a.table_only:
        run(a.which, seeds, a.out.resolve(), a.only, a.extra_toml, a.heading_deg)
    print(table(a.which, seeds, a.out.resolve()))


if __name__ == "__main__":
    main()
