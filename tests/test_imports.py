"""The import graph of agloc has no cycles: every module can be read, and moved, after the ones it uses."""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

KNOWN_CYCLES: list[set[str]] = []
"""Cycles that are being taken apart elsewhere (the last, download <-> tiles, went with agloc.als.urls). An
entry whose cycle is gone fails the test too, so this list only shrinks."""


def import_graph() -> dict[str, set[str]]:
    """Module -> the agloc modules it imports, at module level, inside a function or for annotations
    only (``if TYPE_CHECKING:``: the two modules are still read, and moved, together), as the stages'
    code key follows them (:func:`tasks.caching.agloc_imports`, without module names in strings). A
    module importing a submodule also runs its package's ``__init__``; that edge is left out (it would
    close a cycle through every package that imports anything)."""
    from tasks.caching import agloc_imports, agloc_modules

    mods = agloc_modules(ROOT / "agloc")
    graph: dict[str, set[str]] = {}
    for mod, path in mods.items():
        package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
        graph[mod] = agloc_imports(mod, path, mods, strings=False) - {mod, package}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[set[str]]:
    """The strongly connected components of more than one module (Tarjan's algorithm, iteratively)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[set[str]] = []
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            v, children = work[-1]
            w = next(children, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph.get(w, ())))))
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = set()
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    comp.add(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    found.append(comp)
    return found


def test_the_cycle_finder_finds_a_cycle_and_only_one() -> None:
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a", "d"}, "d": set(), "e": {"d"}}
    assert cycles(graph) == [{"a", "b", "c"}]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_agloc_has_no_import_cycles() -> None:
    graph = import_graph()
    assert graph["agloc.build.steps"] >= {"agloc.build.context", "agloc.io.work_files"}, "the graph must see imports"
    found = cycles(graph)
    unexpected = [sorted(c) for c in found if c not in KNOWN_CYCLES]
    assert not unexpected, f"import cycles in agloc: {unexpected}; move what both sides need into a module of its own"
    gone = [sorted(c) for c in KNOWN_CYCLES if c not in found]
    assert not gone, f"{gone} is no cycle any more: remove it from KNOWN_CYCLES"
