"""The bounded per-process cache: last used kept, one computation per key however many threads ask."""

from __future__ import annotations

import threading
import time

import pytest

from agloc.cache import BoundedCache


def test_keeps_the_last_used_values() -> None:
    cache: BoundedCache[str, int] = BoundedCache(2)
    made: list[str] = []

    def make(k: str) -> int:
        made.append(k)
        return len(made)

    assert cache.get("a", lambda: make("a")) == 1
    assert cache.get("b", lambda: make("b")) == 2
    assert cache.get("a", lambda: make("a")) == 1  # a hit: "a" is now the most recently used
    assert cache.get("c", lambda: make("c")) == 3  # evicts "b", the least recently used
    assert "a" in cache and "c" in cache and "b" not in cache and len(cache) == 2
    assert made == ["a", "b", "c"]
    cache.clear()
    assert len(cache) == 0
    with pytest.raises(ValueError, match="maxsize must be >= 1"):
        BoundedCache(0)


def test_a_failed_make_is_not_kept() -> None:
    cache: BoundedCache[str, int] = BoundedCache(2)

    def fail() -> int:
        raise RuntimeError("no")

    with pytest.raises(RuntimeError):
        cache.get("a", fail)
    assert "a" not in cache
    assert cache.get("a", lambda: 7) == 7


@pytest.mark.parametrize("one_at_a_time", [False, True])
def test_threads_asking_for_one_key_make_it_once(one_at_a_time: bool) -> None:
    cache: BoundedCache[str, object] = BoundedCache(3, one_at_a_time=one_at_a_time)
    calls = []
    start = threading.Barrier(8)

    def make() -> object:
        calls.append(1)
        time.sleep(0.05)  # long enough that the other threads arrive while it is being made
        return object()

    got: list[object] = []

    def ask() -> None:
        start.wait()
        got.append(cache.get("k", make))

    threads = [threading.Thread(target=ask) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(calls) == 1 and len(got) == 8 and all(g is got[0] for g in got)


def test_one_at_a_time_makes_different_keys_in_turn() -> None:
    cache: BoundedCache[int, int] = BoundedCache(8, one_at_a_time=True)
    inside, most = [0], [0]
    lock = threading.Lock()
    start = threading.Barrier(4)

    def make(k: int) -> int:
        with lock:
            inside[0] += 1
            most[0] = max(most[0], inside[0])
        time.sleep(0.02)
        with lock:
            inside[0] -= 1
        return k

    def ask(k: int) -> None:
        start.wait()
        assert cache.get(k, lambda: make(k)) == k

    threads = [threading.Thread(target=ask, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert most[0] == 1 and len(cache) == 4


def test_different_keys_are_made_side_by_side() -> None:
    """Each key has its own lock: the making of one key does not wait for another's."""
    cache: BoundedCache[int, bool] = BoundedCache(8)
    started = [threading.Event(), threading.Event()]

    def make(k: int) -> bool:
        started[k].set()
        return started[1 - k].wait(timeout=60)  # True only if the other key's make runs meanwhile

    results: dict[int, bool] = {}

    def ask(k: int) -> None:
        results[k] = cache.get(k, lambda: make(k))

    threads = [threading.Thread(target=ask, args=(k,)) for k in (0, 1)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert results == {0: True, 1: True}
