"""The system libraries the wheels need are exactly the ones docker/system-packages.txt lists.

The measurement (tests/_syslibs.py) reads DT_NEEDED of every shared object under this venv's
site-packages, drops what the wheels bundle, and maps the rest to Debian packages with dpkg; the
Dockerfile and scripts/setup both install from the list (through scripts/system-libs), whose own
behaviour is tested here with stand-ins for ldconfig, apt-get and id.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import _syslibs
import pytest

ROOT = _syslibs.ROOT
SYSTEM_LIBS = ROOT / "scripts" / "system-libs"

debian_only = pytest.mark.skipif(
    not (shutil.which("dpkg") and shutil.which("dpkg-query") and Path("/etc/debian_version").exists()),
    reason="the wheels' libraries are mapped to Debian packages with dpkg: not a Debian system")


@pytest.fixture(scope="module")
def measured() -> _syslibs.Measured:
    return _syslibs.measure()  # pyelftools (dev extra) reads the ELF files


@pytest.fixture(scope="module")
def base() -> set[str]:
    return _syslibs.base_packages()


@pytest.fixture(scope="module")
def listed() -> dict[str, _syslibs.Listed]:
    return {row.package: row for row in _syslibs.read_listed()}


def _needed_here(measured: _syslibs.Measured, base: set[str]) -> dict[str, dict[str, set[str]]]:
    return {p: names for p, names in measured.packages.items() if p not in base}


@debian_only
def test_measurement_sees_open3d_and_the_c_runtime(measured: _syslibs.Measured, base: set[str]) -> None:
    # a sanity check of the measurement itself: open3d's libGL and everyone's libc
    assert "libGL.so.1" in measured.packages.get("libgl1", {})
    assert any(u.startswith("open3d/") for u in measured.packages["libgl1"]["libGL.so.1"])
    assert "libc.so.6" in measured.packages.get("libc6", {})
    assert {"libc6", "libstdc++6", "libgcc-s1"} <= base
    assert not {"libgl1", "libegl1", "libx11-6", "libusb-1.0-0"} & base


@debian_only
def test_every_needed_library_has_a_debian_package(measured: _syslibs.Measured) -> None:
    assert not measured.unowned, (
        "shared libraries the wheels need that no installed Debian package provides "
        f"(run scripts/setup, or find the package with apt-file): {measured.unowned}")


@debian_only
def test_every_needed_package_is_listed(measured: _syslibs.Measured, base: set[str],
                                        listed: dict[str, _syslibs.Listed]) -> None:
    missing = {p: {so: sorted(u)[:3] for so, u in names.items()}
               for p, names in _needed_here(measured, base).items() if p not in listed}
    assert not missing, (
        f"add these to {_syslibs.PACKAGES_TXT} (package, soname, who needs it): {missing}")


@debian_only
def test_listed_sonames_are_the_needed_ones(measured: _syslibs.Measured, base: set[str],
                                            listed: dict[str, _syslibs.Listed]) -> None:
    needed = _needed_here(measured, base)
    for pkg, row in listed.items():
        if pkg in needed:
            assert set(row.sonames) == set(needed[pkg]), (
                f"{_syslibs.PACKAGES_TXT}:{row.line}: {pkg} lists {row.sonames}, "
                f"the wheels need {sorted(needed[pkg])} from it")
        else:
            assert row.comment.startswith("kept:"), (
                f"{_syslibs.PACKAGES_TXT}:{row.line}: nothing installed needs {pkg} (or every Debian "
                "system has it); remove the line, or say why it stays with '# kept: ...'")
        assert pkg not in base or row.comment.startswith("kept:"), f"{pkg} is in every Debian system"


@debian_only
def test_listed_sonames_belong_to_their_package(listed: dict[str, _syslibs.Listed]) -> None:
    # scripts/setup decides what to install from these names: each must be the package's own file
    cache = _syslibs.ldconfig_cache()
    for pkg, row in listed.items():
        for so in row.sonames:
            assert so in cache, f"{so} ({pkg}) is not in the loader's cache here: run scripts/setup"
            assert _syslibs.dpkg_owner(cache[so]) == pkg, f"{so} is not provided by {pkg}"


def test_dockerfile_and_setup_install_from_the_list() -> None:
    docker = (ROOT / "docker" / "Dockerfile").read_text()
    assert "COPY docker/system-packages.txt ./docker/system-packages.txt" in docker
    assert "COPY scripts/system-libs ./scripts/system-libs" in docker
    run = next(block for block in docker.split("\nRUN ")[1:] if "scripts/system-libs" in block)
    assert run.index("apt-get update") < run.index("scripts/system-libs")
    # system-libs runs before pip, so a missing library fails the build, and the build imports open3d
    assert docker.index("scripts/system-libs \\") < docker.index("pip install")
    assert 'python -c "import open3d' in docker
    setup = (ROOT / "scripts" / "setup").read_text()
    assert "\nscripts/system-libs\n" in setup


def test_list_parser_rejects_a_line_without_soname(tmp_path: Path) -> None:
    bad = tmp_path / "p.txt"
    bad.write_text("# comment\nlibgl1 libGL.so.1\nlibegl1   # no soname\n")
    with pytest.raises(ValueError, match=r"p.txt:3: expected 'PACKAGE SONAME"):
        _syslibs.read_listed(bad)


# -- scripts/system-libs with stand-ins for ldconfig, apt-get and id ----------------------------------

def _stubs(tmp_path: Path, have: list[str], uid: int) -> tuple[dict[str, str], Path]:
    """A PATH whose ldconfig knows ``have``, whose apt-get logs its arguments and adds what it installs."""
    bin_ = tmp_path / "bin"
    bin_.mkdir()
    cache = tmp_path / "cache"
    cache.write_text("".join(f"\t{so} (libc6,x86-64) => /usr/lib/x86_64-linux-gnu/{so}\n" for so in have))
    log = tmp_path / "apt.log"
    (bin_ / "ldconfig").write_text(
        f'#!/bin/sh\necho "{len(have)} libs found in cache"\ncat "{cache}"\n')
    # the stand-in apt-get "installs" libgl1 by adding libGL.so.1 to the cache, like the real trigger
    (bin_ / "apt-get").write_text(
        f'#!/bin/sh\necho "$*" >> "{log}"\n'
        f'case "$*" in *libgl1*) printf "\\tlibGL.so.1 (libc6,x86-64) => /x/libGL.so.1\\n" >> "{cache}";; esac\n')
    (bin_ / "id").write_text(f"#!/bin/sh\necho {uid}\n")
    for f in bin_.iterdir():
        f.chmod(0o755)
    env = {**os.environ, "PATH": f"{bin_}:/usr/bin:/bin"}
    return env, log


def _list(tmp_path: Path) -> Path:
    p = tmp_path / "packages.txt"
    p.write_text("# test list\nlibgl1 libGL.so.1  # open3d\nlibx11-6 libX11.so.6\n")
    return p


def test_system_libs_does_nothing_when_all_present(tmp_path: Path) -> None:
    env, log = _stubs(tmp_path, ["libGL.so.1", "libX11.so.6", "libc.so.6"], uid=0)
    r = subprocess.run([str(SYSTEM_LIBS), str(_list(tmp_path))], env=env, capture_output=True, text=True,
                       timeout=30)
    assert r.returncode == 0, r.stderr
    assert not log.exists()  # no apt-get call at all


def test_system_libs_installs_only_the_missing_package_as_root(tmp_path: Path) -> None:
    env, log = _stubs(tmp_path, ["libX11.so.6"], uid=0)
    r = subprocess.run([str(SYSTEM_LIBS), str(_list(tmp_path))], env=env, capture_output=True, text=True,
                       timeout=30)
    assert r.returncode == 0, r.stderr
    calls = log.read_text().splitlines()
    assert calls[0] == "update -qq"
    assert calls[1] == "install -y -qq --no-install-recommends libgl1"
    assert len(calls) == 2


def test_system_libs_without_root_prints_the_command(tmp_path: Path) -> None:
    env, log = _stubs(tmp_path, [], uid=1000)
    r = subprocess.run([str(SYSTEM_LIBS), str(_list(tmp_path))], env=env, capture_output=True, text=True,
                       timeout=30)
    assert r.returncode == 1
    assert "sudo apt-get install -y --no-install-recommends libgl1 libx11-6" in r.stderr
    assert not log.exists()


def test_system_libs_fails_when_install_does_not_provide_the_library(tmp_path: Path) -> None:
    env, log = _stubs(tmp_path, ["libGL.so.1"], uid=0)  # the stand-in apt-get cannot add libX11
    r = subprocess.run([str(SYSTEM_LIBS), str(_list(tmp_path))], env=env, capture_output=True, text=True,
                       timeout=30)
    assert r.returncode == 1
    assert "still does not find the libraries of: libx11-6" in r.stderr
