"""Cache keys for resume: content hashes of a task's file inputs plus the task's source.

Prefect's default policy includes the flow run id, so nothing would be reused by a new run. Here a
key is built from the task source, the parameters, and the content of every file a parameter names
(large files by size, mtime and their first and last MiB, so a 5 GB bag is not read to hash it),
and agloc's own source (a changed algorithm or default must not be served from an old cache).
Tasks over a sequence's work folder also key on the folder's generation id
(``SequenceContext.generation``), so deleting a work folder forces the work to be redone rather
than returning paths to files that are gone, while a killed build resumes from its cached tasks.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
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


@lru_cache(maxsize=1)
def library_digest() -> str:
    """sha256 over agloc's own source files: a changed algorithm or default invalidates the cache.

    TASK_SOURCE covers only the thin task function, not the library code it calls.
    """
    import agloc

    root = Path(agloc.__file__).parent
    h = hashlib.sha256(agloc.__version__.encode())
    for f in sorted(root.rglob("*.py")):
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
    it reads, its other parameters (records, paths: files by content), the city file's content and
    agloc's source; None (run it) while a file it reads is missing. That the files a cached stage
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
        scope = {"city_file": ctx.city_digest, "sequence": ctx.sequence,
                 "work": str(ctx.work), "generation": ctx.generation}
    blob = json.dumps({"stage": stage, "scope": scope, "reads": reads, "params": _normalise(params),
                       "agloc": library_digest()}, sort_keys=True).encode()
    return hashlib.sha256(blob).hexdigest()


def stage_cache(stage: str) -> CachePolicy:
    """A cache policy keyed on what ``stage`` declares it reads (``agloc.build.stages.SEQUENCE_STAGES``)."""

    def key(_context: TaskRunContext, parameters: TaskParameters) -> str | None:
        return stage_digest(stage, parameters)

    return TASK_SOURCE + CacheKeyFnPolicy(cache_key_fn=key)
