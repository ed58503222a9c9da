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
run cannot resume (and corrupt) a folder that another one is writing.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import json
import logging
import os
import re
import shutil
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from fusionloc.datasets.tum import read_tum, write_tum
from fusionloc.errors import FusionlocError, InputError
from fusionloc.types import FrameRecord, GnssFix, Trajectory
from fusionloc.types import to_jsonable as jsonable

log = logging.getLogger("fusionloc.runs")

DONE_MARKER = "DONE"
LATEST = "latest"
LOCK_NAME = ".lock"
#: bumped when a cache entry's content changes meaning; older entries are then recomputed
CACHE_VERSION = 3
GNSS_HEADER = "t,x,y,z,sigma_x,sigma_y,sigma_z"
T = TypeVar("T")


class RunFolderError(FusionlocError):
    """The run folder cannot be used: locked by another run, or the disk refused a write."""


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


# ---------------------------------------------------------------------------------------------- the lock
class FolderLock:
    """An exclusive advisory lock (flock) on ``folder/.lock`` holding the owner's pid.  The kernel releases it
    when the process ends, killed or not, so a lock never outlives its run."""

    def __init__(self, folder: Path):
        self.path = Path(folder) / LOCK_NAME
        self.fd: int | None = None

    def holder(self) -> str:
        try:
            pid = self.path.read_text().strip()
        except OSError:
            pid = ""
        return f"pid {pid}" if pid else "a process"

    def acquire(self) -> FolderLock:
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise RunFolderError(f"{self.path.parent}: another fusionloc run ({self.holder()}) is writing this "
                                 "folder; wait for it to end, or start a new folder with --fresh") from None
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self.fd = fd
        return self

    def release(self) -> None:
        if self.fd is not None:
            with contextlib.suppress(OSError):
                os.ftruncate(self.fd, 0)
            os.close(self.fd)  # closing drops the flock
            self.fd = None

    def __enter__(self) -> FolderLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()


def is_locked(folder: Path) -> bool:
    """Whether a live run holds ``folder``'s lock."""
    path = Path(folder) / LOCK_NAME
    if not path.is_file():
        return False
    fd = os.open(path, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    finally:
        os.close(fd)
    return False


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
        return FrameCache(self.cache_dir(lod), _sha(config_fingerprint(cfg), inputs_fingerprint(drive, gnss, lod)))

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
        run.write_config(config_text)
        yield run
    except BaseException:
        if run.created and not run.has_work():
            shutil.rmtree(run.root, ignore_errors=True)
        raise
    finally:
        run.lock.release()


# ------------------------------------------------------------------------------------------- fingerprints
def _sha(*parts: Any) -> str:
    h = hashlib.sha256()
    for p in parts:
        if isinstance(p, np.ndarray):
            h.update(np.ascontiguousarray(p, dtype=np.float64).tobytes())
        else:
            h.update(str(p).encode())
        h.update(b"\0")
    return h.hexdigest()


def file_stamp(path: Path | None) -> str:
    """A file's identity for the cache: size and modification time (a rewrite changes them, a copy of the drive
    that keeps the times does not)."""
    if path is None:
        return "-"
    path = Path(path)
    if path.is_dir():  # a folder of tiles: a tile rewritten in place leaves the folder's own time as it was
        return _sha(*(f"{p.relative_to(path)}={file_stamp(p)}" for p in sorted(path.rglob("*")) if p.is_file()))
    try:
        st = path.stat()
    except OSError:
        return "absent"
    return f"{st.st_size}:{st.st_mtime_ns}"


#: configuration parts that never change a frame's map fix (the drive itself is fingerprinted by its inputs)
_NOT_PER_FRAME = {"rerun": True, "report": True, "run": {"out", "estimators", "lods"}, "drive": {"path"}}


def config_fingerprint(cfg: Any) -> str:
    """The configuration that can change a map fix (pydantic model; output and display settings left out)."""
    return _sha(json.dumps(cfg.model_dump(mode="json", exclude=_NOT_PER_FRAME), sort_keys=True))


def inputs_fingerprint(drive: Any, gnss: list[GnssFix], lod: int) -> str:
    """The drive's inputs that every frame depends on: camera, mount, GNSS used, reference, the city models."""
    cam = drive.camera
    g = np.array([[f.t, *f.position, *f.sigma] for f in gnss], float).reshape(-1, 7)
    ref = drive.reference
    models = sorted((k, file_stamp(Path(p))) for k, p in drive.models.items())
    return _sha(lod, cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy, tuple(cam.dist),
                np.asarray(drive.T_body_cam), np.asarray(drive.lever_arm), np.asarray(drive.origin), drive.crs, g,
                "-" if ref is None else np.asarray(ref.poses), "-" if ref is None else np.asarray(ref.t), models)


# -------------------------------------------------------------------------------------------- frame cache
@dataclass
class FrameCache:
    """One JSON entry per frame.  An entry is used only when its key, a fingerprint of the configuration, the
    drive's inputs, the frame's image and mask and the prior it was matched from, equals the key of now; an
    entry that cannot be read is recomputed and counted, never fatal."""

    folder: Path
    base_key: str
    hits: int = 0
    computed: int = 0
    unreadable: list[str] = field(default_factory=list)
    stale: int = 0

    def __post_init__(self) -> None:
        self.folder = Path(self.folder)
        self.folder.mkdir(parents=True, exist_ok=True)

    def key(self, frame: Any, T_prior_cam: np.ndarray) -> str:
        """The prior is rounded to 1e-9 (m, rotation entries) so a replay that differs in the last bit hits."""
        return _sha(self.base_key, CACHE_VERSION, frame.index, frame.t, file_stamp(frame.image),
                    file_stamp(frame.mask), np.round(np.asarray(T_prior_cam, float), 9))

    def path(self, index: int) -> Path:
        return self.folder / f"{index:06d}.json"

    def get(self, index: int, key: str, decode: Callable[[dict], T]) -> T | None:
        """The decoded entry of frame ``index`` when it exists, reads and was made with ``key``; else None
        (counted: a damaged entry, or a stale one)."""
        path = self.path(index)
        if not path.is_file():
            return None
        try:
            d = json.loads(path.read_text())
            if not isinstance(d, dict):
                raise ValueError("not a JSON object")
            if d.get("key") != key:
                self.stale += 1
                return None
            value = decode(d)
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:  # JSONDecodeError is a ValueError
            self.unreadable.append(f"{path.name}: {type(e).__name__}: {e}")
            return None
        self.hits += 1
        return value

    def put(self, index: int, key: str, payload: dict, decode: Callable[[dict], T]) -> T:
        """Store ``payload`` (a JSON object) for frame ``index``; returns it decoded as read back, so a fresh run
        continues exactly as a resumed one."""
        text = json.dumps({"version": CACHE_VERSION, "key": key, **jsonable(payload)})
        atomic_write_text(self.path(index), text)
        self.computed += 1
        return decode(json.loads(text))

    def report(self) -> None:
        """One counted warning for entries that could not be read or no longer fit the inputs."""
        if self.unreadable:
            log.warning("%s: %d cache entries unreadable, recomputed (first: %s)", self.folder,
                        len(self.unreadable), self.unreadable[0])
        if self.stale:
            log.warning("%s: %d cache entries made from other inputs, configuration or prior, recomputed",
                        self.folder, self.stale)
