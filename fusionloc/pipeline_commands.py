"""The commands a user meets first: ``demo``, ``run``, ``config dump``."""

from __future__ import annotations

from pathlib import Path

import typer

config_app = typer.Typer(help="Inspect the configuration.", no_args_is_help=True)


def _rerun_opts():
    return (
        typer.Option(None, "--rerun-save", help="Also write the rerun recording to this .rrd file."),
        typer.Option(False, "--rerun-spawn", help="Stream the recording to a newly spawned rerun viewer."),
        typer.Option(None, "--rerun-connect", help="Stream to a running rerun viewer at ADDR (e.g. rerun+http://127.0.0.1:9876/proxy)."),
    )


def _finish(res, title: str) -> None:
    from fusionloc.runs import RunFolder
    from fusionloc.viz.summary import fix_metrics_lines, focal_line, fusion_left_out_lines, metrics_table, summary_table

    typer.echo("")
    typer.echo(title)
    if res.metrics:
        typer.echo(metrics_table(res.metrics))
        for line in fix_metrics_lines(res.summary or {}):
            typer.echo(line)
    else:
        typer.echo("(no reference trajectory: what the run can say without one)")
        typer.echo(summary_table(res.summary))
    for line in fusion_left_out_lines(res.summary or {}):
        typer.echo(line)
    if focal_line(res.summary or {}):
        typer.echo(focal_line(res.summary or {}))
    typer.echo("")
    typer.echo(f"results:   {res.run_dir}")
    run = RunFolder(res.run_dir)
    for path in (run.metrics_path, run.summary_path, run.report_path, run.rrd_path):
        if path.exists():
            typer.echo(f"  {path.name:<12} {path}")
    typer.echo(f"took {res.seconds:.0f} s")


def _check_reference(cfg) -> None:
    """A reference-perturbed prior on a drive folder without a reference: refused before any frame is localised
    (the prior would otherwise ask for it at the first frame, after the focal length's first pass)."""
    from fusionloc.datasets.drive import has_reference
    from fusionloc.errors import ConfigError
    from fusionloc.pipeline import resolve_data_path
    from fusionloc.prior import prior_attitude

    needs = cfg.run.prior == "reference_perturbed" or prior_attitude(cfg) == "reference_perturbed"
    if needs and cfg.drive.path and cfg.drive.adapter == "folder" and not has_reference(
            resolve_data_path(cfg.drive.path)):
        raise ConfigError(f"{cfg.drive.path}: run.prior / run.prior_attitude = reference_perturbed needs a drive "
                          f"with a reference (reference.tum; for photos: import photos --reference POSES.tum)")


def register(app: typer.Typer) -> None:
    rs, rspawn, rconn = _rerun_opts()

    @app.command()
    def demo(
        frames: int = typer.Option(None, help="Frames of the synthetic drive (default from configs/demo.toml)."),
        seed: int = typer.Option(None, help="Seed of the synthetic city, drive and GNSS."),
        out: Path = typer.Option(None, help="Where run folders go (default logs/)."),
        no_progress: bool = typer.Option(False, "--no-progress", help="No progress bars."),
        rerun_save: Path | None = rs, rerun_spawn: bool = rspawn, rerun_connect: str | None = rconn,
    ):
        """Simulate a street canyon, localise against LoD2 and LoD3, fuse with every estimator, print the table.

        Example: fusionloc demo            (results in logs/latest/)
        """
        from fusionloc.config import CONFIG_DIR, load_config
        from fusionloc.pipeline import run_pipeline

        over: dict = {}
        if frames is not None:
            over.setdefault("simulate", {})["frames"] = frames
        if seed is not None:
            over.setdefault("simulate", {})["seed"] = seed
            over.setdefault("gnss_degrade", {})["seed"] = seed
        if out is not None:
            over.setdefault("run", {})["out"] = str(out)
        cfg = load_config(CONFIG_DIR / "demo.toml", over)
        res = run_pipeline(cfg, progress=not no_progress, rerun_save=rerun_save, rerun_spawn=rerun_spawn,
                           rerun_connect=rerun_connect)
        _finish(res, f"fusionloc demo: {cfg.simulate.preset} drive, {cfg.simulate.frames} frames, "
                     f"matcher {cfg.run.method}, LoD {' and '.join(map(str, cfg.run.lods))}")

    @app.command()
    def run(
        targets: list[Path] = typer.Argument(..., help="Config files (.toml) or drive folders (or a quoted glob)."),
        estimators: str = typer.Option(None, help="Comma list of gnss,ekf,isam2,batch."),
        lod: list[int] = typer.Option(None, "--lod", help="LoD to use (2 or 3); repeat for both."),
        method: str = typer.Option(None, help="Matcher name (see `fusionloc compare-lod --help`)."),
        out: Path = typer.Option(None, "--out", help="Where run folders go (default logs/)."),
        run_dir: Path = typer.Option(None, "--run-dir", help="Write into exactly this folder (resumes it)."),
        fresh: bool = typer.Option(False, "--fresh", help="A new run folder, not the unfinished identical run."),
        max_frames: int = typer.Option(None, help="Use only the first N frames."),
        platform: str = typer.Option(None, help="vehicle (a car: motion model, heading from the GNSS track) or "
                                     "handheld (photos seconds to minutes apart: no car constraints, attitude "
                                     "unknown unless given)."),
        prior: str = typer.Option(None, help="The prior's position: causal (GNSS and the map fixes so far), gnss, "
                                  "reference_perturbed (the reference moved by run.prior_offset_m), or offline "
                                  "(the GNSS smoother)."),
        prior_attitude: str = typer.Option(None, help="The prior's attitude: track (the GNSS track), given (with "
                                           "--prior-heading), compass (each photo's EXIF GPSImgDirection), "
                                           "reference_perturbed (the reference turned by --prior-offset-deg), "
                                           "unknown (the frontend searches the heading)."),
        prior_heading: float = typer.Option(None, help="Given attitude: compass heading, degrees from grid north."),
        prior_offset_deg: float = typer.Option(None, min=0, help="Turn of a reference_perturbed attitude (deg)."),
        no_progress: bool = typer.Option(False, "--no-progress"),
        workers: int = typer.Option(None, help="Run on N local Dask processes (drives, offline frame chunks)."),
        scheduler: str = typer.Option(None, help="Run on the Dask cluster at this address (tcp://HOST:8786)."),
        rerun_save: Path | None = rs, rerun_spawn: bool = rspawn, rerun_connect: str | None = rconn,
    ):
        """Run the pipeline on a drive folder or a config file and write a run folder.

        Examples:
          fusionloc run configs/demo.toml
          fusionloc run DRIVE --lod 3 --method model_edges --estimators ekf,batch --out logs
          fusionloc run PHOTOS_DRIVE --platform handheld --prior-attitude reference_perturbed --prior-offset-deg 5
          fusionloc run configs/route3.toml
          fusionloc run drives/a drives/b --workers 2     (one run folder each, in parallel)
        """
        from fusionloc.config import load_config, target_config
        from fusionloc.distributed import expand_targets
        from fusionloc.errors import FusionlocError
        from fusionloc.pipeline import run_pipeline

        cfgs = []
        for target in expand_targets(targets):
            cfg_path, over = target_config(target)
            r = over.setdefault("run", {})
            if estimators:
                r["estimators"] = [e.strip() for e in estimators.split(",") if e.strip()]
            if lod:
                r["lods"] = list(lod)
            if method:
                r["method"] = method
            if out is not None:
                r["out"] = str(out)
            if max_frames:
                over.setdefault("drive", {})["max_frames"] = max_frames
            for key, value in (("platform", platform), ("prior", prior), ("prior_attitude", prior_attitude),
                               ("prior_heading_deg", prior_heading), ("prior_offset_deg", prior_offset_deg)):
                if value is not None:
                    r[key] = value
            if prior_heading is not None and prior_attitude is None:
                r["prior_attitude"] = "given"
            cfgs.append(cfg := load_config(cfg_path, over))
            from fusionloc.matching import MATCHERS

            if cfg.run.method not in MATCHERS:
                raise FusionlocError(f"run.method: unknown matcher '{cfg.run.method}' (allowed: {', '.join(MATCHERS)})")
            _check_reference(cfg)
        if workers or scheduler or len(cfgs) > 1:
            from fusionloc.distributed import run_drives_cli

            return run_drives_cli(cfgs, workers=workers, scheduler=scheduler, resume=not fresh, run_dir=run_dir)
        res = run_pipeline(cfg, run_dir=run_dir, resume=not fresh, progress=not no_progress,
                           rerun_save=rerun_save, rerun_spawn=rerun_spawn, rerun_connect=rerun_connect)
        _finish(res, f"fusionloc run: {res.drive.name}, matcher {cfg.run.method}")

    @config_app.command("dump")
    def config_dump(path: Path = typer.Argument(None, help="A config file to resolve (presets included).")):
        """Print the effective configuration (the defaults, or PATH resolved over them) as TOML.

        Example: fusionloc config dump > my.toml
        """
        from fusionloc.config import dump_config, load_config

        typer.echo(dump_config(load_config(path)), nl=False)

    app.add_typer(config_app, name="config")
