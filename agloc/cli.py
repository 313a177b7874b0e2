"""The ``agloc`` command line.

Heavy libraries (open3d, gtsam, laspy, prefect) are imported inside the commands, never at
module import, so ``agloc --help`` stays fast. A known ``AglocError`` becomes one line on stderr
and exit code 1; anything else is a bug and keeps its traceback.

Each stage adds its sub-command here when the stage exists; a stage that does not exist yet has
no command (no stubs).
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer

from agloc.errors import AglocError

app = typer.Typer(
    name="agloc",
    help="Build an aerial-ground cross-modal localization dataset: ground images and MLS tied to ALS.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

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
    """Print a city file with every default filled in."""
    from agloc.config import dump_city, load_city

    try:
        typer.echo(dump_city(load_city(file)), nl=False)
    except AglocError as exc:
        _fail(exc)


# -- stage commands are registered below this line, one block each --------------------------


def main() -> None:
    """Entry point: known errors become one line and exit code 1."""
    try:
        app()
    except AglocError as exc:  # raised from inside a command that did not catch it
        typer.echo(f"agloc: error: {exc}", err=True)
        sys.exit(1)


if __name__ == "__main__":
    main()
