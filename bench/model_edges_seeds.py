"""model_edges over many canyon seeds, with and without masks: the per-seed table of docs/model_edges.md.

    .venv/bin/python bench/model_edges_seeds.py --seeds 21-30 --frames 8 --out logs/bench/seeds [--table-only]

For every seed a canyon drive is simulated into OUT/s<seed> (kept; an existing one is reused), and a copy
OUT/s<seed>_nomask without its masks folder (frames.csv without masks: the matcher sees the image alone).
bench/frontend.py then runs on both (5 m / 5 deg priors, LoD3 and LoD2, 616x514) into OUT/<tag>_s<seed>[_nomask].json,
and the table of median position error, failures and NEES (mean / median) per seed is printed as markdown,
with the median over all frames of all seeds, and a table of the fixes kept (their error and NEES) and the
reasons of the refused ones.  --table-only prints the table of the JSON files already there;
--cfg passes ModelEdgesConfig overrides (JSON), --set SECTION.KEY=VALUE (repeatable) any other setting of the
run's config (bench/_settings.py), and --tag names the variant; --offset-m / --offset-deg set
the priors' offsets, --only masks|nomask runs one of the two copies.
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
from _settings import add_set_option, bench_config

from fusionloc.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]


def seed_list(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        out += list(range(int(a), int(b or a) + 1))
    return out


def drives(out: Path, seed: int, frames: int) -> tuple[Path, Path]:
    """The drive of a seed and its copy without masks (made once)."""
    d, n = out / f"s{seed}", out / f"s{seed}_nomask"
    if not (d / "manifest.json").exists():
        subprocess.run([sys.executable, "-m", "fusionloc.cli", "simulate", "--preset", "canyon", "--frames",
                        str(frames), "--seed", str(seed), "--rate", "1", "--out", str(d.resolve())], check=True,
                       cwd=ROOT)  # from ROOT: `python -m` imports the current directory's fusionloc first
    if not n.exists():
        shutil.copytree(d, n)
        shutil.rmtree(n / "masks", ignore_errors=True)
        rows = list(csv.DictReader(open(n / "frames.csv")))
        with open(n / "frames.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["t", "image", "mask"])
            w.writerows([r["t"], r["image"], ""] for r in rows)
    return d, n


def table(out: Path, tag: str, seeds: list[int]) -> str:
    lines = ["| seed | masks | LoD3 median m | LoD3 failed | LoD3 NEES mean / median | LoD2 median m | LoD2 failed "
             "| LoD2 NEES mean / median |", "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    pooled: dict = {}
    for masks in ("yes", "no"):
        for s in seeds:
            f = out / f"{tag}_s{s}{'' if masks == 'yes' else '_nomask'}.json"
            if not f.exists():
                continue
            res = json.loads(f.read_text())
            cells = []
            for lod in (3, 2):
                key = next((k for k in res if k.startswith(f"LoD{lod}@")), None)
                if key is None:
                    cells += ["-"] * 3
                    continue
                rows, summ = res[key]["rows"], res[key]["summary"]
                pe = [r["pos_error"] if r["ok"] else np.inf for r in rows]
                pooled.setdefault((masks, lod), {"pe": [], "nees": [], "reasons": Counter()})
                pooled[(masks, lod)]["pe"] += pe
                pooled[(masks, lod)]["nees"] += [r["nees"] for r in rows if r["ok"]]
                pooled[(masks, lod)]["reasons"].update(r["reason"] for r in rows if not r["ok"])
                cells += [f"{summ['pos_error_median']:.2f}", f"{summ['failures']}/{summ['frames']}",
                          f"{summ['nees_mean']:.1f} / {summ['nees_median']:.1f}"]
            lines.append(f"| {s} | {masks} | " + " | ".join(cells) + " |")
    for masks in ("yes", "no"):
        cells = []
        for lod in (3, 2):
            p = pooled.get((masks, lod))
            if not p:
                cells += ["-"] * 3
                continue
            cells += [f"**{np.median(p['pe']):.2f}**", f"{int(np.sum(np.isinf(p['pe'])))}/{len(p['pe'])}",
                      f"{np.mean(p['nees']):.1f} / {np.median(p['nees']):.1f}" if p["nees"] else "-"]
        lines.append(f"| all frames | {masks} | " + " | ".join(cells) + " |")
    lines += ["", "| masks | LoD | kept | kept error median / p90 m | kept under 1 m | kept NEES median / mean "
              "| refused |", "| --- | --- | --- | --- | --- | --- | --- |"]
    for (masks, lod), p in sorted(pooled.items(), key=lambda kv: (kv[0][0] == "no", -kv[0][1])):
        kept = np.array([e for e in p["pe"] if np.isfinite(e)])
        why = ", ".join(f"{n} {r}" for r, n in p["reasons"].most_common())
        err = f"{np.median(kept):.2f} / {np.percentile(kept, 90):.2f}" if len(kept) else "-"
        share = f"{np.mean(kept < 1.0):.0%}" if len(kept) else "-"
        nees = f"{np.median(p['nees']):.1f} / {np.mean(p['nees']):.1f}" if p["nees"] else "-"
        lines.append(f"| {masks} | {lod} | {len(kept)}/{len(p['pe'])} | {err} | {share} | {nees} | {why or '-'} |")
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="21-30", help="e.g. 21-30 or 21,23,25")
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--out", type=Path, default=ROOT / "logs" / "bench" / "seeds")
    ap.add_argument("--tag", default="model_edges")
    ap.add_argument("--cfg", default="{}", help="ModelEdgesConfig overrides as JSON")
    add_set_option(ap)
    ap.add_argument("--offset-m", type=float, default=5.0, help="the priors' position offset")
    ap.add_argument("--offset-deg", type=float, default=5.0, help="... and rotation")
    ap.add_argument("--only", choices=["masks", "nomask"], default=None, help="run one of the two copies only")
    ap.add_argument("--table-only", action="store_true")
    a = ap.parse_args(argv)
    try:  # checked here, before any seed is simulated
        bench_config(a.settings, {"matching": {"model_edges": json.loads(a.cfg)}})
    except (ConfigError, json.JSONDecodeError) as e:
        ap.error(f"--cfg / --set: {e}")
    seeds = seed_list(a.seeds)
    a.out.mkdir(parents=True, exist_ok=True)
    if not a.table_only:
        for s in seeds:
            for drive in drives(a.out, s, a.frames):
                if a.only and (a.only == "nomask") != drive.name.endswith("_nomask"):
                    continue
                f = a.out / f"{a.tag}_{drive.name}.json"
                if not f.exists():
                    subprocess.run([sys.executable, str(ROOT / "bench" / "frontend.py"), "--drive", str(drive),
                                    "--scales", "1", "--frames", str(a.frames), "--lods", "3", "2",
                                    "--offset-m", str(a.offset_m), "--offset-deg", str(a.offset_deg),
                                    "--cfg", a.cfg, *(f"--set={x}" for x in a.settings), "--json", str(f)],
                                   check=True)
    print(table(a.out, a.tag, seeds))


if __name__ == "__main__":
    main()
