"""Cache keys for resume: content hashes of a task's file inputs plus the task's source.

Prefect's default policy includes the flow run id, so nothing would be reused by a new run. Here a
key is built from the task source, the parameters, and the content of every file a parameter names
(large files by size, mtime and their first and last MiB, so a 5 GB bag is not read to hash it),
and the source of every agloc module a stage can run (a changed algorithm or default must not be
served from an old cache; :func:`library_digest`).
Tasks over a sequence's work folder also key on the folder's generation id
(``SequenceContext.generation``), so deleting a work folder forces the work to be redone rather
than returning paths to files that are gone, while a killed build resumes from its cached tasks.
"""

from __future__ import annotations

import ast
import dataclasses
import hashlib
import json
import os
import re
from collections.abc import Callable, Iterable, Mapping
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
from prefect.cache_policies import TASK_SOURCE, CacheKeyFnPolicy, CachePolicy
from prefect.context import TaskRunContext

_FULL_HASH_LIMIT = 64 * 1024 * 1024


def _file_digest(path: Path) -> str:
    st = path.stat()
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        if st.st_size <= _FULL_HASH_LIMIT:
            while block := fh.read(1 << 20):
                h.update(block)
        else:
            h.update(f"{st.st_size}:{st.st_mtime_ns}".encode())
            h.update(fh.read(1 << 20))
            fh.seek(-(1 << 20), os.SEEK_END)
            h.update(fh.read(1 << 20))
    return h.hexdigest()


STAGE_CODE_ROOTS = ("agloc.build.steps", "agloc.build.stages", "agloc.build.pipeline", "agloc.build.context")
"""The modules a sequence's stages start from: their functions, their declaration, the orchestration
that hands them their arguments, the context. :func:`stage_code_modules` follows their imports."""

_MODULE_NAME = re.compile(r"\bagloc(?:\.[A-Za-z_][A-Za-z0-9_]*)+")


def agloc_modules(root: Path) -> dict[str, Path]:
    """Every module of the agloc package under ``root`` (its folder), by dotted name."""
    out = {}
    for f in sorted(root.rglob("*.py")):
        parts = ["agloc", *f.relative_to(root).with_suffix("").parts]
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = f
    return out


def agloc_imports(mod: str, path: Path, mods: dict[str, Path], *, strings: bool = True) -> set[str]:
    """The agloc modules ``mod`` (at ``path``; ``mods`` from :func:`agloc_modules`) can run: every import
    statement (module level, inside a function, under ``TYPE_CHECKING``; ``from agloc.x import y``
    counts as ``agloc.x.y`` where that is a module), and with ``strings`` every string but a docstring
    naming an agloc module (a worker started as ``python -m agloc.frontend.keyframe_worker``).
    The code key follows it; ``tests/test_imports.py`` walks the same graph, without strings, for cycles."""

    def owner(name: str) -> str | None:
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name or None

    package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    # one walk: it is breadth first, so a body's docstring is known before the walk reaches it
    docstrings: set[int] = set()
    found: set[str | None] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef):
            if node.body and isinstance(node.body[0], ast.Expr) and isinstance(node.body[0].value, ast.Constant):
                docstrings.add(id(node.body[0].value))
        elif isinstance(node, ast.Import):
            found.update(owner(a.name) for a in node.names if a.name.split(".")[0] == "agloc")
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*up, *([node.module] if node.module else [])])
            if base.split(".")[0] == "agloc":
                found.update(f"{base}.{a.name}" if f"{base}.{a.name}" in mods else owner(base) for a in node.names)
        elif strings and isinstance(node, ast.Constant) and isinstance(node.value, str) \
                and "agloc." in node.value and id(node) not in docstrings:
            found.update(owner(m) for m in _MODULE_NAME.findall(node.value))
    return {m for m in found if m is not None}


def stage_code_modules(root: Path | None = None) -> list[str]:
    """The agloc modules a stage can run, sorted: :data:`STAGE_CODE_ROOTS` and everything they import,
    transitively, with the package ``__init__`` of each (run on import). What is left out is code no
    stage reaches: the command line, the reader, the benchmarks' scoring, the scheduling model."""
    import agloc

    mods = agloc_modules(root or Path(agloc.__file__).parent)
    seen: set[str] = set()
    todo = [m for m in STAGE_CODE_ROOTS if m in mods]
    while todo:
        mod = todo.pop()
        if mod in seen:
            continue
        seen.add(mod)
        parts = mod.split(".")
        todo += [p for p in (".".join(parts[:k]) for k in range(1, len(parts))) if p in mods]
        todo += sorted(agloc_imports(mod, mods[mod], mods) - seen)
    return sorted(seen)


@lru_cache(maxsize=1)
def library_digest() -> str:
    """sha256 over agloc's version and the source of every module a stage can run
    (:func:`stage_code_modules`): a changed algorithm, default or shared helper invalidates every
    stage's cache; code no stage reaches (the command line, the reader, the benchmarks' scoring) does not.

    One code version for all stages, not one per stage: every stage function lives in
    ``agloc.build.steps`` and reaches most of the library (the configuration and its defaults, the
    geometry, the formats), so a stage's own version would be a hand-kept module list or a number
    bumped by hand, either of which serves a stale result the day a shared helper changes; and a
    release mixing sequences of two code versions could not say which (``release.json`` has one
    ``agloc_version``). TASK_SOURCE covers only the thin task function, not the library code it calls.
    """
    import agloc

    return code_digest(Path(agloc.__file__).parent, agloc.__version__)


def code_digest(root: Path, version: str) -> str:
    """:func:`library_digest` of the agloc source tree at ``root`` (agloc's folder) and ``version``."""
    mods = agloc_modules(root)
    h = hashlib.sha256(version.encode())
    for mod in stage_code_modules(root):
        f = mods[mod]
        h.update(str(f.relative_to(root)).encode())
        h.update(f.read_bytes())
    return h.hexdigest()


def _normalise(value: Any) -> Any:
    """JSON-able view of a parameter, with files replaced by their digests."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        out = {f.name: _normalise(getattr(value, f.name)) for f in dataclasses.fields(value)}
        if hasattr(value, "generation"):
            out["generation"] = value.generation
        return out
    if isinstance(value, dict):
        return {str(k): _normalise(v) for k, v in sorted(value.items(), key=lambda kv: str(kv[0]))}
    if isinstance(value, list | tuple):
        return [_normalise(v) for v in value]
    if isinstance(value, Path | str):
        s = str(value)
        if len(s) < 4096 and "\n" not in s:
            p = Path(s)
            try:
                if p.is_file():
                    return {"file": s, "sha256": _file_digest(p)}
            except OSError:
                pass
        return s
    if hasattr(value, "model_dump"):
        return value.model_dump(mode="json")
    if isinstance(value, np.ndarray):
        arr = np.ascontiguousarray(value)
        return {"array": hashlib.sha256(arr.tobytes()).hexdigest(), "shape": list(arr.shape), "dtype": str(arr.dtype)}
    if isinstance(value, bool | int | float) or value is None:
        return value
    return repr(value)


TaskParameters = Mapping[str, object]
"""A task run's bound arguments by name, as Prefect hands them to a cache-key function: read, never
changed; each value is only normalised (files by content, records by their fields), never used as its type."""

OutputsFn = Callable[[TaskParameters], Iterable[Path]]


def input_digest(parameters: TaskParameters, outputs: OutputsFn | None = None) -> str | None:
    """sha256 of the parameters with files replaced by their content digests; None while outputs are missing."""
    if outputs is not None and not all(Path(p).exists() for p in outputs(parameters)):
        return None
    blob = json.dumps({"params": _normalise(parameters), "agloc": library_digest()}, sort_keys=True).encode()
    return hashlib.sha256(blob).hexdigest()


def content_key(outputs: OutputsFn | None = None) -> CachePolicy:
    """A cache policy: task source + content hash of the inputs, void while outputs are missing."""

    def key(_context: TaskRunContext, parameters: TaskParameters) -> str | None:
        return input_digest(parameters, outputs)

    return TASK_SOURCE + CacheKeyFnPolicy(cache_key_fn=key)


def stage_digest(stage: str, parameters: TaskParameters) -> str | None:
    """The cache key of a stage of ``agloc.build.stages``: the content of the work files the stage declares
    it reads, its other parameters (records, paths: files by content), the sequence's configuration
    (``SequenceContext.config_digest``: the city file without the other sequences and the release
    settings), the work folder and its generation, and agloc's source; never a release version; None (run it) while a file it reads is missing. That the files a cached stage
    wrote are still there is checked by the runner after the stage returns (``flows.build.PrefectRunner``)."""
    from agloc.build.context import SequenceContext
    from agloc.build.stages import read_paths, reads_remote

    ctx = parameters.get("ctx")
    params = {k: v for k, v in parameters.items() if k != "ctx"}
    reads: dict[str, str] = {}
    scope: dict[str, str] = {}
    if isinstance(ctx, SequenceContext):
        if reads_remote(stage, ctx):
            return None
        for path in read_paths(stage, ctx):
            if not path.is_file():
                return None
            reads[path.name if path.parent == ctx.work else str(path.relative_to(ctx.work))
                  if path.is_relative_to(ctx.work) else str(path)] = _file_digest(path)
        # this sequence's configuration, not the whole city file: a sequence added to the city or a
        # new release version leaves the other sequences' keys as they were (incremental releases)
        scope = {"config": ctx.config_digest, "sequence": ctx.sequence,
                 "work": str(ctx.work), "generation": ctx.generation}
    blob = json.dumps({"stage": stage, "scope": scope, "reads": reads, "params": _normalise(params),
                       "agloc": library_digest()}, sort_keys=True).encode()
    return hashlib.sha256(blob).hexdigest()


def stage_cache(stage: str) -> CachePolicy:
    """A cache policy keyed on what ``stage`` declares it reads (``agloc.build.stages.SEQUENCE_STAGES``)."""

    def key(_context: TaskRunContext, parameters: TaskParameters) -> str | None:
        return stage_digest(stage, parameters)

    return TASK_SOURCE + CacheKeyFnPolicy(cache_key_fn=key)
