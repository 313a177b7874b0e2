"""The build of one sequence, declared once: its stages, what each reads and writes, what runs beside what.

What each stage does is its function in :mod:`agloc.build.steps`; the order they run in and the data they
hand each other is :func:`agloc.build.pipeline.run_sequence_stages`, on a local or a Prefect runner.

``SEQUENCE_STAGES`` is the declaration, and everything per stage is derived from it: the function
each runner calls (``run``), the Prefect task (``task``, or one made around ``run``), the entry of
the build's timings a stage counts in and whether an earlier run's cache can supply it
(:data:`TIMED_STAGES`, the "reused" column of ``agloc build``), the progress it reports. ``reads``
and ``writes`` name :class:`agloc.build.work.WorkLayout` files (or an input of the sequence: ``bag``,
``span_file``, ``tile_index``, ``tiles``) — the Prefect cache key of a stage is the content of the
files it reads plus its record parameters, and a cached result counts only while the files it writes
exist, so resume is correct by construction. ``after`` are the stages whose outputs it needs;
``beside`` those it may run concurrently with. ``per`` marks a mapped stage (one task per ALS window
of submaps, per revisit's loop pairs, per tile). ``docs/architecture.md`` draws the graph from this declaration
(``mermaid()``; a test keeps it current).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from agloc.build import steps

if TYPE_CHECKING:
    from agloc.build.context import SequenceContext


@dataclass(frozen=True)
class Stage:
    """One stage of a sequence build (see the module docstring).

    run: the library function, ``run(ctx, ...)``, with the signature its Prefect task has.
    timing: the entry of the build's timings its time is part of (default: its name).
    cached: its result can come from an earlier run's cache (keyed on ``reads``); False for stages that
        run every time (a tile the download cache finds, the loop check, the copy of the packaged
        sequence into a release, evaluation).
    progress: the stage name its own progress reports under (``agloc.build.progress``; a runner passes
        ``progress=`` to ``run``); may name the call's keyword arguments: ``"odometry-{chunk.index}"``.
    tally: a mapped stage's progress name for its finished items, which its runner reports.
    task: its Prefect task as ``"module:attribute"`` under ``tasks/``; empty: ``tasks.stages`` makes
        one around ``run`` (cached on ``reads`` when ``cached``).
    """

    name: str
    what: str
    run: Callable[..., Any]
    reads: tuple[str, ...] = ()
    writes: tuple[str, ...] = ()
    after: tuple[str, ...] = ()
    beside: tuple[str, ...] = ()
    per: str | None = None
    timing: str = ""
    cached: bool = True
    progress: str = ""
    tally: str = ""
    task: str = ""

    @property
    def timed_as(self) -> str:
        return self.timing or self.name


SEQUENCE_STAGES: tuple[Stage, ...] = (
    Stage("ingest", "IMU, GNSS, camera stamps and the initial trajectory from the bag", run=steps.stage_ingest,
          reads=("bag", "span_file"), writes=("imu", "gnss", "camera_stamps", "initial", "ingest_summary"),
          task="tasks.ingest:ingest"),
    Stage("select_tiles", "ALS tiles of the index that meet the buffered initial trajectory",
          run=steps.stage_select_tiles, reads=("tile_index", "initial"), after=("ingest",),
          beside=("plan_chunks", "odometry_chunk"), timing="tiles", task="tasks.ingest:select_tiles"),
    Stage("fetch_tile", "download, verify and cache one tile", run=steps.fetch_tile, per="tile",
          after=("select_tiles",), beside=("odometry_chunk",), timing="tiles", cached=False,
          task="tasks.tiles:fetch_tile"),
    Stage("als_features", "ALS corridor into the ENU frame; ground, roof and completed façade features",
          run=steps.stage_als, reads=("tiles", "initial"), writes=("als_points", "als_features", "als_summary"),
          after=("fetch_tile",), beside=("odometry_chunk", "odometry", "submaps"), progress="als-features",
          task="tasks.ingest:als_features"),
    Stage("plan_chunks", "the odometry cut into chunks of equal travel along the initial trajectory, with overlap",
          run=steps.stage_odometry_plan, reads=("initial",), after=("ingest",), timing="odometry",
          task="tasks.frontend:plan_chunks"),
    Stage("odometry_chunk", "LiDAR odometry with IMU deskew of one chunk: keyframes, scan poses, keyframe clouds",
          run=steps.stage_odometry_chunk, per="chunk", reads=("bag", "imu", "initial"), writes=("chunks",),
          after=("plan_chunks",), beside=("als_features",), timing="odometry", progress="odometry-{chunk.index}",
          task="tasks.frontend:odometry_chunk"),
    Stage("odometry", "the chunks joined at a keyframe of each overlap into one chain of keyframes and edges",
          run=steps.stage_odometry, writes=("keyframes", "edges", "odometry_scans", "clouds_index",
                                              "odometry_summary"),
          after=("odometry_chunk",), beside=("als_features",), progress="odometry", task="tasks.frontend:odometry"),
    Stage("submaps", "keyframes cut into overlapping submaps, aggregated and voxelised", run=steps.stage_submaps,
          reads=("keyframes", "edges", "clouds_index"), writes=("submap_index",), after=("odometry",),
          beside=("als_features",), progress="submaps", task="tasks.frontend:submaps"),
    Stage("plan_windows", "the submaps in runs that share an ALS target window", run=steps.window_batches,
          reads=("als_features", "submap_index"), after=("submaps", "als_features"), timing="registration",
          cached=False, task="tasks.frontend:plan_windows"),
    Stage("register_submaps", "the submaps sharing an ALS window registered to it (GICP, degeneracy check)",
          run=steps.register_window_submaps, per="ALS window", reads=("als_features",), writes=("registration",),
          after=("plan_windows",), timing="registration", tally="registration",
          task="tasks.frontend:register_submaps"),
    Stage("loop_candidates", "revisited submap pairs by footprint overlap", run=steps.stage_loop_candidates,
          reads=("keyframes",), after=("submaps",), timing="loops", task="tasks.frontend:loop_candidates"),
    Stage("register_loops", "the loop closures of one revisit, each between two submaps",
          run=steps.register_revisit_loops, per="revisit", writes=("loops",), after=("loop_candidates",),
          timing="loops", tally="loops", task="tasks.frontend:register_loops"),
    Stage("loop_consistency", "loops that disagree with their revisit rejected", run=steps.check_loops,
          writes=("loops",), after=("register_loops",), timing="loops", cached=False, task="tasks.frontend:check_loops"),
    Stage("graph", "GTSAM factor graph (IMU, GNSS, odometry, loops, aerial) by Levenberg-Marquardt",
          run=steps.stage_graph, reads=("imu", "gnss", "keyframes", "edges", "odometry_scans", "camera_stamps"),
          writes=("lidar", "lidar_at_camera", "sigmas", "graph_summary", "quality"),
          after=("register_submaps", "loop_consistency"), task="tasks.graph:pose_graph"),
    Stage("package", "released images, poses, ALS patches and projections of the sequence, into the work folder",
          run=steps.stage_package_work,
          reads=("bag", "lidar", "lidar_at_camera", "sigmas", "quality", "als_points", "gnss"),
          writes=("package_tree", "package_summary"), after=("graph",), progress="package",
          task="tasks.package:package_sequence"),
    Stage("copy_package", "the packaged sequence copied into the release", run=steps.copy_package,
          reads=("package_tree", "package_summary"), after=("package",), timing="package", cached=False,
          task="tasks.package:copy_package"),
    Stage("evaluate", "released poses against a reference (when one is given)", run=steps.stage_evaluate,
          reads=("initial",), writes=("accuracy",), after=("copy_package",), cached=False,
          task="tasks.package:evaluate_against_truth"),
)


def timed_stages(declared: tuple[Stage, ...]) -> dict[str, tuple[str, ...]]:
    """Timings entry -> the cached stages inside it, in declared order (entries without any left out)."""
    out: dict[str, tuple[str, ...]] = {}
    for s in declared:
        if s.cached:
            out[s.timed_as] = (*out.get(s.timed_as, ()), s.name)
    return out


STAGES: dict[str, Stage] = {s.name: s for s in SEQUENCE_STAGES}

TIMED_STAGES: dict[str, tuple[str, ...]] = timed_stages(SEQUENCE_STAGES)
"""The cached stages inside each entry of a build's timings (``run_sequence_stages``): what the stage
table names as reused. The stages without a cache across runs (fetch_tile, which finds its tile in
the tile cache, loop_consistency, copy_package, evaluate) run every time."""

TIMINGS: tuple[str, ...] = tuple(dict.fromkeys(s.timed_as for s in SEQUENCE_STAGES))
"""The entries of a build's timings, in declared order (``als_wait``, the time the build waited for
the ALS features after the odometry and the submaps, comes on top)."""


def reused_text(timing: str, reused: dict[str, bool | str]) -> str:
    """How much of a timings entry an earlier run's cache supplied: "yes" (all of it), "5/6" (a mapped
    stage's items), "odometry_chunk 3/4" (the cached stages among several), "" (computed)."""
    parts = []
    stages = TIMED_STAGES.get(timing, ())
    for stage in stages:
        r = reused.get(stage)
        if r is True or (isinstance(r, str) and not r.startswith("0/")):
            parts.append((stage, "yes" if r is True else str(r)))
    if len(stages) == 1 and parts:
        return parts[0][1]
    if stages and len(parts) == len(stages) and all(_all_of(v) for _, v in parts):
        return "yes"
    return ", ".join(stage if v == "yes" else f"{stage} {v}" for stage, v in parts)


def _all_of(v: str) -> bool:
    if v == "yes":
        return True
    done, _, total = v.partition("/")
    return done == total


def check_declaration(declared: tuple[Stage, ...] | None = None) -> None:
    """Every name the declaration uses exists, and ``after`` only points backwards (a DAG in order)."""
    from agloc.build.work import FILES

    declared = SEQUENCE_STAGES if declared is None else declared
    names = {s.name for s in declared}
    inputs = {"bag", "span_file", "tile_index", "tiles", "chunks", "registration", "loops"}
    seen: set[str] = set()
    if len(names) != len(declared):
        raise ValueError("stage names must be unique")
    for s in declared:
        unknown = [f for f in (*s.reads, *s.writes) if f not in FILES and f not in inputs]
        if unknown:
            raise ValueError(f"stage {s.name}: unknown files {unknown}")
        if not set(s.after) <= seen:
            raise ValueError(f"stage {s.name}: runs after {sorted(set(s.after) - seen)}, declared later")
        if not set(s.beside) <= names:
            raise ValueError(f"stage {s.name}: beside unknown stages {sorted(set(s.beside) - names)}")
        if s.tally and s.per is None:
            raise ValueError(f"stage {s.name}: a tally of finished items needs a mapped stage (per)")
        if s.task and (s.task.count(":") != 1 or not s.task.startswith("tasks.")):
            raise ValueError(f"stage {s.name}: task {s.task!r} is not 'tasks.<module>:<task>'")
        if not callable(s.run):
            raise ValueError(f"stage {s.name}: run is not a function")
        seen.add(s.name)


def mermaid(declared: tuple[Stage, ...] | None = None) -> str:
    """The stage graph as a Mermaid flowchart (solid: needs; dotted: may run beside)."""
    declared = SEQUENCE_STAGES if declared is None else declared
    lines = ["flowchart TD"]
    for s in declared:
        label = f"{s.name}<br/><small>{s.what}</small>" + (f"<br/><i>one per {s.per}</i>" if s.per else "")
        shape = f'{s.name}[["{label}"]]' if s.per else f'{s.name}["{label}"]'
        lines.append(f"    {shape}")
    for s in declared:
        lines += [f"    {a} --> {s.name}" for a in s.after]
    done = set()
    for s in declared:
        for b in s.beside:
            pair = tuple(sorted((s.name, b)))
            if pair not in done:
                done.add(pair)
                lines.append(f"    {pair[0]} -.- {pair[1]}")
    return "\n".join(lines) + "\n"


def local_tile_index(ctx: SequenceContext) -> Path | None:
    """The city's tile index file when it is local (a path or file://), else None (https, s3)."""
    ref = ctx.city.resolve(ctx.city.als.tile_index)
    if ref.startswith("file://"):
        return Path(ref[len("file://"):])
    return None if "://" in ref else Path(ref)


def reads_remote(stage: str, ctx: SequenceContext) -> bool:
    """Whether ``stage`` reads an input that is not a local file (a remote tile index): it has no
    content key without downloading it, so it is never served from a cache (an index is one small
    download, and a mapping agency's update must reach the next scheduled build)."""
    return "tile_index" in STAGES[stage].reads and local_tile_index(ctx) is None


def read_paths(stage: str, ctx: SequenceContext) -> list[Path]:
    """The work files ``stage`` reads (the ones its cache key hashes)."""
    layout = ctx.layout
    out = []
    for name in STAGES[stage].reads:
        if name == "bag":
            out.append(ctx.bag)
        elif name == "span_file":  # a sequence's reference INS file, when the city file names one
            seq = ctx.city.sequence(ctx.sequence)
            if seq.span_file:
                out.append(Path(ctx.city.resolve(seq.span_file)))
        elif name == "tile_index":
            local = local_tile_index(ctx)
            if local is not None:
                out.append(local)
        elif hasattr(layout, name):
            out.append(Path(getattr(layout, name)))
    return out


def write_paths(stage: str, ctx: SequenceContext, *args: Any, **kwargs: Any) -> list[Path]:
    """The files ``stage`` writes when called with these arguments (a cached result whose files are
    gone is run again): its single layout files, and a mapped stage's record of its item."""
    layout = ctx.layout
    out = [Path(getattr(layout, name)) for name in STAGES[stage].writes
           if name not in ("chunks", "registration", "loops")]
    positional = {"odometry_chunk": ("chunk",), "register_submaps": ("submaps",), "register_loops": ("pairs",)}
    item = {**dict(zip(positional.get(stage, ()), args, strict=False)), **kwargs}
    if stage == "odometry_chunk" and "chunk" in item:
        out += layout.odometry_chunk(item["chunk"].index).files()
    if stage == "register_submaps" and "submaps" in item:
        out += [layout.registration_record(sub.id) for sub in item["submaps"]]
    if stage == "register_loops" and "pairs" in item:
        out += [layout.loop_record(sub_i.id, sub_j.id) for sub_i, sub_j in item["pairs"]]
    return out


def missing_outputs(stage: str, ctx: SequenceContext, *args: Any, **kwargs: Any) -> list[Path]:
    """The files ``stage`` should have written for these arguments but that are not there."""
    return [p for p in write_paths(stage, ctx, *args, **kwargs) if not p.exists()]


if __name__ == "__main__":  # python -m agloc.build.stages: the graph for docs/architecture.md
    check_declaration()
    print(mermaid(), end="")
