"""The report's figures (matplotlib, Agg canvas, returned as base64 PNG) from a run's data (report.RunData)."""

from __future__ import annotations

import base64
import io
from typing import TYPE_CHECKING

import numpy as np

from fusionloc.types import SemanticMesh, SurfaceClass
from fusionloc.viz.plots import CLASS_COLORS, estimator_color

if TYPE_CHECKING:
    from fusionloc.viz.report import LodRun, RunData

#: line style per LoD in every figure (LoD3 solid, LoD2 dashed)
LOD_STYLE = {1: ":", 2: "--", 3: "-"}
#: order of estimators in legends and tables
EST_ORDER = ["gnss", "ekf", "isam2", "batch"]
#: NEES degrees of freedom (6-DoF pose)
NEES_DOF = 6


def estimator_key(name: str) -> tuple:
    return (EST_ORDER.index(name) if name in EST_ORDER else len(EST_ORDER), name)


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
        for name in sorted(lr.trajectories, key=estimator_key):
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


def run_errors(run: RunData) -> dict[int, dict[str, dict[str, np.ndarray]]]:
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
        for name in sorted(errs[lod], key=estimator_key):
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
        for name in sorted(errs[lod], key=estimator_key):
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


def feature_medians(run: RunData) -> dict[tuple[str, int], dict]:
    """(method, LoD) -> median features per frame, median matches and inliers over the frames that gave a fix
    (where most frames fail, the median over all of them is 0 and says nothing), fixes and frames."""
    groups: dict[tuple[str, int], list[dict]] = {}
    for lod, lr in run.lods.items():
        for r in lr.frames:
            groups.setdefault((str(r.get("method") or "?"), int(r.get("lod", lod))), []).append(r)

    def med(rs, key):
        return float(np.median([r.get(key) or 0 for r in rs])) if rs else 0.0

    out = {}
    for key, rs in groups.items():
        ok = [r for r in rs if r.get("ok")]
        out[key] = {"features": med(rs, "n_features"), "matched": med(ok, "n_matched"),
                    "inliers": med(ok, "n_inliers"), "fixes": len(ok), "frames": len(rs), "rows": rs}
    return out


def fig_features(run: RunData) -> str | None:
    """Median features, matches and inliers per matching method and LoD (from frames.jsonl), and inliers over
    time."""
    groups = feature_medians(run)
    if not groups:
        return None
    methods = sorted({m for m, _ in groups})
    lods = sorted({k for _, k in groups})
    fig = _figure(12, 4.8)
    ax_b, ax_t = fig.subplots(1, 2)
    width = 0.8 / max(len(lods), 1)
    x = np.arange(len(methods))
    empty = {"features": 0.0, "matched": 0.0, "inliers": 0.0, "fixes": 0, "frames": 0}
    for i, lod in enumerate(lods):
        g = [groups.get((m, lod), empty) for m in methods]
        col = _LOD_COLOR.get(lod, (0.4, 0.6, 0.3))
        pos = x - 0.4 + width * (i + 0.5)
        ax_b.bar(pos, [e["features"] for e in g], width * 0.95, color=col, alpha=0.3, label=f"features LoD{lod}")
        ax_b.bar(pos, [e["matched"] for e in g], width * 0.75, color=col, alpha=0.6,
                 label=f"matched LoD{lod} (frames with a fix)")
        ax_b.bar(pos, [e["inliers"] for e in g], width * 0.5, color=col, label=f"inliers LoD{lod} (frames with a fix)")
        for p, e in zip(pos, g):
            ax_b.annotate(f"{e['fixes']}/{e['frames']} fixes", (p, e["features"]), ha="center", va="bottom",
                          fontsize=7)
    ax_b.set_ylim(0, 1.45 * max([e["features"] for e in groups.values()] + [1.0]))  # room for the legend
    ax_b.set_xticks(x, methods)
    ax_b.set_ylabel("per frame (median)")
    ax_b.set_title("Features, matches and inliers per method")
    ax_b.legend(fontsize=8, loc="upper right")
    ax_b.grid(alpha=0.3, axis="y")
    failed_labelled = False
    for (m, lod), e in sorted(groups.items()):
        rs = e["rows"]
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
        for name in sorted(errs[lod], key=estimator_key):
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


