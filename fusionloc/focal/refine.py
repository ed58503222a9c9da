"""The drive's focal length refined against the city model.  A first pass localises frames with the initial focal;
the fixes with the most edge inliers are self-calibrated together (one focal shared by the views, each pose its
own: ``fusionloc.focal.frame``) and the focal refined by a profile of their cost (``fusionloc.focal.profile``),
whose per-view minima screen out views in a wrong basin; the run then localises every frame with the refined
focal.  Too few views that observe the focal keep the initial one, with a counted warning and the reason in the
summary; the run never fails for it.
"""

from __future__ import annotations

import functools
import json
import logging
import time
from collections import Counter
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np

from fusionloc.focal.config import FocalConfig
from fusionloc.focal.frame import View, calibrate_views, with_focal_scale
from fusionloc.focal.profile import profile_focal
from fusionloc.types import CameraModel

log = logging.getLogger("fusionloc.focal")


def intrinsics_source(drive: Any) -> str:
    """Where the drive's intrinsics come from: camera.json's ``intrinsics_source`` ("exif", "calibration",
    "camera_info", ...); a drive written before that field is "exif" where the manifest's meta.focal calls the
    focal uncertain (the photo importer's mark), else "unknown"."""
    try:
        man = json.loads((drive.root / "manifest.json").read_text())
        cam = json.loads((drive.root / man.get("camera", "camera.json")).read_text())
    except (OSError, ValueError, AttributeError, TypeError):
        man, cam = {}, {}
    src = cam.get("intrinsics_source") if isinstance(cam, dict) else None
    if isinstance(src, str) and src:
        return src
    focal = (drive.meta or {}).get("focal") if isinstance(getattr(drive, "meta", None), dict) else None
    return "exif" if isinstance(focal, dict) and focal.get("uncertain") else "unknown"


@dataclass
class FocalResult:
    """The outcome for the run: the focal the frames were localised with and how it was found.  scale, sigma_rel:
    refined / initial and its 1-sigma (relative); per_frame: each self-calibrated view's scale, sigma, use."""

    refined: bool
    reason: str
    intrinsics_source: str
    initial_fx: float
    initial_fy: float
    fx: float
    fy: float
    scale: float = 1.0
    sigma_rel: float | None = None
    frames_used: int = 0
    frames_calibrated: int = 0
    first_pass_frames: int = 0
    first_pass_fixes: int = 0
    lod: int | None = None
    seconds: float = 0.0  # the first passes and the estimates together
    rounds: list[dict] = field(default_factory=list)  # each round's scale (of its start), sigma, views
    summed_profile_scale: float | None = None  # profile: the last round's summed-profile minimum (of its start)
    per_frame: list[dict] = field(default_factory=list)

    @classmethod
    def kept(cls, camera: CameraModel, source: str, reason: str, **kw) -> FocalResult:
        return cls(False, reason, source, camera.fx, camera.fy, camera.fx, camera.fy, **kw)

    def to_json(self) -> dict:
        return asdict(self)

    def line(self) -> str:
        """The line printed after the run's table."""
        if self.refined:
            return (f"focal length: fx {self.initial_fx:.1f} -> {self.fx:.1f} px (x{self.scale:.4f} "
                    f"± {100 * (self.sigma_rel or 0):.2f} %) refined against the LoD{self.lod} model from "
                    f"{self.frames_used} of {self.frames_calibrated} views in {len(self.rounds)} round"
                    f"{'s' if len(self.rounds) != 1 else ''} (intrinsics from {self.intrinsics_source})")
        src = "camera.json" if self.intrinsics_source == "unknown" else self.intrinsics_source
        return f"focal length: fx {self.fx:.1f} px from {src}, not refined: {self.reason}"


def estimate(views: list[View], indices: list[int], camera: CameraModel, source: str, cfg: FocalConfig,
             me_cfg: Any, **kw) -> FocalResult:
    """One focal for the drive from its views by ``cfg.method``: the profile, whose per-view minima screen the
    views (``outlier_mad`` robust sigmas around their median) and give the sigma, or the joint adjustment, whose
    views must observe the focal (``max_frame_sigma_rel``); either must leave ``min_frames`` views."""
    per: list[dict[str, Any]] = [{"frame": i, "scale": None, "used": False, "why": ""} for i in indices]
    kw = dict(kw, frames_calibrated=len(views), per_frame=per)
    bound = np.log1p(cfg.max_change_rel)
    if cfg.method == "joint":
        joint = calibrate_views(views, me_cfg, cfg.levels, cfg.iterations)
        used = joint.view_sigma <= cfg.max_frame_sigma_rel
        for k, p in enumerate(per):
            p.update(scale=float(np.exp(joint.view_s[k])), sigma_rel=float(joint.view_sigma[k]), used=bool(used[k]),
                     why="" if used[k] else "focal not observed")
        s, sigma, n = joint.s, joint.sigma, int(used.sum())
    else:
        prof = profile_focal(views, me_cfg, cfg.max_change_rel, step=cfg.profile_step, iterations=cfg.iterations,
                             outlier_mad=cfg.outlier_mad)
        for k, p in enumerate(per):
            ok = bool(np.isfinite(prof.view_s[k]))
            p.update(scale=float(np.exp(prof.view_s[k])) if ok else None, used=bool(prof.used[k]),
                     why="" if prof.used[k] else ("outlier among the views" if ok else "no minimum in the range"))
        s, sigma, n = prof.s, prof.sigma, int(prof.used.sum())
        kw["summed_profile_scale"] = float(np.exp(prof.s_summed)) if np.isfinite(prof.s_summed) else None
    if n < cfg.min_frames:
        return FocalResult.kept(camera, source, f"{n} of {len(views)} views agree on the focal length "
                                f"(focal.min_frames = {cfg.min_frames})", **kw)
    if not np.isfinite(s) or abs(s) > bound:
        return FocalResult.kept(camera, source, f"the focal's minimum lies outside the searched range "
                                f"(focal.max_change_rel = {cfg.max_change_rel})", **kw)
    if cfg.prior_sigma_rel > 0 and not sigma <= cfg.prior_sigma_rel:
        return FocalResult.kept(camera, source, f"the views give the focal to ± {100 * sigma:.1f} %, no better than "
                                f"the initial one (focal.prior_sigma_rel = {cfg.prior_sigma_rel})", **kw)
    return _refined(camera, source, s, sigma, n, **kw)


def _refined(camera: CameraModel, source: str, s: float, sigma: float, n: int, **kw) -> FocalResult:
    k = float(np.exp(s))
    return FocalResult(True, "", source, camera.fx, camera.fy, camera.fx * k, camera.fy * k, scale=k,
                       sigma_rel=float(sigma), frames_used=n, **kw)


def spread_pick(items: list, n: int, key) -> list:
    """At most ``n`` of ``items`` (in order), spread over them: the best by ``key`` of each of n equal runs."""
    if len(items) <= n:
        return list(items)
    runs = np.array_split(np.arange(len(items)), n)
    return [items[max(r, key=lambda i: key(items[i]))] for r in runs if len(r)]


def views_of_fixes(drive: Any, frames: list, records: list, lod: int, cfg: Any) -> tuple[list[View], list[int]]:
    """The views to calibrate: the fixes with the most edge inliers, spread over the drive, each with its image's
    finest edge level and the model's edge samples rendered at the fix; (views, their frame indices)."""
    from fusionloc.frame_loop import frame_inputs
    from fusionloc.matching.model_edges.edges import RenderEdges
    from fusionloc.matching.model_edges.pyramid import image_pyramid
    from fusionloc.pipeline import load_run_mesh
    from fusionloc.render import VirtualCamera
    from fusionloc.segmentation.frames import PriorView, frame_masks, shipped_segmentation, sigmas_from_cov

    fcfg: FocalConfig = cfg.focal
    me_cfg = cfg.matching.model_edges
    ok = [(f, r) for f, r in zip(frames, records) if r.ok and r.T_world_cam is not None]
    chosen = spread_pick(ok, fcfg.max_frames, key=lambda fr: fr[1].n_inliers)
    if not chosen:
        return [], []
    camera = drive.camera
    vc = VirtualCamera(load_run_mesh(drive, lod, cfg))
    f = min(1.0, me_cfg.render_width / camera.width)
    render_cam = camera if f >= 1.0 else camera.scaled(f)
    views, indices = [], []
    counts: Counter = Counter()
    segment = functools.partial(shipped_segmentation, network=cfg.matching.shipped_network)
    for frame, rec in chosen:
        T = np.asarray(rec.T_world_cam, float)
        try:
            image, mask, sky = frame_inputs(frame, camera)
            sp, sr = sigmas_from_cov(rec.cov) if rec.cov is not None else (1.0, np.deg2rad(1.0))
            mask, sky = frame_masks(image, mask, sky, cfg.matching, counts, prior_view=PriorView(vc, camera, T, sp, sr),
                                    segment=segment)
            levels = image_pyramid(image, mask, sky, camera, me_cfg)[:max(1, fcfg.levels)]
            me = RenderEdges(vc.render(render_cam, T), me_cfg, camera.width).sample()
        except Exception as e:  # one unreadable view costs that view, never the run
            log.debug("focal: frame %d not calibrated: %s", frame.index, e)
            continue
        if len(me.xyz) >= me_cfg.min_points:
            views.append(View(levels, me, T, camera.width))
            indices.append(frame.index)
    return views, indices


def evenly(items: list, n: int) -> list:
    """At most ``n`` of ``items``, evenly spaced, first and last included."""
    if len(items) <= n:
        return list(items)
    return [items[i] for i in np.unique(np.linspace(0, len(items) - 1, n).round().astype(int))]


def refine_run_focal(run: Any, inputs: Any, cfg: Any, progress: bool = True) -> FocalResult:
    """The run's focal length: refined where ``cfg.focal.refine`` asks for it (auto: EXIF intrinsics), in which
    case ``inputs.drive`` gets the refined camera; the first pass's records are cached beside the LoD's cache."""
    from fusionloc.counted import count

    fcfg: FocalConfig = cfg.focal
    drive = inputs.drive
    source = intrinsics_source(drive)
    if fcfg.refine == "off" or (fcfg.refine == "auto" and source != "exif"):
        why = "focal.refine = off" if fcfg.refine == "off" else (
            "camera.json does not say where its intrinsics come from (intrinsics_source)" if source == "unknown"
            else f"intrinsics from {source}")
        return FocalResult.kept(drive.camera, source, why)
    lod = max(cfg.run.lods)
    frames = evenly(list(inputs.frames), fcfg.first_pass_frames)
    t0 = time.perf_counter()
    camera, res, rounds = drive.camera, None, []
    for r in range(fcfg.rounds):
        res_r = _round(run, inputs, replace(drive, camera=camera), frames, lod, cfg, source, r, progress)
        rounds.append({"scale": res_r.scale, "sigma_rel": res_r.sigma_rel, "frames_used": res_r.frames_used,
                       "first_pass_fixes": res_r.first_pass_fixes, "summed_profile_scale": res_r.summed_profile_scale,
                       "reason": res_r.reason})
        if not res_r.refined:
            break
        camera, res = with_focal_scale(camera, res_r.scale), res_r
        if abs(np.log(res_r.scale)) <= max(res_r.sigma_rel or 0.0, fcfg.rounds_tolerance_rel):
            break  # a further round would move the focal by less than it is known
    if res is None:  # not even the first round refined it
        res = res_r
    else:  # the rounds' scales compound; the sigma and the views are the last round's
        res = replace(res, initial_fx=drive.camera.fx, initial_fy=drive.camera.fy, fx=camera.fx, fy=camera.fy,
                      scale=camera.fx / drive.camera.fx)
    res.rounds = rounds
    res.seconds = time.perf_counter() - t0
    if res.refined:
        inputs.drive = replace(drive, camera=camera)
        log.info("%s", res.line())
    else:
        count("focal length not refined", res.reason)
    return res


def first_pass_config(cfg: Any) -> Any:
    """The run's configuration for the focal's first pass: the photo's edges, never the skyline alone, which
    hardly tells the focal length from the distance along the view (a longer focal and a step back draw the
    same roof line)."""
    me = cfg.matching.model_edges
    if not me.skyline_edges:
        return cfg
    return cfg.model_copy(update={"matching": cfg.matching.model_copy(
        update={"model_edges": me.model_copy(update={"skyline_edges": False})})})


def _round(run: Any, inputs: Any, drive: Any, frames: list, lod: int, cfg: Any, source: str, r: int,
           progress: bool) -> FocalResult:
    """One round: the first pass with ``drive``'s camera (cached per round), its views, the estimate."""
    from fusionloc.pipeline import frame_loop
    from fusionloc.run_cache import FrameCache, cache_base_key

    cfg = first_pass_config(cfg)
    folder = run.cache_dir(lod).parent / ("focal_cache" if r == 0 else f"focal_cache_{r + 1}")
    cache = FrameCache(folder, cache_base_key(cfg, drive, inputs.gnss, lod))
    log.info("focal: localising %d frames with fx %.1f px to refine it (LoD%d)", len(frames), drive.camera.fx, lod)
    first = frame_loop(drive, frames, inputs.gnss, lod, cfg, cache=cache, progress=progress)
    n_fix = sum(rec.ok for rec in first.records)
    views, indices = views_of_fixes(drive, frames, first.records, lod, cfg)
    if not views:
        return FocalResult.kept(drive.camera, source, "no map fix in the first pass", first_pass_frames=len(frames),
                                first_pass_fixes=0, lod=lod)
    return estimate(views, indices, drive.camera, source, cfg.focal, cfg.matching.model_edges,
                    first_pass_frames=len(frames), first_pass_fixes=n_fix, lod=lod)
