"""The optional PDAL backend: skipped cleanly where pdal is not installed."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from shapely.geometry import box

from agloc.errors import TileError
from agloc.geo import EnuFrame
from agloc.io import pdal_backend
from agloc.io.las import read_las_enu

FRAME = EnuFrame(44.42, -110.57, 2300.0)


def test_missing_pdal_names_the_package() -> None:
    if pdal_backend.is_available():
        pytest.skip("pdal is installed; the missing-package error cannot be shown")
    with pytest.raises(TileError, match=r"needs the 'pdal' package: pip install 'agloc\[pdal\]'"):
        pdal_backend.read_pdal_enu("x.copc.laz", FRAME)


def test_reader_guess() -> None:
    assert pdal_backend.guess_reader("https://h/ds/ept.json") == "ept"
    assert pdal_backend.guess_reader("/a/b.copc.laz") == "copc"
    with pytest.raises(TileError, match="COPC .* and EPT"):
        pdal_backend.guess_reader("/a/b.laz")


@pytest.mark.skipif(not pdal_backend.is_available(), reason="pdal (optional extra) is not installed")
def test_pdal_copc_matches_laspy(realdata: Path) -> None:
    f = str(realdata / "als" / "lone-star.copc.laz")
    ref = read_las_enu(f, FRAME, crs_fallback="EPSG:32612")
    c = np.median(ref.points_enu, axis=0)
    fp = box(c[0] - 5, c[1] - 5, c[0] + 5, c[1] + 5)
    want = read_las_enu(f, FRAME, crs_fallback="EPSG:32612", footprint=fp)
    got = pdal_backend.read_pdal_enu(f, FRAME, crs_fallback="EPSG:32612", footprint=fp)
    assert len(got) == len(want) > 0
    np.testing.assert_allclose(np.sort(got.points_enu[:, 2]), np.sort(want.points_enu[:, 2]), atol=1e-3)
