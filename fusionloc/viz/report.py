"""The run's report: one self-contained HTML file (PNG figures embedded as base64) a user can mail around.

It reads only the run folder (layout in README "Run folder"): metrics.json, reference.tum, gnss.csv,
config.toml, lod<N>/trajectories/<est>.tum (+ <est>_cov.npy), lod<N>/frames.jsonl.  Anything missing is
left out of the report with a note rather than failing, so a partial run still gets a report.
"""

from __future__ import annotations

import base64
import html
import io
import json
import logging
import re
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fusionloc.datasets.tum import read_tum
from fusionloc.evaluation import RECALL_THRESHOLDS, recall_label
from fusionloc.types import SemanticMesh, SurfaceClass, Trajectory
from fusionloc.viz.plots import CLASS_COLORS, estimator_color

log = logging.getLogger(__name__)

#: line style per LoD in every figure (LoD3 solid, LoD2 dashed)
LOD_STYLE = {1: ":", 2: "--", 3: "-"}
#: order of estimators in legends and tables
EST_ORDER = ["gnss", "ekf", "isam2", "batch"]
#: NEES degrees of freedom (6-DoF pose)
NEES_DOF = 6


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


def _est_key(name: str) -> tuple:
    return (EST_ORDER.index(name) if name in EST_ORDER else len(EST_ORDER), name)


def load_run(run_dir: str | Path) -> RunData:
    """Everything the report shows, read from the run folder; missing pieces become notes."""
    run_dir = Path(run_dir)
    notes: list[str] = []
    ref = None
    if (run_dir / "reference.tum").is_file():
        ref = read_tum(run_dir / "reference.tum", name="reference")
    else:
        notes.append("no reference.tum: errors, CDFs and NEES are not shown")
    gnss = None
    if (run_dir / "gnss.csv").is_file():
        try:
            gnss = np.loadtxt(run_dir / "gnss.csv", delimiter=",", skiprows=1, ndmin=2)
        except ValueError as e:
            notes.append(f"gnss.csv unreadable ({e})")
    metrics = {}
    if (run_dir / "metrics.json").is_file():
        metrics = json.loads((run_dir / "metrics.json").read_text())
    lods: dict[int, LodRun] = {}
    for d in sorted(run_dir.glob("lod*")):
        m = re.fullmatch(r"lod(\d+)", d.name)
        if not (m and d.is_dir()):
            continue
        lr = LodRun(int(m.group(1)))
        for tum in sorted((d / "trajectories").glob("*.tum")):
            traj = read_tum(tum, name=tum.stem)
            cov_path = tum.with_name(f"{tum.stem}_cov.npy")
            cov = np.load(cov_path) if cov_path.is_file() else None
            if cov is not None and cov.shape != (len(traj), 6, 6):
                notes.append(f"{cov_path.relative_to(run_dir)}: shape {cov.shape} does not fit {len(traj)} poses")
                cov = None
            lr.trajectories[tum.stem] = Trajectory(traj.t, traj.poses, cov, tum.stem)
        if (d / "frames.jsonl").is_file():
            for line in (d / "frames.jsonl").read_text().splitlines():
                if line.strip():
                    try:
                        lr.frames.append(json.loads(line))
                    except json.JSONDecodeError:
                        notes.append(f"{d.name}/frames.jsonl: a line is not JSON")
        lr.metrics = metrics.get(d.name) or (json.loads((d / "metrics.json").read_text())
                                             if (d / "metrics.json").is_file() else {})
        lods[lr.lod] = lr
    if not metrics:
        metrics = {f"lod{k}": v.metrics for k, v in lods.items() if v.metrics}
    config_text = (run_dir / "config.toml").read_text() if (run_dir / "config.toml").is_file() else ""
    return RunData(run_dir, ref, gnss, lods, metrics, config_text, notes)


# ------------------------------------------------------------------------------------------------ figures
def _figure(w: float, h: float):
    from matplotlib.figure import Figure

    return Figure(figsize=(w, h), dpi=100, layout="constrained")


def _png(fig) -> str:
    """The figure as a base64 PNG (Agg canvas: no display, no pyplot state)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _rgb(c) -> tuple[float, float, float]:
    return tuple(v / 255.0 for v in c)


def _draw_footprints(ax, mesh: SemanticMesh | None, lo: np.ndarray, hi: np.ndarray) -> None:
    """Ground and roof triangles filled (higher roofs on top), walls as dark outlines, inside [lo, hi]."""
    from matplotlib.collections import PolyCollection

    if mesh is None or mesh.n_triangles == 0:
        return
    tv = mesh.triangle_vertices()
    inside = ((tv[:, :, 0] >= lo[0]) & (tv[:, :, 0] <= hi[0]) & (tv[:, :, 1] >= lo[1])
              & (tv[:, :, 1] <= hi[1])).any(axis=1)
    cls = mesh.tri_class
    roof = 0.55 * np.array(_rgb(CLASS_COLORS[SurfaceClass.ROOF])) + 0.45  # opaque, lightened (no seams)
    for group, face, z in [
        ((SurfaceClass.GROUND, SurfaceClass.OUTER_FLOOR), (0.86, 0.84, 0.8), 1),
        ((SurfaceClass.ROOF, SurfaceClass.OUTER_CEILING), tuple(roof), 2),
        ((SurfaceClass.WALL,), None, 3),
    ]:
        sel = inside & np.isin(cls, group)
        if not sel.any():
            continue
        tri = tv[sel]
        tri = tri[np.argsort(tri[:, :, 2].mean(axis=1))]  # higher roofs drawn last
        if face is None:  # walls seen from above are their outlines
            ax.add_collection(PolyCollection(tri[:, :, :2], facecolors="none", edgecolors=(0.3, 0.3, 0.3),
                                             linewidths=0.6, zorder=z))
        else:
            ax.add_collection(PolyCollection(tri[:, :, :2], facecolors=face, edgecolors=face, linewidths=0.8,
                                             zorder=z))


def _draw_top(ax, run: RunData, mesh: SemanticMesh | None, lo: np.ndarray, hi: np.ndarray,
              markers: bool = False) -> None:
    _draw_footprints(ax, mesh, lo, hi)
    if run.gnss is not None and len(run.gnss):
        ax.scatter(run.gnss[:, 1], run.gnss[:, 2], s=8, color=estimator_color("gnss", True), alpha=0.6,
                   label="GNSS fixes", zorder=4)
    for lod, lr in sorted(run.lods.items()):
        for name in sorted(lr.trajectories, key=_est_key):
            p = lr.trajectories[name].positions
            ax.plot(p[:, 0], p[:, 1], LOD_STYLE.get(lod, "-."), color=estimator_color(name, True),
                    lw=0.9 if name == "gnss" else 1.5, alpha=0.7 if name == "gnss" else 1.0,
                    marker="." if markers else None, ms=5, label=f"{name} (LoD{lod})",
                    zorder=4.5 if name == "gnss" else 5)
    if run.reference is not None:
        p = run.reference.positions
        ax.plot(p[:, 0], p[:, 1], "-", color="k", lw=2.2 if not markers else 1.2, marker="o" if markers else None,
                ms=3, label="reference", zorder=6)
        ax.plot(p[0, 0], p[0, 1], "o", color="k", ms=7, zorder=7)
        ax.annotate("start", p[0, :2], textcoords="offset points", xytext=(6, 6), zorder=7)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_xlabel("east [m] (local)")
    ax.grid(alpha=0.3)


def _detail_centre(run: RunData, errs) -> tuple[np.ndarray, float, str] | None:
    """Where the best map-aided estimator is worst: (centre xy, half window m, caption)."""
    if run.reference is None or not errs:
        return None
    best = None
    for lod, per in errs.items():
        for name, e in per.items():
            h = e["h"][np.isfinite(e["h"])]
            if name != "gnss" and len(h) and (best is None or np.median(h) < best[0]):
                best = (float(np.median(h)), lod, name)
    if best is None:
        return None
    _, lod, name = best
    e = errs[lod][name]
    k = int(np.nanargmax(e["h"]))
    centre = run.reference.positions[e["idx_ref"][k], :2]
    half = float(np.clip(2.5 * e["h"][k], 6.0, 40.0))
    return centre, half, f"detail: {name} (LoD{lod}) at its largest error, {e['h'][k]:.2f} m at t={e['t'][k]:.1f} s"


def fig_top_view(run: RunData, mesh: SemanticMesh | None, errs=None) -> str:
    """Trajectories of every estimator and LoD over the building footprints (top view, ENU), with a detail
    panel where the best estimator is worst (sub-metre errors are invisible at street scale)."""
    pts = [t.positions[:, :2] for lr in run.lods.values() for t in lr.trajectories.values()]
    if run.reference is not None:
        pts.append(run.reference.positions[:, :2])
    if run.gnss is not None and len(run.gnss):
        pts.append(run.gnss[:, 1:3])
    allp = np.concatenate(pts) if pts else np.zeros((1, 2))
    allp = allp[np.isfinite(allp).all(axis=1)]
    if not len(allp):
        allp = np.zeros((1, 2))
    lo, hi = allp.min(axis=0) - 25.0, allp.max(axis=0) + 25.0
    dx, dy = hi - lo
    detail = _detail_centre(run, errs)
    ratio = dy / max(dx, 1e-6)
    fig = _figure(13, float(np.clip(8.0 * ratio + 1.5, 4.5, 11.0)))
    if detail is None:
        ax = fig.add_subplot()
    else:
        ax, ax_d = fig.subplots(1, 2, width_ratios=[2.0, 1.0])
    _draw_top(ax, run, mesh, lo, hi)
    ax.set_ylabel("north [m] (local)")
    ax.set_title("Top view over the building footprints (roofs red, walls dark)")
    if detail is not None:
        c, half, caption = detail
        _draw_top(ax_d, run, mesh, c - half, c + half, markers=True)
        ax_d.set_title(caption, fontsize=9)
        ax.add_patch(__import__("matplotlib.patches", fromlist=["Rectangle"]).Rectangle(
            c - half, 2 * half, 2 * half, fill=False, ec="m", lw=1.5, zorder=8))
    handles, labels = ax.get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=min(len(labels), 6), fontsize=8)
    return _png(fig)


def _errors(run: RunData) -> dict[int, dict[str, dict[str, np.ndarray]]]:
    from fusionloc.evaluation import per_frame_errors

    out: dict[int, dict[str, dict[str, np.ndarray]]] = {}
    if run.reference is None:
        return out
    for lod, lr in run.lods.items():
        for name, traj in lr.trajectories.items():
            try:
                out.setdefault(lod, {})[name] = per_frame_errors(traj, run.reference)
            except Exception as e:  # a trajectory that does not fit the reference is noted, not fatal
                run.notes.append(f"LoD{lod} {name}: not evaluated ({e})")
    return out


def _map_fix_errors(lr: LodRun) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """t, camera position error (m), rotation error (deg) of the successful map fixes (when truth known)."""
    rows = [(r.get("t"), r.get("pos_error"), r.get("rot_error_deg")) for r in lr.frames if r.get("ok")]
    rows = [r for r in rows if all(isinstance(v, (int, float)) for v in r)]
    a = np.asarray(rows, float).reshape(-1, 3)
    return a[:, 0], a[:, 1], a[:, 2]


def fig_error_over_time(run: RunData, errs) -> str:
    """Horizontal and rotation error over time, one column per LoD (log scale: GNSS and map differ 100x)."""
    lods = sorted(errs)
    fig = _figure(5.5 * len(lods) + 1, 7)
    axes = fig.subplots(2, len(lods), squeeze=False, sharex=True, sharey="row")
    for j, lod in enumerate(lods):
        for name in sorted(errs[lod], key=_est_key):
            e = errs[lod][name]
            c = estimator_color(name, True)
            axes[0, j].plot(e["t"], np.maximum(e["h"], 1e-3), color=c, lw=1.3, label=name)
            axes[1, j].plot(e["t"], np.maximum(e["rot_deg"], 1e-4), color=c, lw=1.3, label=name)
        t, pe, re_ = _map_fix_errors(run.lods[lod])
        if len(t):
            c = estimator_color("map", True)
            axes[0, j].scatter(t, np.maximum(pe, 1e-3), s=10, color=c, label="map fix (camera)", zorder=5)
            axes[1, j].scatter(t, np.maximum(re_, 1e-4), s=10, color=c, label="map fix (camera)", zorder=5)
        axes[0, j].set_title(f"LoD{lod}")
        axes[0, j].set_ylabel("horizontal error [m]")
        axes[1, j].set_ylabel("rotation error [deg]")
        axes[1, j].set_xlabel("time [s]")
        for ax in axes[:, j]:
            ax.set_yscale("log")
            ax.grid(alpha=0.3, which="both")
        axes[0, j].legend(fontsize=8)
    return _png(fig)


def fig_cdf(errs) -> str:
    """Cumulative distribution of horizontal error per estimator (LoD as line style) and of rotation error."""
    fig = _figure(12, 4.8)
    ax_h, ax_r = fig.subplots(1, 2)
    for lod in sorted(errs):
        for name in sorted(errs[lod], key=_est_key):
            e = errs[lod][name]
            for ax, key in ((ax_h, "h"), (ax_r, "rot_deg")):
                v = np.sort(e[key][np.isfinite(e[key])])
                if len(v):
                    ax.step(np.maximum(v, 1e-4), np.arange(1, len(v) + 1) / len(e[key]), where="post",
                            ls=LOD_STYLE.get(lod, "-."), color=estimator_color(name, True), lw=1.4,
                            label=f"{name} (LoD{lod})")
    for ax, thr, lab in ((ax_h, [0.25, 0.5, 1.0, 5.0], "horizontal error [m]"),
                         (ax_r, [0.5, 1.0, 2.0, 5.0], "rotation error [deg]")):
        for x in thr:
            ax.axvline(x, color="0.6", lw=0.8, ls=":")
        ax.set_xscale("log")
        ax.set_ylim(0, 1.02)
        ax.set_xlabel(lab + " (dotted: recall thresholds)")
        ax.set_ylabel("share of frames")
        ax.grid(alpha=0.3, which="both")
    ax_h.set_title("CDF of horizontal error")
    ax_r.set_title("CDF of rotation error")
    ax_h.legend(fontsize=8, loc="lower right")
    return _png(fig)


_LOD_COLOR = {2: (0.9, 0.55, 0.2), 3: (0.25, 0.45, 0.8)}
_MARKERS = "o^sDv<>"


def fig_features(run: RunData) -> str | None:
    """Median features and inliers per matching method and LoD (from frames.jsonl), and inliers over time."""
    groups: dict[tuple[str, int], list[dict]] = {}
    for lod, lr in run.lods.items():
        for r in lr.frames:
            groups.setdefault((str(r.get("method") or "?"), int(r.get("lod", lod))), []).append(r)
    if not groups:
        return None
    methods = sorted({m for m, _ in groups})
    lods = sorted({k for _, k in groups})
    fig = _figure(12, 4.8)
    ax_b, ax_t = fig.subplots(1, 2)
    width = 0.8 / max(len(lods), 1)
    x = np.arange(len(methods))
    for i, lod in enumerate(lods):
        def med(key, m):
            rs = groups.get((m, lod), [])
            return float(np.median([r.get(key) or 0 for r in rs])) if rs else 0.0

        col = _LOD_COLOR.get(lod, (0.4, 0.6, 0.3))
        pos = x - 0.4 + width * (i + 0.5)
        ax_b.bar(pos, [med("n_features", m) for m in methods], width * 0.95, color=col, alpha=0.3,
                 label=f"features LoD{lod}")
        ax_b.bar(pos, [med("n_matched", m) for m in methods], width * 0.75, color=col, alpha=0.6,
                 label=f"matched LoD{lod}")
        ax_b.bar(pos, [med("n_inliers", m) for m in methods], width * 0.5, color=col,
                 label=f"inliers LoD{lod}")
    ax_b.set_xticks(x, methods)
    ax_b.set_ylabel("per frame (median)")
    ax_b.set_title("Features, matches and inliers per method")
    ax_b.legend(fontsize=8)
    ax_b.grid(alpha=0.3, axis="y")
    failed_labelled = False
    for (m, lod), rs in sorted(groups.items()):
        t = np.array([r.get("t", r.get("frame", k)) for k, r in enumerate(rs)], float)
        n = np.array([r.get("n_inliers") or 0 for r in rs], float)
        ok = np.array([bool(r.get("ok")) for r in rs])
        ax_t.plot(t, n, LOD_STYLE.get(lod, "-."), marker=_MARKERS[methods.index(m) % len(_MARKERS)], ms=3,
                  color=_LOD_COLOR.get(lod, (0.4, 0.6, 0.3)), lw=1.0, label=f"{m} LoD{lod}")
        if (~ok).any():
            ax_t.scatter(t[~ok], n[~ok], marker="x", s=30, color=(0.85, 0.1, 0.1), zorder=5,
                         label=None if failed_labelled else "no map fix")
            failed_labelled = True
    ax_t.set_xlabel("time [s]")
    ax_t.set_ylabel("inliers")
    ax_t.set_title("Inliers per frame")
    ax_t.grid(alpha=0.3)
    ax_t.legend(fontsize=8)
    return _png(fig)


def fig_nees(errs) -> str | None:
    """6-DoF NEES over time per estimator with its reported covariance, one panel per LoD; honest ~ 6."""
    from scipy.stats import chi2

    lods = [lod for lod in sorted(errs) if any(np.isfinite(e["nees"]).any() for e in errs[lod].values())]
    if not lods:
        return None
    fig = _figure(5.5 * len(lods) + 1, 4.5)
    axes = fig.subplots(1, len(lods), squeeze=False, sharey=True)[0]
    lo, hi = chi2.ppf([0.025, 0.975], NEES_DOF)
    for ax, lod in zip(axes, lods):
        ax.axhspan(lo, hi, color="0.88", zorder=0, label="95 % band per frame")
        ax.axhline(NEES_DOF, color="k", lw=1.0, label=f"dof = {NEES_DOF}")
        for name in sorted(errs[lod], key=_est_key):
            e = errs[lod][name]["nees"]
            if np.isfinite(e).any():
                ax.plot(errs[lod][name]["t"], np.maximum(e, 1e-3), color=estimator_color(name, True), lw=1.2,
                        label=f"{name} (mean {np.nanmean(e):.1f})")
        ax.set_yscale("log")
        ax.set_xlabel("time [s]")
        ax.set_title(f"LoD{lod}")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
    axes[0].set_ylabel("NEES (above the band: over-confident)")
    return _png(fig)


# -------------------------------------------------------------------------------------------------- tables
def _fmt(v, fmt: str = ".2f", scale: float = 1.0) -> str:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
        return "—"
    return format(v * scale, fmt)


_COLUMNS = [("h_median", "h median [m]", ".3f", 1), ("h_rmse", "h RMSE [m]", ".3f", 1),
            ("v_median", "v median [m]", ".3f", 1), ("e3d_median", "3D median [m]", ".3f", 1),
            ("along_median", "along [m]", ".3f", 1), ("cross_median", "cross [m]", ".3f", 1),
            ("rot_median_deg", "rot median [°]", ".3f", 1), ("rel_error_per_10m", "rel. per 10 m [m]", ".3f", 1),
            ("nees_mean", "NEES mean", ".2f", 1), ("availability", "map fixes", ".0f", 100),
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
        for name in sorted(per, key=_est_key):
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


_CSS = """body{font-family:system-ui,sans-serif;margin:2em;max-width:1300px;color:#222}
table{border-collapse:collapse;font-size:13px;margin:1em 0}td,th{border:1px solid #ccc;padding:3px 7px;
text-align:right}th{background:#f0f0f0}td:nth-child(-n+2){text-align:left}img{max-width:100%;
border:1px solid #ddd;margin:0.5em 0}.note{color:#a40}pre{background:#f7f7f7;padding:1em;overflow:auto}"""


def write_report(run_dir: str | Path, mesh: SemanticMesh | None) -> Path:
    """Write ``run_dir/report.html`` (self-contained) from the run folder; returns its path."""
    run = load_run(run_dir)
    errs = _errors(run)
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
                                        "<p class='note'>no metrics.json</p>"))
    parts.append("<p>Errors are absolute (no alignment), body frame, local east-north-up; recall counts frames "
                 "with 3D position error &lt; d and rotation error &lt; a; NEES of an honest 6-DoF covariance "
                 "is about 6.</p>")
    figure("Top view", lambda: fig_top_view(run, mesh, errs),
           "Reference (black), GNSS fixes (grey dots) and every estimator; LoD3 solid, LoD2 dashed.")
    if errs:
        figure("Error over time", lambda: fig_error_over_time(run, errs),
               "Horizontal and rotation error of each estimator; green dots: the camera error of each map fix.")
        figure("Error distribution (CDF)", lambda: fig_cdf(errs),
               "Share of frames below an error; the dotted lines are the recall thresholds.")
        figure("NEES over time", lambda: fig_nees(errs),
               "Normalised estimation error squared of the reported 6-DoF covariance.")
    figure("Features per method", lambda: fig_features(run),
           "Median features found, 2D-2D matches and resection inliers per frame, per matching method, for each LoD.")
    parts.append("<h2>Map fixes per frame</h2>" + frames_table_html(run))
    if run.notes:
        parts.append("<h2>Notes</h2><ul>" + "".join(f"<li class='note'>{html.escape(n)}</li>"
                                                    for n in run.notes) + "</ul>")
    if run.config_text:
        parts.append("<details><summary>Effective configuration (config.toml)</summary><pre>"
                     f"{html.escape(run.config_text)}</pre></details>")
    doc = (f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>fusionloc {html.escape(run.run_dir.name)}"
           f"</title><style>{_CSS}</style></head><body>{''.join(parts)}</body></html>")
    out = run.run_dir / "report.html"
    tmp = out.with_suffix(".html.tmp")
    tmp.write_text(doc, encoding="utf-8")
    tmp.replace(out)
    return out
