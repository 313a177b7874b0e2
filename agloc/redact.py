"""Redaction of anything that looks like a credential before it is logged or shown.

Credentials reach agloc only through the AWS credential chain or a Prefect Secret block, never a
city file; this is the second line of defence for messages that quote URLs or environments.

A URL is redacted as a whole (``redact_url``): its user-info and the value of every query parameter
and fragment are masked, whatever their names, because a presigned URL's signature, session token
or SAS key may sit under any parameter name. Everything that names a Prefect run or stores values
the server keeps (task and flow run names, parameters, artifacts) passes through ``redact`` or
``redact_value``; ``run_name`` makes a redacting ``task_run_name`` callable.
"""

from __future__ import annotations

import logging
import os
import re
from collections.abc import Callable, Mapping
from typing import Any
from urllib.parse import SplitResult, urlsplit, urlunsplit

_PATTERNS = [
    re.compile(r"(?<![A-Z0-9])(AKIA|ASIA)[A-Z0-9]{16}(?![A-Z0-9])"),  # AWS access key ids
    re.compile(r"(?i)(aws_secret_access_key|secret[_-]?key|password|passwd|token|api[_-]?key|auth[_-]?string)"
               r"(\s*[=:]\s*|\"\s*:\s*\")([^\s\"',;&]+)"),
    # signed-URL and credential query parameters
    re.compile(r"(?i)([?&](?:X-Amz-[A-Za-z-]+|Signature|AWSAccessKeyId|sig|token|key|access_token|password))"
               r"=([^&#\s'\"]*)"),
    # user-info in URLs: user:password@ or a bare token@
    re.compile(r"(?P<scheme>[a-zA-Z][a-zA-Z0-9+.-]*://)[^/@\s]+@"),
]
# a URL with an authority inside free text; stops at white space, quotes and brackets
_URL_IN_TEXT = re.compile(r"(?i)(?<![A-Za-z0-9+.-])[a-z][a-z0-9+.-]*://[^\s'\"<>()\[\]{}]+")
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
    out = _URL_IN_TEXT.sub(_redact_url_match, out)
    out = _PATTERNS[0].sub(MASK, out)
    out = _PATTERNS[1].sub(lambda m: f"{m.group(1)}{m.group(2)}{MASK}", out)
    out = _PATTERNS[2].sub(lambda m: f"{m.group(1)}={MASK}", out)
    out = _PATTERNS[3].sub(lambda m: f"{m.group('scheme')}{MASK}@", out)
    return out


def _redact_url_match(m: re.Match[str]) -> str:
    url = m.group(0)
    core = url.rstrip(".,;:!")  # sentence punctuation after a URL in a message is not part of it
    return _redact_url_parts(core) + url[len(core):]


def _mask_query(query: str) -> str:
    """Every ``name=value`` keeps its name and loses its value; a bare item is masked whole."""
    if not query:
        return query
    items = []
    for item in query.split("&"):
        name, sep, _ = item.partition("=")
        items.append(f"{name}={MASK}" if sep else (MASK if item else item))
    return "&".join(items)


def _redact_url_parts(url: str) -> str:
    try:
        parts = urlsplit(url)
        netloc = parts.netloc
    except ValueError:  # a malformed authority ("http://[x"): mask everything after the scheme
        scheme, sep, _ = url.partition("://")
        return f"{scheme}{sep}{MASK}"
    if "@" in netloc:
        netloc = f"{MASK}@{netloc.rpartition('@')[2]}"
    query = _mask_query(parts.query)
    fragment = MASK if parts.fragment else ""
    out = urlunsplit(SplitResult(parts.scheme, netloc, parts.path, query, fragment))
    # urlunsplit drops an empty "?" or "#"; keep the shape so the reader sees something was there
    if url.endswith("?") and not out.endswith("?"):
        out += "?"
    return out


def redact_url(url: str) -> str:
    """``url`` with its user-info, every query value and the fragment masked, then ``redact``.

    ``https://u:p@host/t.laz?X-Amz-Signature=abc&v=1`` becomes
    ``https://***@host/t.laz?X-Amz-Signature=***&v=***``; the scheme, host and path stay readable so
    an operator can still tell which tile it was.
    """
    return redact(_redact_url_parts(url) if "://" in url else url)


def redact_value(obj: Any) -> Any:
    """A copy of ``obj`` (str, dict, list, tuple, set, other) with every string passed through ``redact``.

    For values a server stores: run parameters, artifact tables, result summaries.
    """
    if isinstance(obj, str):
        return redact(obj)
    if isinstance(obj, dict):
        return {redact(k) if isinstance(k, str) else k: redact_value(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple | set):
        return type(obj)(redact_value(v) for v in obj)
    return obj


def run_name(template: str) -> Callable[..., str]:
    """A ``task_run_name`` callable: ``template.format(**parameters)`` with every parameter redacted.

    Prefect calls a run-name callable with ``parameters=`` (the run's bound arguments) when its
    signature has that keyword; a plain template string would put a presigned URL's signature into
    ``task_run.name``, the console and the server's event rows.
    """
    def name(parameters: Mapping[str, object]) -> str:
        return redact(template.format(**{k: redact_value(v) for k, v in parameters.items()}))

    name.__name__ = name.__qualname__ = f"run_name({template!r})"
    return name


def refuse_url_credentials(url: str | None, what: str) -> str | None:
    """``url`` unchanged, or a ``SecurityError`` when it carries user-info, a query or a fragment.

    For endpoints and targets (``--endpoint-url``, ``--publish``): credentials come from the AWS
    chain, never a URL, and a URL that held one would be stored verbatim as a run parameter.
    """
    if url is None or "://" not in url:
        return url
    from agloc.errors import SecurityError

    try:
        parts = urlsplit(url)
        netloc = parts.netloc
    except ValueError:
        raise SecurityError(f"{what}: {_redact_url_parts(url)!r} is not a valid URL") from None
    if "@" in netloc or parts.query or parts.fragment or url.rstrip().endswith("?"):
        raise SecurityError(f"{what}: {redact_url(url)!r} carries user-info, a query or a fragment; credentials "
                            "come from the AWS credential chain (environment, profile, role), never a URL")
    return url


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
