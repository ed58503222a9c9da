"""``fusionloc report`` (re-write a run's report.html) and ``fusionloc evaluate`` (metrics of TUM files)."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import typer

log = logging.getLogger("fusionloc.report")


def _run_mesh(run_dir: Path):
    """The city model of a run (from its config.toml), culled as the run did; None when it cannot be had."""
    try:
        from fusionloc.config import load_config
        from fusionloc.pipeline import load_run_mesh, prepare_drive

        cfg = load_config(run_dir / "config.toml")
        drive = prepare_drive(cfg, Path(cfg.run.out) / "drives", progress=False)
        return load_run_mesh(drive, cfg.run.lods[-1], cfg)
    except Exception as e:  # the report is still useful without footprints
        log.warning("no building footprints in the report (%s)", e)
        return None


def register(app: typer.Typer) -> None:
    @app.command()
    def report(run_dir: Path = typer.Argument(..., help="A run folder (logs/<stamp> or logs/latest)."),
               no_model: bool = typer.Option(False, "--no-model", help="Skip the building footprints.")):
        """Write (again) a run's self-contained report.html from its folder.

        Example: fusionloc report logs/latest
        """
        from fusionloc.errors import InputError
        from fusionloc.viz.report import write_report

        if not run_dir.is_dir():
            raise InputError(run_dir, "not a run folder")
        out = write_report(run_dir, None if no_model else _run_mesh(run_dir))
        typer.echo(str(out))

    @app.command()
    def evaluate(estimate: Path = typer.Argument(..., help="Estimated trajectory, TUM file."),
                 reference: Path = typer.Argument(..., help="Reference trajectory, TUM file (same timestamps)."),
                 cov: Path | None = typer.Option(None, help="(N,6,6) covariances (.npy) for the NEES."),
                 availability: float = typer.Option(float("nan"), help="Share of frames with a map fix, "
                                                    "passed through to the output."),
                 as_json: bool = typer.Option(False, "--json", help="Print the metrics as JSON.")):
        """Absolute errors of a TUM trajectory against a reference (no alignment; local ENU frame).

        Example: fusionloc evaluate logs/latest/lod3/trajectories/batch.tum logs/latest/reference.tum --json
        """
        import numpy as np

        from fusionloc.datasets.tum import read_tum
        from fusionloc.errors import InputError
        from fusionloc.evaluation import evaluate as _evaluate
        from fusionloc.types import Trajectory

        est = read_tum(estimate)
        ref = read_tum(reference)
        if cov is not None:
            c = np.load(cov)
            if c.shape != (len(est), 6, 6):
                raise InputError(cov, f"covariances have shape {c.shape}, expected ({len(est)}, 6, 6)")
            est = Trajectory(est.t, est.poses, c, est.name)
        m = _evaluate(est, ref, availability)
        if not np.isfinite(m["availability"]):
            m["availability"] = None
        if as_json:
            typer.echo(json.dumps(m, indent=2))
            return
        for k, v in m.items():
            if isinstance(v, dict):
                v = ", ".join(f"{kk}: {100 * vv:.0f}%" for kk, vv in v.items())
            elif isinstance(v, float):
                v = f"{v:.4f}"
            typer.echo(f"{k:<20}{v}")
