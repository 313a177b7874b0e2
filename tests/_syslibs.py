"""Which Debian packages the installed wheels need: DT_NEEDED of their shared objects, minus bundled ones.

Used by tests/test_system_libs.py, and runnable to print the measured table:
``.venv/bin/python tests/_syslibs.py``. The list the Dockerfile and scripts/setup install from is
docker/system-packages.txt; this module measures the truth it is checked against.

Rules, and why:

* A NEEDED name counts as bundled when the loader would find it inside site-packages: in a
  directory of the object's DT_RUNPATH/DT_RPATH (``$ORIGIN`` expanded), in the object's own
  directory, or in an auditwheel ``<dist>.libs`` folder (whose names carry a hash, so a match there
  is the wheel's own copy).
* Everything else must come from the system and is mapped to its Debian package by resolving the
  name with ``ldconfig -p`` and asking ``dpkg -S`` who owns that path.
* A package that every Debian system has needs no install: ``Essential: yes`` or
  ``Priority: required`` packages and their Depends/Pre-Depends (debootstrap's minbase, which
  debian:bookworm-slim, and so python:3.11-slim-bookworm, is made of). That covers the C runtime
  (libc6, libstdc++6, libgcc-s1) and a few more (zlib1g, libudev1, libidn2-0).
* A few objects are plug-ins for other Python wheels and are only loaded when that wheel is
  installed (open3d's torch and tensorflow ops): their NEEDED names that no Debian package owns
  come from that wheel and are not system libraries.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import sysconfig
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES_TXT = ROOT / "docker" / "system-packages.txt"

# Objects loaded only when another (optional, not installed) Python wheel is: {relative path: wheel}.
PLUGINS_OF_OTHER_WHEELS: dict[str, str] = {
    "open3d/open3d_torch_ops.so": "torch",
    "open3d/open3d_tf_ops.so": "tensorflow",
}

_ELF_MAGIC = b"\x7fELF"
_SO_NAME = re.compile(r"\.so(\.[0-9]+)*$")


@dataclass(frozen=True)
class ElfDeps:
    """The dynamic-linking facts of one shared object."""

    path: Path
    needed: tuple[str, ...]
    search_dirs: tuple[Path, ...]  # DT_RUNPATH, else DT_RPATH, with $ORIGIN expanded


@dataclass
class Listed:
    """One line of docker/system-packages.txt."""

    package: str
    sonames: tuple[str, ...]
    comment: str
    line: int


@dataclass
class Measured:
    """The system packages the wheels need, with the evidence for each."""

    # package -> {soname -> objects (relative to site-packages) that need it}
    packages: dict[str, dict[str, set[str]]] = field(default_factory=dict)
    # sonames no Debian package on this machine provides: soname -> needing objects
    unowned: dict[str, set[str]] = field(default_factory=dict)
    # sonames needed only by plug-ins of other wheels: soname -> wheel
    from_other_wheels: dict[str, str] = field(default_factory=dict)


def site_packages() -> Path:
    """The running interpreter's site-packages (the venv's, when run with .venv/bin/python)."""
    return Path(sysconfig.get_paths()["platlib"]).resolve()


def iter_shared_objects(root: Path) -> Iterator[Path]:
    """Regular files named like shared objects (``x.so``, ``x.so.1.2``) that start with the ELF magic."""
    for p in sorted(root.rglob("*.so*")):
        if not _SO_NAME.search(p.name) or p.is_symlink() or not p.is_file():
            continue
        with p.open("rb") as fh:
            if fh.read(4) == _ELF_MAGIC:
                yield p


def read_elf_deps(path: Path) -> ElfDeps:
    """DT_NEEDED and the library search path of one ELF file (pyelftools: no binutils needed)."""
    from elftools.elf.dynamic import DynamicSection
    from elftools.elf.elffile import ELFFile

    needed: list[str] = []
    rpath: list[str] = []
    runpath: list[str] = []
    with path.open("rb") as fh:
        elf = ELFFile(fh)  # type: ignore[no-untyped-call]
        for sec in elf.iter_sections():
            if not isinstance(sec, DynamicSection):
                continue
            for tag in sec.iter_tags():
                # pyelftools sets .needed/.rpath/.runpath from the string table for these tags
                kind = tag.entry.d_tag
                if kind == "DT_NEEDED":
                    needed.append(str(getattr(tag, "needed")))  # noqa: B009
                elif kind == "DT_RPATH":
                    rpath.extend(str(getattr(tag, "rpath")).split(":"))  # noqa: B009
                elif kind == "DT_RUNPATH":
                    runpath.extend(str(getattr(tag, "runpath")).split(":"))  # noqa: B009
    origin = str(path.parent)
    dirs = [Path(d.replace("$ORIGIN", origin).replace("${ORIGIN}", origin)) for d in (runpath or rpath) if d]
    return ElfDeps(path=path, needed=tuple(needed), search_dirs=tuple(dirs))


def is_bundled(name: str, deps: ElfDeps, root: Path) -> bool:
    """Whether the loader finds ``name`` for this object inside site-packages (see the module notes)."""
    for d in (*deps.search_dirs, deps.path.parent):
        try:
            inside = d.resolve().is_relative_to(root)
        except OSError:
            continue
        if inside and (d / name).exists():
            return True
    return any((libs / name).exists() for libs in root.glob("*.libs"))


def ldconfig_cache() -> dict[str, list[str]]:
    """soname -> paths, from ``ldconfig -p`` (the loader's cache: what a program would get)."""
    exe = shutil.which("ldconfig") or "/sbin/ldconfig"
    out = subprocess.run([exe, "-p"], capture_output=True, text=True, check=True).stdout
    cache: dict[str, list[str]] = {}
    for line in out.splitlines()[1:]:
        m = re.match(r"\s*(\S+)\s+\(([^)]*)\)\s+=>\s+(\S+)", line)
        if m:
            cache.setdefault(m.group(1), []).append(m.group(3))
    return cache


def dpkg_owner(paths: Iterable[str]) -> str | None:
    """The Debian package (without ``:arch``) that owns the first of ``paths`` dpkg knows, if any."""
    for p in paths:
        # merged-/usr: dpkg may have recorded /lib/... for a file ldconfig lists as /usr/lib/... and back
        variants = [p, p.removeprefix("/usr")] if p.startswith("/usr/") else [p, "/usr" + p]
        for v in variants:
            r = subprocess.run(["dpkg", "-S", v], capture_output=True, text=True)
            if r.returncode == 0 and r.stdout.strip():
                return r.stdout.split(":", 1)[0].split(",")[0].strip()
    return None


def base_packages() -> set[str]:
    """Installed packages every Debian system has: Essential/required ones and their dependencies."""
    fmt = "${Package}\t${Essential}\t${Priority}\t${Pre-Depends}\t${Depends}\t${db:Status-Abbrev}\n"
    out = subprocess.run(["dpkg-query", "-W", "-f=" + fmt], capture_output=True, text=True, check=True).stdout
    deps: dict[str, list[list[str]]] = {}
    roots: list[str] = []
    for line in out.splitlines():
        name, essential, priority, pre, dep, status = line.split("\t")
        if not status.startswith("ii"):
            continue
        clauses: list[list[str]] = []
        for clause in filter(None, (c.strip() for c in f"{pre},{dep}".split(","))):
            clauses.append([re.split(r"[\s(:]", a.strip())[0] for a in clause.split("|")])
        deps[name] = clauses
        if essential == "yes" or priority == "required":
            roots.append(name)
    seen: set[str] = set()
    stack = roots
    while stack:
        p = stack.pop()
        if p in seen or p not in deps:
            continue
        seen.add(p)
        for alts in deps[p]:
            # only the first installed alternative: the one a minimal system would have chosen
            chosen = next((a for a in alts if a in deps), None)
            if chosen:
                stack.append(chosen)
    return seen


def measure(root: Path | None = None) -> Measured:
    """Map every non-bundled NEEDED name of every shared object under ``root`` to its Debian package."""
    root = root or site_packages()
    wanted: dict[str, set[str]] = {}
    plugin_only: dict[str, str] = {}
    for so in iter_shared_objects(root):
        deps = read_elf_deps(so)
        rel = so.relative_to(root).as_posix()
        for name in deps.needed:
            if is_bundled(name, deps, root):
                continue
            wanted.setdefault(name, set()).add(rel)
            if rel in PLUGINS_OF_OTHER_WHEELS:
                plugin_only.setdefault(name, PLUGINS_OF_OTHER_WHEELS[rel])
    cache = ldconfig_cache()
    result = Measured()
    for name, users in sorted(wanted.items()):
        owner = dpkg_owner(cache.get(name, []))
        if owner is not None:
            result.packages.setdefault(owner, {})[name] = users
        elif name in plugin_only and users <= set(PLUGINS_OF_OTHER_WHEELS):
            result.from_other_wheels[name] = plugin_only[name]
        else:
            result.unowned[name] = users
    return result


def read_listed(path: Path = PACKAGES_TXT) -> list[Listed]:
    """Parse docker/system-packages.txt; a malformed line is an error naming the file and line."""
    rows = []
    for i, raw in enumerate(path.read_text().splitlines(), start=1):
        body, _, comment = raw.partition("#")
        words = body.split()
        if not words:
            continue
        if len(words) < 2 or not re.fullmatch(r"[a-z0-9][a-z0-9+.-]+", words[0]):
            raise ValueError(f"{path}:{i}: expected 'PACKAGE SONAME...', got {raw!r}")
        rows.append(Listed(words[0], tuple(words[1:]), comment.strip(), i))
    return rows


def main() -> int:
    m = measure()
    base = base_packages()
    print(f"site-packages: {site_packages()}")
    for pkg, names in sorted(m.packages.items()):
        tag = "base" if pkg in base else "INSTALL"
        for name, users in sorted(names.items()):
            print(f"{tag:8s} {pkg:16s} {name:22s} {', '.join(sorted(users)[:3])}"
                  + (f" (+{len(users) - 3})" if len(users) > 3 else ""))
    for name, wheel in sorted(m.from_other_wheels.items()):
        print(f"{'wheel':8s} {wheel:16s} {name}")
    for name, users in sorted(m.unowned.items()):
        print(f"{'UNOWNED':8s} {'?':16s} {name:22s} {', '.join(sorted(users))}")
    return 1 if m.unowned else 0


if __name__ == "__main__":
    sys.exit(main())
