"""City configuration: the shipped city files validate, broken ones fail with file, field and rule."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from agloc.config import as_matrix, city_from_dict, dump_city, load_city
from agloc.errors import ConfigError
from agloc.sensors.profiles import PROFILES, get_profile

CITIES = sorted((Path(__file__).resolve().parents[1] / "cities").glob("*.yaml"))


def test_four_cities_shipped() -> None:
    assert {p.stem for p in CITIES} >= {"synthetic", "hongkong", "sanfrancisco", "wuhan"}


@pytest.mark.parametrize("path", CITIES, ids=lambda p: p.stem)
def test_city_files_validate(path: Path) -> None:
    cfg = load_city(path)
    assert cfg.sequences
    assert cfg.source == path.resolve()
    T = as_matrix(cfg.sensors.T_cam_lidar)
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)


def test_profiles_expand_and_override(tmp_path: Path) -> None:
    doc = yaml.safe_load((Path(__file__).resolve().parents[1] / "cities" / "sanfrancisco.yaml").read_text())
    cfg = city_from_dict(doc)
    assert cfg.sensors.name == "urbanloco"
    assert cfg.sensors.camera.downscale == 0.25
    assert cfg.sensors.lidar.topic == PROFILES["urbanloco"].lidar.topic


def _minimal() -> dict:
    return {
        "name": "testcity",
        "crs": "EPSG:2326",
        "enu_origin": {"lat": 22.3, "lon": 114.17, "h": 0.0},
        "als": {"tile_index": "als/index.geojson"},
        "sensors": {"profile": "urbannav"},
        "sequences": [{"name": "a", "bag": "bags/a.bag"}],
    }


def _write(tmp_path: Path, doc: dict) -> Path:
    p = tmp_path / "city.yaml"
    p.write_text(yaml.safe_dump(doc))
    return p


def test_defaults_fill_in(tmp_path: Path) -> None:
    cfg = load_city(_write(tmp_path, _minimal()))
    assert cfg.processing.packaging.image_spacing_m == 0.5
    assert cfg.processing.packaging.als_resolution_m == 0.5
    assert cfg.processing.submaps.length_m > 0
    assert cfg.als.buffer_m == 100.0
    assert cfg.resolve("als/index.geojson") == str(tmp_path.resolve() / "als" / "index.geojson")
    assert cfg.resolve("https://example.org/x.geojson") == "https://example.org/x.geojson"
    again = city_from_dict(yaml.safe_load(dump_city(cfg)))
    assert again.model_dump() == cfg.model_dump()


@pytest.mark.parametrize(
    ("mutate", "field", "rule"),
    [
        (lambda d: d.update(crs="EPSG:4326"), "crs", "not projected"),
        (lambda d: d.update(crs="EPSG:999999"), "crs", "unknown CRS"),
        (lambda d: d["enu_origin"].update(lat=123.0), "enu_origin.lat", "less than or equal to 90"),
        (lambda d: d["sensors"].update(T_cam_lidar=[[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]),
         "sensors.T_cam_lidar", "orthonormal"),
        (lambda d: d["sensors"].update(profile="nosuch"), "sensors.profile", "unknown profile"),
        (lambda d: d.update(sequences=[]), "sequences", "at least 1"),
        (lambda d: d["sequences"].append({"name": "a", "bag": "b.bag"}), "(top level)", "unique"),
        (lambda d: d.update(colour="red"), "colour", "Extra inputs"),
        (lambda d: d.setdefault("processing", {}).update(splits={"positive_radius_m": 50}),
         "processing.splits", "larger than positive"),
    ],
)
def test_invalid_city_names_file_field_rule(tmp_path: Path, mutate, field: str, rule: str) -> None:
    doc = _minimal()
    mutate(doc)
    path = _write(tmp_path, doc)
    with pytest.raises(ConfigError) as info:
        load_city(path)
    msg = str(info.value)
    assert str(path) in msg
    assert field in msg
    assert rule in msg


def test_not_yaml_and_missing(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: [unclosed\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_city(bad)
    with pytest.raises(ConfigError, match="not found"):
        load_city(tmp_path / "missing.yaml")
    scalar = tmp_path / "scalar.yaml"
    scalar.write_text("42\n")
    with pytest.raises(ConfigError, match="mapping"):
        load_city(scalar)


def test_get_profile_is_a_copy() -> None:
    p = get_profile("urbannav")
    p.lidar.rate_hz = 20.0
    assert PROFILES["urbannav"].lidar.rate_hz == 10.0
    with pytest.raises(ConfigError, match="unknown sensor profile"):
        get_profile("nope")


# The numbers and names the checks let through before (#29)

_SYNTH = Path(__file__).resolve().parents[1] / "cities" / "synthetic.yaml"


@pytest.mark.parametrize(("path", "value", "message"), [
    (("enu_origin", "h"), float("nan"), "field 'enu_origin.h': Input should be a finite number"),
    (("enu_origin", "h"), 1e300, "field 'enu_origin.h': Input should be less than or equal to 9000"),
    (("als", "buffer_m"), float("inf"), "field 'als.buffer_m': Input should be a finite number"),
    (("sensors", "camera", "cx"), float("nan"), "field 'sensors.camera.cx': Input should be a finite number"),
    (("sensors", "lidar", "min_range_m"), 500.0, "min_range_m (500.0) must be below max_range_m (100.0)"),
    (("sensors", "profile"), ["urbannav"], "field 'sensors.profile': unknown profile ['urbannav']"),
])
def test_non_finite_and_inconsistent_numbers_are_refused(path, value, message):
    doc = yaml.safe_load(_SYNTH.read_text())
    node = doc
    for k in path[:-1]:
        node = node.setdefault(k, {})
    node[path[-1]] = value
    with pytest.raises(ConfigError) as err:
        city_from_dict(doc, "c.yaml")
    assert message in str(err.value) and str(err.value).startswith("c.yaml")


def test_distortion_with_inf_is_refused():
    doc = yaml.safe_load(_SYNTH.read_text())
    doc["sensors"].setdefault("camera", {})["distortion"] = [0.0, float("inf"), 0.0, 0.0, 0.0]
    with pytest.raises(ConfigError, match=r"sensors\.camera\.distortion\.1': Input should be a finite number"):
        city_from_dict(doc, "c.yaml")


def test_a_repeated_key_is_refused(tmp_path):
    text = _SYNTH.read_text().replace("  buffer_m: 100.0\n", "  buffer_m: 100.0\n  buffer_m: 5.0\n", 1)
    assert text.count("buffer_m:") == 2
    (tmp_path / "c.yaml").write_text(text)
    with pytest.raises(ConfigError, match="found duplicate key 'buffer_m'"):
        load_city(tmp_path / "c.yaml")


def test_credentials_in_the_s3_endpoint_are_refused():
    doc = yaml.safe_load(_SYNTH.read_text())
    doc["als"]["s3_endpoint_url"] = "https://AKIAX:hunter2hunter2@minio.example.org"
    with pytest.raises(ConfigError) as err:
        city_from_dict(doc, "c.yaml")
    assert "als.s3_endpoint_url" in str(err.value) and "user-info" in str(err.value)
    assert "hunter2" not in str(err.value)
    doc["als"]["s3_endpoint_url"] = "https://minio.example.org"
    assert city_from_dict(doc, "c.yaml").als.s3_endpoint_url == "https://minio.example.org"
