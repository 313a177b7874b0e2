"""Adding a city: a validated city file from a CRS, an ENU origin and a tile index."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from agloc.config import city_from_dict
from agloc.errors import AglocError, ConfigError
from agloc.io.atomic import write_text_atomic


def _origin(text: str) -> dict[str, float]:
    parts = [p.strip() for p in text.split(",")]
    if len(parts) not in (2, 3):
        raise ConfigError(f"--origin {text!r}: expected LAT,LON or LAT,LON,H")
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        raise ConfigError(f"--origin {text!r}: LAT, LON and H must be numbers") from None
    return {"lat": vals[0], "lon": vals[1], "h": vals[2] if len(vals) == 3 else 0.0}


def new_city_file(name: str, *, crs: str, origin: str, tile_index: str, profile: str, bags: list[str],
                  out: Path, force: bool = False) -> NewCity:
    """Write a city file; it is validated with the same rules as ``agloc config validate`` first, and
    a local tile index is loaded as the build loads it."""
    sequences = []
    for item in bags:
        seq, sep, path = item.partition("=")
        if not sep or not seq or not path:
            raise ConfigError(f"--bag {item!r}: expected NAME=PATH")
        sequences.append({"name": seq, "bag": path, "split": "train"})
    if not sequences:
        sequences = [{"name": "seq01", "bag": f"bags/{name}_seq01.bag", "split": "train"}]
    doc = {
        "name": name,
        "crs": crs,
        "enu_origin": _origin(origin),
        "als": {"tile_index": tile_index, "buffer_m": 100.0},
        "sensors": {"profile": profile},
        "sequences": sequences,
        "release": {"version": "0.1.0", "output_root": "releases"},
    }
    cfg = city_from_dict(doc, where=str(out))
    if out.exists() and not force:
        raise ConfigError(f"{out}: exists already; pass --force to overwrite it")
    n_tiles = _load_local_index(cfg, out)
    header = (f"# City {name}: written by `agloc city new`. Set the sequences' bags, the calibration\n"
              f"# (sensors.T_cam_lidar, T_imu_lidar, gnss_lever_arm_m, camera intrinsics) and check the CRS.\n")
    if len(sequences) > 1:  # a choice for the operator: it changes what the first drive pays (docs/scaling.md)
        header += ("# Several drives: where they cover the same streets, als.feature_area: regions lets a later\n"
                   "# drive take the ALS features the first made (docs/adding-a-city.md).\n")
    write_text_atomic(out, header + yaml.safe_dump(doc, sort_keys=False))
    return NewCity(out, n_tiles)


@dataclass(frozen=True)
class NewCity:
    """What ``new_city_file`` wrote: the file, and the tiles its index lists (None: a remote index,
    not fetched here; ``agloc build`` loads it before any work)."""

    path: Path
    n_tiles: int | None


def _load_local_index(cfg: Any, out: Path) -> int | None:
    """Load a local tile index (a path, relative to the city file, or file://) as the build will:
    a city file is not "validated" while its index may not parse. A remote one is left to the build."""
    from agloc.build.preflight import check_tile_index

    ref = cfg.als.tile_index
    if "://" in ref and not ref.startswith("file://"):
        return None
    cfg._source = out.resolve()
    try:
        return check_tile_index(cfg)
    except AglocError as exc:
        raise ConfigError(f"{out}: not written: its tile index does not load: {exc}") from None
