"""Runs on Dask: several drives in parallel, and one drive's frames in parallel chunks (``run.prior = "offline"``).

A task is a pure function of paths and the effective configuration (as TOML text): workers read the drive
and the city model from shared storage, never a pickled mesh.  The run folder is chosen on the client and
handed to every task, so a task retried after its worker died writes into the same folder and resumes from
the frames already cached there.
"""

from __future__ import annotations

import contextlib
import glob
import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path

from fusionloc.config import FusionlocConfig, dump_config
from fusionloc.errors import FusionlocError

log = logging.getLogger("fusionloc.distributed")

#: times a task is run again after it raised (a worker's death is retried by the scheduler on its own,
#: up to ``distributed.scheduler.allowed-failures``)
RETRIES = 2


@dataclass
class DriveRun:
    """What a drive's run hands back to the client (small: no drive, no mesh)."""

    run_dir: Path
    metrics: dict
    name: str
    seconds: float
    frames: int
    summary: dict


def expand_targets(targets: list[str | Path]) -> list[Path]:
    """Targets as given, a quoted glob expanded (sorted); a pattern that matches nothing is an error."""
    out: list[Path] = []
    for t in targets:
        s = str(t)
        if not Path(s).exists() and any(c in s for c in "*?["):
            hits = sorted(glob.glob(s))
            if not hits:
                raise FusionlocError(f"{s}: the pattern matches no drive folder or config file")
            out.extend(Path(h) for h in hits)
        else:
            out.append(Path(s))
    return out


@contextlib.contextmanager
def dask_client(workers: int | None = None, scheduler: str | None = None):
    """A client of the cluster at ``scheduler``, else of a LocalCluster of ``workers`` processes."""
    from distributed import Client, LocalCluster

    if not log.isEnabledFor(logging.DEBUG):  # the cluster's own INFO lines would bury the run's output
        logging.getLogger("distributed").setLevel(logging.WARNING)
    if scheduler:
        try:
            client = Client(scheduler, timeout="20s")
        except OSError as e:
            raise FusionlocError(f"--scheduler {scheduler}: no Dask scheduler answers ({e})") from None
        with client:
            yield client
        return
    # one thread a process: open3d's ray casting and numpy's BLAS start their own threads, and N processes
    # with several threads each would oversubscribe the cores
    # and the workers' statistical profiler (a sample every 10 ms on the worker's event loop) is off: it
    # costs the frames CPU that a local run's dashboard seldom shows anyone
    import dask

    with dask.config.set({"distributed.worker.profile.enabled": False}), \
            LocalCluster(n_workers=max(int(workers or 1), 1), threads_per_worker=1, processes=True,
                         dashboard_address=":0", silence_logs=logging.ERROR) as cluster, Client(cluster) as client:
        yield client


def _config_of(config_text: str) -> FusionlocConfig:
    from fusionloc.config import load_config

    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib
    return load_config(None, tomllib.loads(config_text))


def choose_run_dir(cfg: FusionlocConfig, resume: bool = True) -> Path:
    """The run folder of ``cfg``: its unfinished identical run (resume), else a new one; config.toml written.
    The lock is released again: the drive's task takes it for the run."""
    from fusionloc.runs import open_run

    with open_run(cfg.run.out, dump_config(cfg), resume=resume) as run:
        return run.root


@contextlib.contextmanager
def _plain_errors():
    """A user error raised on a worker as a plain FusionlocError: the client unpickles it (InputError's
    own arguments do not survive pickling) and prints its one line."""
    try:
        yield
    except FusionlocError as e:
        if type(e) is FusionlocError:
            raise
        raise FusionlocError(str(e)) from None


def follow_worker_threads() -> None:
    """OpenCV's thread pool as wide as OMP_NUM_THREADS (the threads Dask's nanny gives a worker): OpenCV
    ignores that variable, and N worker processes with a pool over every core would oversubscribe them."""
    n = os.environ.get("OMP_NUM_THREADS", "")
    if n.isdigit() and int(n) > 0:
        import cv2

        cv2.setNumThreads(int(n))


def run_drive_task(config_text: str, run_dir: str, *chunks_done) -> DriveRun:
    """One drive through ``pipeline.run_pipeline`` into ``run_dir`` (frames already cached are replayed)."""
    from fusionloc.pipeline import run_pipeline
    from fusionloc.runs import RunFolder

    follow_worker_threads()
    with _plain_errors():
        res = run_pipeline(_config_of(config_text), run_dir=Path(run_dir), progress=False)
    folder = RunFolder(Path(run_dir))
    n = sum(folder.cached_frames(lod) for lod in folder.lods())
    return DriveRun(run_dir=res.run_dir, metrics=res.metrics, name=res.drive.name, seconds=res.seconds, frames=n,
                    summary=res.summary)


def localise_chunk_task(config_text: str, run_dir: str, start: int, stop: int) -> int:
    """Frames [start, stop) of an offline run localised into the run folder's cache, every LoD (the drive's
    run then finds them there, keyed to the same inputs and prior)."""
    from fusionloc.pipeline import frame_loop, prepare_inputs, runnable_lods
    from fusionloc.runs import RunFolder

    cfg = _config_of(config_text)
    follow_worker_threads()
    with _plain_errors():
        inputs = prepare_inputs(cfg, progress=False)
        cfg = runnable_lods(inputs.drive, cfg)  # the LoDs the drive's run localises
        folder = RunFolder(Path(run_dir))
        for lod in cfg.run.lods:
            cache = folder.frame_cache(lod, cfg, inputs.drive, inputs.gnss)
            frame_loop(inputs.drive, inputs.frames[start:stop], inputs.gnss, lod, cfg, cache=cache, progress=False)
    return stop - start


def chunk_bounds(n_frames: int, n_chunks: int) -> list[tuple[int, int]]:
    """``n_chunks`` contiguous ranges covering [0, n_frames), sizes within one of each other."""
    n_chunks = max(1, min(n_chunks, n_frames))
    edges = [round(i * n_frames / n_chunks) for i in range(n_chunks + 1)]
    return [(a, b) for a, b in zip(edges[:-1], edges[1:]) if b > a]


def submit_drive(client, cfg: FusionlocConfig, run_dir: Path, chunks_per_worker: int = 2, retries: int = RETRIES):
    """The future of one drive: an offline drive's frame chunks first (in parallel), then the drive's run."""
    text = dump_config(cfg)
    deps = []
    if cfg.run.prior == "offline":
        from fusionloc.pipeline import prepare_inputs

        frames = prepare_inputs(cfg, progress=False).frames  # on the client: a synthetic drive is simulated once
        n_workers = max(len(client.scheduler_info(n_workers=-1)["workers"]), 1)
        deps = [client.submit(localise_chunk_task, text, str(run_dir), a, b, retries=retries, pure=False,
                              key=f"chunk-{run_dir.name}-{a}-{b}")
                for a, b in chunk_bounds(len(frames), n_workers * chunks_per_worker)]
    return client.submit(run_drive_task, text, str(run_dir), *deps, retries=retries, pure=False,
                         key=f"drive-{run_dir.parent.name}-{run_dir.name}")


def run_drives(cfgs: list[FusionlocConfig], *, workers: int | None = None, scheduler: str | None = None,
               resume: bool = True, retries: int = RETRIES, run_dir: Path | None = None) -> list[DriveRun]:
    """Every config's drive in its own run folder, in parallel on Dask; the results in the configs' order.
    ``run_dir``: exactly this folder for a single drive (resumed)."""
    from distributed import wait

    from fusionloc.runs import point_latest

    if run_dir is not None and len(cfgs) != 1:
        raise FusionlocError(f"--run-dir {run_dir}: one folder for {len(cfgs)} drives; leave it out")
    with dask_client(workers, scheduler) as client:  # connected first: a wrong address leaves no folder
        run_dirs: list[Path] = []
        for cfg in cfgs:
            d = Path(run_dir) if run_dir is not None else choose_run_dir(cfg, resume)
            if d in run_dirs:  # two identical configs: the second gets its own folder
                d = choose_run_dir(cfg, resume=False)
            d.mkdir(parents=True, exist_ok=True)
            run_dirs.append(d)
        futures = [submit_drive(client, cfg, d, retries=retries) for cfg, d in zip(cfgs, run_dirs)]
        wait(futures)
        out = []
        for d, fut in zip(run_dirs, futures):
            if fut.status != "finished":
                exc = fut.exception()
                if isinstance(exc, FusionlocError):
                    raise FusionlocError(str(exc)) from None
                raise FusionlocError(f"{d}: the drive's task failed on Dask ({type(exc).__name__}: {exc}); "
                                     "run the same command again to resume it") from None
            out.append(fut.result())
    for cfg, res in zip(cfgs, out if run_dir is None else []):  # as a serial run: latest = the newest complete
        point_latest(cfg.run.out, res.run_dir)
    return out


def run_drives_cli(cfgs: list[FusionlocConfig], *, workers: int | None, scheduler: str | None, resume: bool,
                   run_dir: Path | None) -> None:
    """``fusionloc run D1 D2 ... --workers N``: the drives on Dask, each drive's table and folder printed."""
    import typer

    from fusionloc.pipeline_commands import _finish

    where = f"the Dask cluster at {scheduler}" if scheduler else f"{max(workers or 1, 1)} local Dask worker(s)"
    typer.echo(f"fusionloc run: {len(cfgs)} drive(s) on {where}")
    t0 = time.time()
    for cfg, res in zip(cfgs, run_drives(cfgs, workers=workers, scheduler=scheduler, resume=resume,
                                         run_dir=run_dir)):
        _finish(res, f"fusionloc run: {res.name} ({res.frames} frames), matcher {cfg.run.method}")
    typer.echo(f"all drives took {time.time() - t0:.0f} s")
