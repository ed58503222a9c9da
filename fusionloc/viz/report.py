"""The run's report: one self-contained HTML file (PNG figures embedded as base64) a user can mail around.

It reads only the run folder, through fusionloc.runs.  Anything missing is left out of the report with a note
rather than failing, so a partial run, or a drive without a reference, still gets a report.
"""

from __future__ import annotations

import html
import logging
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fusionloc.evaluation import RECALL_THRESHOLDS, recall_label
from fusionloc.runs import RunFolder, atomic_write_text
from fusionloc.types import SemanticMesh, Trajectory
from fusionloc.viz import figures
from fusionloc.viz.figures import estimator_key
from fusionloc.viz.overlays import gallery_html

log = logging.getLogger(__name__)

@dataclass
class LodRun:
    lod: int
    trajectories: dict[str, Trajectory] = field(default_factory=dict)
    frames: list[dict] = field(default_factory=list)
    metrics: dict = field(default_factory=dict)


@dataclass
class RunData:
    run_dir: Path
    reference: Trajectory | None
    gnss: np.ndarray | None  # (M,7) t,x,y,z,sx,sy,sz
    lods: dict[int, LodRun]
    metrics: dict
    config_text: str
    notes: list[str]
    summary: dict = field(default_factory=dict)  # summary.json: what the run says without a reference


def load_run(run_dir: str | Path) -> RunData:
    """Everything the report shows, read from the run folder; missing or malformed pieces become notes."""
    from fusionloc.errors import InputError

    folder = RunFolder(Path(run_dir))
    notes: list[str] = []

    def read(what, default):
        try:
            return what()
        except (InputError, OSError, ValueError) as e:
            notes.append(str(e))
            return default

    ref = read(folder.read_reference, None)
    if ref is None:
        notes.append("no reference trajectory: errors, CDFs and NEES are not shown")
    gnss = read(folder.read_gnss, None)
    metrics = read(folder.read_metrics, {})
    lods: dict[int, LodRun] = {}
    for lod in folder.lods():
        lr = LodRun(lod)
        trajectories, traj_notes = read(lambda lod=lod: folder.read_trajectories(lod), ({}, []))
        lr.trajectories = trajectories
        notes.extend(traj_notes)
        lr.frames, bad = folder.read_frames(lod)
        if bad:
            notes.append(f"lod{lod}/frames.jsonl: {bad} lines are not JSON records")
        lr.metrics = metrics.get(f"lod{lod}") or read(lambda lod=lod: folder.read_metrics(lod), {})
        lods[lod] = lr
    if not metrics:
        metrics = {f"lod{k}": v.metrics for k, v in lods.items() if v.metrics}
    summary = read(folder.read_summary, {})
    return RunData(folder.root, ref, gnss, lods, metrics, folder.read_config_text(), notes, summary)


# -------------------------------------------------------------------------------------------------- tables
def _fmt(v, fmt: str = ".2f", scale: float = 1.0) -> str:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
        return "—"
    return format(v * scale, fmt)


_COLUMNS = [("h_median", "h median [m]", ".3f", 1), ("h_rmse", "h RMSE [m]", ".3f", 1),
            ("v_median", "v median [m]", ".3f", 1), ("e3d_median", "3D median [m]", ".3f", 1),
            ("along_median", "along [m]", ".3f", 1), ("cross_median", "cross [m]", ".3f", 1),
            ("rot_median_deg", "rot median [°]", ".3f", 1), ("rel_error_per_10m", "rel. per 10 m [m]", ".3f", 1),
            ("nees_mean", "NEES mean", ".2f", 1), ("nees_rot_median", "NEES rot. median (3 DoF)", ".2f", 1),
            ("nees_pos_median", "NEES pos. median (3 DoF)", ".2f", 1), ("availability", "map fixes", ".0f", 100),
            ("frames", "frames", "d", 1)]
_RECALL = [(k, recall_label(k)) for k in RECALL_THRESHOLDS]


def metrics_table_html(metrics: dict) -> str:
    """Every LoD and estimator; the best horizontal median per LoD in bold."""
    head = "".join(f"<th>{html.escape(h)}</th>" for _, h, _, _ in _COLUMNS)
    head += "".join(f"<th>recall {html.escape(h)}</th>" for _, h in _RECALL)
    rows = []
    for lod_key, per in metrics.items():
        vals = [m.get("h_median") for m in per.values() if isinstance(m.get("h_median"), (int, float))]
        best = min(vals) if vals else None
        for name in sorted(per, key=estimator_key):
            m = per[name]
            cells = []
            for key, _, fmt, scale in _COLUMNS:
                s = _fmt(m.get(key), fmt, scale) + ("%" if key == "availability" and m.get(key) is not None else "")
                if key == "h_median" and best is not None and m.get(key) == best:
                    s = f"<b>{s}</b>"
                cells.append(f"<td>{s}</td>")
            rec = m.get("recall") or {}
            cells += [f"<td>{_fmt(rec.get(k), '.0f', 100)}%</td>" for k, _ in _RECALL]
            rows.append(f"<tr><td>{html.escape(lod_key.replace('lod', 'LoD'))}</td>"
                        f"<td>{html.escape(name)}</td>{''.join(cells)}</tr>")
    return (f"<table><tr><th>LoD</th><th>estimator</th>{head}</tr>{''.join(rows)}</table>")


def frames_table_html(run: RunData) -> str:
    """Map-fix statistics per LoD and method, with the most frequent failure reasons."""
    rows = []
    for lod, lr in sorted(run.lods.items()):
        by_method: dict[str, list[dict]] = {}
        for r in lr.frames:
            by_method.setdefault(str(r.get("method") or "?"), []).append(r)
        for method, rs in sorted(by_method.items()):
            ok = [r for r in rs if r.get("ok")]

            def med(key, rs=ok):
                v = [r[key] for r in rs if isinstance(r.get(key), (int, float))]
                return float(np.median(v)) if v else None

            reasons = Counter(str(r.get("reason") or "?") for r in rs if not r.get("ok"))
            why = "; ".join(f"{html.escape(k)} ({n})" for k, n in reasons.most_common(3)) or "—"
            rows.append(f"<tr><td>LoD{lod}</td><td>{html.escape(method)}</td><td>{len(ok)} / {len(rs)}</td>"
                        f"<td>{_fmt(med('n_features', rs), '.0f')}</td><td>{_fmt(med('n_inliers'), '.0f')}</td>"
                        f"<td>{_fmt(med('residual_rms_px'), '.2f')}</td><td>{_fmt(med('pos_error'), '.3f')}</td>"
                        f"<td>{_fmt(med('rot_error_deg'), '.3f')}</td><td>{_fmt(med('prior_pos_error', rs), '.2f')}"
                        f"</td><td>{why}</td></tr>")
    if not rows:
        return "<p>No per-frame records (frames.jsonl) in this run.</p>"
    return ("<table><tr><th>LoD</th><th>method</th><th>map fixes</th><th>features (median)</th>"
            "<th>inliers (median)</th><th>residual RMS [px]</th><th>fix position error [m]</th>"
            "<th>fix rotation error [°]</th><th>prior error [m]</th><th>why frames failed</th></tr>"
            + "".join(rows) + "</table>")


def summary_table_html(summary: dict) -> str:
    """Per LoD: map fixes used and refused (by reason) with their sigma; per estimator its distance from the
    GNSS fixes (median, 95th percentile, share within 3 sigma) and its reported horizontal sigma."""
    rows = []
    for lod_key, s in summary.items():
        refused = "; ".join(f"{html.escape(k)} ({n})" for k, n in
                            sorted(s.get("fixes_refused", {}).items(), key=lambda kv: -kv[1])) or "—"
        left = "; ".join(f"{html.escape(k)} ({n})" for k, n in (s.get("fusion_left_out") or {}).items())
        if left:
            refused += f"; the fusion left out: {left}"
        head = (f"<tr><td>{html.escape(lod_key.replace('lod', 'LoD'))}</td><td>frames with a map fix</td>"
                f"<td>{s.get('fixes_used')} / {s.get('frames')}</td><td>{_fmt(s.get('availability'), '.0f', 100)}%</td>"
                f"<td>σ_h {_fmt(s.get('fix_sigma_h_median_m'), '.2f')} m, σ_rot "
                f"{_fmt(s.get('fix_sigma_rot_median_deg'), '.2f')}°</td><td>refused: {refused}</td></tr>")
        rows.append(head)
        for name in sorted(s.get("estimators", {}), key=estimator_key):
            e = s["estimators"][name]
            a = e.get("gnss_agreement", {})
            rows.append(f"<tr><td></td><td>{html.escape(name)}</td><td>vs GNSS {_fmt(a.get('median_m'), '.2f')} m"
                        f"</td><td>p95 {_fmt(a.get('p95_m'), '.2f')} m</td><td>within 3σ "
                        f"{_fmt(a.get('within_3sigma'), '.0f', 100)}%</td><td>σ_h (reported) "
                        f"{_fmt(e.get('sigma_h_median_m'), '.2f')} m</td></tr>")
    return "<table>" + "".join(rows) + "</table>"


_CSS = """body{font-family:system-ui,sans-serif;margin:2em;max-width:1300px;color:#222}
table{border-collapse:collapse;font-size:13px;margin:1em 0}td,th{border:1px solid #ccc;padding:3px 7px;
text-align:right}th{background:#f0f0f0}td:nth-child(-n+2){text-align:left}img{max-width:100%;
border:1px solid #ddd;margin:0.5em 0}figure{display:inline-block;margin:0 1em 1em 0;max-width:640px}
figcaption{font-size:13px}.note{color:#a40}pre{background:#f7f7f7;padding:1em;overflow:auto}"""


def write_report(run_dir: str | Path, mesh: SemanticMesh | None) -> Path:
    """Write ``run_dir/report.html`` (self-contained) from the run folder; returns its path."""
    run = load_run(run_dir)
    errs = figures.run_errors(run)
    parts: list[str] = [f"<h1>fusionloc run {html.escape(run.run_dir.resolve().name)}</h1>"]

    def figure(title: str, make, caption: str) -> None:
        try:
            b64 = make()
        except Exception as e:  # one broken figure must not cost the whole report
            log.warning("report figure %r: %s", title, e)
            run.notes.append(f"figure '{title}' failed: {e}")
            return
        if b64 is None:
            return
        parts.append(f"<h2>{html.escape(title)}</h2><img alt='{html.escape(title)}' "
                     f"src='data:image/png;base64,{b64}'><p>{html.escape(caption)}</p>")

    parts.append("<h2>Results</h2>" + (metrics_table_html(run.metrics) if run.metrics else
                                        "<p class='note'>no reference: no errors to show</p>"))
    if run.metrics:
        parts.append("<p>Errors are absolute (no alignment), body frame, local east-north-up; recall counts frames "
                     "with 3D position error &lt; d and rotation error &lt; a; NEES of an honest 6-DoF covariance "
                     "is about 6.</p>")
    if run.summary:
        parts.append("<h2>Map fixes and agreement with GNSS</h2>" + summary_table_html(run.summary))
    figure("Top view", lambda: figures.fig_top_view(run, mesh, errs),
           "Reference (black), GNSS fixes (grey dots) and every estimator; LoD3 solid, LoD2 dashed.")
    if errs:
        figure("Error over time", lambda: figures.fig_error_over_time(run, errs),
               "Horizontal and rotation error of each estimator; green dots: the camera error of each map fix.")
        figure("Error distribution (CDF)", lambda: figures.fig_cdf(errs),
               "Share of frames below an error; the dotted lines are the recall thresholds.")
        figure("NEES over time", lambda: figures.fig_nees(errs),
               "Normalised estimation error squared of the reported 6-DoF covariance.")
    figure("Features per method", lambda: figures.fig_features(run),
           "Median features found per frame, and matches and resection inliers over the frames that gave a fix "
           "(the count above each bar), per matching method, for each LoD.")
    parts.append(gallery_html(run.run_dir, sorted(run.lods)))
    parts.append("<h2>Map fixes per frame</h2>" + frames_table_html(run))
    if run.notes:
        parts.append("<h2>Notes</h2><ul>" + "".join(f"<li class='note'>{html.escape(n)}</li>"
                                                    for n in run.notes) + "</ul>")
    if run.config_text:
        parts.append("<details><summary>Effective configuration (config.toml)</summary><pre>"
                     f"{html.escape(run.config_text)}</pre></details>")
    doc = (f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>fusionloc {html.escape(run.run_dir.name)}"
           f"</title><style>{_CSS}</style></head><body>{''.join(parts)}</body></html>")
    out = RunFolder(run.run_dir).report_path
    atomic_write_text(out, doc)
    return out
