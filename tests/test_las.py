"""LAS/LAZ writing and streaming reading into the city ENU frame, on synthetic and real tiles."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest
from shapely.geometry import box

from agloc.errors import TileError
from agloc.geo import EnuFrame
from agloc.io.las import (
    PIPELINE_TOLERANCE_M,
    AlsCloud,
    TilePolynomial,
    check_las_header,
    las_crs,
    read_las_enu,
    read_las_raw,
    write_las,
)

CRS = "EPSG:32650"  # UTM 50N (Hong Kong)
FRAME = EnuFrame(22.30, 114.17, 0.0)


@pytest.fixture
def tile_points(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) points in EPSG:32650 around the frame origin, plus their classes."""
    centre = FRAME.enu_to_crs(np.zeros((1, 3)), CRS)[0]
    n = 5000
    pts = centre + np.column_stack([rng.uniform(-200, 200, n), rng.uniform(-200, 200, n), rng.uniform(0, 30, n)])
    cls = rng.choice(np.array([1, 2, 6], np.uint8), n)
    return pts, cls


@pytest.mark.parametrize("suffix", [".las", ".laz"])
def test_write_read_roundtrip(tmp_path: Path, tile_points, suffix: str) -> None:
    pts, cls = tile_points
    inten = np.arange(len(pts), dtype=np.uint16)
    f = tmp_path / f"t{suffix}"
    write_las(f, pts, cls, inten, crs=CRS, scale=0.001)
    info = check_las_header(f)
    assert info.point_count == len(pts) and info.point_format == 6 and info.compressed == (suffix == ".laz")
    raw, raw_cls = read_las_raw(f)
    np.testing.assert_allclose(raw, pts, atol=0.0006)
    np.testing.assert_array_equal(raw_cls, cls)
    cloud = read_las_enu(f, FRAME, chunk_size=1234)  # several chunks
    assert isinstance(cloud, AlsCloud) and len(cloud) == len(pts) and cloud.source == str(f)
    np.testing.assert_allclose(cloud.points_enu, FRAME.crs_to_enu(pts, CRS), atol=0.002)
    np.testing.assert_array_equal(cloud.intensity, inten)
    assert "UTM zone 50N" in (las_crs(f) or "")
    assert not list(tmp_path.glob("*.part"))


def test_classes_and_footprint_filter(tmp_path: Path, tile_points) -> None:
    pts, cls = tile_points
    f = tmp_path / "t.laz"
    write_las(f, pts, cls, crs=CRS)
    fp = box(-50, -80, 60, 40)
    cloud = read_las_enu(f, FRAME, classes={2, 6}, footprint=fp, chunk_size=999)
    enu = FRAME.crs_to_enu(pts, CRS)
    want = np.isin(cls, [2, 6]) & (enu[:, 0] >= -50) & (enu[:, 0] <= 60) & (enu[:, 1] >= -80) & (enu[:, 1] <= 40)
    assert len(cloud) == want.sum() > 0
    assert set(np.unique(cloud.classification)) <= {2, 6}


def test_crs_fallback_and_missing_crs(tmp_path: Path, tile_points) -> None:
    pts, cls = tile_points
    f = tmp_path / "nocrs.laz"
    write_las(f, pts, cls)
    assert las_crs(f) is None
    with pytest.raises(TileError, match=r"nocrs\.laz: the file has no usable CRS.*als.tile_crs"):
        read_las_enu(f, FRAME)
    cloud = read_las_enu(f, FRAME, crs_fallback=CRS)
    np.testing.assert_allclose(cloud.points_enu, FRAME.crs_to_enu(pts, CRS), atol=0.01)


def test_feet_crs_converts_heights(tmp_path: Path, rng: np.random.Generator) -> None:
    """EPSG:2994 (Oregon Lambert, international feet): z in feet becomes metres, like x and y."""
    frame = EnuFrame(44.05, -123.07, 0.0)
    enu = np.column_stack([rng.uniform(-100, 100, 500), rng.uniform(-100, 100, 500), rng.uniform(100, 150, 500)])
    pts_ft = frame.enu_to_crs(enu, "EPSG:2994")  # x, y in feet; z comes back as an ellipsoidal height in m
    pts_ft[:, 2] /= 0.3048  # a 2D feet CRS file stores its heights in feet too
    f = tmp_path / "feet.laz"
    write_las(f, pts_ft, crs="EPSG:2994")
    cloud = read_las_enu(f, frame)
    np.testing.assert_allclose(cloud.points_enu, enu, atol=0.01)


def test_truncated_laz_names_file(tmp_path: Path, tile_points) -> None:
    pts, cls = tile_points
    good = tmp_path / "good.laz"
    write_las(good, np.repeat(pts, 20, axis=0), np.repeat(cls, 20), crs=CRS)
    bad = tmp_path / "cut.laz"
    data = good.read_bytes()
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(TileError, match=r"cut\.laz: corrupt or truncated"):
        read_las_enu(bad, FRAME)


def test_truncated_las_refused_by_header_check(tmp_path: Path, tile_points) -> None:
    pts, cls = tile_points
    good = tmp_path / "good.las"
    write_las(good, pts, cls, crs=CRS)
    bad = tmp_path / "cut.las"
    bad.write_bytes(good.read_bytes()[:5000])
    with pytest.raises(TileError, match=r"cut\.las: header claims 5000 points .*truncated"):
        read_las_enu(bad, FRAME)


def test_empty_file_and_empty_tile(tmp_path: Path) -> None:
    zero = tmp_path / "zero.laz"
    zero.write_bytes(b"")
    with pytest.raises(TileError, match=r"zero\.laz: empty file"):
        read_las_enu(zero, FRAME, crs_fallback=CRS)
    empty = tmp_path / "empty.laz"
    write_las(empty, np.empty((0, 3)), crs=CRS)
    with pytest.raises(TileError, match=r"empty\.laz: the tile holds no points"):
        read_las_enu(empty, FRAME)
    assert check_las_header(empty, allow_empty=True).point_count == 0
    junk = tmp_path / "junk.las"
    junk.write_bytes(b"x" * 400)
    with pytest.raises(TileError, match=r"junk\.las: not a LAS/LAZ file"):
        check_las_header(junk)


@pytest.mark.parametrize("suffix", [".las", ".laz"])
def test_header_claiming_a_billion_points_is_refused(tmp_path: Path, tile_points, suffix: str) -> None:
    pts, cls = tile_points
    f = tmp_path / f"liar{suffix}"
    write_las(f, pts, cls, crs=CRS)
    data = bytearray(f.read_bytes())
    struct.pack_into("<Q", data, 247, 10**9)  # LAS 1.4 point count
    f.write_bytes(bytes(data))
    with pytest.raises(TileError, match=rf"liar\{suffix}: header claims 1000000000 points"):
        read_las_enu(f, FRAME)


def test_hostile_evlr_length_refused(tmp_path: Path, tile_points) -> None:
    pts, cls = tile_points
    f = tmp_path / "evlr.las"
    write_las(f, pts, cls, crs=CRS)
    size = f.stat().st_size
    evlr = b"\0\0" + b"agloc".ljust(16, b"\0") + struct.pack("<HQ", 1, 2**62) + b"\0" * 32
    data = bytearray(f.read_bytes() + evlr)
    struct.pack_into("<QI", data, 235, size, 1)
    f.write_bytes(bytes(data))
    with pytest.raises(TileError, match=r"evlr\.las: an EVLR claims"):
        check_las_header(f)


def test_write_refuses_bad_input(tmp_path: Path) -> None:
    with pytest.raises(TileError, match="NaN or Inf"):
        write_las(tmp_path / "a.las", np.array([[0.0, np.nan, 0.0]]))
    with pytest.raises(TileError, match=r"\(N, 3\)"):
        write_las(tmp_path / "a.las", np.zeros((3, 2)))
    assert not list(tmp_path.iterdir())


# -- real files -------------------------------------------------------------------------------


def test_autzen_feet_crs_to_enu(realdata: Path) -> None:
    """PDAL's autzen: Oregon Lambert in feet; ENU heights come out in metres, classes kept."""
    from pyproj import Transformer

    f = realdata / "als" / "autzen_trim.laz"
    wkt = las_crs(f)
    assert wkt is not None and "foot" in wkt
    raw, cls = read_las_raw(f)
    assert len(raw) == 110_000 and set(np.unique(cls)) == {1, 2}
    lon, lat = Transformer.from_crs(wkt, "EPSG:4326", always_xy=True).transform(*raw[:, :2].mean(axis=0))
    frame = EnuFrame(lat, lon, 0.0)
    cloud = read_las_enu(f, frame)
    assert len(cloud) == 110_000
    # horizontal distances: feet * 0.3048 up to the projection's scale factor (~1e-4 here); the grid is
    # rotated against ENU by the meridian convergence, so compare distances, not extents
    i, j = np.arange(0, 110_000, 7), np.arange(3, 110_000, 7)[: len(np.arange(0, 110_000, 7))]
    i = i[: len(j)]
    d_enu = np.linalg.norm(cloud.points_enu[i, :2] - cloud.points_enu[j, :2], axis=1)
    d_ft = np.linalg.norm(raw[i, :2] - raw[j, :2], axis=1)
    far = d_ft > 30
    np.testing.assert_allclose(d_enu[far], d_ft[far] * 0.3048, rtol=1e-3)
    # heights 406..520 ft -> ~124..159 m; the NAD83(HARN) -> WGS 84 datum shift moves them by < 2 m
    dz = cloud.points_enu[:, 2] - raw[:, 2] * 0.3048
    assert np.abs(dz).max() < 2.0
    assert dz.max() - dz.min() < 0.02  # the same shift for every point: z was scaled, not left in feet
    assert np.abs(cloud.points_enu[:, :2].mean(axis=0)).max() < 1.0  # centred on the frame origin
    ground = read_las_enu(f, frame, classes={2})
    assert 0 < len(ground) < len(cloud) and set(np.unique(ground.classification)) == {2}


def test_copc_bounds_query(realdata: Path) -> None:
    """lone-star.copc.laz: its WKT says geocentric for UTM-like numbers, so the fallback is used; a
    footprint bounds the COPC octree query and equals the exact filter of the full read."""
    f = realdata / "als" / "lone-star.copc.laz"
    frame = EnuFrame(44.42, -110.57, 2300.0)
    with pytest.raises(TileError, match="Geocentric CRS, which the coordinates cannot be in"):
        read_las_enu(f, frame)
    full = read_las_enu(f, frame, crs_fallback="EPSG:32612")
    assert len(full) == 518_862
    c = np.median(full.points_enu, axis=0)
    fp = box(c[0] - 6, c[1] - 4, c[0] + 3, c[1] + 5)
    part = read_las_enu(f, frame, crs_fallback="EPSG:32612", footprint=fp)
    x, y = full.points_enu[:, 0], full.points_enu[:, 1]
    want = (x >= c[0] - 6) & (x <= c[0] + 3) & (y >= c[1] - 4) & (y <= c[1] + 5)
    assert 0 < len(part) == want.sum() < len(full)
    np.testing.assert_allclose(np.sort(part.points_enu[:, 2]), np.sort(full.points_enu[want, 2]), atol=1e-9)


def test_pipeline_reprojection_equals_frame_crs_to_enu(tmp_path: Path, rng: np.random.Generator) -> None:
    """The fast path (tile polynomial) and frame.crs_to_enu agree (feet CRS with a datum shift too)."""
    frame = EnuFrame(44.05, -123.07, 30.0)
    enu = np.column_stack([rng.uniform(-800, 800, 30_000), rng.uniform(-800, 800, 30_000),
                           rng.uniform(-20, 200, 30_000)])
    pts = frame.enu_to_crs(enu, "EPSG:2994")
    pts[:, 2] /= 0.3048
    f = tmp_path / "t.laz"
    write_las(f, pts, crs="EPSG:2994", scale=0.001)
    fast = read_las_enu(f, frame, chunk_size=7000)
    exact = read_las_enu(f, frame, exact=True)
    np.testing.assert_allclose(fast.points_enu, exact.points_enu, atol=1e-6)
    np.testing.assert_allclose(fast.points_enu, enu, atol=0.005)


# -- the tile polynomial (fast CRS -> ENU) ------------------------------------------------------


def test_tile_polynomial_equals_proj_and_ignores_chunking(tmp_path: Path, rng: np.random.Generator) -> None:
    """A 2 km UTM tile with 300 m of relief: the polynomial is PROJ to a few nanometres, and a point's
    ENU does not depend on how the file is chunked (one fit per tile), so COPC queries match full reads."""
    centre = FRAME.enu_to_crs(np.zeros((1, 3)), CRS)[0]
    pts = centre + np.column_stack([rng.uniform(-1000, 1000, 20_000), rng.uniform(-1000, 1000, 20_000),
                                    rng.uniform(-20, 300, 20_000)])
    f = tmp_path / "t.laz"
    write_las(f, pts, crs=CRS, scale=0.001)
    fast = read_las_enu(f, FRAME)
    exact = read_las_enu(f, FRAME, exact=True)
    assert np.abs(fast.points_enu - exact.points_enu).max() < 1e-8
    # the same polynomial for every chunking; only BLAS's blocking may differ, in the last bits
    np.testing.assert_allclose(read_las_enu(f, FRAME, chunk_size=777).points_enu, fast.points_enu, rtol=0, atol=1e-9)


def _spy_polynomial(monkeypatch: pytest.MonkeyPatch) -> list[bool]:
    """The results of every TilePolynomial.apply call from now on."""
    calls: list[bool] = []
    apply = TilePolynomial.apply

    def spy(self: TilePolynomial, *args: np.ndarray) -> bool:
        calls.append(apply(self, *args))
        return calls[-1]

    monkeypatch.setattr(TilePolynomial, "apply", spy)
    return calls


def test_points_outside_the_header_box_go_through_proj(tmp_path: Path, tile_points,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    """A header whose bounding box is too small (the polynomial's box) must not extrapolate it: those
    chunks are reprojected by PROJ, the others still by the polynomial."""
    pts, cls = tile_points
    f = tmp_path / "box.laz"
    write_las(f, pts[np.argsort(pts[:, 0])], cls, crs=CRS)  # sorted by x: the last chunks leave the box
    data = bytearray(f.read_bytes())
    (max_x,) = struct.unpack_from("<d", data, 179)
    struct.pack_into("<d", data, 179, max_x - 100.0)  # LAS max X, 100 m short of the points
    f.write_bytes(bytes(data))
    calls = _spy_polynomial(monkeypatch)
    cloud = read_las_enu(f, FRAME, chunk_size=1000)
    assert True in calls and False in calls
    np.testing.assert_allclose(cloud.points_enu, read_las_enu(f, FRAME, exact=True).points_enu,
                               atol=PIPELINE_TOLERANCE_M)


def test_tile_too_large_for_the_polynomial_uses_proj(tmp_path: Path, rng: np.random.Generator,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """A 40 km tile: the cubic misses PROJ by more than the tolerance on the check grid, so it is not
    used and every chunk goes through PROJ."""
    centre = FRAME.enu_to_crs(np.zeros((1, 3)), CRS)[0]
    lo, hi = centre - [20_000, 20_000, 0], centre + [20_000, 20_000, 100]
    assert TilePolynomial.fit(FRAME, CRS, lo, hi) is None
    small = TilePolynomial.fit(FRAME, CRS, centre - [500, 500, 0], centre + [500, 500, 100])
    assert small is not None and small.max_error_m < 1e-8
    pts = lo + (hi - lo) * rng.uniform(0, 1, (3000, 3))
    f = tmp_path / "big.laz"
    write_las(f, pts, crs=CRS)
    calls = _spy_polynomial(monkeypatch)
    cloud = read_las_enu(f, FRAME)
    assert not calls
    np.testing.assert_allclose(cloud.points_enu, read_las_enu(f, FRAME, exact=True).points_enu,
                               atol=PIPELINE_TOLERANCE_M)
    np.testing.assert_allclose(cloud.points_enu, FRAME.crs_to_enu(pts, CRS), atol=0.01)


def test_damaged_laz_chunk_table_is_refused_before_lazrs(tmp_path: Path, tile_points) -> None:
    """lazrs allocates what the chunk table and the LASzip VLR say and aborts the process when that
    fails (a fuzzed file asked for 68 GB): such files are refused with a TileError first."""
    import laspy

    pts, cls = tile_points
    f = tmp_path / "good.laz"
    write_las(f, pts, cls, crs=CRS)
    data = f.read_bytes()
    offset = check_las_header(f).offset_to_points
    with laspy.open(f) as r:
        record = r.header.vlrs.get("LasZipVlr")[0].record_data
    table = bytearray(data)
    table[offset + 7] = 0x40  # the chunk table offset, 2^62
    vlr = bytearray(data)
    struct.pack_into("<I", vlr, data.index(record) + 12, 3_573_597_008)  # the VLR's chunk size
    for name, bad in (("table", table), ("vlr", vlr)):
        g = tmp_path / f"{name}.laz"
        g.write_bytes(bytes(bad))
        with pytest.raises(TileError, match=rf"{name}\.laz: corrupt or truncated LAZ file, damaged chunk table"):
            read_las_enu(g, FRAME)


@pytest.mark.parametrize("suffix", [".las", ".laz"])
def test_returns_survive_filters_and_reprojection(tmp_path: Path, tile_points, suffix: str) -> None:
    """Return number and number of returns are read with the points (patches carry them), and stay
    aligned with their points through the class and footprint filters."""
    import laspy

    pts, cls = tile_points
    rng = np.random.default_rng(7)
    nret = rng.integers(1, 5, len(pts)).astype(np.uint8)
    ret = (rng.integers(0, 4, len(pts)) % nret + 1).astype(np.uint8)
    f = tmp_path / f"t{suffix}"
    write_las(f, pts, cls, crs=CRS, scale=0.001)
    las = laspy.read(f)
    las.return_number, las.number_of_returns = ret, nret
    las.write(f)
    fp = box(-50, -80, 60, 40)
    cloud = read_las_enu(f, FRAME, classes={2, 6}, footprint=fp, chunk_size=777)
    enu = FRAME.crs_to_enu(pts, CRS)
    want = np.isin(cls, [2, 6]) & (enu[:, 0] >= -50) & (enu[:, 0] <= 60) & (enu[:, 1] >= -80) & (enu[:, 1] <= 40)
    assert cloud.return_number is not None and cloud.number_of_returns is not None
    np.testing.assert_array_equal(cloud.return_number, ret[want])
    np.testing.assert_array_equal(cloud.number_of_returns, nret[want])
    half = cloud.subset(np.arange(len(cloud)) % 2 == 0)
    np.testing.assert_array_equal(half.return_number, ret[want][::2])
