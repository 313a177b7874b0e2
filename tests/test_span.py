"""SPAN-CPT text files: the UrbanNav layout, write-then-read round trips, GPS time, hostile files."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agloc.errors import AglocError, BagError
from agloc.io.span import (
    R_enu_body,
    gps_to_unix,
    parse_span_file,
    unix_to_gps,
    write_span_file,
)
from agloc.sensors.data import InsSolution

FUZZ = settings(max_examples=int(os.environ.get("AGLOC_FUZZ_EXAMPLES", "150")), deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])

# Two header lines and rows laid out as UrbanNav's UrbanNav_TST_GT_raw.txt (20 tokens a row).
URBANNAV_TEXT = """\
UTCTime Week GPSTime Latitude Longitude H-Ell VelBdyX VelBdyY VelBdyZ AccBdyX AccBdyY AccBdyZ Roll Pitch Heading Q
(sec) (weeks) (sec) (+/-D M S) (+/-D M S) (m) (m/s) (m/s) (m/s) (m/s^2) (m/s^2) (m/s^2) (deg) (deg) (deg)
1621218775.00 2158.00000 95593.00 22 18 04.31949 114 10 44.60559 3.472 0.0010 0.0002 -0.0013 0.0021 -0.0110 0.0034 -0.7491022101 -0.4393383077 -133.811686506 1
1621218776.00 2158.00000 95594.00 22 18 04.31950 114 10 44.60560 3.474 0.0000 2.0000 0.0000 0.0000 0.0000 0.0000 0.0000000000 0.0000000000 90.0000000000 2
"""


def _ins(rng: np.random.Generator, n: int, vel: bool = True, std: bool = True) -> InsSolution:
    return InsSolution(
        stamps=1621218775.0 + np.cumsum(rng.uniform(0.005, 1.0, n)),
        lat=rng.uniform(-89.9, 89.9, n), lon=rng.uniform(-179.9, 179.9, n), h=rng.uniform(-50, 3000, n),
        rpy_deg=np.column_stack([rng.uniform(-30, 30, n), rng.uniform(-30, 30, n), rng.uniform(-180, 180, n)]),
        vel_enu=rng.normal(0, 5, (n, 3)) if vel else None, std_enu=rng.uniform(0.01, 8, (n, 3)) if std else None)


def test_reads_urbannav_layout(tmp_path: Path) -> None:
    f = tmp_path / "UrbanNav_TST_GT_raw.txt"
    f.write_text(URBANNAV_TEXT)
    ins = parse_span_file(f)
    assert len(ins) == 2
    assert ins.stamps[0] == 1621218775.0  # GPS week/seconds with 18 leap seconds = the UTCTime column
    assert ins.lat[0] == pytest.approx(22 + 18 / 60 + 4.31949 / 3600, abs=1e-12)
    assert ins.lon[0] == pytest.approx(114 + 10 / 60 + 44.60559 / 3600, abs=1e-12)
    assert ins.h[0] == 3.472
    np.testing.assert_allclose(ins.rpy_deg[0], [-0.7491022101, -0.4393383077, -133.811686506])
    # heading 90 deg (east), body y forward at 2 m/s -> moving east
    assert ins.vel_enu is not None and ins.std_enu is not None
    np.testing.assert_allclose(ins.vel_enu[1], [2.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(ins.std_enu[:, 0], [0.15, 0.4])  # from the quality number Q


def test_gps_time_conversion() -> None:
    assert gps_to_unix(0, 0.0, leap_seconds=0) == 315964800.0  # 1980-01-06T00:00:00Z
    w, s = unix_to_gps(np.array([1621218775.0]))
    assert int(w[0]) == 2158 and float(s[0]) == 95593.0


@pytest.mark.parametrize(("vel", "std"), [(True, True), (False, True), (True, False), (False, False)])
def test_round_trip(tmp_path: Path, rng: np.random.Generator, vel: bool, std: bool) -> None:
    ins = _ins(rng, 50, vel, std)
    f = tmp_path / "gt.txt"
    write_span_file(f, ins)
    back = parse_span_file(f)
    np.testing.assert_allclose(back.stamps, ins.stamps, atol=2e-6, rtol=0)
    np.testing.assert_allclose(back.lat, ins.lat, atol=1e-5 / 3600)
    np.testing.assert_allclose(back.lon, ins.lon, atol=1e-5 / 3600)
    np.testing.assert_allclose(back.h, ins.h, atol=1e-4)
    np.testing.assert_allclose(back.rpy_deg, ins.rpy_deg, atol=1e-9)
    if vel:
        assert back.vel_enu is not None and ins.vel_enu is not None
        np.testing.assert_allclose(back.vel_enu, ins.vel_enu, atol=2e-4)
    else:
        assert back.vel_enu is None
    if std:
        assert back.std_enu is not None and ins.std_enu is not None
        np.testing.assert_allclose(back.std_enu, ins.std_enu, atol=1e-4)
    else:
        assert back.std_enu is None
    assert not list(tmp_path.glob(".gt.txt.*"))  # no temporary left behind


def test_dms_carry_and_negative_zero_degrees(tmp_path: Path) -> None:
    lat = np.array([-0.5, 10.0 - 1e-12, -33.999999999])
    ins = InsSolution(stamps=np.arange(3.0) + 1.6e9, lat=lat, lon=np.array([-0.25, 179.99999999, 0.0]),
                      h=np.zeros(3), rpy_deg=np.zeros((3, 3)))
    f = tmp_path / "gt.txt"
    write_span_file(f, ins)
    text = f.read_text()
    assert "-0 30 00.00000" in text and "10 00 00.00000" in text and " 60." not in text
    back = parse_span_file(f)
    np.testing.assert_allclose(back.lat, lat, atol=1e-9)


def test_body_rotation_is_a_rotation(rng: np.random.Generator) -> None:
    R = R_enu_body(rng.uniform(-180, 180, (20, 3)))
    np.testing.assert_allclose(R @ np.transpose(R, (0, 2, 1)), np.broadcast_to(np.eye(3), (20, 3, 3)), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0)


@pytest.mark.parametrize(("text", "match"), [
    ("", "no SPAN header line"),
    ("UTCTime Week GPSTime Latitude Longitude H-Ell Roll Pitch Heading\n", "header but no epochs"),
    ("Week GPSTime Latitude Longitude H-Ell\n1 2 3 4 5 6 7 8 9\n", "lacks column.*Roll"),
    ("Week GPSTime Latitude Longitude H-Ell Roll Pitch Heading\n2158 1 22 1 1 114 1 1 3 0 0\n",
     "11 values, the header's columns need 12"),
    ("Week GPSTime Latitude Longitude H-Ell Roll Pitch Heading\n2158 1 22 1 x 114 1 1 3 0 0 0\n", "not a number"),
    ("Week GPSTime Latitude Longitude H-Ell Roll Pitch Heading\n2158 1 22 61 1 114 1 1 3 0 0 0\n",
     "not degrees minutes seconds"),
    ("Week GPSTime Latitude Longitude H-Ell Roll Pitch Heading\n2158 1 22 1 1 114 1 1 nan 0 0 0\n", "NaN or Inf"),
    ("Week GPSTime Latitude Longitude H-Ell Roll Pitch Heading\n2158 1 95 0 0 114 1 1 3 0 0 0\n", "out of range"),
    ("Week GPSTime Latitude Longitude H-Ell Roll Pitch Heading\n2158 2 22 1 1 114 1 1 3 0 0 0\n"
     "2158 2 22 1 1 114 1 1 3 0 0 0\n", "epoch 2 does not come after epoch 1"),
    ("UTCTime Week GPSTime Latitude Longitude H-Ell Roll Pitch Heading\n"
     "1621218758.0 2158 95593 22 1 1 114 1 1 3 0 0 0\n", "disagrees with GPS week/seconds"),
    ("Week GPSTime Latitude Longitude H-Ell Roll Pitch Heading Q\n2158 2 22 1 1 114 1 1 3 0 0 0 9\n",
     "quality number Q"),
])
def test_bad_files_name_file_line_and_rule(tmp_path: Path, text: str, match: str) -> None:
    f = tmp_path / "gt.txt"
    f.write_text(text)
    with pytest.raises(BagError, match=match):
        parse_span_file(f)


def test_unreadable_and_binary(tmp_path: Path) -> None:
    with pytest.raises(BagError, match="cannot read SPAN file"):
        parse_span_file(tmp_path / "missing.txt")
    f = tmp_path / "bin.txt"
    f.write_bytes(b"\xff\xfe\x00GPSTime")
    with pytest.raises(BagError, match=r"bin\.txt: SPAN file is not UTF-8"):
        parse_span_file(f)


def test_writer_refuses_bad_solution(tmp_path: Path, rng: np.random.Generator) -> None:
    ins = _ins(rng, 3)
    ins.lat[1] = np.nan
    with pytest.raises(BagError, match="NaN or Inf"):
        write_span_file(tmp_path / "gt.txt", ins)
    ins = _ins(rng, 3)
    ins.stamps[2] = ins.stamps[0]
    with pytest.raises(BagError, match="strictly increasing"):
        write_span_file(tmp_path / "gt.txt", ins)
    assert not (tmp_path / "gt.txt").exists()


_token = st.one_of(st.sampled_from(["2158", "95593.0", "22", "18", "04.3", "-0", "nan", "inf", "1e308", "(sec)",
                                    "GPSTime", "Week", "Latitude", "Longitude", "H-Ell", "Roll", "Pitch",
                                    "Heading", "Q", "UTCTime", "VelBdyX", "SDEast", "-", "60", "1621218775"]),
                   st.text(max_size=6))


@FUZZ
@given(lines=st.lists(st.lists(_token, max_size=22).map(" ".join), max_size=8))
def test_fuzz_span_text(tmp_path: Path, lines: list[str]) -> None:
    f = tmp_path / "fuzz.txt"
    f.write_bytes("\n".join(lines).encode("utf-8", errors="replace"))
    try:
        ins = parse_span_file(f)
    except AglocError:
        return
    assert len(ins) >= 1 and np.all(np.diff(ins.stamps) > 0) and np.all(np.isfinite(ins.lat))


@FUZZ
@given(raw=st.binary(max_size=600))
def test_fuzz_span_bytes(tmp_path: Path, raw: bytes) -> None:
    f = tmp_path / "fuzz.bin"
    f.write_bytes(b"Week GPSTime Latitude Longitude H-Ell Roll Pitch Heading\n" + raw)
    with contextlib.suppress(AglocError):
        parse_span_file(f)
