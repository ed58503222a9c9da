"""The wiring: drive -> per-frame map fixes (render, match, resect) -> estimators -> metrics, report, recording.

The steps of a run (``run_pipeline``): check the inputs, open the run folder (fusionloc.runs), localise
every frame per LoD (cached per frame, so a killed run resumes to the same result), fuse with each estimator,
evaluate against the reference where there is one, summarise, report, and mark the run complete.
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fusionloc.config import FusionlocConfig, dump_config
from fusionloc.datasets.drive import Drive, Frame, load_drive, read_image
from fusionloc.errors import InputError
from fusionloc.geometry import interpolate_poses
from fusionloc.runs import FrameCache, RunFolder, open_run, os_errors, read_record_entry, record_entry
from fusionloc.types import FrameRecord, GnssFix, MapFix, Trajectory, to_jsonable

log = logging.getLogger("fusionloc.pipeline")

# ------------------------------------------------------------------------------------------------- the drive
def resolve_data_path(path: str | Path) -> Path:
    """A data path as given, else relative to the repository root (configs say ``../shared/...``), else with
    ``../shared`` replaced by $FUSIONLOC_SHARED."""
    p = Path(path)
    if p.exists() or p.is_absolute():
        return p
    from fusionloc.config import CONFIG_DIR

    root = CONFIG_DIR.parent
    if (root / p).exists():
        return root / p
    shared = os.environ.get("FUSIONLOC_SHARED")
    parts = p.parts
    if shared and len(parts) >= 2 and parts[:2] == ("..", "shared"):
        return Path(shared).joinpath(*parts[2:])
    return p


def prepare_drive(cfg: FusionlocConfig, work_dir: Path | None = None, progress: bool = True) -> Drive:
    """The drive of a config: a folder, an adapter's output, or a synthetic drive (simulated once, cached)."""
    if cfg.drive.path:
        path = resolve_data_path(cfg.drive.path)
        if cfg.drive.adapter == "route3":
            from fusionloc.datasets.route3 import route3_drive

            return route3_drive(path, work_dir or Path(cfg.run.out) / "drives")
        return load_drive(path)
    from fusionloc.datasets.synthetic import simulate_drive

    s = cfg.simulate
    base = work_dir or Path(cfg.run.out) / "drives"
    folder = base / f"sim_{s.preset}_{s.frames}f_{s.width}x{s.height}_{s.rate_hz:g}hz_seed{s.seed}"
    if not (folder / "manifest.json").is_file():
        log.info("simulating a %s drive: %d frames at %dx%d (seed %d) -> %s", s.preset, s.frames, s.width,
                 s.height, s.seed, folder)
        tmp = folder.with_name(folder.name + ".partial")
        if tmp.exists():
            import shutil

            shutil.rmtree(tmp)
        simulate_drive(tmp, preset=s.preset, frames=s.frames, seed=s.seed, width=s.width, height=s.height,
                       rate_hz=s.rate_hz)
        os.replace(tmp, folder)
    return load_drive(folder)


def degrade_gnss(drive: Drive, cfg: FusionlocConfig) -> list[GnssFix]:
    """GNSS copies of the reference with the urban error model (for drives whose GNSS is the reference)."""
    from fusionloc.datasets.synthetic.gnss import degrade_reference_gnss

    if drive.reference is None:
        raise InputError(drive.root, "gnss_degrade needs a reference trajectory")
    return degrade_reference_gnss(drive.reference, drive.lever_arm, sigma_m=cfg.gnss_degrade.sigma_m,
                                  seed=cfg.gnss_degrade.seed)


def lod_model(drive: Drive, lod: int, cfg: FusionlocConfig) -> tuple[Path, bool, bool]:
    """(model file, LoD2 generalised from it, the drive has a model of this LoD) for a run at ``lod``."""
    generalize = cfg.run.generalize_lod3_to_lod2 and lod == 2 and 3 in drive.models
    return drive.model_path(3 if generalize else lod), generalize, generalize or lod in drive.models


def runnable_lods(drive: Drive, cfg: FusionlocConfig) -> FusionlocConfig:
    """``cfg`` with the LoDs of run.lods the drive can run on its own: a LoD it has no model for would repeat,
    on the same file, another requested LoD's run (an imported drive has its LoD2 model alone), and one with
    no model at or below it (a LoD3 model alone asked for LoD2) has none to run on; either is left out with a
    counted warning.  A LoD that is all a run asks for runs on the nearest lower model, or fails naming the
    drive's models."""
    from fusionloc.counted import count

    models: dict[int, tuple[Path, bool, bool]] = {}
    for lod in cfg.run.lods:
        try:
            models[lod] = lod_model(drive, lod, cfg)
        except InputError:
            if len(cfg.run.lods) == 1:
                raise
    owner: dict[tuple[Path, bool], int] = {}
    for lod, (path, generalize, own) in models.items():
        key = (path, generalize)
        if key not in owner or (own and not models[owner[key]][2]):
            owner[key] = lod
    kept = [lod for lod in cfg.run.lods if lod in owner.values()]
    if not kept:  # no requested LoD has a model: the first says which the drive has
        lod_model(drive, cfg.run.lods[0], cfg)
    for lod in cfg.run.lods:
        if lod in kept:
            continue
        if lod not in models:
            count(f"LoD{lod} not run: the drive has no model at LoD{lod} or below",
                  f"it has LoD {', '.join(map(str, sorted(drive.models)))}"
                  + ("; run.generalize_lod3_to_lod2 = true derives a LoD2 from the LoD3" if lod == 2 else ""))
        else:
            path, generalize, _ = models[lod]
            count(f"LoD{lod} not run: the drive has no LoD{lod} model",
                  f"LoD{owner[(path, generalize)]} runs on {path.name}; --lod {lod} alone would run it there too")
    if kept == list(cfg.run.lods):
        return cfg
    return cfg.model_copy(update={"run": cfg.run.model_copy(update={"lods": kept})})


def load_run_mesh(drive: Drive, lod: int, cfg: FusionlocConfig):
    """The drive's city model at ``lod`` in the drive's local frame, culled to the buildings near the track."""
    from fusionloc.citymodel.tiles import load_model_near
    from fusionloc.render import cull_near

    path, generalize, own = lod_model(drive, lod, cfg)
    if not own:
        log.warning("drive has no LoD%d model; LoD%d uses %s", lod, lod, path.name)
    track = drive.reference.positions if drive.reference is not None and len(drive.reference) else \
        np.array([g.position for g in drive.gnss]).reshape(-1, 3)
    mesh = load_model_near(path, track, cfg.run.cull_radius_m, lod=3 if generalize else lod,
                           generalize_to_lod2=generalize, source_crs=drive.crs, project_crs=drive.crs,
                           origin=drive.origin)
    if mesh.n_triangles == 0:
        raise InputError(path, f"the city model has no triangles at LoD {lod}")
    if len(track):
        mesh = cull_near(mesh, track, cfg.run.cull_radius_m)
    return mesh


# ----------------------------------------------------------------------------------------------- frame loop
@dataclass
class LodResult:
    lod: int
    fixes: list[MapFix]
    records: list[FrameRecord]
    trajectories: dict[str, Trajectory] = field(default_factory=dict)
    metrics: dict[str, dict] = field(default_factory=dict)
    fix_metrics: dict = field(default_factory=dict)  # the single map fixes against the reference
    fusion_left_out: dict = field(default_factory=dict)  # ok fixes the fusion did not use, per reason
    compass_headings: int = 0  # the photos' compass headings the estimators took


def _reference_at(drive: Drive, times: np.ndarray) -> np.ndarray | None:
    if drive.reference is None or len(drive.reference) == 0:
        return None
    return interpolate_poses(drive.reference.t, drive.reference.poses, times)


def frame_loop(drive: Drive, frames, gnss: list[GnssFix], lod: int, cfg: FusionlocConfig,
               cache: FrameCache | None = None, logger=None, progress: bool = True) -> LodResult:
    """Causal loop over the frames: prior -> frontend -> map fix; each record taken from ``cache`` when it holds
    one made from the same inputs and prior, else computed (and stored there, and read back: a fresh run
    continues exactly as a resumed one)."""
    from fusionloc.citymodel.tiles import WindowCamera
    from fusionloc.datasets.compass import compass_headings
    from fusionloc.frame_loop import localize_frames
    from fusionloc.frontend import with_reference_errors
    from fusionloc.prior import make_prior, prior_attitude
    from fusionloc.render import VirtualCamera

    times = np.array([f.t for f in frames])
    T_ref_body = _reference_at(drive, times)
    T_true_cam = None if T_ref_body is None else T_ref_body @ drive.T_body_cam
    state: dict = {"vc": None}

    def make_vc():
        if state["vc"] is None:  # a tile folder: the tiles near each frame, not the whole corridor at once
            generalize = cfg.run.generalize_lod3_to_lod2 and lod == 2 and 3 in drive.models
            tiled = None if generalize else WindowCamera.for_model(
                drive.model_path(lod), cfg.run.cull_radius_m, lod=lod, project_crs=drive.crs, origin=drive.origin,
                source_crs=drive.crs)
            state["vc"] = tiled if tiled is not None else VirtualCamera(load_run_mesh(drive, lod, cfg))
        return state["vc"]

    def cached(frame, prior) -> FrameRecord | None:
        if cache is None:
            return None
        return cache.get(frame.index, cache.key(frame, prior.T_world_cam), read_record_entry)

    def store(frame, prior, record: FrameRecord) -> FrameRecord:
        if cache is None:
            return FrameRecord.from_json(json.loads(json.dumps(record.to_json())))
        return cache.put(frame.index, cache.key(frame, prior.T_world_cam), record_entry(record), read_record_entry)

    def on_frame(frame, record, prior, image):
        if logger is None:
            return
        # a resumed run's recording shows the cached frames' renders too
        _log_frame(logger, drive, frame, lod, record.fix(), prior.T_world_cam, image, make_vc(), cfg)

    compass = compass_headings(drive, frames) if prior_attitude(cfg) == "compass" else None
    priors = make_prior(gnss, drive.T_body_cam, drive.lever_arm, cfg, lod, times, compass)
    records = localize_frames(frames, priors, make_vc, drive.camera, cfg, lod=lod, T_true_cam=T_true_cam,
                              cached=cached, store=store, on_frame=on_frame, progress=progress)[cfg.run.method]
    if isinstance(state["vc"], WindowCamera):
        log.info("LoD%d: the tile window held at most %d tiles and let go of %d", lod, state["vc"].held,
                 state["vc"].dropped)
    if T_true_cam is not None:
        records = with_reference_errors(records, Trajectory(times, T_true_cam))
    return LodResult(lod=lod, fixes=[r.fix() for r in records], records=records)


def _log_frame(logger, drive, frame, lod, fix, T_prior_cam, image, vc, cfg) -> None:
    """Real image, the virtual image at the final pose and the model edges drawn over the image."""
    try:
        from fusionloc.render.images import edge_image, normal_image
        from fusionloc.viz.overlays import log_frame_overlays

        if image is None:
            image = read_image(frame.image)
        cam = drive.camera.scaled(cfg.rerun.image_scale)
        small = _resize(image, cam)
        T = fix.T_world_cam if fix.ok else T_prior_cam
        edges_uv = virt = None
        if vc is not None:
            r = vc.render(cam, T)
            virt = normal_image(r)
            ev, eu = np.nonzero(edge_image(r))
            edges_uv = np.column_stack([eu, ev]).astype(float)
        logger.log_frame(frame.index, frame.t, cam, T, small, virtual_image=virt, edges_uv=edges_uv,
                         name=f"lod{lod}/camera")
        log_frame_overlays(logger, f"lod{lod}/camera", cam, small, frame.mask, cfg.matching, vc, T_prior_cam, fix)
    except Exception as e:  # the recording must never end a run
        log.debug("rerun frame %d: %s", frame.index, e)


def _resize(image: np.ndarray, cam) -> np.ndarray:
    import cv2

    if image.shape[1] == cam.width and image.shape[0] == cam.height:
        return image
    return cv2.resize(image, (cam.width, cam.height), interpolation=cv2.INTER_AREA)


# ------------------------------------------------------------------------------------------------ the run
@dataclass
class RunResult:
    run_dir: Path
    metrics: dict
    drive: Drive
    seconds: float
    summary: dict = field(default_factory=dict)


@dataclass
class RunInputs:
    """What a run works on, checked before any run folder exists (a bad drive leaves nothing behind)."""

    drive: Drive
    frames: list[Frame]
    gnss: list[GnssFix]
    times: np.ndarray
    reference: Trajectory | None  # at the frame times


def prepare_inputs(cfg: FusionlocConfig, progress: bool = True) -> RunInputs:
    drive = prepare_drive(cfg, Path(cfg.run.out) / "drives", progress)
    frames = drive.frames[cfg.drive.first_frame:]
    if cfg.drive.max_frames:
        frames = frames[:cfg.drive.max_frames]
    if len(frames) < 2:
        raise InputError(drive.root, f"needs at least 2 frames, has {len(frames)}")
    gnss = degrade_gnss(drive, cfg) if cfg.gnss_degrade.enabled else list(drive.gnss)
    if not gnss:
        raise InputError(drive.root, "the drive has no GNSS fixes")
    times = np.array([fr.t for fr in frames])
    ref = None
    if drive.reference is not None and len(drive.reference):
        ref = Trajectory(times, _reference_at(drive, times), name="reference")
    return RunInputs(drive, frames, gnss, times, ref)


def open_recording(cfg: FusionlocConfig, run: RunFolder, inputs: RunInputs, rerun_save: Path | None,
                   rerun_spawn: bool, rerun_connect: str | None):
    """(rerun logger with the model, the reference and the GNSS fixes logged, the model) or (None, None) when
    no sink is asked for."""
    if not (cfg.rerun.save or rerun_save or rerun_spawn or rerun_connect or cfg.rerun.spawn or cfg.rerun.connect):
        return None, None
    from fusionloc.viz.rerun_log import RerunLogger

    save = rerun_save or (run.rrd_path if cfg.rerun.save else None)
    logger = RerunLogger(save=save, spawn=rerun_spawn or cfg.rerun.spawn,
                         connect=rerun_connect or (cfg.rerun.connect or None))
    mesh = load_run_mesh(inputs.drive, cfg.run.lods[0], cfg)
    logger.log_model(mesh)
    if inputs.reference is not None:
        logger.log_trajectory("reference", inputs.reference)
    gnss = inputs.gnss
    gp = np.stack([np.eye(4)] * len(gnss))
    gp[:, :3, 3] = [g.position for g in gnss]
    logger.log_trajectory("gnss_fixes", Trajectory(np.array([g.t for g in gnss]), gp, name="gnss_fixes"))
    return logger, mesh


def localise(run: RunFolder, inputs: RunInputs, lod: int, cfg: FusionlocConfig, logger, progress: bool) -> LodResult:
    """Map fixes of every frame at ``lod`` (cached entries reused where they still fit), written to frames.jsonl."""
    cache = run.frame_cache(lod, cfg, inputs.drive, inputs.gnss)
    res = frame_loop(inputs.drive, inputs.frames, inputs.gnss, lod, cfg, cache=cache, logger=logger,
                     progress=progress)
    cache.report()
    run.write_frames(lod, res.records)
    return res


def fuse(run: RunFolder, inputs: RunInputs, res: LodResult, cfg: FusionlocConfig, logger) -> LodResult:
    """Every estimator over the GNSS and the LoD's map fixes; trajectories written, metrics where a reference is."""
    from fusionloc.datasets.compass import compass_fixes
    from fusionloc.evaluation import evaluate
    from fusionloc.fusion import run_estimator

    ok_fixes = [f for f in res.fixes if f.ok]
    availability = len(ok_fixes) / len(inputs.frames)
    ref = inputs.reference
    if ref is not None and ok_fixes:
        from fusionloc.evaluation import evaluate_fixes

        res.fix_metrics = to_jsonable(evaluate_fixes(
            np.array([f.t for f in ok_fixes]), np.stack([f.T_world_cam for f in ok_fixes]),
            np.stack([f.cov for f in ok_fixes]), ref, inputs.drive.T_body_cam, len(inputs.frames)))
    if inputs.gnss and any(n != "gnss" for n in cfg.run.estimators):
        from fusionloc.fusion import map_fixes_left_out

        res.fusion_left_out = {k: n for k, n in map_fixes_left_out(
            inputs.gnss, ok_fixes, inputs.drive.T_body_cam, inputs.drive.lever_arm, cfg.fusion,
            tuple(cfg.run.estimators)).items() if n}
    compass = compass_fixes(inputs.drive, inputs.frames) if cfg.fusion.compass.enabled else []
    res.compass_headings = len(compass)
    if compass:
        log.info("fusion: %d photos' compass headings as measurements (fusion.compass)", len(compass))
    for name in cfg.run.estimators:
        traj = run_estimator(name, inputs.times, inputs.gnss, ok_fixes, inputs.drive.T_body_cam,
                             inputs.drive.lever_arm, cfg.fusion, compass)
        run.write_trajectory(res.lod, name, traj)
        res.trajectories[name] = traj
        if ref is not None:
            res.metrics[name] = to_jsonable(evaluate(traj, ref, availability=availability if name != "gnss" else 0.0))
        if logger is not None:
            _log_estimate(logger, f"lod{res.lod}/{name}", traj, ref)
    run.write_metrics(res.metrics, res.lod)
    return res


def summarise(run: RunFolder, inputs: RunInputs, results: list[LodResult],
              focal: dict | None = None) -> tuple[dict, dict]:
    """metrics.json (against the reference, where there is one) and summary.json (what needs none); focal: how
    the focal length the fixes used was found (fusionloc.focal), in every LoD's entry."""
    from fusionloc.viz.summary import run_summary

    metrics = {f"lod{r.lod}": r.metrics for r in results if r.metrics}
    run.write_metrics(metrics)
    summary = run_summary(results, inputs.gnss, len(inputs.frames), inputs.drive.lever_arm, focal)
    run.write_summary(summary)
    return metrics, summary


def write_report(run: RunFolder, inputs: RunInputs, cfg: FusionlocConfig, mesh) -> None:
    """report.html; a report problem is a warning, never the loss of the results."""
    if not cfg.report.enabled:
        return
    try:
        from fusionloc.viz.report import write_report as write_html

        _write_gallery(run, inputs, cfg)
        write_html(run.root, mesh if mesh is not None else load_run_mesh(inputs.drive, cfg.run.lods[-1], cfg))
    except Exception as e:
        log.warning("report not written: %s", e)
        if log.isEnabledFor(logging.DEBUG):
            log.exception("report")


def _write_gallery(run: RunFolder, inputs: RunInputs, cfg: FusionlocConfig) -> None:
    """The report's pictures of a few frames per LoD; a problem costs the pictures, not the report."""
    from fusionloc.render import VirtualCamera
    from fusionloc.viz.overlays import write_gallery

    for lod in cfg.run.lods:
        try:
            vc = VirtualCamera(load_run_mesh(inputs.drive, lod, cfg))
            write_gallery(run, lod, inputs.frames, inputs.drive.camera, vc, cfg.matching)
        except Exception as e:
            log.warning("report gallery (LoD%d) not written: %s", lod, e)


def run_pipeline(cfg: FusionlocConfig, *, run_dir: Path | None = None, resume: bool = True,
                 progress: bool = True, rerun_save: Path | None = None, rerun_spawn: bool = False,
                 rerun_connect: str | None = None) -> RunResult:
    """One run into a locked run folder (``run_dir``, else resumed or new under ``cfg.run.out``); ``latest``
    points at it once it completed."""
    t_start = time.time()
    with os_errors():
        inputs = prepare_inputs(cfg, progress)
        cfg = runnable_lods(inputs.drive, cfg)
        with open_run(cfg.run.out, dump_config(cfg), run_dir=run_dir, resume=resume) as run:
            run.write_gnss(inputs.gnss)
            if inputs.reference is not None:
                run.write_reference(inputs.reference)
            logger, mesh = open_recording(cfg, run, inputs, rerun_save, rerun_spawn, rerun_connect)
            from fusionloc.focal import refine_run_focal  # inputs.drive gets the refined camera where it is refined

            focal = refine_run_focal(run, inputs, cfg, progress)
            try:
                results = [fuse(run, inputs, localise(run, inputs, lod, cfg, logger, progress), cfg, logger)
                           for lod in cfg.run.lods]
            finally:
                if logger is not None:
                    logger.close()
            metrics, summary = summarise(run, inputs, results, focal.to_json())
            write_report(run, inputs, cfg, mesh)
            seconds = time.time() - t_start
            run.finish(seconds, Path(cfg.run.out) if run_dir is None else None)
    return RunResult(run_dir=run.root, metrics=metrics, drive=inputs.drive, seconds=seconds, summary=summary)


def _log_estimate(logger, name: str, traj: Trajectory, ref: Trajectory | None) -> None:
    """An estimator's path, its 3-sigma position ellipsoids and, with a reference, its errors over time."""
    from fusionloc.geometry import pose_error, position_cov_world

    logger.log_trajectory(name, traj)
    if ref is not None:
        h = np.linalg.norm(traj.poses[:, :2, 3] - ref.poses[:, :2, 3], axis=1)
        rot = np.array([np.rad2deg(pose_error(T, R)[1]) for T, R in zip(traj.poses, ref.poses)])
        logger.log_error_series(name, traj.t, h, rot)
    if traj.cov is not None:
        cov3 = np.array([position_cov_world(T, c) for T, c in zip(traj.poses, traj.cov)])
        logger.log_covariances(name, traj.t, traj.poses[:, :3, 3], cov3)
