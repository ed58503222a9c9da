"""Whether two runs gave the same answers, frame by frame: every pose of each frame record (the fix, the
matcher's candidate, the region search's pose), its outcome and its iteration counts, compared exactly.

    .venv/bin/python bench/compare_frames.py BEFORE/route3_nomask_s0 AFTER/route3_nomask_s0

Each argument is a run directory (every lod*/frames.jsonl in it is compared) or a frames.jsonl.  Prints one
line per file and per differing frame; exits 1 when any frame differs.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

POSE_KEYS = ("T_world_cam", "cov")
INFO_POSE_KEYS = ("T_candidate", "T_region")
COUNT_KEYS = ("ok", "reason", "n_inliers", "n_correspondences", "iterations")
INFO_COUNT_KEYS = ("iterations", "rerenders", "region_hypotheses", "n_points", "final_cost", "region_cost")


def _files(p: Path) -> dict[str, Path]:
    if p.is_file():
        return {p.parent.name: p}
    return {f.parent.name: f for f in sorted(p.glob("lod*/frames.jsonl"))}


def differences(a: dict, b: dict) -> list[str]:
    """What differs between two frame records (poses bit for bit, then the outcome and counts)."""
    out = []
    ia, ib = a.get("match_info") or {}, b.get("match_info") or {}
    for src_a, src_b, keys in ((a, b, POSE_KEYS), (ia, ib, INFO_POSE_KEYS)):
        for k in keys:
            x, y = src_a.get(k), src_b.get(k)
            if (x is None) != (y is None):
                out.append(f"{k}: {'none' if x is None else 'set'} / {'none' if y is None else 'set'}")
            elif x is not None and not np.array_equal(np.asarray(x, float), np.asarray(y, float), equal_nan=True):
                d = np.nanmax(np.abs(np.asarray(x, float) - np.asarray(y, float)))
                out.append(f"{k}: max |diff| {d:.3g}")
    for src_a, src_b, keys in ((a, b, COUNT_KEYS), (ia, ib, INFO_COUNT_KEYS)):
        out += [f"{k}: {src_a.get(k)} / {src_b.get(k)}" for k in keys if src_a.get(k) != src_b.get(k)]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("before", type=Path)
    ap.add_argument("after", type=Path)
    a = ap.parse_args()
    fa, fb = _files(a.before), _files(a.after)
    if not fa or set(fa) != set(fb):
        raise SystemExit(f"compare_frames: the runs hold different frames.jsonl files: {sorted(fa)} / {sorted(fb)}")
    bad = 0
    for name in fa:
        ra = [json.loads(x) for x in fa[name].read_text().splitlines() if x.strip()]
        rb = [json.loads(x) for x in fb[name].read_text().splitlines() if x.strip()]
        if len(ra) != len(rb):
            print(f"{name}: {len(ra)} / {len(rb)} frames")
            bad += 1
            continue
        diff = [(k, d) for k, (x, y) in enumerate(zip(ra, rb)) if (d := differences(x, y))]
        print(f"{name}: {len(ra)} frames, {len(ra) - len(diff)} identical")
        for k, d in diff:
            print(f"  frame {k}: " + "; ".join(d))
        bad += len(diff)
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()
