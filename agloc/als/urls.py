"""Which URLs and local files agloc may read: allowed schemes, no control characters, local files
inside allowed folders, regular files only.

The downloader (``agloc.als.download``) and the tile index (``agloc.als.tiles``) both check what they are
handed with these; neither imports the other for them.
"""

from __future__ import annotations

import fcntl
import os
import re
from collections.abc import Sequence
from pathlib import Path
from typing import BinaryIO
from urllib.parse import unquote, urlsplit

from agloc.errors import DownloadError, SecurityError, TileError
from agloc.io.regular import file_kind
from agloc.redact import redact

CONTROL = re.compile(r"[\x00-\x1f\x7f]")
"""NUL and control characters: refused anywhere in a URL or a relative tile reference."""
_SCHEME = re.compile(r"^([A-Za-z][A-Za-z0-9+.-]*):")


def url_scheme(url: str) -> str | None:
    """The lower-case scheme of ``url``, or None for a relative reference or a plain path."""
    m = _SCHEME.match(url)
    if m is None or len(m.group(1)) == 1:  # "C:" is a drive letter, not a scheme
        return None
    return m.group(1).lower()


def check_url(url: str, allowed_schemes: Sequence[str], *, where: str) -> str:
    """Refuse a URL whose scheme is not allowed or that carries NUL/control characters; return it.

    ``where`` names the file (and row) the URL came from, for the message.
    """
    if not isinstance(url, str) or not url:
        raise TileError(f"{where}: url must be a non-empty string")
    if CONTROL.search(url) or "\x00" in unquote(url):
        raise SecurityError(f"{where}: url contains NUL or control characters; refused")
    scheme = url_scheme(url)
    allowed = [s.lower() for s in allowed_schemes]
    if scheme is None:
        raise SecurityError(f"{where}: url {redact(url)!r} has no scheme; expected one of {', '.join(allowed)}")
    if scheme not in allowed:
        raise SecurityError(f"{where}: url scheme {scheme!r} is not allowed for this city "
                            f"(allowed: {', '.join(allowed) or 'none'}); add it to als.allowed_schemes "
                            "only if you trust the source")
    parts = urlsplit(url)
    if scheme in ("http", "https", "s3") and not parts.netloc:
        raise TileError(f"{where}: url {redact(url)!r} names no host or bucket")
    if scheme == "file" and parts.netloc not in ("", "localhost"):
        raise SecurityError(f"{where}: file url {redact(url)!r} names a remote host; refused")
    return url


def _inside(real: str, roots: Sequence[str | Path]) -> bool:
    for root in roots:
        r = os.path.realpath(root)
        if real == r or real.startswith(r.rstrip(os.sep) + os.sep):
            return True
    return False


def check_local_path(path: str | Path, roots: Sequence[str | Path] | None, *, where: str) -> str:
    """The real path of ``path`` (symlinks resolved), refused unless it lies inside one of ``roots``
    (None: any folder). ``where`` names the index row or URL for the message."""
    real = os.path.realpath(path)
    if roots is not None and not _inside(real, roots):
        shown = ", ".join(str(r) for r in roots) or "none"
        raise SecurityError(f"{where}: the local tile {str(path)!r} resolves to {real!r}, outside the folders "
                            f"local tiles may be read from ({shown}); move the tile there or add its folder to "
                            "als.local_tile_roots if you trust it")
    return real


def open_regular_file(path: str | Path, *, what: str = "tile file") -> BinaryIO:
    """``path`` opened for reading, refused unless it is a regular file.

    The open is non-blocking (a FIFO with no writer would block ``open`` forever) and does not
    follow a final symlink swapped in after the caller resolved it; the type is checked on the
    open descriptor, so nothing can be substituted between the check and the read.
    """
    p = Path(path)
    flags = os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(p, flags)
    except FileNotFoundError:
        raise DownloadError(f"{p}: {what} not found") from None
    except OSError as exc:
        if p.is_symlink():
            raise SecurityError(f"{p}: {what} became a symlink after it was checked; refused") from None
        raise DownloadError(f"{p}: cannot open {what}: {exc.strerror or exc}") from None
    try:
        kind = file_kind(os.fstat(fd).st_mode)
        if kind is not None:
            raise SecurityError(f"{p}: the {what} is {kind}, not a regular file; refused")
        fcntl.fcntl(fd, fcntl.F_SETFL, fcntl.fcntl(fd, fcntl.F_GETFL) & ~os.O_NONBLOCK)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise
