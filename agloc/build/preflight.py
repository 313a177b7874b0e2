"""Checks a build makes before any work: every input it will need is there and well formed.

A build runs for minutes to hours; a wrong version string, a mistyped bag path or a tile index
that does not parse should stop it in its first second, with one message that names the file and
the rule, instead of after the odometry. The flows run the same checks at their start, so a
deployment run fails as early as the command line does.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from agloc.config import CityConfig
from agloc.errors import AglocError, ConfigError, ReleaseError
from agloc.io.regular import require_regular_file
from agloc.io.release_files import SEMVER
from agloc.redact import refuse_url_credentials


@dataclass
class BuildPlan:
    """What a validated build will read and write."""

    cities: list[CityConfig]
    version: str
    release_dir: Path
    work_root: Path
    truth_dirs: dict[str, str] = field(default_factory=dict)
    bags: list[Path] = field(default_factory=list)


def check_version(version: str) -> str:
    if not isinstance(version, str) or not SEMVER.match(version):
        raise ReleaseError(f"release version {str(version)[:40]!r} is not MAJOR.MINOR.PATCH (e.g. 0.2.0)")
    return version


def _writable_folder(path: Path, what: str) -> None:
    """``path`` exists as a writable folder or can be created (its first existing parent is writable)."""
    probe = path
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    if not probe.is_dir():
        raise ConfigError(f"{path}: the {what} cannot be created: {probe} is not a folder")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise ConfigError(f"{path}: the {what} is not writable ({probe} denies write access)")


def check_bag(city: CityConfig, sequence: str) -> Path:
    """The sequence's bag exists, opens, and holds every topic its sensor profile reads."""
    from agloc.io.rosbag import bag_summary, check_profile

    seq = city.sequence(sequence)
    bag = Path(city.resolve(seq.bag))
    where = f"city {city.name!r}, sequence {sequence!r}"
    if not bag.exists():
        raise ConfigError(f"{bag}: bag of {where} not found")
    bad = [e for e in check_profile(bag_summary(bag), city.sensors) if e.status != "ok"]
    if bad:
        listing = "; ".join(f"{e.role} {e.topic} ({e.msgtype}): {e.status}" for e in bad)
        raise ConfigError(f"{bag}: bag of {where} does not match the {city.sensors.name!r} profile: {listing}")
    return bag


def check_tile_index(city: CityConfig) -> int:
    """The city's tile index loads and parses; returns its number of tiles."""
    from agloc.als.tiles import city_tile_index

    index = city_tile_index(city)
    if not index.tiles:
        raise ConfigError(f"{index.source}: the tile index of city {city.name!r} lists no tile")
    return len(index.tiles)


def check_truth(truth_dir: str, city: CityConfig) -> str:
    """A reference folder holds ``<sequence>/T_map_lidar.tum`` for every sequence of the city."""
    root = Path(truth_dir)
    if not root.is_dir():
        raise ConfigError(f"{root}: truth folder of city {city.name!r} not found")
    for s in city.sequences:
        tum = root / s.name / "T_map_lidar.tum"
        require_regular_file(tum, "reference trajectory", ConfigError)  # a FIFO is not "missing"
        if not tum.is_file():
            raise ConfigError(f"{tum}: reference trajectory of sequence {s.name!r} missing "
                              "(expected TRUTH/<sequence>/T_map_lidar.tum)")
    return str(root.resolve())


def check_build(city_files: Sequence[str | Path], *, out_root: str | Path, version: str | None,
                work_root: str | Path, truth_dirs: dict[str, str] | None = None,
                publish_to: str | None = None, endpoint_url: str | None = None,
                check_inputs: bool = True) -> BuildPlan:
    """Validate a build's version, folders, city files, bags, tile indexes, truth folders, and that the
    publish target and endpoint carry no credentials (they would be stored as run parameters).

    Raises the first problem found as an :class:`AglocError`; nothing is written.
    """
    from agloc.config import load_city

    if not city_files:
        raise ConfigError("no city file given")
    refuse_url_credentials(publish_to, "--publish")
    refuse_url_credentials(endpoint_url, "--endpoint-url")
    cities = [load_city(f) for f in city_files]
    names = [c.name for c in cities]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise ConfigError(f"city {dupes[0]!r} is given more than once")
    ver = check_version(version or cities[0].release.version)
    out, work = Path(out_root).resolve(), Path(work_root).resolve()
    release_dir = out / f"agloc-{ver}"
    if (release_dir / "release.json").exists():
        raise ReleaseError(f"{release_dir}: release {ver} already exists and releases are immutable; "
                           "choose a new version")
    if release_dir.exists() and not release_dir.is_dir():
        raise ReleaseError(f"{release_dir}: exists and is not a folder")
    if work == release_dir or work.is_relative_to(release_dir):
        raise ConfigError(f"--work {work}: lies inside the release folder {release_dir}; the work files would "
                          "become part of the release (or be removed with a failed one): choose a folder outside it")
    if publish_to:
        _check_publish_target(publish_to, release_dir)
    _writable_folder(out, "release folder")
    _writable_folder(work, "work folder")
    truth = {}
    for name, path in (truth_dirs or {}).items():
        city = next((c for c in cities if c.name == name), None)
        if city is None:
            raise ConfigError(f"--truth {name}={path}: no city named {name!r} in this build ({', '.join(names)})")
        truth[name] = check_truth(path, city)
    plan = BuildPlan(cities=cities, version=ver, release_dir=release_dir, work_root=work, truth_dirs=truth)
    if check_inputs:
        # every input checked, every problem named in one message: an operator fixing them one
        # failed build at a time would lose a run per missing file
        problems: list[AglocError] = []
        for city in cities:
            try:
                check_tile_index(city)
            except AglocError as exc:
                problems.append(exc)
            for s in city.sequences:
                try:
                    plan.bags.append(check_bag(city, s.name))
                except AglocError as exc:
                    problems.append(exc)
        if len(problems) == 1:
            raise problems[0]
        if problems:
            kinds = {type(e) for e in problems}
            cls = kinds.pop() if len(kinds) == 1 else ConfigError
            raise cls(f"{len(problems)} inputs of the build are not usable:\n  " +
                      "\n  ".join(str(e).replace("\n", "\n    ") for e in problems))
    return plan


PUBLISH_SCHEMES = ("s3", "file")
"""What ``agloc.release.storage.open_target`` publishes to (besides a plain folder path)."""


def _check_publish_target(target: str, release_dir: Path) -> None:
    """A ``--publish`` target the build can publish to, said before the build rather than after it."""
    from agloc.redact import redact_url

    if "://" in target:
        scheme = target.split("://", 1)[0]
        if scheme not in PUBLISH_SCHEMES:
            raise ConfigError(f"--publish {redact_url(target)!r}: unsupported scheme {scheme!r}; publish to "
                              "s3://bucket/prefix, file:///folder or a folder path")
        if scheme == "s3":
            return
        target = target[len("file://"):]
    tgt = Path(target).resolve()
    if tgt == release_dir or tgt.is_relative_to(release_dir):
        raise ConfigError(f"--publish {target}: lies inside the release folder {release_dir}; publish to a "
                          "folder outside it")


def remove_partial_release(release_dir: Path, existed_before: bool) -> None:
    """Remove a release folder this build created and did not finish (no ``release.json``).

    Stage outputs live in the work folder, so a resumed build loses nothing; a folder that was
    there before the build, or a finished release, is never touched.
    """
    import shutil

    if existed_before or not release_dir.is_dir() or (release_dir / "release.json").exists():
        return
    shutil.rmtree(release_dir, ignore_errors=True)


__all__ = ["SEMVER", "AglocError", "BuildPlan", "check_bag", "check_build", "check_tile_index", "check_truth",
           "check_version", "remove_partial_release"]
