"""The run folder's lock: one run writes a folder at a time, and a lock never outlives the run that took it."""

from __future__ import annotations

import contextlib
import fcntl
import os
from pathlib import Path

from fusionloc.errors import FusionlocError

LOCK_NAME = ".lock"


class RunFolderError(FusionlocError):
    """The run folder cannot be used: locked by another run, or the disk refused a write."""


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
