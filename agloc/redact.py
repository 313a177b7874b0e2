"""Redaction of anything that looks like a credential before it is logged or shown.

Credentials reach agloc only through the AWS credential chain or a Prefect Secret block, never a
city file; this is the second line of defence for messages that quote URLs or environments.
"""

from __future__ import annotations

import logging
import os
import re

_PATTERNS = [
    re.compile(r"(?<![A-Z0-9])(AKIA|ASIA)[A-Z0-9]{16}(?![A-Z0-9])"),  # AWS access key ids
    re.compile(r"(?i)(aws_secret_access_key|secret[_-]?key|password|passwd|token|api[_-]?key|auth[_-]?string)"
               r"(\s*[=:]\s*|\"\s*:\s*\")([^\s\"',;&]+)"),
    # signed-URL and credential query parameters
    re.compile(r"(?i)([?&](?:X-Amz-[A-Za-z-]+|Signature|AWSAccessKeyId|sig|token|key|access_token|password))"
               r"=([^&#\s]*)"),
    # user-info in URLs: user:password@ or a bare token@
    re.compile(r"(?P<scheme>[a-zA-Z][a-zA-Z0-9+.-]*://)[^/@\s]+@"),
]
_SECRET_ENV = re.compile(r"(?i)(SECRET|TOKEN|PASSWORD|PASSWD|API_KEY|AUTH_STRING|ACCESS_KEY)")
MASK = "***"


def _secret_env_values() -> list[str]:
    return [v for k, v in os.environ.items() if _SECRET_ENV.search(k) and len(v) >= 8]


def redact(text: str, extra: tuple[str, ...] | list[str] = ()) -> str:
    """``text`` with credential-looking substrings, the values of secret environment variables and
    the ``extra`` strings masked."""
    out = text
    for value in extra:
        if value:
            out = out.replace(value, MASK)
    for value in _secret_env_values():
        out = out.replace(value, MASK)
    out = _PATTERNS[0].sub(MASK, out)
    out = _PATTERNS[1].sub(lambda m: f"{m.group(1)}{m.group(2)}{MASK}", out)
    out = _PATTERNS[2].sub(lambda m: f"{m.group(1)}={MASK}", out)
    out = _PATTERNS[3].sub(lambda m: f"{m.group('scheme')}{MASK}@", out)
    return out


class RedactingFilter(logging.Filter):
    """A logging filter that redacts every record's rendered message."""

    def filter(self, record: logging.LogRecord) -> bool:
        try:
            msg = record.getMessage()
        except Exception:  # noqa: BLE001 - a broken record is logged as is
            return True
        red = redact(msg)
        if red != msg:
            record.msg, record.args = red, None
        return True


class DropMessages(logging.Filter):
    """Drops records whose message starts with one of the given prefixes (known, documented noise)."""

    def __init__(self, prefixes: tuple[str, ...]) -> None:
        super().__init__()
        self.prefixes = prefixes

    def filter(self, record: logging.LogRecord) -> bool:
        try:
            return not record.getMessage().startswith(self.prefixes)
        except Exception:  # noqa: BLE001
            return True


def install_log_redaction(drop_prefixes: tuple[str, ...] = ()) -> None:
    """Attach the redacting filter to every configured logging handler (idempotent).

    Filters on a logger see only records logged to that very logger, not those propagated from its
    children, so the filter goes on the handlers: the console, files, and Prefect's API handler that
    ships logs to the server and UI.
    """
    loggers = [logging.getLogger()] + [lg for lg in logging.root.manager.loggerDict.values()
                                        if isinstance(lg, logging.Logger)]
    for lg in loggers:
        for handler in lg.handlers:
            if not any(isinstance(f, RedactingFilter) for f in handler.filters):
                handler.addFilter(RedactingFilter())
            if drop_prefixes and not any(isinstance(f, DropMessages) for f in handler.filters):
                handler.addFilter(DropMessages(drop_prefixes))
