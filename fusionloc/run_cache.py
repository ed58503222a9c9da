"""The run folder's frame cache: one JSON entry per frame, used only while everything it depends on is unchanged.

An entry's key fingerprints the configuration (output settings left out), the drive's inputs (camera, mount,
GNSS used, reference, city model files), the frame's image and mask and the prior it was matched from; a
changed input, a damaged entry or an entry of another version is recomputed and counted, never fatal.
"""

from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from fusionloc.types import GnssFix

log = logging.getLogger("fusionloc.runs")

T = TypeVar("T")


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
_NOT_PER_FRAME = {"rerun": True, "report": True, "run": {"out", "estimators", "lods", "prefetch_frames"},
                  "drive": {"path"}}


def config_fingerprint(cfg: Any) -> str:
    """The configuration that can change a map fix (pydantic model; output and display settings left out)."""
    return _sha(json.dumps(cfg.model_dump(mode="json", exclude=_NOT_PER_FRAME), sort_keys=True))


def cache_base_key(cfg: Any, drive: Any, gnss: list[GnssFix], lod: int) -> str:
    """What every entry of ``lod``'s cache shares: the configuration's and the inputs' fingerprints."""
    return _sha(config_fingerprint(cfg), inputs_fingerprint(drive, gnss, lod))


def inputs_fingerprint(drive: Any, gnss: list[GnssFix], lod: int) -> str:
    """The drive's inputs that every frame depends on: camera, mount, GNSS used, reference, the city models."""
    cam = drive.camera
    g = np.array([[f.t, *f.position, *f.sigma] for f in gnss], float).reshape(-1, 7)
    ref = drive.reference
    models = sorted((k, file_stamp(Path(p))) for k, p in drive.models.items())
    return _sha(lod, cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy, tuple(cam.dist),
                np.asarray(drive.T_body_cam), np.asarray(drive.lever_arm), np.asarray(drive.origin), drive.crs, g,
                "-" if ref is None else np.asarray(ref.poses), "-" if ref is None else np.asarray(ref.t), models)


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
        from fusionloc.runs import CACHE_VERSION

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
        from fusionloc.runs import CACHE_VERSION, atomic_write_text, jsonable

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
