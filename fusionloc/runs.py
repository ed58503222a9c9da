"""The run folder: where a run's files live, how a run is started, resumed and finished, and its frame cache.

Layout of ``<out>/<YYYY-mm-dd_HH-MM-SS>/`` (every writer and reader of it is here, so nothing else spells a path):
    config.toml        the effective configuration
    gnss.csv           t,x,y,z,sigma_x,sigma_y,sigma_z of the GNSS fixes the run used (antenna, local frame)
    reference.tum      the reference at the frame times (absent for a drive without one)
    metrics.json       per LoD and estimator, against the reference
    summary.json       per LoD: map fixes used and refused (with reasons), their sigma, GNSS-fusion agreement
    report.html, run.rrd
    DONE               written last: the run completed
    lod<N>/frames.jsonl, lod<N>/metrics.json, lod<N>/trajectories/<estimator>.tum (+ <estimator>_cov.npy)
    lod<N>/cache/<frame>.json   one map fix per frame, keyed by a fingerprint of everything it depends on

``<out>/latest`` points at the newest completed run.  A run holds an exclusive lock on its folder, so a second
run cannot resume (and corrupt) a folder that another one is writing (fusionloc.run_lock).  The frame cache's
keys and entries are in fusionloc.run_cache; its names are imported from here.
"""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import os
import re
import shutil
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fusionloc.datasets.tum import read_tum, write_tum
from fusionloc.errors import InputError
from fusionloc.run_lock import FolderLock, RunFolderError
from fusionloc.run_lock import is_locked as is_locked
from fusionloc.types import FrameRecord, GnssFix, Trajectory
from fusionloc.types import to_jsonable as jsonable

log = logging.getLogger("fusionloc.runs")

DONE_MARKER = "DONE"
LATEST = "latest"
#: bumped when a cache entry's content changes meaning; older entries are then recomputed
CACHE_VERSION = 3
GNSS_HEADER = "t,x,y,z,sigma_x,sigma_y,sigma_z"


# ------------------------------------------------------------------------------------------------ OS errors
def os_error_message(e: OSError) -> str:
    """One line naming the path and what the system said (no traceback for a full or read-only disk)."""
    path = e.filename if e.filename is not None else "?"
    what = e.strerror or errno.errorcode.get(e.errno or 0, "") or str(e)
    return f"{path}: {what}"


@contextlib.contextmanager
def os_errors() -> Iterator[None]:
    """Turn an OSError raised inside into a RunFolderError naming its path."""
    try:
        yield
    except OSError as e:
        raise RunFolderError(os_error_message(e)) from e


# ---------------------------------------------------------------------------------------------- JSON helpers
def record_entry(record: FrameRecord) -> dict:
    """A frame's cache entry: its FrameRecord (which holds the fix)."""
    return {"record": record.to_json()}


def read_record_entry(d: dict) -> FrameRecord:
    """The inverse of record_entry; KeyError, TypeError or ValueError when the entry is malformed."""
    if not isinstance(d["record"], dict):
        raise ValueError("record is not a JSON object")
    return FrameRecord.from_json(d["record"])


# ------------------------------------------------------------------------------------------- atomic writes
def _tmp_name(path: Path) -> Path:
    return path.with_name(f".{path.name}.tmp{os.getpid()}")


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """A temporary path next to ``path`` to write to; it replaces ``path`` only when the block succeeds, so a
    reader (or a resume after kill -9) sees the old file or the new one, never half of one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_name(path)
    try:
        yield tmp
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:  # name the file meant, not its temporary twin
        raise OSError(e.errno, e.strerror or str(e), str(path)) from e
    finally:
        if tmp.exists():
            tmp.unlink()


def atomic_write_text(path: str | Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


# ------------------------------------------------------------------------------------------- the run folder
@dataclass
class RunFolder:
    """One run's folder: its paths, and the writers and readers of its tables."""

    root: Path
    created: bool = False  # made by this process (removed again if the run fails before any work)
    lock: FolderLock | None = field(default=None, repr=False)

    # paths
    @property
    def config_path(self) -> Path:
        return self.root / "config.toml"

    @property
    def gnss_path(self) -> Path:
        return self.root / "gnss.csv"

    @property
    def reference_path(self) -> Path:
        return self.root / "reference.tum"

    @property
    def metrics_path(self) -> Path:
        return self.root / "metrics.json"

    @property
    def summary_path(self) -> Path:
        return self.root / "summary.json"

    @property
    def report_path(self) -> Path:
        return self.root / "report.html"

    @property
    def rrd_path(self) -> Path:
        return self.root / "run.rrd"

    @property
    def done(self) -> bool:
        return (self.root / DONE_MARKER).is_file()

    def lod_dir(self, lod: int) -> Path:
        return self.root / f"lod{lod}"

    def frames_path(self, lod: int) -> Path:
        return self.lod_dir(lod) / "frames.jsonl"

    def cache_dir(self, lod: int) -> Path:
        return self.lod_dir(lod) / "cache"

    def gallery_path(self, lod: int, frame: int) -> Path:
        """The report's picture of one frame: segmentation and model outline at the prior and at the fix."""
        return self.lod_dir(lod) / "gallery" / f"frame_{frame:06d}.png"

    def trajectory_path(self, lod: int, estimator: str) -> Path:
        return self.lod_dir(lod) / "trajectories" / f"{estimator}.tum"

    def covariance_path(self, lod: int, estimator: str) -> Path:
        """(N,6,6) covariances of the trajectory's poses, [rotation, translation] in the body frame."""
        return self.lod_dir(lod) / "trajectories" / f"{estimator}_cov.npy"

    def lods(self) -> list[int]:
        """The LoDs this folder holds results of."""
        found = [re.fullmatch(r"lod(\d+)", p.name) for p in self.root.glob("lod*") if p.is_dir()]
        return sorted(int(m.group(1)) for m in found if m)

    def cached_frames(self, lod: int) -> int:
        """How many frames of ``lod`` have a cache entry (a killed run's progress)."""
        d = self.cache_dir(lod)
        return sum(1 for _ in d.glob("*.json")) if d.is_dir() else 0

    def has_work(self) -> bool:
        return any(self.cached_frames(lod) for lod in self.lods())

    # writers
    def write_config(self, text: str) -> None:
        atomic_write_text(self.config_path, text)

    def write_gnss(self, gnss: list[GnssFix]) -> None:
        rows = [",".join(f"{v:.6f}" for v in [g.t, *g.position, *g.sigma]) for g in gnss]
        atomic_write_text(self.gnss_path, "\n".join([GNSS_HEADER, *rows]) + "\n")

    def write_reference(self, ref: Trajectory) -> None:
        with atomic_path(self.reference_path) as tmp:
            write_tum(tmp, ref)

    def write_frames(self, lod: int, records: list[FrameRecord]) -> None:
        atomic_write_text(self.frames_path(lod), "".join(json.dumps(r.to_json()) + "\n" for r in records))

    def write_trajectory(self, lod: int, name: str, traj: Trajectory) -> None:
        path = self.trajectory_path(lod, name)
        with atomic_path(path) as tmp:
            write_tum(tmp, traj)
        cov_path = self.covariance_path(lod, name)
        if traj.cov is not None:
            with atomic_path(cov_path) as tmp, open(tmp, "wb") as f:
                np.save(f, np.asarray(traj.cov))
        elif cov_path.exists():
            cov_path.unlink()

    def write_metrics(self, metrics: dict, lod: int | None = None) -> None:
        path = self.metrics_path if lod is None else self.lod_dir(lod) / "metrics.json"
        atomic_write_text(path, json.dumps(jsonable(metrics), indent=2))

    def write_summary(self, summary: dict) -> None:
        atomic_write_text(self.summary_path, json.dumps(jsonable(summary), indent=2))

    # readers (None or empty for a missing file; InputError naming the file for a malformed one)
    def read_config_text(self) -> str:
        return self.config_path.read_text() if self.config_path.is_file() else ""

    def read_gnss(self) -> np.ndarray | None:
        """(M,7) t,x,y,z,sigma_x,sigma_y,sigma_z."""
        if not self.gnss_path.is_file():
            return None
        try:
            a = np.loadtxt(self.gnss_path, delimiter=",", skiprows=1, ndmin=2)
        except ValueError as e:
            raise InputError(self.gnss_path, f"not a table of numbers ({e})") from None
        if a.size and a.shape[1] != 7:
            raise InputError(self.gnss_path, f"{a.shape[1]} columns, wanted 7 ({GNSS_HEADER})")
        return a.reshape(-1, 7)

    def read_gnss_fixes(self) -> list[GnssFix]:
        a = self.read_gnss()
        return [] if a is None else [GnssFix(float(r[0]), r[1:4].copy(), r[4:7].copy()) for r in a]

    def read_reference(self) -> Trajectory | None:
        return read_tum(self.reference_path, name="reference") if self.reference_path.is_file() else None

    def read_json(self, path: Path) -> dict:
        if not path.is_file():
            return {}
        try:
            d = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise InputError(path, f"not JSON ({e})") from None
        if not isinstance(d, dict):
            raise InputError(path, "not a JSON object")
        return d

    def read_metrics(self, lod: int | None = None) -> dict:
        return self.read_json(self.metrics_path if lod is None else self.lod_dir(lod) / "metrics.json")

    def read_summary(self) -> dict:
        return self.read_json(self.summary_path)

    def read_frames(self, lod: int) -> tuple[list[dict], int]:
        """The per-frame records of ``lod`` and how many lines were not JSON objects."""
        path = self.frames_path(lod)
        if not path.is_file():
            return [], 0
        records, bad = [], 0
        for line in path.read_text().splitlines():
            if not line.strip():
                continue
            try:
                r = json.loads(line)
            except json.JSONDecodeError:
                r = None
            if isinstance(r, dict):
                records.append(r)
            else:
                bad += 1
        return records, bad

    def read_trajectories(self, lod: int) -> tuple[dict[str, Trajectory], list[str]]:
        """Every estimator's trajectory of ``lod`` (with its covariances where they fit) and notes on what did not."""
        out: dict[str, Trajectory] = {}
        notes: list[str] = []
        for tum in sorted((self.lod_dir(lod) / "trajectories").glob("*.tum")):
            traj = read_tum(tum, name=tum.stem)
            cov_path = self.covariance_path(lod, tum.stem)
            cov = np.load(cov_path) if cov_path.is_file() else None
            if cov is not None and cov.shape != (len(traj), 6, 6):
                notes.append(f"{cov_path.relative_to(self.root)}: shape {cov.shape} does not fit {len(traj)} poses")
                cov = None
            out[tum.stem] = Trajectory(traj.t, traj.poses, cov, tum.stem)
        return out, notes

    def frame_cache(self, lod: int, cfg: Any, drive: Any, gnss: list[GnssFix]) -> FrameCache:
        """The cache of ``lod``'s map fixes, keyed to this configuration and these inputs."""
        return FrameCache(self.cache_dir(lod), cache_base_key(cfg, drive, gnss, lod))

    # the end of a run
    def finish(self, seconds: float, out: Path | None = None) -> None:
        """Mark the run complete and, for a run started into ``out``, point ``out/latest`` at it."""
        atomic_write_text(self.root / DONE_MARKER, f"{seconds:.1f} s\n")
        if out is not None:
            point_latest(out, self.root)


# ------------------------------------------------------------------------------------ new / resume / latest
def new_run_dir(out: str | Path) -> Path:
    """A new, empty folder named by the time (a suffix when that name is taken)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    stamp = time.strftime("%Y-%m-%d_%H-%M-%S")
    for k in range(1000):
        run_dir = out / (stamp if k == 0 else f"{stamp}_{k}")
        try:
            run_dir.mkdir()
        except FileExistsError:
            continue
        return run_dir
    raise RunFolderError(f"{out}: no free run folder name for {stamp}")


def point_latest(out: str | Path, run_dir: Path) -> None:
    out = Path(out)
    tmp = out / f".{LATEST}.tmp{os.getpid()}"
    if tmp.is_symlink() or tmp.exists():
        tmp.unlink()
    tmp.symlink_to(run_dir.name)
    os.replace(tmp, out / LATEST)


def latest(out: str | Path) -> RunFolder | None:
    """The newest completed run in ``out``."""
    p = Path(out) / LATEST
    return RunFolder(p.resolve()) if p.is_symlink() and p.resolve().is_dir() else None


def run_folders(out: str | Path) -> list[RunFolder]:
    """The run folders in ``out``, newest first."""
    out = Path(out)
    if not out.is_dir():
        return []
    dirs = [p for p in out.iterdir() if p.is_dir() and not p.is_symlink() and (p / "config.toml").is_file()]
    return [RunFolder(p) for p in sorted(dirs, key=lambda p: p.name, reverse=True)]


def find_resumable(out: str | Path, config_text: str) -> RunFolder | None:
    """The newest unfinished run in ``out`` made with the identical effective configuration."""
    for run in run_folders(out)[:20]:
        if not run.done and run.read_config_text() == config_text:
            return run
    return None


@contextlib.contextmanager
def open_run(out: str | Path, config_text: str, *, run_dir: Path | None = None,
             resume: bool = True) -> Iterator[RunFolder]:
    """The locked run folder of a run: ``run_dir`` itself, else the unfinished identical run in ``out``
    (``resume``), else a new one.  A folder this call made is removed again when the block fails before any
    frame was computed, so failed starts leave nothing behind; ``latest`` is left to ``RunFolder.finish``."""
    out = Path(out)
    if run_dir is not None:
        run = RunFolder(Path(run_dir), created=not Path(run_dir).exists())
        run.root.mkdir(parents=True, exist_ok=True)
        run.lock = FolderLock(run.root).acquire()
    else:
        out.mkdir(parents=True, exist_ok=True)
        with FolderLock(out):  # choosing and locking a folder is one step for concurrent starts
            found = find_resumable(out, config_text) if resume else None
            if found is not None:
                run = found
                log.info("resuming the unfinished run %s", run.root)
            else:
                run = RunFolder(new_run_dir(out), created=True)
            run.lock = FolderLock(run.root).acquire()
    try:
        (run.root / DONE_MARKER).unlink(missing_ok=True)  # a folder being written is not complete
        run.write_config(config_text)
        yield run
    except BaseException:
        if run.created and not run.has_work():
            shutil.rmtree(run.root, ignore_errors=True)
        raise
    finally:
        run.lock.release()


# the frame cache lives in fusionloc.run_cache; its names are part of the run folder's interface
from fusionloc.run_cache import FrameCache as FrameCache  # noqa: E402
from fusionloc.run_cache import cache_base_key as cache_base_key  # noqa: E402
from fusionloc.run_cache import config_fingerprint as config_fingerprint  # noqa: E402
from fusionloc.run_cache import file_stamp as file_stamp  # noqa: E402
from fusionloc.run_cache import inputs_fingerprint as inputs_fingerprint  # noqa: E402
