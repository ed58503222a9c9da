"""Counted warnings: what a C library writes to stderr during a capture is counted; the run's own log lines,
written from another thread meanwhile, reach stderr as they are and are not taken for a library's."""

from __future__ import annotations

import logging
import os
import threading

from fusionloc import counted


def test_a_log_line_from_another_thread_during_a_capture_is_not_counted(capfd):
    counted.COUNTS.clear()
    log = logging.getLogger("fusionloc.test_counted")
    log.propagate = False
    fd2 = open(2, "w", buffering=1, closefd=False)  # as a run's stderr: file descriptor 2 itself
    handler = counted.StderrHandler(fd2)
    log.addHandler(handler)
    try:
        inside, logged = threading.Event(), threading.Event()

        def read_image():  # what the prefetch thread does: a C library's line, then a wait for the other thread
            with counted.captured_stderr("image.png"):
                os.write(2, b"libpng warning: iCCP: known incorrect sRGB profile\n")
                inside.set()
                logged.wait(0.5)  # the log call below waits for the capture: this times out, then it goes on

        t = threading.Thread(target=read_image)
        t.start()
        inside.wait(5)
        log.warning("a line of the run's own")
        logged.set()
        t.join(5)
        handler.flush()
    finally:
        log.removeHandler(handler)
    err = capfd.readouterr().err
    assert "a line of the run's own" in err
    assert list(counted.COUNTS) == ["libpng warning: iCCP: known incorrect sRGB profile"]
    counted.COUNTS.clear()
