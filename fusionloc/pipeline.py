"""The wiring: drive -> per-frame map fixes (render, match, resect) -> estimators -> metrics, report, recording.

A run folder (``logs/<YYYY-mm-dd_HH-MM-SS>/``) holds everything needed to understand a run afterwards:
``config.toml`` (effective), ``reference.tum``, ``gnss.csv``, ``metrics.json``, per LoD ``lodN/frames.jsonl``,
``lodN/trajectories/*.tum`` (+ ``*_cov.npy``), ``lodN/metrics.json``, ``report.html`` and ``run.rrd``.

Per-frame results are cached in ``lodN/cache/`` (one atomically written JSON per frame), so a run killed at
any point continues where it stopped when the same command is given again, with the same final result: the
causal frame loop replays cached fixes through the predictor exactly as it first computed them.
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
from fusionloc.datasets.drive import Drive, load_drive, read_image
from fusionloc.datasets.tum import write_tum
from fusionloc.errors import InputError
from fusionloc.geometry import interpolate_poses
from fusionloc.types import FrameRecord, GnssFix, MapFix, Trajectory, to_jsonable

log = logging.getLogger("fusionloc.pipeline")

DONE_MARKER = "DONE"


# ----------------------------------------------------------------------------------------------- run folders
def new_run_dir(out: str | Path) -> Path:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    stamp = time.strftime("%Y-%m-%d_%H-%M-%S")
    run_dir = out / stamp
    k = 1
    while run_dir.exists():
        run_dir = out / f"{stamp}_{k}"
        k += 1
    run_dir.mkdir()
    return run_dir


def point_latest(out: str | Path, run_dir: Path) -> None:
    latest = Path(out) / "latest"
    tmp = Path(out) / ".latest.tmp"
    if tmp.is_symlink() or tmp.exists():
        tmp.unlink()
    tmp.symlink_to(run_dir.name)
    os.replace(tmp, latest)


def find_resumable(out: str | Path, config_text: str) -> Path | None:
    """The newest unfinished run in ``out`` made with the identical effective configuration."""
    out = Path(out)
    if not out.is_dir():
        return None
    runs = sorted((p for p in out.iterdir() if p.is_dir() and not p.is_symlink() and (p / "config.toml").is_file()),
                  key=lambda p: p.name, reverse=True)
    for p in runs[:20]:
        if not (p / DONE_MARKER).exists() and (p / "config.toml").read_text() == config_text:
            return p
    return None


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


# ------------------------------------------------------------------------------------------------ fix caching
def read_cached_record(path: Path) -> FrameRecord | None:
    """The cached FrameRecord of a frame, None when there is none (or one from before records held the fix)."""
    if not path.is_file():
        return None
    d = json.loads(path.read_text()).get("record") or {}
    return FrameRecord.from_json(d) if "reason_code" in d else None


def write_frames(path: Path, records: list[FrameRecord]) -> None:
    """frames.jsonl: one FrameRecord per line."""
    _atomic_write(path, "".join(json.dumps(r.to_json()) + "\n" for r in records))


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


def load_run_mesh(drive: Drive, lod: int, cfg: FusionlocConfig):
    """The drive's city model at ``lod`` in the drive's local frame, culled to the buildings near the track."""
    from fusionloc.citymodel.tiles import load_model_near
    from fusionloc.render import cull_near

    generalize = cfg.run.generalize_lod3_to_lod2 and lod == 2 and 3 in drive.models
    path = drive.model_path(3 if generalize else lod)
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


def _reference_at(drive: Drive, times: np.ndarray) -> np.ndarray | None:
    if drive.reference is None or len(drive.reference) == 0:
        return None
    return interpolate_poses(drive.reference.t, drive.reference.poses, times)


def frame_loop(drive: Drive, frames, gnss: list[GnssFix], lod: int, cfg: FusionlocConfig, lod_dir: Path,
               logger=None, progress: bool = True) -> LodResult:
    """Causal loop over the frames: prior -> frontend -> map fix; cached per frame."""
    from fusionloc.frame_loop import localize_frames
    from fusionloc.frontend import with_reference_errors
    from fusionloc.prior import CausalPrior
    from fusionloc.render import VirtualCamera

    cache = lod_dir / "cache"
    cache.mkdir(parents=True, exist_ok=True)
    times = np.array([f.t for f in frames])
    T_ref_body = _reference_at(drive, times)
    T_true_cam = None if T_ref_body is None else T_ref_body @ drive.T_body_cam
    state: dict = {"vc": None}

    def make_vc():
        state["vc"] = VirtualCamera(load_run_mesh(drive, lod, cfg))
        return state["vc"]

    def cached(frame, prior):
        return read_cached_record(cache / f"{frame.index:06d}.json")

    def store(frame, prior, record):
        path = cache / f"{frame.index:06d}.json"
        _atomic_write(path, json.dumps({"record": record.to_json()}))
        return read_cached_record(path)  # identical to a resumed run's

    def on_frame(frame, record, prior, image):
        if logger is not None:
            _log_frame(logger, drive, frame, lod, record.fix(), prior.T_world_cam, image, state["vc"], cfg)

    priors = CausalPrior(gnss, drive.T_body_cam, drive.lever_arm, cfg, lod)
    records = localize_frames(frames, priors, make_vc, drive.camera, cfg, lod=lod, T_true_cam=T_true_cam,
                              cached=cached, store=store, on_frame=on_frame, progress=progress)[cfg.run.method]
    if T_true_cam is not None:
        records = with_reference_errors(records, Trajectory(times, T_true_cam))
    write_frames(lod_dir / "frames.jsonl", records)
    return LodResult(lod=lod, fixes=[r.fix() for r in records], records=records)


def _log_frame(logger, drive, frame, lod, fix, T_prior_cam, image, vc, cfg) -> None:
    """Real image, the virtual image at the final pose and the model edges drawn over the image."""
    try:
        from fusionloc.render.images import edge_image, normal_image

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


def run_pipeline(cfg: FusionlocConfig, *, run_dir: Path | None = None, resume: bool = True,
                 progress: bool = True, rerun_save: Path | None = None, rerun_spawn: bool = False,
                 rerun_connect: str | None = None) -> RunResult:
    from fusionloc.evaluation import evaluate
    from fusionloc.fusion import run_estimator

    t_start = time.time()
    config_text = dump_config(cfg)
    out = Path(cfg.run.out)
    if run_dir is None:
        run_dir = find_resumable(out, config_text) if resume else None
        if run_dir is not None:
            log.info("resuming the unfinished run %s", run_dir)
        else:
            run_dir = new_run_dir(out)
        point_latest(out, run_dir)
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    _atomic_write(run_dir / "config.toml", config_text)

    drive = prepare_drive(cfg, out / "drives", progress)
    frames = drive.frames[cfg.drive.first_frame:]
    if cfg.drive.max_frames:
        frames = frames[:cfg.drive.max_frames]
    if len(frames) < 2:
        raise InputError(drive.root, f"needs at least 2 frames, has {len(frames)}")
    gnss = degrade_gnss(drive, cfg) if cfg.gnss_degrade.enabled else list(drive.gnss)
    if not gnss:
        raise InputError(drive.root, "the drive has no GNSS fixes")
    with open(run_dir / "gnss.csv", "w") as f:
        f.write("t,x,y,z,sigma_x,sigma_y,sigma_z\n")
        for g in gnss:
            f.write(",".join(f"{v:.6f}" for v in [g.t, *g.position, *g.sigma]) + "\n")
    times = np.array([fr.t for fr in frames])
    ref = None
    if drive.reference is not None and len(drive.reference):
        ref = Trajectory(times, _reference_at(drive, times), name="reference")
        write_tum(run_dir / "reference.tum", ref)

    logger = None
    want_rrd = cfg.rerun.save or rerun_save or rerun_spawn or rerun_connect or cfg.rerun.spawn or cfg.rerun.connect
    if want_rrd:
        from fusionloc.viz.rerun_log import RerunLogger

        save = rerun_save or (run_dir / "run.rrd" if cfg.rerun.save else None)
        logger = RerunLogger(save=save, spawn=rerun_spawn or cfg.rerun.spawn,
                             connect=rerun_connect or (cfg.rerun.connect or None))
        if ref is not None:
            logger.log_trajectory("reference", ref)
        gt = np.array([g.t for g in gnss])
        gp = np.stack([np.eye(4)] * len(gnss))
        gp[:, :3, 3] = [g.position for g in gnss]
        logger.log_trajectory("gnss_fixes", Trajectory(gt, gp, name="gnss_fixes"))

    all_metrics: dict[str, dict] = {}
    mesh_for_report = None
    for lod in cfg.run.lods:
        lod_dir = run_dir / f"lod{lod}"
        lod_dir.mkdir(exist_ok=True)
        if logger is not None and mesh_for_report is None:
            mesh_for_report = load_run_mesh(drive, lod, cfg)
            logger.log_model(mesh_for_report)
        res = frame_loop(drive, frames, gnss, lod, cfg, lod_dir, logger=logger, progress=progress)
        ok_fixes = [f for f in res.fixes if f.ok]
        availability = len(ok_fixes) / len(frames)
        lod_metrics = {}
        for name in cfg.run.estimators:
            traj = run_estimator(name, times, gnss, ok_fixes, drive.T_body_cam, drive.lever_arm, cfg.fusion)
            traj_dir = lod_dir / "trajectories"
            write_tum(traj_dir / f"{name}.tum", traj)
            if traj.cov is not None:
                np.save(traj_dir / f"{name}_cov.npy", traj.cov)
            if ref is not None:
                m = evaluate(traj, ref, availability=availability if name != "gnss" else 0.0)
                lod_metrics[name] = to_jsonable(m)
                if logger is not None:
                    _log_estimate(logger, f"lod{lod}/{name}", traj, ref)
        _atomic_write(lod_dir / "metrics.json", json.dumps(lod_metrics, indent=2))
        all_metrics[f"lod{lod}"] = lod_metrics
    _atomic_write(run_dir / "metrics.json", json.dumps(all_metrics, indent=2))
    if logger is not None:
        logger.close()
    if cfg.report.enabled:
        try:
            from fusionloc.viz.report import write_report

            if mesh_for_report is None:
                mesh_for_report = load_run_mesh(drive, cfg.run.lods[-1], cfg)
            write_report(run_dir, mesh_for_report)
        except Exception as e:  # a report problem must not lose the results
            log.warning("report not written: %s", e)
            if log.isEnabledFor(logging.DEBUG):
                log.exception("report")
    seconds = time.time() - t_start
    _atomic_write(run_dir / DONE_MARKER, f"{seconds:.1f} s\n")
    return RunResult(run_dir=run_dir, metrics=all_metrics, drive=drive, seconds=seconds)


def _log_estimate(logger, name: str, traj: Trajectory, ref: Trajectory) -> None:
    """An estimator's path, its errors against the reference over time, and its 3-sigma position ellipsoids."""
    from fusionloc.geometry import pose_error, position_cov_world

    logger.log_trajectory(name, traj)
    h = np.linalg.norm(traj.poses[:, :2, 3] - ref.poses[:, :2, 3], axis=1)
    rot = np.array([np.rad2deg(pose_error(T, R)[1]) for T, R in zip(traj.poses, ref.poses)])
    logger.log_error_series(name, traj.t, h, rot)
    if traj.cov is not None:
        cov3 = np.array([position_cov_world(T, c) for T, c in zip(traj.poses, traj.cov)])
        logger.log_covariances(name, traj.t, traj.poses[:, :3, 3], cov3)


# ------------------------------------------------------------------------------------------------- tables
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
