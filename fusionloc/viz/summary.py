"""What a run can say without a reference: map fixes used and refused (with reasons), their sigma, availability,
and how far each estimator lies from the GNSS fixes it was given; printed at the end of a run and in the report.
"""

from __future__ import annotations

from collections import Counter
from typing import Any

import numpy as np

from fusionloc.evaluation import recall_label
from fusionloc.types import GnssFix, MapFix, Trajectory


def reason_kind(reason: str) -> str:
    """A failure reason without its figures ("too few points: 3 < 6" -> "too few points"), for counting."""
    return (reason or "unknown").split(":", 1)[0].strip() or "unknown"


def fix_sigmas(fixes: list[MapFix]) -> tuple[float | None, float | None]:
    """Median horizontal position sigma (m) and rotation sigma (deg) of the used fixes' covariances."""
    from fusionloc.geometry import position_cov_world

    h, r = [], []
    for f in fixes:
        cov = np.asarray(f.cov, float)
        if cov.shape != (6, 6) or not np.all(np.isfinite(cov)):
            continue
        p = position_cov_world(np.asarray(f.T_world_cam, float), cov)
        h.append(np.sqrt(max(np.trace(p[:2, :2]) / 2.0, 0.0)))
        r.append(np.rad2deg(np.sqrt(max(np.trace(cov[:3, :3]) / 3.0, 0.0))))
    return (float(np.median(h)) if h else None, float(np.median(r)) if r else None)


def gnss_agreement(traj: Trajectory, gnss: list[GnssFix], lever_arm: np.ndarray) -> dict[str, Any]:
    """Horizontal distance of the estimated antenna from each GNSS fix inside the trajectory's span: median,
    95th percentile, and the share within 3 sigma of the fix (a consistency check a drive without truth allows)."""
    from fusionloc.geometry import interpolate_poses

    inside = [g for g in gnss if traj.t[0] <= g.t <= traj.t[-1]]
    if not inside or len(traj) < 2:
        return {"n": 0}
    T = interpolate_poses(traj.t, traj.poses, np.array([g.t for g in inside]))
    antenna = T[:, :3, 3] + np.einsum("nij,j->ni", T[:, :3, :3], np.asarray(lever_arm, float))
    d = np.linalg.norm(antenna[:, :2] - np.array([g.position[:2] for g in inside]), axis=1)
    sigma = np.array([np.hypot(*g.sigma[:2]) for g in inside])
    return {"n": len(inside), "median_m": float(np.median(d)), "p95_m": float(np.percentile(d, 95)),
            "within_3sigma": float(np.mean(d <= 3.0 * sigma))}


def run_summary(results: list[Any], gnss: list[GnssFix], n_frames: int,
                lever_arm: np.ndarray = np.zeros(3), focal: dict | None = None) -> dict[str, Any]:
    """Per LoD (``results``: pipeline.LodResult): fixes used / refused by reason, their sigma, availability, and
    per estimator its agreement with the GNSS fixes and its median reported horizontal sigma."""
    from fusionloc.geometry import position_cov_world

    out: dict[str, Any] = {}
    for res in results:
        used = [f for f in res.fixes if f.ok]
        refused = Counter(reason_kind(f.reason) for f in res.fixes if not f.ok)
        sigma_h, sigma_deg = fix_sigmas(used)
        estimators = {}
        for name, traj in res.trajectories.items():
            e: dict[str, Any] = {"gnss_agreement": gnss_agreement(traj, gnss, lever_arm)}
            if traj.cov is not None:
                s = [np.sqrt(max(np.trace(position_cov_world(T, c)[:2, :2]) / 2.0, 0.0))
                     for T, c in zip(traj.poses, traj.cov)]
                e["sigma_h_median_m"] = float(np.median(s))
            estimators[name] = e
        out[f"lod{res.lod}"] = {"frames": n_frames, "fixes_used": len(used), "fixes_refused": dict(refused),
                                "availability": len(used) / max(n_frames, 1), "fix_sigma_h_median_m": sigma_h,
                                "fix_sigma_rot_median_deg": sigma_deg, "estimators": estimators}
        out[f"lod{res.lod}"]["fusion_left_out"] = dict(getattr(res, "fusion_left_out", {}) or {})
        out[f"lod{res.lod}"]["compass_headings"] = int(getattr(res, "compass_headings", 0) or 0)
        if getattr(res, "fix_metrics", None):  # the single fixes against the reference, where there is one
            out[f"lod{res.lod}"]["fix_metrics"] = res.fix_metrics
        if focal is not None:  # the focal length every LoD's fixes were made with (fusionloc.focal.FocalResult)
            out[f"lod{res.lod}"]["focal"] = focal
    return out


def metrics_table(metrics: dict) -> str:
    """The comparison table printed at the end of a run (per LoD and estimator)."""
    head = f"{'LoD':<5}{'estimator':<10}{'h median':>10}{'h RMS':>9}{'v median':>10}{'rot med':>9}" \
           f"{'<0.5m/1°':>10}{'NEES':>8}{'avail':>7}"
    lines = [head, "-" * len(head)]
    for lod_key, per in metrics.items():
        for name, m in per.items():
            def f(x, fmt):
                return format(x, fmt) if isinstance(x, (int, float)) else "—"

            rec = (m.get("recall") or {}).get("0.5m_1deg")
            avail = m.get("availability")
            lines.append(f"{lod_key.replace('lod', 'LoD'):<5}{name:<10}{f(m.get('h_median'), '9.2f')}m"
                         f"{f(m.get('h_rmse'), '8.2f')}m{f(m.get('v_median'), '9.2f')}m"
                         f"{f(m.get('rot_median_deg'), '8.2f')}°{f(None if rec is None else 100 * rec, '9.0f')}%"
                         f"{f(m.get('nees_mean'), '8.2f')}{f(None if avail is None else 100 * avail, '6.0f')}%")
    return "\n".join(lines)


def fix_metrics_lines(summary: dict) -> list[str]:
    """One line per LoD on the single map fixes against the reference (empty without a reference)."""
    lines = []
    for lod_key, s in summary.items():
        fm = s.get("fix_metrics")
        if not fm:
            continue
        rec = fm.get("recall") or {}
        bins = ", ".join(f"{recall_label(k)} {100 * rec[k]:.0f}%" for k in ("0.5m_2deg", "2m_5deg", "5m_10deg")
                         if k in rec)
        def f(x, spec):
            return "—" if x is None else format(x, spec)

        lines.append(f"{lod_key.replace('lod', 'LoD')} single fixes: h median {f(fm.get('h_median'), '.2f')} m, "
                     f"NEES median {f(fm.get('nees_median'), '.1f')} (3-DoF parts: rotation "
                     f"{f(fm.get('nees_rot_median'), '.1f')}, position {f(fm.get('nees_pos_median'), '.1f')}); "
                     f"recall over all frames: {bins}")
    return lines


def fusion_left_out_lines(summary: dict) -> list[str]:
    """One line per LoD on the frontend's ok fixes the fusion did not use (empty where it used them all)."""
    lines = []
    for lod_key, s in summary.items():
        out = s.get("fusion_left_out") or {}
        if out:
            why = ", ".join(f"{k} {n}" for k, n in out.items())
            lines.append(f"{lod_key.replace('lod', 'LoD')}: of {s['fixes_used']} map fixes the fusion left out {why}")
    return lines


def focal_line(summary: dict) -> str | None:
    """The line on the run's focal length printed after its table (None where the summary has none)."""
    from fusionloc.focal.refine import FocalResult

    focal = next((s["focal"] for s in summary.values() if isinstance(s, dict) and s.get("focal")), None)
    return None if focal is None else FocalResult(**focal).line()


def summary_table(summary: dict) -> str:
    """The summary as the text table a run prints when it has no reference to score against."""
    def f(x: Any, fmt: str) -> str:
        return format(x, fmt) if isinstance(x, (int, float)) else "—"

    head = f"{'LoD':<5}{'estimator':<10}{'vs GNSS med':>12}{'p95':>8}{'<3σ':>6}{'σ_h med':>9}"
    lines = []
    for lod_key, s in summary.items():
        refused = ", ".join(f"{k} ({n})" for k, n in sorted(s["fixes_refused"].items(), key=lambda kv: -kv[1]))
        # the frontend's fixes; which of them each estimator left out follows the table (fusion_left_out)
        lines.append(f"{lod_key.replace('lod', 'LoD')}: {s['fixes_used']} / {s['frames']} frames gave a map fix "
                     f"(σ_h median {f(s['fix_sigma_h_median_m'], '.2f')} m, rotation "
                     f"{f(s['fix_sigma_rot_median_deg'], '.2f')}°); refused: {refused or 'none'}")
    lines += [head, "-" * len(head)]
    for lod_key, s in summary.items():
        for name, e in s["estimators"].items():
            a = e["gnss_agreement"]
            share = a.get("within_3sigma")
            lines.append(f"{lod_key.replace('lod', 'LoD'):<5}{name:<10}{f(a.get('median_m'), '10.2f')}m"
                         f"{f(a.get('p95_m'), '7.2f')}m{f(None if share is None else 100 * share, '5.0f')}%"
                         f"{f(e.get('sigma_h_median_m'), '8.2f')}m")
    return "\n".join(lines)
