"""sha256 of files: the one implementation the manifest, the tile cache, the simulator and the
release provenance share (a digest computed two ways is a mismatch waiting to happen)."""

from __future__ import annotations

import hashlib
import os
import stat
from pathlib import Path

from agloc.errors import SecurityError

BLOCK = 1 << 20
"""Bytes read at a time."""


def sha256_file(path: str | Path) -> str:
    """Hex sha256 of a file's content."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(BLOCK):
            h.update(block)
    return h.hexdigest()


def sha256_regular_file(path: str | Path) -> tuple[str, int]:
    """(hex sha256, size) of a regular file, opened without following a symlink: a release's
    manifest covers its own regular files only, never what a link points to."""
    flags = os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_BINARY", 0)
    fd = os.open(path, flags)
    h = hashlib.sha256()
    n = 0
    with os.fdopen(fd, "rb") as fh:
        if not stat.S_ISREG(os.fstat(fh.fileno()).st_mode):
            raise SecurityError(f"{path}: not a regular file; a release holds regular files only")
        while block := fh.read(BLOCK):
            h.update(block)
            n += len(block)
    return h.hexdigest(), n
