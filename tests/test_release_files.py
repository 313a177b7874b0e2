"""Release text formats: round trips, strict errors naming file and line, fuzzing (only AglocError)."""

from __future__ import annotations

import contextlib
import os

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agloc.errors import AglocError, ReleaseError, SecurityError
from agloc.io import release_files as rf
from agloc.release.tree import parse_manifest
from agloc.trajectory import make_T

# CI runs a bounded number of examples (seconds); a long local run: AGLOC_FUZZ_PROFILE=...-long (as the
# other fuzz tests) or AGLOC_FUZZ_EXAMPLES=N
_LONG = os.environ.get("AGLOC_FUZZ_PROFILE", "").endswith("-long")
FUZZ = settings(max_examples=int(os.environ.get("AGLOC_FUZZ_EXAMPLES", "5000" if _LONG else "150")), deadline=None,
                suppress_health_check=[HealthCheck.too_slow])


def _random_poses(rng: np.random.Generator, n: int) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    R = Rotation.random(n, random_state=1).as_matrix()
    return np.stack([make_T(R[i], rng.uniform(-500, 500, 3)) for i in range(n)])


def test_poses_round_trip_and_bytes_are_stable(tmp_path, rng):
    P = _random_poses(rng, 5)
    rf.write_poses(tmp_path / "poses.txt", P)
    back = rf.read_poses(tmp_path / "poses.txt")
    assert np.allclose(back, P, atol=1e-9)
    first = (tmp_path / "poses.txt").read_bytes()
    rf.write_poses(tmp_path / "poses.txt", back)
    assert (tmp_path / "poses.txt").read_bytes() == first
    assert all(len(line.split(" ")) == 16 for line in first.decode().splitlines())


def test_negative_zero_written_as_zero(tmp_path):
    T = np.eye(4)
    T[0, 3] = -0.0
    T[1, 3] = -1e-12
    rf.write_poses(tmp_path / "p.txt", T[None])
    assert "-0.000000000" not in (tmp_path / "p.txt").read_text()


@pytest.mark.parametrize("line, rule", [
    ("1 0 0 0 0 1 0 0 0 0 1 0 0 0 0", "needs 16 values"),
    ("1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 nan", "not a decimal number"),
    ("1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1e999", "not finite"),
    ("1 0 0 0 0 1 0 0 0 0 1 0 0 0 1 1", "last row must be 0 0 0 1"),
    ("1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1_0", "not a decimal number"),
    ("1\t0 0 0 0 1 0 0 0 0 1 0 0 0 0 1", "tab"),
])
def test_poses_reader_names_file_line_and_rule(tmp_path, line, rule):
    good = " ".join(["1", "0", "0", "0", "0", "1", "0", "0", "0", "0", "1", "0", "0", "0", "0", "1"])
    (tmp_path / "poses.txt").write_text(good + "\n" + line + "\n")
    with pytest.raises(ReleaseError, match=rule) as ei:
        rf.read_poses(tmp_path / "poses.txt")
    assert "poses.txt" in str(ei.value)
    if "last row" not in rule:
        assert ":2:" in str(ei.value)


def test_missing_file_is_a_release_error(tmp_path):
    with pytest.raises(ReleaseError, match="missing"):
        rf.read_times(tmp_path / "times.txt")


def test_times_sigma_positions_round_trip(tmp_path):
    t = np.array([1.5e9 + 0.123456789, 1.5e9 + 0.5, 1.5e9 + 1.0])
    rf.write_times(tmp_path / "times.txt", t)
    first = (tmp_path / "times.txt").read_text().splitlines()[0]
    assert first.startswith("1500000000.123456") and len(first.split(".")[1]) == 9  # float64 keeps ~0.1 us
    assert np.allclose(rf.read_times(tmp_path / "times.txt"), t, atol=1e-6)
    (tmp_path / "bad.txt").write_text("2.0\n1.0\n")
    with pytest.raises(ReleaseError, match="line 2: stamps must increase"):
        rf.read_times(tmp_path / "bad.txt")
    s = np.array([[0.05, 0.1], [0.07, 0.12]])
    rf.write_poses_sigma(tmp_path / "s.txt", s)
    assert np.allclose(rf.read_poses_sigma(tmp_path / "s.txt"), s)
    (tmp_path / "neg.txt").write_text("0.1 0.1\n-0.1 0.1\n")
    with pytest.raises(ReleaseError, match="cannot be negative"):
        rf.read_poses_sigma(tmp_path / "neg.txt")


def test_patch_index_round_trip_and_refuses_paths(tmp_path):
    rows = [rf.PatchIndexRow("000000.jpg", "patch_0_-1.las", (10.0, -10.0, 3.25))]
    rf.write_patch_index(tmp_path / "pi.txt", rows)
    assert (tmp_path / "pi.txt").read_text() == "000000.jpg patch_0_-1.las 10.000 -10.000 3.250\n"
    assert rf.read_patch_index(tmp_path / "pi.txt") == rows
    for bad in ("../000000.jpg patch.las 0 0 0", "000000.jpg /etc/passwd 0 0 0", "a.jpg .hidden 0 0 0",
                "a.jpg sub/p.las 0 0 0"):
        (tmp_path / "bad.txt").write_text(bad + "\n")
        with pytest.raises(ReleaseError, match="not a plain file name"):
            rf.read_patch_index(tmp_path / "bad.txt")
    (tmp_path / "bad.txt").write_text("a.jpg p.las 0 0\n")
    with pytest.raises(ReleaseError, match=r"bad.txt:1: needs 5 fields"):
        rf.read_patch_index(tmp_path / "bad.txt")


def test_calibration_round_trip(tmp_path):
    K = np.array([[300.0, 0, 159.5], [0, 301.0, 119.5], [0, 0, 1]])
    T = make_T(np.array([[0, -1, 0], [0, 0, -1], [1, 0, 0.0]]), np.array([0.0, 0.1, -0.3]))
    cal = rf.Calibration(320, 240, K, "plumb_bob", np.array([-0.1, 0.02, 0.001, -0.001, 0.0]), T)
    rf.write_calibration(tmp_path / "calib", cal)
    back = rf.read_calibration(tmp_path / "calib")
    assert (back.width, back.height, back.distortion_model) == (320, 240, "plumb_bob")
    assert np.allclose(back.K, K) and np.allclose(back.T_cam_lidar, T) and np.allclose(back.distortion, cal.distortion)
    header = (tmp_path / "calib" / "T_cam_lidar.txt").read_text()
    assert "X_cam = T_cam_lidar * X_lidar" in header
    bad = "".join(" ".join(f"{v:.9f}" for v in row) + "\n" for row in np.diag([2.0, 1.0, 1.0, 1.0]))
    (tmp_path / "calib" / "T_cam_lidar.txt").write_text(bad)
    with pytest.raises(ReleaseError, match="not a rigid transform"):
        rf.read_calibration(tmp_path / "calib")


def test_patch_bytes_deterministic_and_read_back(tmp_path, rng):
    pts = rng.uniform(0, 20, (200, 3))
    cls = rng.integers(1, 7, 200).astype(np.uint8)
    for suffix in ("las", "laz"):
        rf.write_patch(tmp_path / f"a.{suffix}", pts, cls)
        rf.write_patch(tmp_path / f"b.{suffix}", pts, cls)
        assert (tmp_path / f"a.{suffix}").read_bytes() == (tmp_path / f"b.{suffix}").read_bytes()
        back, bcls = rf.read_patch(tmp_path / f"a.{suffix}")
        assert np.allclose(back, pts, atol=1e-3) and np.array_equal(bcls, cls)
    (tmp_path / "junk.las").write_bytes(b"LASF" + b"\x00" * 50)
    with pytest.raises(ReleaseError, match="does not open as LAS"):
        rf.read_patch(tmp_path / "junk.las")


def test_keyed_poses_refuses_non_rigid():
    good = "c/s/000001 " + " ".join(str(v) for v in np.eye(4).reshape(16)) + "\n"
    assert set(rf.parse_keyed_poses(good.encode(), "sub.txt")) == {"c/s/000001"}
    bad = "c/s/000001 " + " ".join(str(v) for v in (2 * np.eye(4)).reshape(16)) + "\n"
    with pytest.raises(ReleaseError, match="sub.txt:1: not a rigid pose"):
        rf.parse_keyed_poses(bad.encode(), "sub.txt")
    with pytest.raises(ReleaseError, match="listed twice"):
        rf.parse_keyed_poses((good + good).encode(), "sub.txt")


# ----------------------------------------------------------------------------------------------
# Fuzzing: arbitrary bytes give an AglocError subclass, never another exception

_NUMERIC_TEXT = st.lists(
    st.one_of(st.sampled_from(["0", "1", "-1", "1e3", "nan", "inf", "1e999", "0.5", "", " ", "x", "1_0", "\t",
                               "\r", "#", "\x00", "é", "..", "/", "a.jpg", "p.las", "0x10", "+.5", "-.e1"]),
              st.text(max_size=6)),
    max_size=60).map(lambda toks: " ".join(toks).replace("  ", "\n").encode("utf-8", "surrogatepass"))

_BYTES = st.one_of(st.binary(max_size=400), _NUMERIC_TEXT)


def _only_agloc_errors(fn, data: bytes) -> None:
    with contextlib.suppress(AglocError):
        fn(data)


@FUZZ
@given(_BYTES)
def test_fuzz_poses_reader(data):
    _only_agloc_errors(lambda d: rf.parse_poses(d, "poses.txt"), data)


@FUZZ
@given(_BYTES)
def test_fuzz_patch_index_reader(data):
    _only_agloc_errors(lambda d: rf.parse_patch_index(d, "patch_index.txt"), data)


@FUZZ
@given(_BYTES)
def test_fuzz_times_sigmas_intrinsics_keyed(data):
    for fn in (rf.parse_times, rf.parse_poses_sigma, rf.parse_intrinsics, rf.parse_positions, rf.parse_poses_tum,
               rf.parse_poses_kitti):
        _only_agloc_errors(lambda d, fn=fn: fn(d, "f.txt"), data)
    for fn in (rf.parse_keyed_poses, rf.parse_key_lists, rf.parse_keyed_positions):
        _only_agloc_errors(lambda d, fn=fn: fn(d, "f.txt"), data)


_MANIFEST_TEXT = st.lists(
    st.tuples(st.sampled_from(["0" * 64, "a" * 64, "xyz", "A" * 64]), st.sampled_from(["  ", " *", " ", "\t"]),
              st.one_of(st.sampled_from(["a/b.txt", "../x", "/etc/passwd", "C:\\x", "a//b", "a/./b", ".hid",
                                         "MANIFEST.sha256", "a/b.txt", "x\x00y", "A/B.TXT"]), st.text(max_size=12))),
    max_size=8).map(lambda rows: "".join(f"{h}{sep}{p}\n" for h, sep, p in rows).encode("utf-8", "surrogatepass"))


@FUZZ
@given(st.one_of(st.binary(max_size=300), _MANIFEST_TEXT))
def test_fuzz_manifest_parser(data):
    try:
        entries = parse_manifest(data, "MANIFEST.sha256")
    except (ReleaseError, SecurityError):
        return
    for _, rel in entries:  # anything accepted stays inside the release
        assert not rel.startswith("/") and ".." not in rel.split("/") and "\\" not in rel


def test_patch_with_a_lying_point_count_refused_before_allocation(tmp_path, rng):
    import struct

    rf.write_patch(tmp_path / "p.las", rng.uniform(0, 10, (50, 3)), np.full(50, 2, np.uint8))
    data = bytearray((tmp_path / "p.las").read_bytes())
    struct.pack_into("<Q", data, 247, 10**9)  # LAS 1.4 64-bit point count
    (tmp_path / "p.las").write_bytes(bytes(data))
    with pytest.raises(ReleaseError, match="does not open as LAS"):
        rf.read_patch(tmp_path / "p.las")


def test_camera_pose_files_round_trip(tmp_path, rng):
    poses = _random_poses(rng, 50)
    # rotations near 180 degrees about each axis, where a naive quaternion formula divides by ~0
    for k, axis in enumerate(np.eye(3)):
        from scipy.spatial.transform import Rotation

        poses[k, :3, :3] = Rotation.from_rotvec(axis * (np.pi - 1e-9)).as_matrix()
    stamps = 1000.0 + np.arange(50) * 0.1
    rf.write_poses_tum(tmp_path / "p.tum", stamps, poses)
    rf.write_poses_kitti(tmp_path / "p_kitti.txt", poses)
    t, back = rf.read_poses_tum(tmp_path / "p.tum")
    assert np.allclose(t, stamps, atol=1e-9) and np.allclose(back, poses, atol=2e-8)
    assert np.allclose(rf.read_poses_kitti(tmp_path / "p_kitti.txt"), poses, atol=1e-8)
    first = (tmp_path / "p.tum").read_text().splitlines()[0].split(" ")
    assert len(first) == 8 and float(first[7]) >= 0  # qw last and non-negative (one sign per rotation)
    assert len((tmp_path / "p_kitti.txt").read_text().splitlines()[0].split(" ")) == 12
    # the quaternion is scipy's (x, y, z, w) up to sign
    from scipy.spatial.transform import Rotation

    q = rf.rotation_to_quaternion(poses[:, :3, :3])
    ref = Rotation.from_matrix(poses[:, :3, :3]).as_quat()
    assert np.allclose(np.abs(np.einsum("ni,ni->n", q, ref)), 1.0, atol=1e-9)
    rf.write_poses_tum(tmp_path / "p2.tum", stamps, poses)
    assert (tmp_path / "p2.tum").read_bytes() == (tmp_path / "p.tum").read_bytes()


@pytest.mark.parametrize("line, rule", [
    ("1.0 0 0 0 0 0 0 2\n", "quaternion norm"),
    ("1.0 0 0 0 0 0 1\n", "needs 8 values"),
])
def test_tum_reader_names_file_line_and_rule(line, rule):
    with pytest.raises(ReleaseError, match=rf"^poses_cam.tum:1: .*{rule}"):
        rf.parse_poses_tum(line.encode(), "poses_cam.tum")


def test_patch_attributes_and_crs_round_trip(tmp_path, rng):
    from agloc.geo import EnuFrame, enu_crs_wkt2

    wkt = enu_crs_wkt2(EnuFrame(30.5, 114.3, 20.0), "agloc wuhan ENU")
    pts = rng.uniform(-50, 50, (300, 3))
    cls = rng.integers(0, 20, 300).astype(np.uint8)
    inten = rng.integers(0, 65535, 300).astype(np.uint16)
    nret = rng.integers(1, 6, 300).astype(np.uint8)
    ret = np.minimum(rng.integers(1, 6, 300), nret).astype(np.uint8)
    for suffix in ("las", "laz"):
        p = tmp_path / f"patch.{suffix}"
        rf.write_patch(p, pts, cls, intensity=inten, return_number=ret, number_of_returns=nret, crs_wkt=wkt)
        back = rf.read_patch_points(p)
        assert np.allclose(back.points, pts, atol=5e-4) and np.array_equal(back.classification, cls)
        assert np.array_equal(back.intensity, inten) and np.array_equal(back.return_number, ret)
        assert np.array_equal(back.number_of_returns, nret) and back.crs_wkt == wkt
    with pytest.raises(ReleaseError, match=r"return_number must lie in \[0, 15\]"):
        rf.write_patch(tmp_path / "bad.las", pts, cls, return_number=np.full(300, 16))
    with pytest.raises(ReleaseError, match="WKT does not parse"):
        rf.write_patch(tmp_path / "bad.las", pts, cls, crs_wkt="PROJCRS[nonsense")
    # no CRS given: no WKT VLR (and zeros for what the source lacks)
    rf.write_patch(tmp_path / "plain.las", pts, cls)
    plain = rf.read_patch_points(tmp_path / "plain.las")
    assert plain.crs_wkt is None and not plain.intensity.any()


@pytest.mark.parametrize(("data", "match"), [
    (b"{not json", "not valid JSON"),
    (b"\xff\xfe", "not valid JSON"),
    (b"[1, 2]", "not an agloc release.json"),
    (b'{"format": "other", "version": "1.0.0"}', "format must be 'agloc-release'"),
    (b'{"format": "agloc-release", "version": "1.0"}', "MAJOR.MINOR.PATCH"),
    (b'{"format": "agloc-release"}', "MAJOR.MINOR.PATCH"),
    (b" " * (rf.MAX_RELEASE_JSON_BYTES + 1), "larger than"),
])
def test_one_release_json_check_for_every_reader(tmp_path, data: bytes, match: str) -> None:
    """The verifier and the dataset reader refuse a broken release.json with the same message."""
    from agloc.dataset import Release
    from agloc.release.tree import verify_release

    with pytest.raises(ReleaseError, match=match):
        rf.load_release_json(data, "x/release.json")
    (tmp_path / "release.json").write_bytes(data)
    with pytest.raises(ReleaseError, match=match):
        Release(tmp_path)
    (tmp_path / "MANIFEST.sha256").write_text("")
    if len(data) <= rf.MAX_RELEASE_JSON_BYTES:  # the verifier refuses an oversized file before reading it
        assert any(match.split("'")[0] in p for p in verify_release(tmp_path).problems), match
    good = rf.load_release_json(b'{"format": "agloc-release", "version": "1.2.3"}', "x")
    assert good["version"] == "1.2.3"


def test_latest_json_pointer() -> None:
    assert rf.pointer_version(b'{"version": "0.2.0"}', "latest.json") == "0.2.0"
    with pytest.raises(ReleaseError, match="not a valid pointer"):
        rf.pointer_version(b"{}", "latest.json")
    with pytest.raises(ReleaseError, match=r"'v1' is not MAJOR.MINOR.PATCH"):
        rf.pointer_version(b'{"version": "v1"}', "latest.json")
