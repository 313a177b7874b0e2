"""Resume cache keys: content of file inputs, not their names or the run."""

from __future__ import annotations

from pathlib import Path

from agloc.build.context import SequenceContext
from tasks.caching import input_digest


def test_digest_follows_file_content(tmp_path: Path) -> None:
    f = tmp_path / "city.yaml"
    f.write_text("a: 1\n")
    ctx = SequenceContext(f, "seq01", tmp_path / "work")
    k1 = input_digest({"ctx": ctx, "n": 3})
    assert k1 == input_digest({"ctx": SequenceContext(f, "seq01", tmp_path / "work"), "n": 3})
    f.write_text("a: 2\n")
    k2 = input_digest({"ctx": ctx, "n": 3})
    assert k2 != k1
    assert input_digest({"ctx": ctx, "n": 4}) != k2
    assert input_digest({"ctx": SequenceContext(f, "seq02", tmp_path / "work"), "n": 3}) != k2


def test_missing_outputs_void_the_key(tmp_path: Path) -> None:
    out = tmp_path / "result.json"
    assert input_digest({"x": 1}, lambda _p: [out]) is None
    out.write_text("{}")
    assert input_digest({"x": 1}, lambda _p: [out]) is not None


def test_large_file_digest_without_reading_it_all(tmp_path: Path) -> None:
    big = tmp_path / "big.bag"
    with open(big, "wb") as fh:
        fh.truncate(70 * 1024 * 1024)
    k1 = input_digest({"bag": str(big)})
    with open(big, "r+b") as fh:
        fh.seek(-10, 2)
        fh.write(b"x" * 10)
    assert input_digest({"bag": str(big)}) != k1


def test_deleting_the_work_folder_changes_the_key(tmp_path: Path) -> None:
    import shutil

    city = Path(__file__).resolve().parents[1] / "cities" / "synthetic.yaml"
    ctx = SequenceContext(city, "seq01", tmp_path / "work")
    gen = ctx.ensure_generation()
    assert gen and ctx.ensure_generation() == gen, "stable while the folder lives"
    k1 = input_digest({"ctx": ctx})
    assert input_digest({"ctx": ctx}) == k1
    shutil.rmtree(ctx.work)
    ctx.ensure_generation()
    assert input_digest({"ctx": ctx}) != k1


def test_select_tiles_keys_on_the_tile_index_content(tmp_path: Path) -> None:
    """An edited tile index (a tile added, removed or replaced) with the city file untouched must not
    be served from the cache (#29: a rebuild used the previous index's tiles)."""
    import yaml

    from tasks.caching import stage_digest

    doc = yaml.safe_load((Path(__file__).resolve().parents[1] / "cities" / "synthetic.yaml").read_text())
    doc["als"]["tile_index"] = "index.geojson"
    city = tmp_path / "city.yaml"
    city.write_text(yaml.safe_dump(doc))
    (tmp_path / "index.geojson").write_text('{"features": [1]}')
    ctx = SequenceContext(city, "seq01", tmp_path / "work")
    ctx.ensure_generation()
    initial = Path(ctx.layout.initial)
    initial.parent.mkdir(parents=True, exist_ok=True)
    initial.write_text("0 0 0\n")
    k1 = stage_digest("select_tiles", {"ctx": ctx})
    assert k1 is not None and stage_digest("select_tiles", {"ctx": ctx}) == k1
    (tmp_path / "index.geojson").write_text('{"features": [1, 2]}')
    assert stage_digest("select_tiles", {"ctx": ctx}) not in (None, k1)
    # a remote index has no content key without downloading it: never cached
    doc["als"]["tile_index"] = "https://example.org/index.geojson"
    city.write_text(yaml.safe_dump(doc))
    assert stage_digest("select_tiles", {"ctx": SequenceContext(city, "seq01", tmp_path / "work")}) is None


def test_ingest_keys_on_the_span_file_content(tmp_path: Path) -> None:
    """The reference INS file (``span_file``) is read by ingest: editing it must invalidate ingest."""
    import yaml

    from tasks.caching import stage_digest

    doc = yaml.safe_load((Path(__file__).resolve().parents[1] / "cities" / "synthetic.yaml").read_text())
    (tmp_path / "seq01.bag").write_bytes(b"bag")
    (tmp_path / "span.txt").write_text("a\n")
    doc["sequences"][0].update(bag="seq01.bag", span_file="span.txt")
    city = tmp_path / "city.yaml"
    city.write_text(yaml.safe_dump(doc))
    ctx = SequenceContext(city, "seq01", tmp_path / "work")
    ctx.ensure_generation()
    k1 = stage_digest("ingest", {"ctx": ctx})
    assert k1 is not None and stage_digest("ingest", {"ctx": ctx}) == k1
    (tmp_path / "span.txt").write_text("b\n")
    assert stage_digest("ingest", {"ctx": ctx}) not in (None, k1)
