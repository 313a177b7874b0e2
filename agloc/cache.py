"""A bounded cache of values that are costly to make, shared by the threads of one process.

A build prepares some things once per process and reuses them across its stage threads: the ALS
registration targets of the submap windows (``agloc.als.targets``) and the loop registration's prepared
submaps (``agloc.frontend.loops``). Each is large (tens of MB to GB), so only the last few used are kept;
each takes seconds, so threads asking for the same key at once wait for one computation instead of
each making its own copy (a thread pool starts its registrations together).
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable
from typing import Generic, TypeVar

K = TypeVar("K", bound=Hashable)
V = TypeVar("V")


class BoundedCache(Generic[K, V]):
    """The ``maxsize`` values last used, by key; thread-safe, each key made once at a time.

    one_at_a_time: make at most one value at a time over all keys (a value too large for two to be
    made side by side: an ALS target of millions of points). Otherwise different keys are made in
    parallel and only callers of the same key wait for each other. A value whose making raises is
    not kept; the next caller tries again.
    """

    def __init__(self, maxsize: int, *, one_at_a_time: bool = False) -> None:
        if maxsize < 1:
            raise ValueError(f"BoundedCache: maxsize must be >= 1, got {maxsize}")
        self.maxsize = maxsize
        self._values: OrderedDict[K, V] = OrderedDict()
        self._lock = threading.Lock()  # guards _values and _making
        self._making: dict[K, threading.Lock] = {}
        self._one = threading.Lock() if one_at_a_time else None

    def get(self, key: K, make: Callable[[], V]) -> V:
        """The value of ``key``: the kept one (now the most recently used), or ``make()``'s, kept."""
        with self._lock:
            if key in self._values:
                self._values.move_to_end(key)
                return self._values[key]
            key_lock = self._one or self._making.setdefault(key, threading.Lock())
        with key_lock:
            with self._lock:
                if key in self._values:  # made by the caller this one waited for
                    self._values.move_to_end(key)
                    return self._values[key]
            try:
                value = make()
            except BaseException:
                with self._lock:
                    self._making.pop(key, None)
                raise
            with self._lock:  # kept and its key lock dropped at once: a later caller finds the value
                self._values[key] = value
                while len(self._values) > self.maxsize:
                    self._values.popitem(last=False)
                self._making.pop(key, None)
            return value

    def clear(self) -> None:
        """Forget every kept value (frees their memory once no caller holds them)."""
        with self._lock:
            self._values.clear()

    def __len__(self) -> int:
        with self._lock:
            return len(self._values)

    def __contains__(self, key: object) -> bool:
        with self._lock:
            return key in self._values
