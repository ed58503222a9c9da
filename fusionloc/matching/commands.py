"""``fusionloc compare-lod``: the paper's Tables 1-6 (found features, sigma of the camera position, LoD3 gain over
LoD2) for every matcher, plus what the paper lacked: the true position and orientation error and the failures.

Every method sees the same frames and the same priors (the reference camera pose perturbed by a seeded offset
of ``run.prior_offset_m`` metres and ``run.prior_offset_deg`` degrees, 5 m / 5 deg by default), with LoD2 and LoD3.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import numpy as np
import typer

log = logging.getLogger("fusionloc.compare_lod")


def _median(xs) -> float | None:
    xs = [x for x in xs if x is not None and np.isfinite(x)]
    return float(np.median(xs)) if xs else None


def summarise(records: list[dict]) -> dict:
    """The table entries of one (method, LoD) from its per-frame records.

    features_median: median over all frames of the 2D-2D matches (the paper's "found features"; a matcher without
    2D-2D matches counts its correspondences); sigma_median: per-axis median over the fixes of the world-axis
    position sigma; errors: medians over the fixes."""
    ok = [r for r in records if r.get("ok")]
    feats = [r.get("n_matched") or r.get("n_correspondences") or 0 for r in records]
    sig = np.array([r["sigma_pos"] for r in ok if r.get("sigma_pos") and None not in r["sigma_pos"]], float)
    reasons: dict[str, int] = {}
    for r in records:
        if not r.get("ok"):
            key = (r.get("reason") or "?").split(":")[0][:60]
            reasons[key] = reasons.get(key, 0) + 1
    return {
        "features_median": _median(feats),
        "correspondences_median": _median([r.get("n_correspondences", 0) for r in records]),
        "inliers_median": _median([r.get("n_inliers", 0) for r in ok]),
        "sigma_median": [float(x) for x in np.median(sig, axis=0)] if len(sig) else None,
        "pos_error_median": _median([r.get("pos_error") for r in ok]),
        "rot_error_median_deg": _median([r.get("rot_error_deg") for r in ok]),
        "pos_error_p90": (float(np.percentile([r["pos_error"] for r in ok if r.get("pos_error") is not None], 90))
                          if any(r.get("pos_error") is not None for r in ok) else None),
        "failures": len(records) - len(ok),
        "failure_reasons": reasons,
        "frames": len(records),
        "seconds_median": _median([r.get("seconds", {}).get("total") for r in records]),
    }


def compare_lod(drive, cfg, methods: list[str], lods=(2, 3), max_frames: int | None = None, seed: int = 0,
                progress: bool = True, scale: float = 1.0) -> dict:
    """Run every method with every LoD on the drive's frames; returns the JSON document of ``compare-lod``.

    scale < 1 works on downscaled images (and masks, and the camera) for speed."""
    from fusionloc.errors import InputError
    from fusionloc.frame_loop import GivenPriors, localize_frames
    from fusionloc.geometry import interpolate_poses, perturb_pose
    from fusionloc.pipeline import load_run_mesh
    from fusionloc.render import VirtualCamera

    if drive.reference is None or len(drive.reference) == 0:
        raise InputError(drive.root, "compare-lod needs a reference trajectory (the priors are the reference "
                         "perturbed)")
    frames = drive.frames[cfg.drive.first_frame:]
    if max_frames:
        frames = frames[:max_frames]
    if not frames:
        raise InputError(drive.root, "no frames to compare")
    T_ref_body = interpolate_poses(drive.reference.t, drive.reference.poses, np.array([f.t for f in frames]))
    T_true = [T @ drive.T_body_cam for T in T_ref_body]
    off_m, off_deg = cfg.run.prior_offset_m, cfg.run.prior_offset_deg
    # one prior per frame, the same for every method and LoD
    priors = [perturb_pose(T, np.random.default_rng([seed, f.index]), off_m, off_deg)
              for T, f in zip(T_true, frames)]
    camera = drive.camera if scale == 1.0 else drive.camera.scaled(scale)
    out: dict = {"drive": str(drive.root), "frames": len(frames), "scale": scale,
                 "image_size": [camera.width, camera.height], "prior": {"offset_m": off_m, "offset_deg": off_deg,
                 "seed": seed}, "lods": {}, "methods": {m: {} for m in methods}, "records": {m: {} for m in methods}}
    for lod in lods:
        if lod not in drive.models:
            log.warning("drive has no LoD%d model; LoD%d uses %s", lod, lod, drive.model_path(lod).name)
        t0 = time.perf_counter()
        vc = VirtualCamera(load_run_mesh(drive, lod, cfg))
        out["lods"][f"LoD{lod}"] = {"model": str(drive.model_path(lod)), "triangles": vc.mesh.n_triangles,
                                    "load_seconds": time.perf_counter() - t0}
        recs = localize_frames(frames, GivenPriors(priors, cfg.matching, "reference perturbed"), vc, camera, cfg,
                               lod=lod, methods=methods, T_true_cam=T_true, progress=progress, desc=f"LoD{lod}")
        for m in methods:
            out["methods"][m][f"LoD{lod}"] = summarise([r.to_json() for r in recs[m]])
            out["records"][m][f"LoD{lod}"] = [r.to_json() for r in recs[m]]
    return out


def _gain(a, b, larger_is_better: bool) -> str:
    """The paper's gain of LoD3 (b) over LoD2 (a) in percent; positive = LoD3 better."""
    if a is None or b is None or a == 0:
        return "-"
    g = (b - a) / a if larger_is_better else (a - b) / a
    return f"{100 * g:+.0f}%"


def _xyz(s) -> str:
    return "/".join(f"{x:.2f}" for x in s) if s else "-"


def _f(x, fmt="{:.2f}") -> str:
    return "-" if x is None else fmt.format(x)


def format_table(res: dict) -> str:
    """Plain-text table, one row per method: the paper's columns, then the true errors and failures."""
    l2, l3 = "LoD2", "LoD3"
    head = ["method", "feat L2", "feat L3", "gain", "sigma XYZ L2 [m]", "sigma XYZ L3 [m]", "gain XYZ",
            "pos err L2", "pos err L3", "rot L2 [deg]", "rot L3 [deg]", "fail L2", "fail L3"]
    rows = [head]
    for m, d in res["methods"].items():
        a, b = d.get(l2, {}), d.get(l3, {})
        sa, sb = a.get("sigma_median"), b.get("sigma_median")
        gains = "/".join(_gain(sa[i], sb[i], False) for i in range(3)) if sa and sb else "-"
        rows.append([m, _f(a.get("features_median"), "{:.0f}"), _f(b.get("features_median"), "{:.0f}"),
                     _gain(a.get("features_median"), b.get("features_median"), True),
                     _xyz(sa), _xyz(sb), gains, _f(a.get("pos_error_median")), _f(b.get("pos_error_median")),
                     _f(a.get("rot_error_median_deg")), _f(b.get("rot_error_median_deg")),
                     f"{a.get('failures', '-')}/{a.get('frames', '-')}",
                     f"{b.get('failures', '-')}/{b.get('frames', '-')}"])
    w = [max(len(r[i]) for r in rows) for i in range(len(head))]
    lines = ["  ".join(c.rjust(w[i]) if i else c.ljust(w[i]) for i, c in enumerate(r)) for r in rows]
    lines.insert(1, "-" * len(lines[0]))
    p = res["prior"]
    size = "x".join(map(str, res.get("image_size", []))) or "?"
    lines.append(f"{res['frames']} frames ({size}) of {res['drive']}; priors {p['offset_m']:g} m / "
                 f"{p['offset_deg']:g} deg off the reference (seed {p['seed']}). Medians; sigma and errors over the "
                 "fixes only. gain: LoD3 over LoD2, positive = LoD3 better (more features, smaller sigma).")
    return "\n".join(lines)


def resolve_methods(spec: str) -> list[str]:
    from fusionloc.errors import ConfigError
    from fusionloc.matching import PAPER_METHODS, matcher_names

    names = [n for n in matcher_names() if not n.startswith("_")]
    if spec.strip() in ("all", ""):
        return [m for m in PAPER_METHODS if m in names] + [m for m in names if m not in PAPER_METHODS]
    if spec.strip() == "paper":
        return list(PAPER_METHODS)
    out = [s.strip() for s in spec.split(",") if s.strip()]
    bad = [s for s in out if s not in names]
    if bad:
        raise ConfigError(f"--methods: unknown matcher {', '.join(bad)} (available: {', '.join(names)})")
    return out


def register(app: typer.Typer) -> None:
    @app.command("compare-lod")
    def compare_lod_cmd(
        target: Path = typer.Argument(..., help="A drive folder, or a config file (.toml) naming the drive."),
        methods: str = typer.Option("all", help="all, paper (the seven), or a comma list of matcher names."),
        json_out: Path = typer.Option(None, "--json", help="Write the table (and every per-frame record) here."),
        max_frames: int = typer.Option(None, "--max-frames", min=1, help="Use only the first N frames."),
        lods: str = typer.Option("2,3", help="Comma list of LoDs to compare."),
        offset_m: float = typer.Option(None, "--offset-m", min=0, help="Prior position offset (default 5 m)."),
        offset_deg: float = typer.Option(None, "--offset-deg", min=0, help="Prior rotation offset (default 5 deg)."),
        seed: int = typer.Option(0, help="Seed of the prior offsets."),
        scale: float = typer.Option(1.0, min=0.05, max=1.0, help="Work on images downscaled by this (speed)."),
        paper: bool = typer.Option(False, "--paper", help="The paper preset: no RANSAC on the 2D-2D matches, "
                                   "no re-render, the plain |normal| image."),
        no_progress: bool = typer.Option(False, "--no-progress"),
    ):
        """Every matcher with LoD2 and LoD3, in the layout of the paper's tables, with the true errors.

        Examples:
          fusionloc compare-lod DRIVE --max-frames 20 --json compare.json
          fusionloc compare-lod DRIVE --methods sobel,canny,model_edges --paper
        """
        from fusionloc.config import load_config, target_config
        from fusionloc.errors import ConfigError
        from fusionloc.pipeline import prepare_drive
        from fusionloc.types import to_jsonable

        cfg_path, over = target_config(target)
        r = over.setdefault("run", {})
        if offset_m is not None:
            r["prior_offset_m"] = offset_m
        if offset_deg is not None:
            r["prior_offset_deg"] = offset_deg
        if paper:
            over["matching"] = {"verification": {"enabled": False}, "rerender_rounds": 0,
                               "openings_shade": 1.0}
        cfg = load_config(cfg_path, over)
        try:
            lod_list = [int(x) for x in lods.split(",") if x.strip()]
        except ValueError:
            raise ConfigError(f"--lods: {lods!r} is not a comma list of integers") from None
        if not lod_list or any(x not in (1, 2, 3) for x in lod_list):
            raise ConfigError(f"--lods: {lods!r} (allowed: 1, 2, 3)")
        names = resolve_methods(methods)
        drive = prepare_drive(cfg, progress=not no_progress)
        res = compare_lod(drive, cfg, names, lod_list, max_frames or cfg.drive.max_frames, seed,
                          progress=not no_progress, scale=scale)
        typer.echo(format_table(res))
        if json_out is not None:
            json_out.parent.mkdir(parents=True, exist_ok=True)
            json_out.write_text(json.dumps(to_jsonable(res), indent=1, allow_nan=False))
            typer.echo(f"wrote {json_out}")
