"""Refusing what is not a regular file before it is opened.

Every path a user names (a city file, a bag, a ROS 2 bag's ``metadata.yaml``, a benchmark
submission) could be a FIFO, a device or a link to one: opening a FIFO blocks until someone
writes to it, and ``/dev/zero`` reads without end. A check of ``stat`` (links followed: a link to
a regular file is fine) costs nothing and turns a hang into a one-line error naming the path.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

_KINDS = ((stat.S_ISFIFO, "a FIFO (named pipe)"), (stat.S_ISCHR, "a character device"),
          (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"), (stat.S_ISDIR, "a folder"))


def file_kind(mode: int) -> str | None:
    """What an ``st_mode`` is when it is not a regular file ("a FIFO (named pipe)", "a folder", ...),
    or None for a regular file (also ``agloc.als.download.open_regular_file``'s words)."""
    if stat.S_ISREG(mode):
        return None
    return next((name for test, name in _KINDS if test(mode)), "not a regular file")


def special_file_kind(path: str | Path) -> str | None:
    """What ``path`` is when it is not a regular file ("a FIFO (named pipe)", "a character device",
    ...), or None for a regular file or a path that does not exist (the caller's own open then
    says "not found" in its words)."""
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        return None
    except OSError:
        return None  # a broken link or no permission: the caller's open reports it
    return file_kind(mode)


def require_regular_file(path: str | Path, what: str, error: type[Exception]) -> None:
    """Raise ``error`` when ``path`` exists and is not a regular file (``what``: "city file", "bag", ...)."""
    kind = special_file_kind(path)
    if kind is not None:
        raise error(f"{path}: {kind}, not a regular file; a {what} must be a regular file (reading a pipe or "
                    "a device would block or never end)")
