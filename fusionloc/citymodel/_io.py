"""Opening model files, gzip-compressed ones (``.gml.gz``, ``.json.gz`` ...) included, streamed."""

from __future__ import annotations

import gzip
import io
from pathlib import Path


def is_gzip(path) -> bool:
    with open(path, "rb") as f:
        return f.read(2) == b"\x1f\x8b"


def open_binary(path):
    """A binary file object; gzip files are decompressed on the fly (never all in memory)."""
    return gzip.open(path, "rb") if is_gzip(path) else open(path, "rb")


def open_text(path):
    return io.TextIOWrapper(open_binary(path), encoding="utf-8")


def base_name(path) -> str:
    """The lower-case file name without a trailing .gz."""
    name = Path(path).name.lower()
    return name[:-3] if name.endswith(".gz") else name


#: errors a broken gzip stream raises
GZIP_ERRORS = (gzip.BadGzipFile, EOFError, __import__("zlib").error)
