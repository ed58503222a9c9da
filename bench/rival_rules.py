"""Rules on a fix's rivals judged offline against the truth, from bench/model_edges_seeds.py's JSON files.

    .venv/bin/python bench/model_edges_seeds.py --seeds 21-40 --frames 4 --only nomask --tag infl \
        --cfg '{"ambiguous_fix": "inflate"}'
    .venv/bin/python bench/model_edges_seeds.py --seeds 21-40 --frames 4 --only nomask --tag rpinfl \
        --cfg '{"ambiguous_fix": "inflate", "computed_masks_refined_at": "region_pose"}'
    .venv/bin/python bench/rival_rules.py --seeds 21-40 --tag infl --other rpinfl

With 'inflate' every fix that passes the gates is kept with its covariance before the rivals
(cov_before_rivals), the rivals' tangent offsets and its true error (xi_true), so each rule below gives the
fixes it keeps and their NEES without a rerun: the refusal beyond ambiguity_sigmas, the rivals' second moment
(inflate), a rank-one inflation along each rival until it lies within k sigma, and with --other the tag of the
region-pose order: its fix where the prior order gives none and the two agree (matcher.orders_sigma).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def load(out: Path, tag: str, seeds: list[int]) -> dict:
    """(lod, seed, frame) -> row, from OUT/<tag>_s<seed>_nomask.json."""
    rows = {}
    for s in seeds:
        f = out / f"{tag}_s{s}_nomask.json"
        if f.exists():
            for key, res in json.loads(f.read_text()).items():
                for r in res["rows"]:
                    rows[(int(key[3]), s, r["frame"])] = r
    return rows


def kept_cov(r: dict, sigmas: float) -> np.ndarray | None:
    """The covariance of a fix kept by the refusal (its rivals' second moment added), None if refused."""
    if not r["ok"] or "cov_before_rivals" not in r:
        return None
    if r["rival_sigmas"] and max(r["rival_sigmas"]) > sigmas:
        return None
    return inflated(r)


def inflated(r: dict) -> np.ndarray:
    C = np.asarray(r["cov_before_rivals"], float)
    for xi in r["rival_offsets"]:
        C = C + np.outer(xi, xi)
    return C


def rank_one(r: dict, k: float) -> np.ndarray:
    """The covariance grown along each rival's offset until the rival lies k sigma away (no more)."""
    C = np.asarray(r["cov_before_rivals"], float)
    for xi in map(np.asarray, r["rival_offsets"]):
        d2 = float(xi @ np.linalg.solve(C, xi))
        if d2 > k * k:  # Sherman-Morrison: xi' (C + a xi xi')^-1 xi = d2 / (1 + a d2) = k^2
            C = C + (1.0 / k**2 - 1.0 / d2) * np.outer(xi, xi)
    return C


def orders_sigma(ra: dict, rb: dict) -> float | None:
    """matcher.orders_sigma on two rows: the prior order's candidate (all rivals) and the region order's fix."""
    from fusionloc.matching.model_edges.matcher import orders_sigma as sig

    if not ra["ok"] or not rb["ok"]:
        return None
    return sig({"T_candidate": ra["T_fix"], "cov_before_rivals": ra["cov_before_rivals"],
                "rival_offsets": ra["rival_offsets"]}, {"T_candidate": rb["T_fix"]}, kept_cov(rb, np.inf))


def line(name: str, picked: list[tuple[dict, np.ndarray]], n: int) -> str:
    if not picked:
        return f"| {name} | 0/{n} | - | - | - | - |"
    e = np.array([r["pos_error"] for r, _ in picked])
    nees = np.array([float(np.asarray(r["xi_true"]) @ np.linalg.solve(C, np.asarray(r["xi_true"]))) for r, C in picked])
    return (f"| {name} | {len(e)}/{n} | {np.median(e):.2f} / {np.percentile(e, 90):.2f} | {int(np.sum(e < 1))} | "
            f"{np.median(nees):.1f} / {np.mean(nees):.1f} | {int(np.sum(nees > 20))} |")


def main(argv=None) -> None:
    from model_edges_seeds import seed_list

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", default="21-40")
    ap.add_argument("--tag", default="infl", help="the prior order's run with ambiguous_fix 'inflate'")
    ap.add_argument("--other", default=None, help="the region-pose order's run, the same way")
    ap.add_argument("--out", type=Path, default=ROOT / "logs" / "bench" / "seeds")
    ap.add_argument("--sigmas", type=float, default=5.0, help="ambiguity_sigmas of the refusal")
    ap.add_argument("--agree", default="3,5", help="orders_agree_sigmas to try")
    a = ap.parse_args(argv)
    seeds = seed_list(a.seeds)
    A = load(a.out, a.tag, seeds)
    B = load(a.out, a.other, seeds) if a.other else {}
    print("| LoD | rule | kept | error median / p90 m | under 1 m | NEES median / mean | NEES > 20 |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for lod in (3, 2):
        keys = sorted(k for k in A if k[0] == lod)
        ok = [A[k] for k in keys if A[k]["ok"] and "cov_before_rivals" in A[k]]
        rules = {f"refuse beyond {a.sigmas:g} sigma": [(r, kept_cov(r, a.sigmas)) for r in ok],
                 "inflate (rivals' second moment)": [(r, inflated(r)) for r in ok],
                 **{f"rank one, rival at {k:g} sigma": [(r, rank_one(r, k)) for r in ok] for k in (2.0, 3.0)}}
        if B:
            for k_agree in map(float, a.agree.split(",")):
                picked = []
                for k in keys:
                    ca = kept_cov(A[k], a.sigmas)
                    if ca is not None:
                        picked.append((A[k], ca))
                    elif k in B and (cb := kept_cov(B[k], a.sigmas)) is not None:
                        d = orders_sigma(A[k], B[k])
                        if d is not None and d <= k_agree:
                            picked.append((B[k], cb))
                rules[f"both orders, agree within {k_agree:g} sigma"] = picked
            rules["region order alone, refuse"] = [(B[k], kept_cov(B[k], a.sigmas)) for k in keys if k in B]
        for name, picked in rules.items():
            print(f"| {lod} " + line(name, [(r, C) for r, C in picked if C is not None], len(keys)))


if __name__ == "__main__":
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    main()
