"""Counted warnings: what libraries print (numpy, OpenCV, libpng, PIL, pyproj) and oddities of the inputs go to
the log once per kind and are counted, instead of one stderr line per frame that buries the run's own output.

``count(kind)`` records one; ``capture_library_warnings()`` routes Python's ``warnings`` here and quiets OpenCV's
own logger; ``captured_stderr()`` catches what C libraries write straight to file descriptor 2 (libpng's
"iCCP: known incorrect sRGB profile") around a call; ``summary_line()`` is the tally the CLI prints at the end.

File descriptor 2 is the process's, and the frame loop reads images (inside ``captured_stderr``) in a thread
beside the one that logs and draws the progress bar: the run's own stderr output goes through ``StderrHandler``
and ``STDERR``, which wait while a capture holds the descriptor, so that its lines are not taken for a library's.
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import sys
import tempfile
import threading
import warnings
from collections import Counter

log = logging.getLogger("fusionloc.warnings")

COUNTS: Counter = Counter()
_LOCK = threading.Lock()
_INSTALLED = {"done": False}
#: held by captured_stderr while file descriptor 2 is redirected, and by the run's own writes to stderr
_FD2 = threading.RLock()


class StderrHandler(logging.StreamHandler):
    """The log on stderr, its lock the capture's: a record logged while another thread captures waits for it.
    (One lock, not two: a library warning logged inside a capture takes the handler's lock there.)"""

    def createLock(self) -> None:  # noqa: N802 (logging's name)
        self.lock = _FD2


class _SerialStderr:
    """sys.stderr for the progress bar: each write waits while another thread's capture holds the descriptor."""

    def write(self, s: str) -> int:
        with _FD2:
            return sys.stderr.write(s)

    def flush(self) -> None:
        with _FD2:
            sys.stderr.flush()

    def __getattr__(self, name: str):
        return getattr(sys.stderr, name)


STDERR = _SerialStderr()


def count(kind: str, detail: str = "") -> None:
    """One occurrence of ``kind``; the first is logged (with ``detail``), the rest are only counted."""
    with _LOCK:
        COUNTS[kind] += 1
        first = COUNTS[kind] == 1
    if first:
        log.warning("%s%s (further ones are counted)", kind, f": {detail}" if detail else "")


def summary_line() -> str | None:
    """'warnings: 12 x ..., 3 x ...' or None when there were none."""
    if not COUNTS:
        return None
    return "warnings: " + "; ".join(f"{n} x {k}" for k, n in COUNTS.most_common())


def print_summary() -> None:
    """Print the tally on stderr and start a new one (the CLI calls it as a command ends, so a process that runs
    several commands, such as a test session, prints each command's own)."""
    line = summary_line()
    if line:
        print(f"fusionloc: {line}", file=sys.stderr)
    with _LOCK:
        COUNTS.clear()


def _kind_of(text: str) -> str:
    """A message with its numbers and quoted names taken out: the same warning on other frames is one kind."""
    text = " ".join(text.split())
    text = re.sub(r"'[^']*'|\"[^\"]*\"", "'…'", text)
    return re.sub(r"\d+(\.\d+)?", "N", text)[:200]


def _showwarning(message, category, filename, lineno, file=None, line=None) -> None:
    text = f"{category.__name__}: {message}"
    count(_kind_of(text), f"{filename}:{lineno}")


def capture_library_warnings() -> None:
    """Python warnings (numpy's RuntimeWarning, PIL's, pyproj's) and OpenCV's logger into the counted warnings."""
    if _INSTALLED["done"]:
        return
    _INSTALLED["done"] = True
    warnings.showwarning = _showwarning
    warnings.simplefilter("always")  # every occurrence reaches the counter (which logs each kind once)
    try:
        import cv2

        # errors only: its warnings (a file it cannot read) duplicate the InputError the readers raise
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)
    except (ImportError, AttributeError):
        pass


@contextlib.contextmanager
def captured_stderr(source: str):
    """Run the block with file descriptor 2 sent to a temporary file; each line it got becomes a counted warning
    of ``source`` (e.g. the image file)."""
    fd = 2  # the descriptor C libraries write to, whatever sys.stderr is
    with _FD2, tempfile.TemporaryFile() as tmp:
        with contextlib.suppress(Exception):
            sys.stderr.flush()
        saved = os.dup(fd)
        os.dup2(tmp.fileno(), fd)
        try:
            yield
        finally:
            os.dup2(saved, fd)
            os.close(saved)
            tmp.seek(0)
            for ln in tmp.read().decode("utf-8", "replace").splitlines():
                if ln.strip():
                    count(_kind_of(ln), source)
