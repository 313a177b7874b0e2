"""Geodetic / projected / ENU transforms: round trips below a millimetre, curvature kept."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agloc.errors import GeoError
from agloc.geo import EnuFrame, crs_linear_unit_m

HK = EnuFrame(22.3, 114.17, 5.0)


def test_origin_maps_to_zero() -> None:
    p = HK.geodetic_to_enu([22.3], [114.17], [5.0])
    np.testing.assert_allclose(p, 0.0, atol=1e-6)


def test_axes_point_east_north_up() -> None:
    east = HK.geodetic_to_enu([22.3], [114.171], [5.0])[0]
    north = HK.geodetic_to_enu([22.301], [114.17], [5.0])[0]
    up = HK.geodetic_to_enu([22.3], [114.17], [105.0])[0]
    assert east[0] > 100 and abs(east[1]) < 0.01
    assert north[1] > 100 and abs(north[0]) < 0.01
    np.testing.assert_allclose(up, [0, 0, 100.0], atol=1e-6)


def test_earth_curvature_is_not_flattened() -> None:
    # 2 km east at the same ellipsoidal height drops ~0.31 m below the tangent plane.
    lon = 114.17 + 2000.0 / (111320.0 * np.cos(np.radians(22.3)))
    p = HK.geodetic_to_enu([22.3], [lon], [5.0])[0]
    assert -0.35 < p[2] < -0.28


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.tuples(st.floats(-3000, 3000), st.floats(-3000, 3000), st.floats(-100, 500)),
             min_size=1, max_size=20)
)
def test_enu_geodetic_round_trip(points: list[tuple[float, float, float]]) -> None:
    p = np.array(points)
    llh = HK.enu_to_geodetic(p)
    back = HK.geodetic_to_enu(llh[:, 0], llh[:, 1], llh[:, 2])
    np.testing.assert_allclose(back, p, atol=1e-3)


@pytest.mark.parametrize("crs", ["EPSG:2326", "EPSG:32650"])
def test_projected_round_trip_below_mm(crs: str, rng: np.random.Generator) -> None:
    p = rng.uniform([-2000, -2000, -50], [2000, 2000, 300], size=(500, 3))
    proj = HK.enu_to_crs(p, crs)
    back = HK.crs_to_enu(proj, crs)
    assert np.max(np.abs(back - p)) < 1e-3


def test_projected_matches_geodetic_path() -> None:
    # HK1980 sits on another datum: its z (ellipsoidal on Hayford) differs from WGS84's h by metres,
    # so the comparison goes through a full 3D transform, datum shift included.
    from pyproj import CRS, Transformer

    t = Transformer.from_crs("EPSG:4979", CRS("EPSG:2326").to_3d(), always_xy=True)
    e, n, z = t.transform(114.172, 22.301, 10.0)
    via_crs = HK.crs_to_enu(np.array([[e, n, z]]), "EPSG:2326")[0]
    via_geo = HK.geodetic_to_enu([22.301], [114.172], [10.0])[0]
    np.testing.assert_allclose(via_crs, via_geo, atol=1e-3)


def test_feet_unit() -> None:
    assert crs_linear_unit_m("EPSG:2994") == pytest.approx(0.3048, rel=1e-4)  # Oregon Lambert, ft
    assert crs_linear_unit_m("EPSG:2326") == 1.0


def test_bad_inputs() -> None:
    with pytest.raises(GeoError, match=r"\(N, 3\)"):
        HK.ecef_to_enu(np.zeros((3,)))
    with pytest.raises(GeoError, match="NaN"):
        HK.geodetic_to_enu([np.nan], [114.0], [0.0])
    with pytest.raises(GeoError, match="cannot build a transform"):
        HK.crs_to_enu(np.zeros((1, 3)), "EPSG:999999")
