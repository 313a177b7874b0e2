"""A method author's install: the base dependencies of pyproject.toml run the reader, `agloc bench` and
`agloc verify`; the pipeline's stack is the ``pipeline`` extra.

Installing a second environment without the extra costs minutes and a network, so the test runs the
commands in a subprocess whose ``sys.meta_path`` makes every third-party module unimportable that the
base dependencies (and what they require, as installed) do not provide: prefect, open3d, gtsam,
small_gicp and the rest of the pipeline extra, and also what those bring (requests, which laspy
imports when it finds it). The release is the tiny one of ``_release_scene``.
"""

from __future__ import annotations

import importlib.metadata as md
import json
import re
import subprocess
import sys
import textwrap
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))


def _canon(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _modules_of(dist: str) -> set[str]:
    """Top-level importable names a distribution installs (packages, modules, extension modules)."""
    files = md.distribution(dist).files or []
    out = set()
    for f in files:
        head = f.parts[0]
        if head.endswith((".dist-info", ".data", ".libs")) or head in ("..", "__pycache__") or head.startswith("."):
            continue
        if len(f.parts) == 1:
            if head.endswith(".py"):
                out.add(head[:-3])
            elif head.endswith((".so", ".pyd")):
                out.add(head.split(".", 1)[0])
        else:
            out.add(head)
    return {m for m in out if m.isidentifier()}


def _closure(requirements: list[str]) -> set[str]:
    """Canonical names of the distributions ``requirements`` install, with what they require (as installed)."""
    from packaging.requirements import Requirement

    seen: set[tuple[str, frozenset[str]]] = set()
    todo = [Requirement(r) for r in requirements]
    while todo:
        req = todo.pop()
        key = (_canon(req.name), frozenset(req.extras))
        if key in seen:
            continue
        seen.add(key)
        for spec in md.requires(req.name) or []:
            sub = Requirement(spec)
            if sub.marker is None or any(sub.marker.evaluate({"extra": e}) for e in ("", *req.extras)):
                todo.append(sub)
    return {name for name, _ in seen}


BASE = PYPROJECT["project"]["dependencies"]
PIPELINE = PYPROJECT["project"]["optional-dependencies"]["pipeline"]


def _pipeline_only_modules() -> set[str]:
    from packaging.requirements import Requirement

    base = _closure(BASE)
    mods: set[str] = set()
    for r in PIPELINE:
        name = _canon(Requirement(r).name)
        if name not in base:
            mods |= _modules_of(name)
    return mods


def test_the_base_install_leaves_out_the_pipeline_stack():
    from packaging.requirements import Requirement

    base = {_canon(Requirement(r).name) for r in BASE}
    pipeline = {_canon(Requirement(r).name) for r in PIPELINE}
    assert {"prefect", "open3d", "gtsam", "small-gicp", "pyproj", "boto3", "rosbags", "pystac"} <= pipeline
    assert not base & pipeline
    assert not {"prefect", "open3d", "gtsam", "small-gicp"} & _closure(BASE)
    # the CLI's one-line "install the pipeline extra" names exactly the extra's modules
    from agloc.cli import PIPELINE_MODULES

    public = {m for m in _pipeline_only_modules() if not m.startswith("_")}
    assert set(PIPELINE_MODULES) - {"botocore"} == public - {"mpl_toolkits", "pylab", "gtsam_unstable"}
    # every installer of the project installs the extra: make setup, the worker image
    assert re.search(r'^EXTRAS=\$\{AGLOC_EXTRAS:-[^}]*\bpipeline\b', (ROOT / "scripts" / "setup").read_text(), re.M)
    assert re.search(r'pip install [^\n]*"\.\[[^\]]*\bpipeline\b', (ROOT / "docker" / "Dockerfile").read_text())


RUNNER = textwrap.dedent("""
    import io, json, sys, importlib.abc, contextlib
    ALLOWED = set(json.loads(sys.argv[1])) | set(sys.stdlib_module_names) | {"agloc"}
    PRIVATE = set(json.loads(sys.argv[4]))  # installed packages' _modules (the rest are the interpreter's)
    class Block(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            top = name.split(".")[0]
            if top not in ALLOWED and (not top.startswith("_") or top in PRIVATE):
                raise ModuleNotFoundError(f"No module named {name!r} (blocked for the test)", name=name)
            return None
    sys.meta_path.insert(0, Block())
    from agloc.cli import main

    def run(*argv):
        sys.argv = ["agloc", *argv]
        out, err = io.StringIO(), io.StringIO()
        code = 0
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                main()
            except SystemExit as exc:
                code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
        return {"argv": list(argv), "code": code, "out": out.getvalue(), "err": err.getvalue()}

    rel, work = sys.argv[2], sys.argv[3]
    from agloc.dataset import Release
    r = Release(rel)
    have = json.load(open(rel + "/splits/splits.json"))["splits"]
    split = next(s for s in ("test", "eval", "val", "train") if have.get(s, {}).get("queries"))
    view = r.split(split)
    s = r[0]
    reader = {"n": len(r), "split": split, "queries": len(view.queries), "image": list(s.image.shape),
              "patch": len(s.patch.points), "role": r.subset(view.queries)[0].role}
    # a perfect fine-localization submission: every image of the split (images.txt) at its released pose
    images = {line.split()[0] for line in open(rel + "/splits/" + split + "/images.txt") if line.strip()}
    with open(work + "/poses.txt", "w") as fh:
        for smp in Release(rel, images=False, patches=False):
            if smp.key in images:
                fh.write(smp.key + " " + " ".join(f"{v:.9f}" for v in smp.T_map_lidar.reshape(-1)) + "\\n")
    runs = [run("verify", rel),
            run("bench", "baseline", "random", "--release", rel, "--out", work + "/random.txt", "--split", split),
            run("bench", "baseline", "gnss", "--release", rel, "--out", work + "/gnss.txt", "--split", split),
            run("bench", "global", "--release", rel, "--ranking", work + "/gnss.txt", "--split", split,
                "--json", work + "/global.json"),
            run("bench", "fine", "--release", rel, "--poses", work + "/poses.txt", "--split", split,
                "--json", work + "/fine.json"),
            run("config", "validate", work + "/city.yaml")]
    third = sorted({m.split(".")[0] for m in sys.modules} - set(sys.stdlib_module_names) - {"agloc", "__main__"})
    print(json.dumps({"reader": reader, "runs": runs, "modules": [m for m in third if not m.startswith("_")]}))
""")


def test_reader_bench_and_verify_run_without_the_pipeline_extra(release, tmp_path):
    allowed = set().union(*(_modules_of(d) for d in _closure(BASE)))
    assert not {"prefect", "open3d", "gtsam", "small_gicp", "pyproj", "yaml", "pystac", "boto3"} & allowed
    assert _pipeline_only_modules().isdisjoint(allowed)
    (tmp_path / "city.yaml").write_text(json.dumps({"name": "x"}))  # JSON is YAML: reading it needs pyyaml
    private = {m for d in md.distributions() for m in _modules_of(d.metadata["Name"]) if m.startswith("_")}
    out = subprocess.run([sys.executable, "-c", RUNNER, json.dumps(sorted(allowed)), str(release), str(tmp_path),
                          json.dumps(sorted(private - allowed))],
                         capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    res = json.loads(out.stdout.splitlines()[-1])
    reader = res["reader"]
    assert reader["n"] == 63 and reader["image"] == [32, 48, 3] and reader["patch"] > 0
    assert reader["queries"] > 0 and reader["role"] == "query"
    runs = {" ".join(r["argv"][:2]) if r["argv"][0] == "bench" else r["argv"][0]: r for r in res["runs"]}
    for name in ("verify", "bench baseline", "bench global", "bench fine"):
        r = next(v for k, v in runs.items() if k.startswith(name))
        assert r["code"] == 0, (name, r["err"][-2000:])
        assert "Traceback" not in r["err"] and "blocked" not in r["err"], (name, r["err"][-2000:])
    assert "ok (version 1.0.0" in runs["verify"]["out"]
    glob = json.loads((tmp_path / "global.json").read_text())
    assert glob["coverage"]["scored"] == glob["coverage"]["expected"] == reader["queries"]
    fine = json.loads((tmp_path / "fine.json").read_text())
    assert fine["coverage"]["scored"] == fine["coverage"]["expected"] > 0
    flat = json.dumps(fine)
    assert re.search(r'"rte[^"]*": \{[^}]*"mean": 0\.0', flat), "the released poses themselves score RTE 0"
    # a pipeline command says, in one line, which extra it needs
    cfg = runs["config"]
    assert cfg["code"] == 1 and "pip install 'agloc[pipeline]'" in cfg["err"] and "Traceback" not in cfg["err"]
    # and nothing outside the base install (and what it depends on) was imported
    assert set(res["modules"]) - {"cython_runtime"} <= allowed, sorted(set(res["modules"]) - allowed)
