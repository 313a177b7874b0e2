"""docs/configuration.md is the rendering of the config models: it cannot drift from the code."""

from __future__ import annotations

from pathlib import Path

from agloc.config import CityConfig
from agloc.config_docs import render

DOC = Path(__file__).resolve().parents[1] / "docs" / "configuration.md"


def test_reference_is_current() -> None:
    assert DOC.read_text() == render(), "regenerate: python -m agloc.config_docs > docs/configuration.md"


def test_every_field_is_described() -> None:
    text = render()
    for name in CityConfig.model_fields:
        assert f"| `{name}` |" in text
    assert "| `T_cam_lidar` |" in text and "| `image_spacing_m` |" in text
