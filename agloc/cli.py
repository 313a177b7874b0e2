"""The ``agloc`` command line.

Heavy libraries (open3d, gtsam, laspy, prefect) are imported inside the commands, never at
module import, so ``agloc --help`` stays fast. A known ``AglocError`` a command raises becomes one
line on stderr and exit code 1 (``_Commands``, for all of them); anything else is a bug and keeps its
traceback.

Each stage adds its sub-command here when the stage exists; a stage that does not exist yet has
no command (no stubs).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer
from typer.core import TyperGroup

from agloc.errors import AglocError

if TYPE_CHECKING:
    from typer._click import Context  # the click typer carries, which TyperGroup is typed with

    from agloc.build.summaries import ReleaseResult


class _Commands(TyperGroup):
    """The command group whose commands let a known error rise: it becomes one line on stderr and exit
    code 1 here, for every command at once (and in tests that invoke the app, which bypass ``main``)."""

    def invoke(self, ctx: Context) -> Any:
        try:
            return super().invoke(ctx)
        except AglocError as exc:
            _fail(exc)


app = typer.Typer(
    name="agloc",
    help="Build an aerial-ground cross-modal localization dataset: ground images and MLS tied to ALS.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    cls=_Commands,
)

def _version_callback(value: bool) -> None:
    if value:
        from agloc import __version__

        typer.echo(f"agloc {__version__}")
        raise typer.Exit()


@app.callback()
def _main(
    version: Annotated[bool, typer.Option("--version", help="print the package version and exit",
                                          callback=_version_callback, is_eager=True)] = False,
) -> None:
    """Build an aerial-ground cross-modal localization dataset: ground images and MLS tied to ALS."""


config_app = typer.Typer(help="Validate and show city configuration files.", no_args_is_help=True)
app.add_typer(config_app, name="config")


def _fail(exc: AglocError) -> None:
    typer.echo(f"agloc: error: {exc}", err=True)
    raise typer.Exit(code=1)


@config_app.command("validate")
def config_validate(
    files: Annotated[list[Path], typer.Argument(help="city YAML files", exists=False)],
) -> None:
    """Check city files; every problem names the file, the field and the rule."""
    from agloc.config import load_city

    failed = 0
    for f in files:
        try:
            cfg = load_city(f)
        except AglocError as exc:
            failed += 1
            typer.echo(f"agloc: error: {exc}", err=True)
            continue
        typer.echo(f"{f}: ok (city {cfg.name!r}, {len(cfg.sequences)} sequence(s), profile {cfg.sensors.name!r})")
    if failed:
        raise typer.Exit(code=1)


@config_app.command("show")
def config_show(file: Annotated[Path, typer.Argument(help="city YAML file")]) -> None:
    """Print a city file with every default filled in (URL credentials and signatures masked)."""
    from agloc.config import dump_city, load_city
    from agloc.redact import redact

    typer.echo(redact(dump_city(load_city(file))), nl=False)


# -- stage commands are registered below this line, one block each --------------------------


# ---- build (Prefect flow) -----------------------------------------------------------------
def _truth_dirs(truth: list[str] | None, city_names: list[str]) -> dict[str, str]:
    out: dict[str, str] = {}
    for item in truth or []:
        name, sep, path = item.partition("=")
        if not sep:
            if len(city_names) != 1:
                raise AglocError(f"--truth {item!r}: with several cities use CITY=DIR")
            name, path = city_names[0], item
        out[name] = str(Path(path).resolve())
    return out


class _StageDisplay:
    """A rich progress bar per stage and sequence, fed by ``agloc.build.progress`` events from the flow."""

    def __init__(self) -> None:
        from rich.console import Console
        from rich.progress import BarColumn, Progress, TaskID, TextColumn, TimeElapsedColumn

        self.progress = Progress(TextColumn("{task.description:<34}"), BarColumn(), TextColumn("{task.percentage:>5.1f}%"),
                                 TextColumn("{task.fields[note]}"), TimeElapsedColumn(),
                                 console=Console(stderr=True), transient=False)
        self.rows: dict[tuple[str, str], TaskID] = {}

    def __call__(self, scope: str, stage: str, fraction: float, message: str) -> None:
        key = (scope, stage)
        if key not in self.rows:
            self.rows[key] = self.progress.add_task(f"{scope} {stage}", total=1.0, note="")
        self.progress.update(self.rows[key], completed=fraction, note=message[:40])

    def __enter__(self) -> _StageDisplay:
        from agloc.build import progress as events

        self._unsubscribe = events.subscribe(self)
        self.progress.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._unsubscribe()
        self.progress.stop()


@app.command("build")
def build(
    city_files: Annotated[list[Path], typer.Argument(help="city YAML file(s)")],
    out: Annotated[Path, typer.Option("--out", help="release root; the release lands in OUT/agloc-VERSION/")],
    version: Annotated[str | None, typer.Option("--version", help="release version X.Y.Z (default: the city file's)")] = None,
    work: Annotated[Path | None, typer.Option("--work", help="work folder for intermediate files (default OUT/../work)")] = None,
    truth: Annotated[list[str] | None, typer.Option("--truth", help="[CITY=]DIR reference (e.g. the synthetic truth/) to evaluate against")] = None,
    publish: Annotated[str | None, typer.Option("--publish", help="publish to a directory or s3://bucket/prefix")] = None,
    endpoint_url: Annotated[str | None, typer.Option("--endpoint-url", help="S3-compatible endpoint for --publish")] = None,
    create_bucket: Annotated[bool, typer.Option("--create-bucket", help="with --publish s3://...: create the bucket when it is missing")] = False,
    runner: Annotated[str, typer.Option("--runner", help="task runner: thread, process or dask")] = "thread",
    workers: Annotated[int | None, typer.Option("--workers", help="parallel workers for the per-submap work")] = None,
    dask_address: Annotated[str | None, typer.Option("--dask-address", help="existing Dask scheduler (runner dask)")] = None,
    parallel_sequences: Annotated[int | None, typer.Option("--parallel-sequences", min=1, help="sequences built at once (default: all of them with --dask-address, else 1; docs/scaling.md)")] = None,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Prefect's log on the console instead of WORK/logs/")] = False,
) -> None:
    """Build a release through the Prefect flow (a temporary server, or PREFECT_API_URL when set).

    Every input is checked before any work starts. A failure is one line (Prefect's log and
    tracebacks go to WORK/logs/build-*.log, or the console with --verbose) and leaves no partial
    release folder. SIGTERM or Ctrl-C stops the build within seconds, its child processes included;
    finished stages stay in the work folder and the next run resumes from them.
    """
    from agloc.build.preflight import check_build

    work_root = (work or out.parent / "work").resolve()
    from agloc.config import load_city

    names = [load_city(f).name for f in city_files]
    truth_dirs = _truth_dirs(truth, names)
    plan = check_build(city_files, out_root=out, version=version, work_root=work_root, truth_dirs=truth_dirs,
                       publish_to=publish, endpoint_url=endpoint_url)
    from agloc.build.stopping import hard_exit, install_stop_handler
    from flows.local import configure_environment, launch_early_server

    log_file = configure_environment(work_root, verbose=verbose)
    launch_early_server()  # its start-up overlaps the imports below (flows.local)
    where = f" (log: {log_file})" if log_file else ""
    install_stop_handler()
    try:
        from flows.build import build_release
        from flows.local import ensure_server

        ensure_server()
        with _StageDisplay():
            result = build_release(city_files=[str(f.resolve()) for f in city_files], version=plan.version,
                                   out_root=str(out.resolve()), work_root=str(work_root), truth_dirs=truth_dirs or None,
                                   publish_to=publish, endpoint_url=endpoint_url, runner=runner, workers=workers,
                                   dask_address=dask_address, create_bucket=create_bucket,
                                   max_parallel_sequences=parallel_sequences)
    except KeyboardInterrupt:
        typer.echo(f"agloc: stopped; finished stages are kept in {work_root}, rerun the same command to resume{where}",
                   err=True)
        hard_exit(130)
        return
    except AglocError as exc:
        typer.echo(f"agloc: error: {exc}{where}", err=True)
        raise typer.Exit(code=1) from None
    except Exception as exc:  # noqa: BLE001 - Prefect or a bug: one line here, the traceback in the log
        from agloc.redact import redact

        first = (str(exc).strip().splitlines() or [""])[0][:300]
        typer.echo(f"agloc: error: build failed: {type(exc).__name__}: {redact(first)}{where}", err=True)
        raise typer.Exit(code=1) from None
    _print_build_result(result)
    if log_file:
        typer.echo(f"log: {log_file}")
    _DONE.append(0)


def _print_build_result(result: ReleaseResult) -> None:
    from rich.console import Console
    from rich.table import Table

    from agloc.build.stages import reused_text

    con = Console()
    for seq in result.sequences:
        t = Table(title=f"{seq.city}/{seq.sequence}: stage timings")
        t.add_column("stage")
        t.add_column("seconds", justify="right")
        # a stage served from an earlier run's cache did not run in this one (als_features then shows
        # its first run's time)
        reused_rows = [reused_text(k, seq.reused) for k in seq.timings]
        reused = any(reused_rows)  # the column only where something was reused
        if reused:
            t.add_column("reused from an earlier run")
        for (k, v), r in zip(seq.timings.items(), reused_rows, strict=True):
            t.add_row(k, f"{v:.2f}", *([r] if reused else []))
        t.add_row("total", f"{sum(seq.timings.values()):.2f}")
        con.print(t)
        acc = seq.accuracy
        if acc:
            a = Table(title=f"{seq.city}/{seq.sequence}: accuracy against the reference")
            for col in ("metric", "mean", "median", "max", "rmse"):
                a.add_column(col, justify="right" if col != "metric" else "left")
            for name in ("position_error_m", "rotation_error_deg"):
                m = acc[name]
                a.add_row(name, *(f"{m[k]:.4f}" for k in ("mean", "median", "max", "rmse")))
            cp = acc.get("checkpoint_error_m")
            if cp:
                a.add_row("checkpoint_error_m (avg/min/max)", f"{cp['avg']:.4f}", f"{cp['min']:.4f}",
                          f"{cp['max']:.4f}", "")
            con.print(a)
    con.print(f"release: [bold]{result.release}[/bold]")
    if result.published:
        con.print(f"published: {result.published.to_dict()}")


# ---- ablation (agloc.graph.factor_graph.ablation over a built sequence) ----------------------------------
@app.command("ablation")
def ablation_cmd(
    city_file: Annotated[Path, typer.Argument(help="city YAML file the sequence was built from")],
    work: Annotated[Path, typer.Option("--work", help="the build's work folder (agloc build --work)")],
    sequence: Annotated[str | None, typer.Option("--sequence", help="sequence name (default: the first)")] = None,
    truth: Annotated[Path | None, typer.Option("--truth", help="truth folder to score each row against")] = None,
) -> None:
    """What each factor buys: the graph re-solved as GNSS+IMU, +odometry, +aerial, +loops (one table)."""
    from rich.console import Console
    from rich.table import Table

    from agloc.build.context import SequenceContext
    from agloc.build.steps import stage_ablation
    from agloc.config import load_city

    city = load_city(city_file)
    seq = sequence or city.sequences[0].name
    city.sequence(seq)
    rows = stage_ablation(SequenceContext(city_file.resolve(), seq, work.resolve()), truth)
    table = Table(title=f"{city.name}/{seq}: factor ablation (keyframe poses)")
    for col in ("factors", "aerial", "loops", "iterations", "pos mean m", "pos max m", "rot mean deg",
                "rot max deg", "checkpoint avg m"):
        table.add_column(col, justify="left" if col == "factors" else "right")
    for r in rows:
        m = r.get("metrics") or {}
        p, q, c = m.get("position_error_m", {}), m.get("rotation_error_deg", {}), m.get("checkpoint_error_m") or {}

        def f(d: dict, k: str) -> str:
            return f"{d[k]:.4f}" if k in d else "-"

        table.add_row(r["name"], str(r["factor_counts"].get("aerial", 0)), str(r["factor_counts"].get("loop", 0)),
                      str(r["iterations"]), f(p, "mean"), f(p, "max"), f(q, "mean"), f(q, "max"), f(c, "avg"))
    Console().print(table)


# ---- serve, deploy (operations) -------------------------------------------------------------
@app.command("serve")
def serve(
    port: Annotated[int, typer.Option("--port", help="Prefect server port")] = 4200,
    pool: Annotated[str, typer.Option("--pool", help="process work pool the worker polls")] = "agloc-process",
    host: Annotated[str, typer.Option("--host", help="address the server binds")] = "127.0.0.1",
    startup_timeout: Annotated[float, typer.Option("--startup-timeout", help="seconds to wait for a starting server")] = 600.0,
    tile_limit: Annotated[int, typer.Option("--tile-limit", help="tile downloads at a time, over all builds")] = 4,
    dask: Annotated[int, typer.Option("--dask", help="also start a Dask scheduler and this many worker processes (agloc build --runner dask)")] = 0,
    dask_host: Annotated[str | None, typer.Option("--dask-host", help="address the Dask scheduler binds (default: --host; 0.0.0.0 for workers on other machines)")] = None,
    dask_port: Annotated[int, typer.Option("--dask-port", help="Dask scheduler port")] = 8786,
) -> None:
    """Start a local Prefect server (SQLite) and a process worker in this repository (AGLOC_HOME).

    Creates the work pool and the tile download concurrency limit, prints the UI address and the
    deploy command, and stops both on Ctrl-C or SIGTERM. With --dask N also a Dask scheduler and N
    workers (printed: the address for ``agloc build --runner dask --dask-address``; docs/scaling.md).
    """
    from agloc.serve import run_local_stack

    run_local_stack(host=host, port=port, pool=pool, startup_timeout_s=startup_timeout, tile_limit=tile_limit,
                    dask_workers=dask, dask_host=dask_host, dask_port=dask_port)


@app.command("deploy")
def deploy_cmd(
    prefect_file: Annotated[Path | None, typer.Option("--prefect-file", help="deployments file (default deployments/prefect.yaml)")] = None,
    pool: Annotated[str, typer.Option("--pool", help="process work pool")] = "agloc-process",
    tile_limit: Annotated[int | None, typer.Option("--tile-limit", help="tile downloads at a time, over all builds (default: keep the server's, else 4)")] = None,
    notify_url: Annotated[str | None, typer.Option("--notify-url", envvar="AGLOC_NOTIFY_URL", help="webhook that is told of every failed or crashed deployment run")] = None,
) -> None:
    """Register every deployment (with its schedule) on the server at PREFECT_API_URL, from the
    repository root; also the work pool, the tile limit and, with --notify-url, the failure alert."""
    from flows.operations import deploy

    res = deploy(prefect_file=prefect_file, pool=pool, tile_limit=tile_limit, notify_url=notify_url)
    typer.echo(f"{len(res.deployments)} deployment(s) on {res.api}: {', '.join(res.deployments)}")
    typer.echo(f"flow runs start in {res.home}")
    if res.alert_automation:
        typer.echo("failed or crashed deployment runs are posted to the --notify-url webhook")
    else:
        typer.echo("no --notify-url: failed runs show in the UI only (Flow Runs, filtered by state)")


# ---- city new -------------------------------------------------------------------------------
city_app = typer.Typer(help="Add a city: write a validated city file.", no_args_is_help=True)
app.add_typer(city_app, name="city")


@city_app.command("new")
def city_new(
    name: Annotated[str, typer.Argument(help="city id, lower case")],
    crs: Annotated[str, typer.Option("--crs", help="projected CRS of the ALS, e.g. EPSG:2326")],
    origin: Annotated[str, typer.Option("--origin", help="ENU origin LAT,LON[,H] in degrees (and metres)")],
    tile_index: Annotated[str, typer.Option("--tile-index", help="tile index path or URL (GeoJSON or CSV)")],
    profile: Annotated[str, typer.Option("--profile", help="sensor profile: urbannav, urbanloco or helmet")] = "urbannav",
    bag: Annotated[list[str] | None, typer.Option("--bag", help="NAME=PATH of a sequence's bag (repeatable)")] = None,
    out: Annotated[Path | None, typer.Option("--out", help="file to write (default cities/NAME.yaml)")] = None,
    force: Annotated[bool, typer.Option("--force", help="overwrite an existing file")] = False,
) -> None:
    """Write ``cities/NAME.yaml`` from a CRS, an origin and a tile index, validated before it is written."""
    from agloc.citynew import new_city_file

    made = new_city_file(name, crs=crs, origin=origin, tile_index=tile_index, profile=profile,
                         bags=bag or [], out=out or Path("cities") / f"{name}.yaml", force=force)
    index = (f"its tile index loaded ({made.n_tiles} tiles)" if made.n_tiles is not None else
             "its remote tile index not fetched here (agloc build loads it before any work)")
    typer.echo(f"wrote {made.path} (fields validated; {index}); add sequences and calibration, then: "
               f"agloc build {made.path} --out releases")


# ---- verify, publish, bench (release) ------------------------------------------------------
@app.command("verify")
def verify(
    target: Annotated[str, typer.Argument(help="release folder, or s3://bucket/prefix (a release or latest.json)")],
    endpoint_url: Annotated[str | None, typer.Option("--endpoint-url", help="S3-compatible endpoint")] = None,
) -> None:
    """Check a release: manifest hashes, counts, pairing, pose validity, every patch opens."""
    from agloc.release.storage import verify as verify_target

    report = verify_target(target, endpoint_url=endpoint_url)
    for seq, counts in report.sequences.items():
        typer.echo(f"{seq}: {counts.get('images', 0)} images, {counts.get('patches', 0)} patches")
    if not report.ok:
        for p in report.problems:
            typer.echo(f"agloc: problem: {p}", err=True)
        typer.echo(f"agloc: error: {target}: verification failed ({len(report.problems)} problem(s))", err=True)
        raise typer.Exit(code=1)
    typer.echo(f"{target}: ok (version {report.version}, {report.files} files, {report.bytes} bytes)")


@app.command("publish")
def publish_cmd(
    release_dir: Annotated[Path, typer.Argument(help="release folder agloc-X.Y.Z")],
    to: Annotated[str, typer.Option("--to", help="target folder or s3://bucket/prefix")],
    endpoint_url: Annotated[str | None, typer.Option("--endpoint-url", help="S3-compatible endpoint")] = None,
    create_bucket: Annotated[bool, typer.Option(
        "--create-bucket", help="create the S3 bucket if it does not exist (nothing happens if it is yours)")] = False,
) -> None:
    """Publish a verified release: staged, verified object by object, release.json and latest.json last.

    One publish of a version at a time: a second one stops with an error naming the lock or claim.
    """
    from agloc.release.storage import publish

    rep = publish(release_dir, to, endpoint_url=endpoint_url, create_bucket=create_bucket)
    if rep.already_published:
        typer.echo(f"{rep.url}: version {rep.version} already published, byte-identical; nothing uploaded")
    else:
        typer.echo(f"{rep.url}: published {rep.version} ({rep.uploaded} uploaded, {rep.skipped} already "
                   f"verified, {rep.bytes_uploaded} bytes)")


bench_app = typer.Typer(help="Score benchmark submissions and run the reference baselines.", no_args_is_help=True)
app.add_typer(bench_app, name="bench")


def _write_json(path: Path | None, data: dict) -> None:
    if path is not None:
        import json

        path.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n", encoding="utf-8")


@bench_app.command("global")
def bench_global(
    release: Annotated[Path, typer.Option("--release", help="release folder")],
    ranking: Annotated[Path, typer.Option("--ranking", help="ranking file: query key, then database keys")],
    split: Annotated[str, typer.Option("--split", help="split to score: test, val or train (eval in releases "
                                       "before the train/val/test rule)")] = "test",
    allow_partial: Annotated[bool, typer.Option("--allow-partial", help="score a ranking that omits queries "
                                                "(they count as misses; the result is marked partial)")] = False,
    json_out: Annotated[Path | None, typer.Option("--json", help="also write the scores as JSON")] = None,
    markdown_out: Annotated[Path | None, typer.Option("--markdown", help="also write the scores as a Markdown "
                                                      "table")] = None,
    method: Annotated[str, typer.Option("--method", help="the method's name in the Markdown table")] = "submission",
) -> None:
    """Recall@1/5/20 beside its chance level, per region, sequence and overall, with coverage."""
    from agloc.bench.global_localization import global_markdown, score_global

    _check_out_paths(json_out, markdown_out)
    res = score_global(release, ranking, split=split, allow_partial=allow_partial)
    cov = res["coverage"]
    typer.echo(f"split {res['split']}: {cov['scored']}/{cov['expected']} queries submitted"
               + (" (PARTIAL: missing queries count as misses)" if res["partial"] else "")
               + f"; {res['database_items']} database items ({res['database']}); positives within "
               f"{res['positive_radius_m']:g} m")
    ks = res["ks"]
    typer.echo(f"{'group':<34} {'queries':>7} {'no pos.':>7} "
               + " ".join(f"{'R@' + str(k) + ' %':>7}" for k in ks) + "   "
               + " ".join(f"{'chance@' + str(k):>9}" for k in ks))
    groups = [*(("region " + n, r) for n, r in res["per_region"].items()),
              *(("sequence " + n, r) for n, r in res["per_sequence"].items()), ("overall", res["overall"])]
    for name, r in groups:
        vals = " ".join(f"{100 * r.get(f'recall@{k}', float('nan')):7.2f}" for k in ks)
        ch = " ".join(f"{100 * r['chance'][f'recall@{k}']:9.2f}" for k in ks)
        typer.echo(f"{name:<34} {r['queries']:>7} {r['without_positive']:>7} {vals}   {ch}")
    _write_json(json_out, res)
    if markdown_out is not None:
        markdown_out.write_text(global_markdown(res, method), encoding="utf-8")


@bench_app.command("table")
def bench_table(
    results: Annotated[list[str], typer.Argument(help="NAME=scores.json pairs, one per method (the --json of "
                                                  "`agloc bench global`), in table order")],
    out: Annotated[Path | None, typer.Option("--out", help="write the Markdown table here too")] = None,
) -> None:
    """Several methods' global scores as the paper's recall table, with the chance level as its first row."""
    import json

    from agloc.bench.global_localization import recall_table

    loaded: dict[str, dict] = {}
    try:
        _check_out_paths(out)
        for item in results:
            name, sep, path = item.partition("=")
            if not sep or not name or not path:
                raise AglocError(f"{item!r}: give each result as NAME=scores.json")
            try:
                loaded[name] = json.loads(Path(path).read_text(encoding="utf-8"))
            except (OSError, ValueError) as exc:
                raise AglocError(f"{path}: cannot read a scores file ({exc})") from None
        text = recall_table(loaded)
    except (AglocError, KeyError, TypeError) as exc:
        _fail(exc if isinstance(exc, AglocError) else AglocError(f"not a scores file of `agloc bench global` "
                                                                  f"({type(exc).__name__}: {exc})"))
        return
    typer.echo(text, nl=False)
    if out is not None:
        out.write_text(text, encoding="utf-8")


def _check_out_paths(*paths: Path | None) -> None:
    """An output file's folder must exist before any work is done (a typo costs no scoring run)."""
    for p in paths:
        if p is not None and not p.parent.is_dir():
            raise AglocError(f"{p}: its folder {p.parent} does not exist")


@bench_app.command("fine")
def bench_fine(
    release: Annotated[Path, typer.Option("--release", help="release folder")],
    poses: Annotated[Path, typer.Option("--poses", help="pose file: image key, then 16 values of T_map_lidar")],
    split: Annotated[str | None, typer.Option("--split", help="split to score: test, val, train or all (default: "
                                              "test; eval in releases before the train/val/test rule)")] = None,
    frame: Annotated[str, typer.Option("--frame", help="what the pose file holds: lidar (T_map_lidar, as "
                                       "poses.txt) or camera (T_map_cam, as poses_cam.tum)")] = "lidar",
    queries: Annotated[str, typer.Option("--queries", help="scored set: images (every image of the split), "
                                         "windows (the protocol's window queries, as fine-baseline writes) or "
                                         "auto (windows when the file holds exactly those)")] = "auto",
    rte_threshold_m: Annotated[float, typer.Option("--rte-threshold-m", help="registration recall: RTE below "
                                                   "this (m; 2 as DeepI2P / CorrI2P)")] = 2.0,
    rre_threshold_deg: Annotated[float, typer.Option("--rre-threshold-deg", help="registration recall: RRE below "
                                                     "this (deg; 5 as DeepI2P / CorrI2P)")] = 5.0,
    rre_definition: Annotated[str, typer.Option("--rre-definition", help="the RRE the recall thresholds: euler "
                                                "(sum of |Euler angles|, the paper family) or geodesic "
                                                "(the rotation angle)")] = "euler",
    window_spacing_m: Annotated[float, typer.Option("--window-spacing-m", help="protocol windows: one query "
                                                    "per this much travel, m (as fine-baseline)")] = 100.0,
    window_radius_m: Annotated[float, typer.Option("--window-radius-m", help="protocol windows: images within "
                                                   "this travel of the query, m (as fine-baseline)")] = 15.0,
    allow_partial: Annotated[bool, typer.Option("--allow-partial", help="score a file that omits images "
                                                "(they are left out; the result is marked partial)")] = False,
    json_out: Annotated[Path | None, typer.Option("--json", help="also write the scores as JSON")] = None,
    out_dir: Annotated[Path | None, typer.Option("--out-dir", help="write fine.json, fine.md, fine_images.csv "
                                                 "(per image), fine_sweep.csv and fine_sweep.png (the "
                                                 "threshold sweep) here")] = None,
) -> None:
    """RRE (both definitions) and RTE mean ± std and registration recall per region and sequence, with coverage."""
    from agloc.bench.fine_localization import WindowProtocol, score_fine, write_outputs

    _check_out_paths(json_out)
    protocol = WindowProtocol(spacing_m=window_spacing_m, radius_m=window_radius_m)
    res = score_fine(release, poses, split=split, allow_partial=allow_partial, frame=frame, queries=queries,
                     protocol=protocol, rte_threshold_m=rte_threshold_m, rre_threshold_deg=rre_threshold_deg,
                     rre_definition=rre_definition)
    cov, th = res["coverage"], res["thresholds"]
    what = "protocol-window queries" if res["queries"] == "windows" else "images"
    typer.echo(f"split {res['split']}, {res['frame']} poses: {cov['scored']}/{cov['expected']} {what} scored"
               + (" (PARTIAL: means over the submitted images only)" if res["partial"] else ""))
    rre_name = "RRE" if th["rre_definition"] == "euler" else "geodesic RRE"
    typer.echo(f"recall: RTE < {th['rte_m']:g} m and {rre_name} < {th['rre_deg']:g} deg")
    typer.echo(f"{'region / sequence':<32} {'n/images':>12} {'RRE (deg)':>18} {'geodesic RRE':>18} "
               f"{'RTE (m)':>18} {'recall %':>9}")
    for name, r in [*res["per_region"].items(), *res["per_sequence"].items(), ("overall", res["overall"])]:
        typer.echo(f"{name:<32} {str(r['n']) + '/' + str(r['images']):>12} {r['rre_deg']['mean']:9.2f} ± "
                   f"{r['rre_deg']['std']:6.2f} {r['rre_geodesic_deg']['mean']:9.2f} ± "
                   f"{r['rre_geodesic_deg']['std']:6.2f} {r['rte_m']['mean']:9.2f} ± {r['rte_m']['std']:6.2f} "
                   f"{100 * r['recall']:9.1f}")
    for w in res["warnings"]:
        typer.echo(f"agloc: warning: {w}", err=True)
    _write_json(json_out, res)
    if out_dir is not None:
        written = write_outputs(res, out_dir)
        typer.echo("wrote " + ", ".join(str(p) for p in written.values()))


@bench_app.command("baseline")
def bench_baseline(
    kind: Annotated[str, typer.Argument(help="random or gnss")],
    release: Annotated[Path, typer.Option("--release", help="release folder")],
    out: Annotated[Path, typer.Option("--out", help="ranking file to write")],
    split: Annotated[str, typer.Option("--split", help="split to rank (test, val, train)")] = "test",
    k: Annotated[int, typer.Option("--k", help="items per query")] = 20,
    seed: Annotated[int, typer.Option("--seed", help="seed of the random baseline")] = 0,
) -> None:
    """Write a reference ranking: random, or the database items nearest the noisy GNSS fix."""
    from agloc.bench.global_localization import baseline_gnss, baseline_random

    if kind == "random":
        path = baseline_random(release, out, split=split, k=k, seed=seed)
    elif kind == "gnss":
        path = baseline_gnss(release, out, split=split, k=k)
    else:
        raise AglocError(f"unknown baseline {kind!r}; use random or gnss")
    typer.echo(f"wrote {path}; score it with: agloc bench global --release {release} --ranking {path}")


# ---- bench fine-baseline (SfM + GICP reference baseline) -----------------------------------
@bench_app.command("fine-baseline")
def bench_fine_baseline(
    release: Annotated[Path, typer.Option("--release", help="release folder")],
    out: Annotated[Path, typer.Option("--out", help="pose file to write (the `agloc bench fine` format)")],
    window_spacing_m: Annotated[float, typer.Option("--window-spacing-m", help="one window per this much travel, m")] = 100.0,
    window_radius_m: Annotated[float, typer.Option("--window-radius-m", help="images within this travel of the query, m")] = 15.0,
    seed: Annotated[int, typer.Option("--seed", help="seed of the initial-pose perturbation")] = 0,
    max_windows: Annotated[int | None, typer.Option("--max-windows", help="at most this many windows a sequence")] = None,
    threads: Annotated[int, typer.Option("--threads", help="CPU threads for SfM (GICP runs on one, to repeat "
                                         "exactly)")] = 2,
    split: Annotated[str | None, typer.Option("--split", help="split whose images the windows are drawn on "
                                              "(default: test; all: every image)")] = None,
) -> None:
    """SfM on each window, GICP to the ALS with walls at the scale its depth gives; writes poses and the table."""
    from agloc.bench.baselines.sfm_icp import BaselineParams, format_table, run_release

    params = BaselineParams(window_spacing_m=window_spacing_m, window_radius_m=window_radius_m, seed=seed,
                            num_threads=threads)
    report = run_release(release, out, params, split=split, max_windows=max_windows)
    typer.echo(format_table(report), nl=False)
    extra = "" if (window_spacing_m, window_radius_m) == (100.0, 15.0) else (
        f" --window-spacing-m {window_spacing_m:g} --window-radius-m {window_radius_m:g}")
    typer.echo(f"wrote {report.submission} and {report.report}; score it with: "
               f"agloc bench fine --release {release} --poses {report.submission} --split {report.split}{extra}")


# ---- bench train-global (learned LIP-Loc-style reference baseline) --------------------------
@bench_app.command("train-global")
def bench_train_global(
    release: Annotated[Path, typer.Argument(help="release folder with train, val and test splits and a city map")],
    out: Annotated[Path, typer.Option("--out", help="folder for the checkpoint, curve (CSV, PNG), rankings, "
                                      "scores, table and the cache of rendered inputs (cache/)")],
    epochs: Annotated[int, typer.Option("--epochs", help="passes over the train pairs")] = 10,
    batch_size: Annotated[int, typer.Option("--batch-size", help="pairs per batch")] = 64,
    seed: Annotated[int, typer.Option("--seed", help="seed of the weights, pairs and augmentation")] = 0,
    threads: Annotated[int, typer.Option("--threads", help="torch CPU threads (fixed, so a run repeats)")] = 2,
    k: Annotated[int, typer.Option("--k", help="items ranked per query")] = 20,
) -> None:
    """Train the learned (LIP-Loc-style) baseline on train on the CPU, choose its checkpoint by val recall,
    rank test and score it beside chance, random and the GNSS prior (docs/learned-baseline.md)."""
    from agloc.bench.baselines.learned import require_torch

    try:
        require_torch()
        _check_out_paths(out)  # its parent must exist; the folder itself is made
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TaskID,
            TextColumn,
            TimeElapsedColumn,
        )

        from agloc.bench.baselines.learned.training import TrainSettings, format_report, train_global

        settings = TrainSettings(epochs=epochs, batch_size=batch_size, seed=seed, threads=threads, k=k)
        with Progress(TextColumn("{task.description:<28}"), BarColumn(), MofNCompleteColumn(),
                      TimeElapsedColumn()) as bar:
            rows: dict[str, TaskID] = {}

            def progress(stage: str, done: int, total: int) -> None:
                if stage not in rows:
                    rows[stage] = bar.add_task(stage, total=total)
                bar.update(rows[stage], completed=done, total=total)

            report = train_global(release, out, settings, progress=progress)
    except AglocError as exc:
        _fail(exc)
        return
    typer.echo(format_report(report), nl=False)
    typer.echo(f"wrote {report.checkpoint}, {report.curve_csv}"
               + (f", {report.curve_png}" if report.curve_png else "")
               + f", {report.ranking}, {report.scores}, {report.table}; score the ranking again with: "
               f"agloc bench global --release {release} --ranking {report.ranking}")


# ---- bag info -------------------------------------------------------------------------------
bag_app = typer.Typer(help="Inspect ROS bags against a sensor profile.", no_args_is_help=True)
app.add_typer(bag_app, name="bag")


@bag_app.command("info")
def bag_info(
    bag: Annotated[Path, typer.Argument(help="ROS1 .bag file or ROS2 bag folder")],
    profile: Annotated[str, typer.Option("--profile", help="sensor profile: urbannav, urbanloco or helmet")] = "urbannav",
) -> None:
    """Per topic: type, count, rate, first/last stamp, largest gap, and what the profile expects.

    Exit 1 if a topic is missing, empty or of the wrong type; a gap above the profile's limit for its
    role (``max_gap_s``, or a few nominal periods) is flagged in the table and warned about.
    """
    import datetime as _dt

    from rich.console import Console
    from rich.table import Table

    from agloc.io.rosbag import bag_summary, check_profile
    from agloc.sensors.profiles import get_profile

    prof = get_profile(profile)
    summary = bag_summary(bag)
    checks = check_profile(summary, prof)
    roles: dict[str, list[str]] = {}
    limits: dict[str, float] = {}
    for c in checks:
        roles.setdefault(c.topic, []).append(c.role)
        if c.gap_limit_s is not None:
            limits[c.topic] = min(limits.get(c.topic, c.gap_limit_s), c.gap_limit_s)

    def _utc(t: object) -> str:
        if not isinstance(t, float) or t != t:
            return "-"
        return _dt.datetime.fromtimestamp(t, _dt.UTC).strftime("%Y-%m-%d %H:%M:%S.%f")[:-3]

    table = Table(title=f"{bag} ({summary.duration_s:.1f} s) against profile {prof.name!r}")
    for col in ("topic", "type", "count", "rate Hz", "first (UTC)", "last (UTC)", "largest gap s", "profile role",
                "status"):
        table.add_column(col, justify="right" if col in ("count", "rate Hz", "largest gap s") else "left")
    status = {c.topic: c.status for c in checks}
    gaps = [c for c in checks if c.gap_flagged]
    flagged = {c.topic for c in gaps}
    for topic, info in summary.topics.items():
        rate, gap = info["rate_hz"], info.get("max_gap_s")
        gap_text = f"{gap:.3f}" if isinstance(gap, float) and gap == gap else "-"
        if topic in flagged:
            gap_text = f"[yellow]{gap_text} > {limits[topic]:.3g}[/yellow]"
        table.add_row(topic, str(info["msgtype"]), str(info["count"]),
                      f"{rate:.2f}" if isinstance(rate, float) and rate == rate else "-",
                      _utc(info["first_stamp"]), _utc(info["last_stamp"]), gap_text,
                      ", ".join(roles.get(topic, [])) or "-",
                      status.get(topic, "unused") + (" [yellow]GAP[/yellow]" if topic in flagged else ""))
    for c in checks:
        if c.status == "missing":
            table.add_row(c.topic, c.msgtype, "0", "-", "-", "-", "-", ", ".join(roles[c.topic]),
                          "[red]MISSING[/red]")
    console = Console()
    if not console.is_terminal:
        console = Console(width=200)  # piped output: keep the full topic names and stamps
    console.print(table)
    bad = [c for c in checks if c.status != "ok"]
    for c in gaps:
        typer.echo(f"agloc: warning: {c.role} topic {c.topic!r}: a gap of {c.max_gap_s:.3f} s from "
                   f"{_utc(c.max_gap_at)} UTC, above the profile's {c.gap_limit_s:.3g} s (sensors.{c.role.split('+')[0]}"
                   ".max_gap_s); the data has an outage there", err=True)
    if prof.gnss.source == "span":
        typer.echo(f"GNSS comes from the SPAN-CPT file (reference.span_file: {prof.reference.span_file or 'not set'})")
    if bad:
        typer.echo("agloc: error: " + "; ".join(f"{c.role} topic {c.topic!r} ({c.msgtype}): {c.status}"
                                                for c in bad), err=True)
        raise typer.Exit(code=1)


# ---- eval (agloc.bench.evaluation) ---------------------------------------------------------------
@app.command("eval")
def eval_sequence(
    sequence_dir: Annotated[Path, typer.Argument(help="release sequence folder (poses.txt, times.txt)")],
    truth: Annotated[Path, typer.Option("--truth", help="truth folder: <sequence>/T_map_lidar.tum, checkpoints.csv")],
    json_out: Annotated[Path | None, typer.Option("--json", help="write the metrics as JSON here")] = None,
    plots: Annotated[Path | None, typer.Option("--plots", help="write trajectory.png and error_histogram.png here")] = None,
    before: Annotated[Path | None, typer.Option("--before", help="TUM T_map_lidar before optimisation, for the plots")] = None,
    observe_radius_m: Annotated[float, typer.Option("--observe-radius", help="checkpoint observation radius, m")] = 40.0,
) -> None:
    """Accuracy of a release sequence's poses against a reference trajectory and checkpoints."""
    from rich.console import Console
    from rich.table import Table

    from agloc.bench.evaluation import evaluate_release_sequence
    from agloc.trajectory import Trajectory

    pre = Trajectory.load_tum(before) if before is not None else None
    metrics = evaluate_release_sequence(sequence_dir, truth, json_out=json_out, plots_dir=plots, before=pre,
                                        observe_radius_m=observe_radius_m)
    seq, tum = metrics["sequence"], metrics["reference"]
    table = Table(title=f"{seq}: {metrics['n_poses']} poses against {tum}")
    for col in ("metric", "mean", "median", "max", "rmse"):
        table.add_column(col, justify="left" if col == "metric" else "right")
    for name in ("position_error_m", "rotation_error_deg"):
        m = metrics[name]
        table.add_row(name, *(f"{m[k]:.4f}" for k in ("mean", "median", "max", "rmse")))
    r = metrics["rpe_100m"]
    table.add_row("rpe_100m translation %", f"{r['translation_pct']:.4f}", "", "", "")
    table.add_row("rpe_100m rotation deg/100 m", f"{r['rotation_deg_per_100m']:.4f}", "", "", "")
    cp = metrics.get("checkpoint_error_m")
    if cp:
        table.add_row(f"checkpoint_error_m avg/min/max ({cp['n_observed']}/{cp['n_total']} seen)",
                      f"{cp['avg']:.4f}", f"{cp['min']:.4f}", f"{cp['max']:.4f}", "")
    Console().print(table)


# ---- export (agloc.release.export) -----------------------------------------------------------------
@app.command("export")
def export_cmd(
    release: Annotated[str, typer.Argument(help="release folder (or s3://bucket/prefix)")],
    out: Annotated[Path, typer.Option("--out", help="new (or empty) folder to write the export into")],
    split: Annotated[list[str], typer.Option(
        "--split", help="release split to export (train, val, test); repeat for train and a held-out split")],
    fmt: Annotated[str, typer.Option("--format", help="layout to write: corri2p (CorrI2P's and CoFiI2P's KITTI "
                                     "loader; docs/export.md)")] = "corri2p",
    radius_m: Annotated[float, typer.Option("--radius-m", help="horizontal radius of each image's ALS crop, m")] = 50.0,
    crop: Annotated[str | None, typer.Option("--crop", help="the loader's img_H x img_W crop, e.g. 160x512 (the "
                                             "format's default); images are enlarged to fit it")] = None,
    min_points: Annotated[int, typer.Option("--min-points", help="skip images whose crop holds fewer ALS points")] = 1024,
    endpoint_url: Annotated[str | None, typer.Option("--endpoint-url", help="S3-compatible endpoint")] = None,
) -> None:
    """Write image/point-cloud pairs (camera-centred ALS crops, intrinsics, pose) for an I2P code base's loader."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from agloc import dataset
    from agloc.release.export import export_release

    crop_hw: tuple[int, int] | None = None
    if crop is not None:
        parts = crop.lower().split("x")
        if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
            _fail(AglocError(f"--crop {crop!r}: needs img_H x img_W in pixels, e.g. 160x512"))
        crop_hw = (int(parts[0]), int(parts[1]))
    rel = dataset.Release(release, patches=False, endpoint_url=endpoint_url)
    with Progress(TextColumn("[bold]export[/bold]"), BarColumn(), MofNCompleteColumn(),
                  TextColumn("{task.description}"), TimeElapsedColumn()) as bars:
        bar = bars.add_task("", total=None)

        def progress(done: int, total: int, key: str) -> None:
            bars.update(bar, completed=done, total=total, description=key)

        summary = export_release(rel, out, split, fmt=fmt, radius_m=radius_m, crop_hw=crop_hw,
                                 min_points=min_points, progress=progress)
    for sp, n in summary.frames.items():
        typer.echo(f"{sp}: {n} frames")
    if summary.skipped:
        typer.echo(f"skipped {len(summary.skipped)} image(s) with fewer than {min_points} ALS points in the crop "
                   "(listed in agloc_export.json)")
    typer.echo(f"wrote {out} ({summary.format} layout; what each file holds: {out / 'README.md'})")


# ---- synth (agloc.synthetic) ---------------------------------------------------------------
@app.command("synth")
def synth(
    out: Annotated[Path, typer.Option("--out", help="folder to write the synthetic city into")],
    length_m: Annotated[float, typer.Option("--length-m", help="length of the drive, m")] = 1000.0,
    seed: Annotated[int, typer.Option("--seed", help="random seed (same seed, same bytes)")] = 0,
    profile: Annotated[str, typer.Option("--profile", help="sensor profile: urbannav, urbanloco or helmet")] = "urbannav",
    als_offset: Annotated[str, typer.Option("--als-offset", help="shift of the ALS georeferencing DX,DY,DZ in metres (ENU)")] = "0,0,0",
    als_spacing_m: Annotated[float, typer.Option("--als-spacing-m", help="ALS point spacing, m (0.15..0.25 realistic)")] = 0.25,
    camera_rate_hz: Annotated[float | None, typer.Option("--camera-rate-hz", help="camera frame rate, Hz (default 10; UrbanNav's ZED2 records at 15)")] = None,
    epoch_change: Annotated[float, typer.Option("--epoch-change", help="fraction of buildings changed between ALS and MLS")] = 0.0,
    margin_m: Annotated[float, typer.Option("--margin-m", help="how far the city and its ALS reach beyond the drive's blocks, m")] = 120.0,
    imu_grade: Annotated[str | None, typer.Option("--imu-grade", help="IMU grade: tactical or mems (default: the profile's IMU; figures in docs/synthetic.md)")] = None,
    camera_time_offset_s: Annotated[float, typer.Option("--camera-time-offset", help="camera clock offset, s: a frame captured at LiDAR time t is stamped t - offset (city.yaml records it)")] = 0.0,
    drives: Annotated[int, typer.Option("--drives", help="drives through the city (1..8), each --length-m long on its own day: overlapping routes, one bag and sequence each, held-out test/val regions in city.yaml (docs/synthetic.md)")] = 1,
) -> None:
    """Simulate a city and a drive (or several) through it, written as the real data is: LAZ tiles, ROS bags, a city file."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from agloc.synthetic import simulate

    try:
        parts = [float(v) for v in als_offset.split(",")]
    except ValueError:
        parts = []
    if len(parts) != 3:
        _fail(AglocError(f"--als-offset {als_offset!r}: needs three numbers DX,DY,DZ (metres east, north, up)"))
    if not 1 <= drives <= 8:
        _fail(AglocError(f"--drives {drives}: a synthetic city has 1 to 8 drives"))
    # the ranges a simulation can honour, said before anything is written (NaN fails every comparison)
    for flag, value, lo, hi, unit in (("--length-m", length_m, 50.0, 50_000.0, "m"),
                                      ("--als-spacing-m", als_spacing_m, 0.05, 5.0, "m"),
                                      ("--epoch-change", epoch_change, 0.0, 1.0, "(a fraction)"),
                                      ("--margin-m", margin_m, 0.0, 2_000.0, "m"),
                                      ("--camera-time-offset", camera_time_offset_s, -1.0, 1.0, "s")):
        if not lo <= value <= hi:
            _fail(AglocError(f"{flag} {value}: must lie within {lo:g}..{hi:g} {unit}"))
    if camera_rate_hz is not None and not 0.05 <= camera_rate_hz <= 60.0:
        _fail(AglocError(f"--camera-rate-hz {camera_rate_hz}: must lie within 0.05..60 Hz"))
    if not all(abs(v) <= 100.0 for v in parts):
        _fail(AglocError(f"--als-offset {als_offset!r}: each shift must be finite and within 100 m"))
    if out.exists() and not out.is_dir():
        _fail(AglocError(f"--out {out}: exists and is not a folder; name a folder to write the city into"))
    stages = {"scene": "city mesh and drive", "als": "ALS tiles", "lidar": "LiDAR sweeps", "camera": "camera images"}
    with Progress(TextColumn("{task.description:<22}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                  TimeElapsedColumn()) as bars:
        tasks: dict[str, object] = {}

        def progress(stage: str, done: int, total: int) -> None:
            if stage not in tasks:  # a multi-drive city's stages are "lidar seq02", ...
                head, _, seq = stage.partition(" ")
                tasks[stage] = bars.add_task(f"{stages.get(head, head)} {seq}".strip(), total=total)
            bars.update(tasks[stage], completed=done, total=total)  # type: ignore[arg-type]

        summary = simulate(out, length_m=length_m, seed=seed, profile=profile, als_offset_enu=tuple(parts),
                           als_spacing_m=als_spacing_m, camera_rate_hz=camera_rate_hz,
                           epoch_change=epoch_change, margin_m=margin_m, imu_grade=imu_grade,
                           camera_time_offset_s=camera_time_offset_s, progress=progress, drives=drives)
    c = summary.counts
    if drives == 1:
        typer.echo(f"{summary.city_file}: {summary.length_m:.0f} m drive, {summary.duration_s:.0f} s; "
                   f"{c['tiles']} ALS tiles ({c['als_points']} points), bag {summary.bag.name}; "
                   f"truth in {summary.truth_dir}")
        return
    typer.echo(f"{summary.city_file}: {drives} drives of {summary.length_m:.0f} m, "
               f"{summary.distinct_street_m:.0f} m of distinct street; {c['tiles']} ALS tiles ({c['als_points']} points); "
               f"truth in {summary.truth_dir}")
    for sq in summary.sequences:
        typer.echo(f"  {sq.name}: bag {sq.bag.name}, {sq.duration_s:.0f} s, {sq.shared_fraction:.0%} on earlier drives' "
                   f"streets ({sq.opposite_fraction:.0%} the other way), {sq.parked_cars} parked cars")
    for r in summary.regions:
        typer.echo(f"  {r.split} region: {r.street_m:.0f} m of street ({r.fraction:.0%}), "
                   + ", ".join(f"seq{k:02d} {v:.0f} m" for k, v in r.drive_m.items()))


# ---- tiles fetch ----------------------------------------------------------------------------
tiles_app = typer.Typer(help="ALS tiles: select and download a city's tiles into the cache.", no_args_is_help=True)
app.add_typer(tiles_app, name="tiles")


@tiles_app.command("fetch")
def tiles_fetch(
    city_file: Annotated[Path, typer.Argument(help="city YAML file")],
    cache: Annotated[Path, typer.Option("--cache", help="tile cache folder (a build uses WORK/cache/tiles)")] = Path(
        "work/cache/tiles"),
    trajectory: Annotated[list[Path] | None, typer.Option(
        "--trajectory", help="TUM trajectory in the city ENU frame (e.g. WORK/<city>/<seq>/ingest/initial_lidar.tum); "
        "repeatable; the tiles a build over them reads are fetched (within als.buffer_m of any, or with "
        "als.feature_area: regions those of the whole regions it meets)")] = None,
    all_tiles: Annotated[bool, typer.Option("--all", help="fetch every tile of the index")] = False,
) -> None:
    """Download (or find in the cache) the city's ALS tiles, verified, with a progress bar."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from agloc.als.download import FetchStats, city_fetch_limits, fetch_all
    from agloc.als.tiles import TileEntry, city_tile_index, select_city_tiles
    from agloc.config import load_city

    cfg = load_city(city_file)
    als = cfg.als
    if all_tiles == bool(trajectory):
        raise AglocError("give either --trajectory FILE (one or more) or --all")
    if all_tiles:
        entries = city_tile_index(cfg).tiles
    else:
        from agloc.trajectory import Trajectory

        entries = select_city_tiles(cfg, [Trajectory.load_tum(t).positions for t in trajectory or []])
    stats: list[FetchStats] = []
    with Progress(TextColumn("[bold]tiles[/bold]"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.description}"),
                  TimeElapsedColumn()) as bars:
        bar = bars.add_task("", total=len(entries))

        def done(entry: TileEntry, s: FetchStats) -> None:
            stats.append(s)
            bars.update(bar, advance=1, description=f"{entry.id} ({'cached' if s.cached else 'downloaded'})")

        fetch_all(entries, cache, concurrency=als.concurrency, on_done=done, limits=city_fetch_limits(cfg))
    fresh = [s for s in stats if not s.cached]
    typer.echo(f"{len(stats)} tile(s) in {cache}: {len(fresh)} downloaded "
               f"({sum(s.bytes_downloaded for s in fresh) / 1e6:.1f} MB), {len(stats) - len(fresh)} already cached")


_DONE: list[int] = []
"""The exit code of a command that finished its work (``agloc build``): :func:`_exit_without_teardown`
ends the process with it once every exit hook has run."""


def _exit_without_teardown() -> None:
    """The last exit hook of the command line (registered by :func:`main` before any command's): after a
    finished build, leave without the interpreter's teardown. Every other exit hook has run by then (the
    Prefect server stopped, spare children ended, log handlers flushed again below); what is left is
    freeing a heap of Open3D, GTSAM and Prefect modules one object at a time, 1.0-1.4 s measured at the
    end of a 1 km build (#30). Files are written atomically and closed long before, so nothing is lost."""
    if _DONE:
        import logging

        logging.shutdown()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(_DONE[0])


def main() -> None:
    """Entry point: known errors become one line and exit code 1."""
    import atexit

    from agloc.runtime import configure_process

    atexit.register(_exit_without_teardown)  # first registered: runs after every hook a command adds
    configure_process()  # before any command imports numpy
    try:
        app()
    except AglocError as exc:  # raised from inside a command that did not catch it
        typer.echo(f"agloc: error: {exc}", err=True)
        sys.exit(1)
    except ModuleNotFoundError as exc:  # a build command on a method author's install (no pipeline extra)
        if (exc.name or "").split(".")[0] not in PIPELINE_MODULES:
            raise
        typer.echo(f"agloc: error: this command needs {exc.name!r}, part of the pipeline's stack; install it with "
                   "pip install 'agloc[pipeline]' (the reader, `agloc bench` and `agloc verify` do without it)",
                   err=True)
        sys.exit(1)


PIPELINE_MODULES = frozenset({"prefect", "open3d", "gtsam", "small_gicp", "pyproj", "yaml", "boto3", "botocore",
                              "rosbags", "matplotlib", "shapely", "pystac", "psutil"})
"""Top-level modules of the ``pipeline`` extra (pyproject.toml): a command that imports one of them
without it installed says which extra to install, in one line."""


if __name__ == "__main__":
    main()
