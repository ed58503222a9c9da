"""One exception hierarchy; the CLI turns it into a one-line message and a non-zero exit."""

from __future__ import annotations


class FusionlocError(Exception):
    """Base of every error a user can cause (bad file, bad config, bad argument)."""


class InputError(FusionlocError):
    """A bad input file.  The message names the file and, where it applies, the object id."""

    def __init__(self, path, message: str, obj: str | None = None):
        self.path = str(path)
        self.obj = obj
        where = f"{self.path}" + (f" [{obj}]" if obj else "")
        super().__init__(f"{where}: {message}")


class ConfigError(FusionlocError):
    """A wrong configuration key or value; the message names the key and what is allowed."""

