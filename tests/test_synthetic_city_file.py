"""cities/synthetic.yaml is exactly what `agloc synth` writes, seen from cities/."""

from __future__ import annotations

from pathlib import Path

import yaml

from agloc.config import load_city
from agloc.synthetic.simulation import SITES, _rig, city_document

ROOT = Path(__file__).resolve().parents[1]


def test_cities_synthetic_matches_the_simulator() -> None:
    shipped = yaml.safe_load((ROOT / "cities" / "synthetic.yaml").read_text())
    doc = city_document("urbannav", SITES["urbannav"], _rig("urbannav", None, 1.0), "seq01", 0.25,
                        "../data/synthetic/bags/seq01.bag", "../data/synthetic/bags/seq01_span.txt")
    for key in ("name", "crs", "enu_origin", "sensors", "sequences"):
        assert shipped[key] == doc[key], key
    assert shipped["als"]["tile_index"] == "../data/synthetic/als/index.geojson"
    cfg = load_city(ROOT / "cities" / "synthetic.yaml")
    assert cfg.resolve(cfg.sequences[0].bag) == str(ROOT / "data" / "synthetic" / "bags" / "seq01.bag")
