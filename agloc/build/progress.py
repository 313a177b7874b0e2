"""Stage progress as events: the build emits them, whoever watches (the CLI's display, Prefect's
progress artifacts) subscribes.

The library reports progress through plain callables (``ProgressFn``); this hub lets the
orchestration layer fan one report out to several watchers in the same process without the
library knowing about rich or Prefect.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

log = logging.getLogger(__name__)

ProgressFn = Callable[[float, str], None]
"""What a long library call reports progress to: a fraction in [0, 1] and a message."""

Listener = Callable[[str, str, float, str], None]
"""Called with (scope, stage, fraction in [0, 1], message); scope is e.g. ``"synthetic/seq01"``."""

_listeners: list[Listener] = []
_lock = threading.Lock()


def subscribe(listener: Listener) -> Callable[[], None]:
    """Add a listener; returns the function that removes it again."""
    with _lock:
        _listeners.append(listener)

    def unsubscribe() -> None:
        with _lock:
            if listener in _listeners:
                _listeners.remove(listener)

    return unsubscribe


def emit(scope: str, stage: str, fraction: float, message: str = "") -> None:
    """Tell every listener how far ``stage`` of ``scope`` is. A failing listener never stops a build."""
    with _lock:
        listeners = list(_listeners)
    frac = max(0.0, min(1.0, float(fraction)))
    for fn in listeners:
        try:
            fn(scope, stage, frac, message)
        except Exception:  # noqa: BLE001 - a display must not break the build it displays
            log.debug("progress listener failed", exc_info=True)
