"""ROS bag sensor streams: bags written with rosbags, read back through the three sensor profiles."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from _bags import BagBuilder

from agloc.errors import BagError
from agloc.io.msgdefs import INSPVAX_TYPE
from agloc.io.rosbag import (
    StreamReport,
    bag_summary,
    image_stamps,
    imu_gaps,
    iter_images,
    iter_scans,
    open_bag,
    read_gnss,
    read_imu,
    read_inspvax,
)
from agloc.io.span import write_span_file
from agloc.sensors.data import STATUS_FIX, InsSolution
from agloc.sensors.profiles import get_profile

T0 = 1621218775.0
PC2 = "sensor_msgs/msg/PointCloud2"
IMU = "sensor_msgs/msg/Imu"
FIX = "sensor_msgs/msg/NavSatFix"


def _velodyne_columns(rng: np.random.Generator, n: int) -> dict[str, np.ndarray]:
    az = rng.uniform(0, 2 * np.pi, n)
    r = rng.uniform(2.0, 60.0, n)
    return {
        "x": (r * np.cos(az)).astype(np.float32), "y": (r * np.sin(az)).astype(np.float32),
        "z": rng.uniform(-2, 5, n).astype(np.float32), "intensity": rng.uniform(0, 255, n).astype(np.float32),
        "ring": rng.integers(0, 32, n).astype(np.uint16), "time": np.linspace(0, 0.099, n).astype(np.float32),
    }


# --------------------------------------------------------------------------------------------
# UrbanNav: PointCloud2 with time + ring, Xsens IMU, INSPVAX, raw ZED2 images


@pytest.fixture
def urbannav_bag(tmp_path: Path, rng: np.random.Generator) -> tuple[Path, dict]:
    prof = get_profile("urbannav")
    b = BagBuilder()
    clouds = []
    for k in range(3):
        cols = _velodyne_columns(rng, 500)
        cols["x"][:5] = np.nan  # missing returns
        cols["x"][5:8] = 0.2  # closer than min_range: with y small
        cols["y"][5:8] = 0.1
        cols["z"][5:8] = 0.0
        cols["x"][8] = 500.0  # beyond max_range
        clouds.append(cols)
        b.add(prof.lidar.topic, PC2, T0 + 0.1 * k, b.pointcloud2(T0 + 0.1 * k, cols))
    stamps = T0 + np.arange(200) / 400.0
    stamps = np.concatenate([stamps[:100], stamps[100:101], stamps[100:]])  # one duplicate
    stamps[150:] += 0.2  # a 0.2 s outage
    for t in stamps:
        b.add(prof.imu.topic, IMU, t, b.imu(t, (0.1, 0.2, 9.8), (0.01, 0.0, -0.01)))
    for k in range(4):
        b.add(str(prof.reference.inspvax_topic), INSPVAX_TYPE, T0 + k,
              b.inspvax(T0 + k, 22.3 + 1e-5 * k, 114.17, 3.0 + k))
    imgs = []
    for k in range(3):
        img = rng.integers(0, 255, (prof.camera.height, prof.camera.width, 3), dtype=np.uint8)
        imgs.append(img)
        b.add(prof.camera.topic, "sensor_msgs/msg/Image", T0 + k / 15, b.image(T0 + k / 15, img, "bgr8"))
    path = b.write(tmp_path / "urbannav.bag")
    return path, {"profile": prof, "clouds": clouds, "imgs": imgs, "imu_stamps": stamps}


def test_urbannav_scans_keep_time_and_ring(urbannav_bag: tuple[Path, dict]) -> None:
    path, d = urbannav_bag
    prof = d["profile"]
    rep = StreamReport()
    scans = list(iter_scans(path, prof.lidar, report=rep))
    assert len(scans) == 3 and rep.n_messages == 3
    assert rep.n_nonfinite == 15 and rep.n_out_of_range == 12
    for k, s in enumerate(scans):
        cols = d["clouds"][k]
        keep = np.ones(500, bool)
        keep[:9] = False
        assert s.stamp == pytest.approx(T0 + 0.1 * k, abs=1e-6)
        assert s.points_lidar.dtype == np.float32 and s.points_lidar.shape == (491, 3)
        np.testing.assert_array_equal(s.points_lidar[:, 0], cols["x"][keep])
        np.testing.assert_allclose(s.time_offset, cols["time"][keep].astype(np.float64), atol=1e-7)
        np.testing.assert_array_equal(s.ring, cols["ring"][keep])
        np.testing.assert_array_equal(s.intensity, cols["intensity"][keep])
    windowed = list(iter_scans(path, prof.lidar, start=T0 + 0.05, end=T0 + 0.15))
    assert [round(s.stamp - T0, 3) for s in windowed] == [0.1]


def test_urbannav_imu_duplicates_dropped_and_gap_reported(urbannav_bag: tuple[Path, dict]) -> None:
    path, d = urbannav_bag
    rep = StreamReport()
    imu = read_imu(path, d["profile"].imu, report=rep)
    assert len(imu) == 200 and rep.n_duplicates == 1 and rep.n_messages == 201
    assert np.all(np.diff(imu.stamps) > 0)
    assert len(rep.gaps) == 1
    t0, t1 = rep.gaps[0]
    assert t1 - t0 == pytest.approx(0.2025, abs=1e-6)
    np.testing.assert_allclose(imu.acc[0], [0.1, 0.2, 9.8])
    assert imu.orientation is not None and imu.orientation.shape == (200, 4)


def test_urbannav_gnss_from_inspvax(urbannav_bag: tuple[Path, dict]) -> None:
    path, d = urbannav_bag
    prof = d["profile"]
    assert prof.gnss.source == "inspvax"
    g = read_gnss(path, prof)
    assert len(g) == 4 and np.all(g.status == STATUS_FIX)
    np.testing.assert_allclose(g.h, 3.0 + np.arange(4) + 2.0, atol=1e-9)  # altitude + undulation
    np.testing.assert_allclose(np.sqrt(g.cov_enu[0].diagonal()), [0.03, 0.02, 0.05], rtol=1e-6)
    ins = read_inspvax(path, prof.reference.inspvax_topic)
    assert ins.vel_enu is not None
    np.testing.assert_allclose(ins.vel_enu[0], [2, 1, 0])
    np.testing.assert_allclose(ins.rpy_deg[0], [0.5, -1.0, 45.0])


def test_reads_of_one_opened_bag_equal_reads_by_path(urbannav_bag: tuple[Path, dict],
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """The ingest's four reads share one open (each open reads the bag's whole index): the same arrays."""
    from rosbags.highlevel import AnyReader

    path, d = urbannav_bag
    prof = d["profile"]
    by_path = (read_imu(path, prof.imu), read_gnss(path, prof), image_stamps(path, prof.camera),
               read_inspvax(path, prof.reference.inspvax_topic))
    opens: list[int] = []
    real_open = AnyReader.open

    def counted_open(self: AnyReader) -> None:
        opens.append(1)
        real_open(self)

    monkeypatch.setattr(AnyReader, "open", counted_open)
    with open_bag(path) as bag:
        shared = (read_imu(bag, prof.imu), read_gnss(bag, prof), image_stamps(bag, prof.camera),
                  read_inspvax(bag, prof.reference.inspvax_topic))
        assert str(bag) == str(path)
    assert len(opens) == 1
    for a, b in zip(by_path, shared, strict=True):
        arrays_a = vars(a) if not isinstance(a, np.ndarray) else {"stamps": a}
        arrays_b = vars(b) if not isinstance(b, np.ndarray) else {"stamps": b}
        assert arrays_a.keys() == arrays_b.keys()
        for k, v in arrays_a.items():
            if isinstance(v, np.ndarray):
                np.testing.assert_array_equal(v, arrays_b[k])
            else:
                assert v == arrays_b[k]
    # errors still name the bag
    with pytest.raises(BagError, match=f"{path.name}.*no_such_topic"), open_bag(path) as bag:
        read_imu(bag, prof.imu.model_copy(update={"topic": "/no_such_topic"}))


def test_urbannav_raw_images_only_requested(urbannav_bag: tuple[Path, dict]) -> None:
    path, d = urbannav_bag
    cam = d["profile"].camera
    st = image_stamps(path, cam)
    assert st.shape == (3,)
    frames = list(iter_images(path, cam, stamps=[st[2]]))
    assert len(frames) == 1 and frames[0].stamp == st[2]
    np.testing.assert_array_equal(frames[0].image, d["imgs"][2])  # bgr8 came back as RGB
    with pytest.raises(BagError, match="no image at 1 requested"):
        list(iter_images(path, cam, stamps=[st[0] + 0.5]))


def test_bag_summary_and_profile_topics(urbannav_bag: tuple[Path, dict]) -> None:
    path, d = urbannav_bag
    s = bag_summary(path)
    assert s.topics["/imu/data"]["count"] == 201 and s.topics["/velodyne_points"]["msgtype"] == PC2
    assert s.topics["/velodyne_points"]["rate_hz"] == pytest.approx(10.0, rel=1e-6)
    assert s.duration_s == pytest.approx(3.0, abs=1e-6)


# --------------------------------------------------------------------------------------------
# UrbanLoco: organised RoboSense cloud with absolute time, compressed images, u-blox NavSatFix


def test_urbanloco_absolute_time_compressed_images_and_no_fix(tmp_path: Path, rng: np.random.Generator) -> None:
    prof = get_profile("urbanloco")
    prof.camera.width, prof.camera.height = 160, 128
    b = BagBuilder()
    n = 2 * 300
    cols = _velodyne_columns(rng, n)
    del cols["time"]
    cols["timestamp"] = (T0 + np.linspace(0, 0.1, n)).astype(np.float64)
    cols["x"][::50] = np.nan
    b.add(prof.lidar.topic, PC2, T0, b.pointcloud2(T0, cols, height=2))
    img = np.zeros((128, 160, 3), np.uint8)
    img[:, :80] = (200, 30, 30)
    img[:, 80:] = (20, 200, 60)
    b.add(prof.camera.topic, "sensor_msgs/msg/CompressedImage", T0, b.compressed(T0, img))
    b.add(str(prof.gnss.topic), FIX, T0, b.fix(T0, 37.77, -122.41, 10.0, cov=[1, 0, 0, 0, 4, 0, 0, 0, 9]))
    b.add(str(prof.gnss.topic), FIX, T0 + 1, b.fix(T0 + 1, float("nan"), float("nan"), float("nan"), status=-1))
    b.add(str(prof.gnss.topic), FIX, T0 + 2, b.fix(T0 + 2, 37.7701, -122.41, 10.0))  # covariance UNKNOWN
    path = b.write(tmp_path / "urbanloco.bag")

    (scan,) = list(iter_scans(path, prof.lidar))
    assert len(scan) == n - n // 50
    assert scan.time_offset.min() >= 0 and scan.time_offset.max() == pytest.approx(0.1, abs=1e-6)

    (frame,) = list(iter_images(path, prof.camera))
    assert frame.image.shape == (128, 160, 3)
    assert np.abs(frame.image.astype(int) - img.astype(int)).mean() < 3.0  # JPEG is lossy

    g = read_gnss(path, prof)
    assert len(g) == 2 and g.n_no_fix == 1
    np.testing.assert_allclose(g.cov_enu[0].diagonal(), [1, 4, 9])
    np.testing.assert_allclose(g.cov_enu[1], np.eye(3) * prof.gnss.default_sigma_m**2)


# --------------------------------------------------------------------------------------------
# WHU-Helmet: Livox CustomMsg (ROS1 and ROS2)


@pytest.mark.parametrize("ros2", [False, True])
def test_helmet_livox_custom_msg(tmp_path: Path, rng: np.random.Generator, ros2: bool) -> None:
    prof = get_profile("helmet")
    b = BagBuilder(ros2=ros2)
    n = 200
    xyz = rng.uniform(-20, 20, (n, 3)).astype(np.float32)
    xyz[0] = (0.1, 0.0, 0.0)  # inside min range
    off = np.sort(rng.integers(0, 100_000_000, n)).astype(np.uint32)
    line = rng.integers(0, 4, n)
    for k in range(2):
        t = T0 + 0.1 * k
        b.add(prof.lidar.topic, prof.lidar.msgtype, t, b.livox(t, xyz, off, line, timebase_ns=int(t * 1e9) + 1000))
    b.add(str(prof.gnss.topic), FIX, T0, b.fix(T0, 30.5, 114.3, 20.0, cov=[4, 0, 0, 0, 4, 0, 0, 0, 16]))
    path = b.write(tmp_path / ("helmet_ros2" if ros2 else "helmet.bag"))
    rep = StreamReport()
    scans = list(iter_scans(path, prof.lidar, report=rep))
    assert len(scans) == 2 and rep.n_out_of_range >= 1
    s = scans[1]
    keep = np.linalg.norm(xyz.astype(np.float64), axis=1)
    keep = (keep >= prof.lidar.min_range_m) & (keep <= prof.lidar.max_range_m)
    np.testing.assert_array_equal(s.points_lidar, xyz[keep])
    np.testing.assert_array_equal(s.ring, line[keep])
    # timebase is 1 us after the header stamp; offsets are ns after the timebase
    np.testing.assert_allclose(s.time_offset, off[keep] * 1e-9 + 1e-6, atol=2e-7)
    g = read_gnss(path, prof)
    assert len(g) == 1 and g.lat[0] == 30.5
    summary = bag_summary(path)
    assert summary.topics[prof.lidar.topic]["count"] == 2
    assert summary.topics[prof.lidar.topic]["rate_hz"] == pytest.approx(10.0, rel=1e-4)


# --------------------------------------------------------------------------------------------
# GNSS from a SPAN-CPT file


def test_gnss_from_span_file(tmp_path: Path) -> None:
    prof = get_profile("urbannav")
    prof.gnss.source = "span"
    n = 5
    ins = InsSolution(stamps=T0 + np.arange(n, dtype=float), lat=np.full(n, 22.3), lon=np.full(n, 114.17),
                      h=np.full(n, 4.0), rpy_deg=np.zeros((n, 3)), std_enu=np.full((n, 3), 0.05))
    f = tmp_path / "gt.txt"
    write_span_file(f, ins)
    b = BagBuilder()
    b.add("/imu/data", IMU, T0, b.imu(T0, (0, 0, 9.8), (0, 0, 0)))
    path = b.write(tmp_path / "x.bag")
    g = read_gnss(path, prof, span_file=str(f))
    assert len(g) == n
    np.testing.assert_allclose(g.stamps, ins.stamps)
    np.testing.assert_allclose(g.cov_enu[:, 0, 0], 0.05**2, rtol=1e-3)
    with pytest.raises(BagError, match="none is given"):
        read_gnss(path, prof)


# --------------------------------------------------------------------------------------------
# bad bags


def test_missing_topic_lists_what_the_bag_has(urbannav_bag: tuple[Path, dict]) -> None:
    path, d = urbannav_bag
    imu = d["profile"].imu.model_copy(update={"topic": "/xsens/imu"})
    with pytest.raises(BagError, match=r"urbannav\.bag: imu topic '/xsens/imu' not in the bag.*/imu/data"):
        read_imu(path, imu)


def test_message_type_the_profile_does_not_name(urbannav_bag: tuple[Path, dict]) -> None:
    path, d = urbannav_bag
    cam = d["profile"].camera.model_copy(update={"msgtype": "sensor_msgs/msg/CompressedImage"})
    with pytest.raises(BagError, match="carries sensor_msgs/msg/Image, but the profile's camera expects"):
        image_stamps(path, cam)


def test_empty_topic_and_empty_bag(tmp_path: Path) -> None:
    from rosbags.rosbag1 import Writer

    from agloc.io.msgdefs import typestore

    p = tmp_path / "empty.bag"
    with Writer(p) as w:
        w.add_connection("/imu/data", IMU, typestore=typestore())
    with pytest.raises(BagError, match="has no messages"):
        read_imu(p, get_profile("urbannav").imu)
    with pytest.raises(BagError, match="the bag is empty"):
        bag_summary(p)
    with pytest.raises(BagError, match="bag not found"):
        bag_summary(tmp_path / "nope.bag")
    junk = tmp_path / "junk.bag"
    junk.write_bytes(b"#ROSBAG V2.0\n" + b"\x00" * 100)
    with pytest.raises(BagError, match="cannot open"):
        bag_summary(junk)


def test_imu_nan_and_clock_reset(tmp_path: Path) -> None:
    imu = get_profile("urbannav").imu
    b = BagBuilder()
    for t in T0 + np.arange(10) / 400:
        b.add(imu.topic, IMU, t, b.imu(t, (0, 0, float("nan") if t == T0 + 5 / 400 else 9.8), (0, 0, 0)))
    with pytest.raises(BagError, match=r"imu/data'.*NaN or Inf"):
        read_imu(b.write(tmp_path / "nan.bag"), imu)
    b = BagBuilder()
    for k, t in enumerate([T0, T0 + 0.0025, T0 + 0.005, T0 - 3.0, T0 - 2.9975]):
        b.add(imu.topic, IMU, T0 + k * 0.0025, b.imu(t, (0, 0, 9.8), (0, 0, 0)))  # bag time runs on
    with pytest.raises(BagError, match="jump back 3.005 s"):
        read_imu(b.write(tmp_path / "reset.bag"), imu)
    b = BagBuilder()
    for k, t in enumerate([T0, T0 + 0.005, T0 + 0.0025, T0 + 0.0075]):  # one small reordering
        b.add(imu.topic, IMU, T0 + k * 0.0025, b.imu(t, (0, 0, 9.8), (0, 0, 0), has_orientation=False))
    rep = StreamReport()
    d = read_imu(b.write(tmp_path / "reorder.bag"), imu, report=rep)
    assert rep.n_reordered == 1 and np.all(np.diff(d.stamps) > 0) and d.orientation is None


def test_cloud_without_xyz_and_truncated_cloud(tmp_path: Path, rng: np.random.Generator) -> None:
    lidar = get_profile("urbannav").lidar
    b = BagBuilder()
    cols = _velodyne_columns(rng, 50)
    b.add(lidar.topic, PC2, T0, b.pointcloud2(T0, {"intensity": cols["intensity"], "ring": cols["ring"]}))
    with pytest.raises(BagError, match="has no x/y/z field"):
        list(iter_scans(b.write(tmp_path / "noxyz.bag"), lidar))
    b = BagBuilder()
    b.add(lidar.topic, PC2, T0, b.pointcloud2(T0, cols))
    p = b.write(tmp_path / "cut.bag", mutate=lambda topic, raw: raw[: len(raw) - 37])
    with pytest.raises(BagError, match=r"cut\.bag: topic '/velodyne_points'"):
        list(iter_scans(p, lidar))
    b = BagBuilder()
    b.add(lidar.topic, PC2, T0, b.pointcloud2(T0, cols, width=51))
    with pytest.raises(BagError, match="row_step 1100 is smaller than width x point_step"):
        list(iter_scans(b.write(tmp_path / "wide.bag"), lidar))


def test_wrong_time_convention_is_caught(tmp_path: Path, rng: np.random.Generator) -> None:
    lidar = get_profile("urbannav").lidar
    b = BagBuilder()
    cols = _velodyne_columns(rng, 50)
    cols["time"] = np.full(50, T0, dtype=np.float64)  # absolute time while the profile says relative
    b.add(lidar.topic, PC2, T0, b.pointcloud2(T0, cols))
    with pytest.raises(BagError, match="check time_relative/time_scale"):
        list(iter_scans(b.write(tmp_path / "abs.bag"), lidar))


def test_image_size_disagrees_with_buffer_or_profile(tmp_path: Path) -> None:
    cam = get_profile("urbannav").camera.model_copy(update={"width": 8, "height": 6})
    img = np.zeros((6, 8, 3), np.uint8)
    b = BagBuilder()
    b.add(cam.topic, "sensor_msgs/msg/Image", T0, b.image(T0, img, height=7))
    with pytest.raises(BagError, match="needs 168 bytes"):
        list(iter_images(b.write(tmp_path / "short.bag"), cam))
    b = BagBuilder()
    b.add(cam.topic, "sensor_msgs/msg/Image", T0, b.image(T0, np.zeros((6, 9, 3), np.uint8)))
    with pytest.raises(BagError, match="the profile's camera is 8 x 6"):
        list(iter_images(b.write(tmp_path / "size.bag"), cam))
    b = BagBuilder()
    b.add(cam.topic, "sensor_msgs/msg/Image", T0, b.image(T0, img, encoding="yuv422"))
    with pytest.raises(BagError, match="encoding 'yuv422' is not supported"):
        list(iter_images(b.write(tmp_path / "enc.bag"), cam))
    cam_c = cam.model_copy(update={"msgtype": "sensor_msgs/msg/CompressedImage"})
    b = BagBuilder()
    b.add(cam.topic, cam_c.msgtype, T0, b.compressed(T0, img, data=b"\xff\xd8\xff\xe0 not a jpeg"))
    with pytest.raises(BagError, match="does not decode"):
        list(iter_images(b.write(tmp_path / "badjpeg.bag"), cam_c))


def test_hostile_livox_point_num(tmp_path: Path, rng: np.random.Generator) -> None:
    lidar = get_profile("helmet").lidar
    b = BagBuilder()
    xyz = rng.uniform(-5, 5, (10, 3)).astype(np.float32)
    b.add(lidar.topic, lidar.msgtype, T0, b.livox(T0, xyz, np.zeros(10, np.uint32), np.zeros(10), point_num=10**9))
    with pytest.raises(BagError, match="point_num 1000000000 disagrees with its 10 points"):
        list(iter_scans(b.write(tmp_path / "livox.bag"), lidar))


# --------------------------------------------------------------------------------------------
# real bag


def test_real_bag_imu_fix_to_enu(realdata: Path) -> None:
    from agloc.config import GnssSensor, ImuSensor, SensorProfile
    from agloc.geo import EnuFrame

    bag = realdata / "bags" / "robot_localization_test1.bag"
    base = get_profile("urbanloco")
    prof = SensorProfile(name="robot_localization", lidar=base.lidar, camera=base.camera,
                         imu=ImuSensor(topic="/imu/data", rate_hz=30.0, max_gap_s=0.05),
                         gnss=GnssSensor(source="fix", topic="/fix", rate_hz=2.5))
    rep = StreamReport()
    imu = read_imu(bag, prof.imu, report=rep)
    assert len(imu) > 10000 and rep.n_messages == 11865
    rate = (len(imu) - 1) / (imu.stamps[-1] - imu.stamps[0])
    assert 25.0 < rate < 35.0
    assert np.all(np.diff(imu.stamps) > 0)
    assert rep.gaps == imu_gaps(imu.stamps, 0.05) == []  # this recording is regular at 33.3 ms
    g_norm = np.linalg.norm(imu.acc, axis=1)
    assert 9.0 < np.median(g_norm) < 10.5  # specific force at rest-ish ~ gravity
    print(f"IMU: {len(imu)} samples at {rate:.1f} Hz, {rep.n_duplicates} duplicates, {len(rep.gaps)} gaps > "
          f"{prof.imu.max_gap_s} s, longest {max((b - a for a, b in rep.gaps), default=0.0):.3f} s")
    grep = StreamReport()
    g = read_gnss(bag, prof, report=grep)
    assert len(g) + g.n_no_fix + grep.n_duplicates == 989
    frame = EnuFrame(float(g.lat[0]), float(g.lon[0]), float(g.h[0]))
    enu = frame.geodetic_to_enu(g.lat, g.lon, g.h)
    assert np.allclose(enu[0], 0.0, atol=1e-6)
    extent = np.ptp(enu[:, :2], axis=0)
    assert 10.0 < extent.max() < 2000.0  # a few hundred metres of driving
    steps = np.linalg.norm(np.diff(enu[:, :2], axis=0), axis=1)
    assert np.median(steps) < 5.0  # successive fixes at ~1 Hz are metres apart, not kilometres


# --------------------------------------------------------------------------------------------
# INSPVAX as novatel_span_driver defines it (UrbanNav's bags): a NovAtel CommonHeader, no ROS header

_COMMON_HEADER = """
uint16 id
uint8 msg_type
uint8 port_addr
uint16 length
uint16 sequence
uint8 idle_time
uint8 time_status
uint16 gps_week
uint32 gps_week_seconds
uint32 receiver_status
uint16 reserved
uint16 software_version
"""

_SPAN_DRIVER_INSPVAX = """
novatel_msgs/CommonHeader header
uint32 ins_status
uint32 position_type
float64 latitude
float64 longitude
float64 altitude
float32 undulation
float64 north_velocity
float64 east_velocity
float64 up_velocity
float64 roll
float64 pitch
float64 azimuth
float32 latitude_std
float32 longitude_std
float32 altitude_std
float32 north_velocity_std
float32 east_velocity_std
float32 up_velocity_std
float32 roll_std
float32 pitch_std
float32 azimuth_std
uint32 extended_status
uint16 seconds_since_update
"""


def _foreign_store(defs: dict[str, str], base: bool = True) -> object:
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC if base else Stores.EMPTY)
    types: dict = {}
    for name, text in defs.items():
        types.update(get_types_from_msg(text, name))
    ts.register(types)
    return ts


def test_inspvax_with_novatel_common_header_uses_gps_time(tmp_path: Path) -> None:
    from rosbags.rosbag1 import Writer

    ts: Any = _foreign_store({"novatel_msgs/msg/CommonHeader": _COMMON_HEADER,
                              "novatel_msgs/msg/INSPVAX": _SPAN_DRIVER_INSPVAX})
    T = ts.types
    p = tmp_path / "urbannav_real_layout.bag"
    with Writer(p) as w:
        c = w.add_connection("/novatel_data/inspvax", INSPVAX_TYPE, typestore=ts)
        for k, pt in enumerate([56, 0, 56]):
            hdr = T["novatel_msgs/msg/CommonHeader"](id=1465, msg_type=0, port_addr=32, length=126, sequence=0,
                                                     idle_time=0, time_status=180, gps_week=2158,
                                                     gps_week_seconds=95593000 + 1000 * k, receiver_status=0,
                                                     reserved=0, software_version=0)
            m = T["novatel_msgs/msg/INSPVAX"](
                header=hdr, ins_status=3, position_type=pt, latitude=22.3, longitude=114.17, altitude=3.0,
                undulation=-2.5, north_velocity=1.0, east_velocity=0.0, up_velocity=0.0, roll=0.0, pitch=0.0,
                azimuth=10.0, latitude_std=0.01, longitude_std=0.02, altitude_std=0.03, north_velocity_std=0.0,
                east_velocity_std=0.0, up_velocity_std=0.0, roll_std=0.0, pitch_std=0.0, azimuth_std=0.0,
                extended_status=0, seconds_since_update=0)
            w.write(c, int((T0 + k + 0.01) * 1e9), ts.serialize_ros1(m, INSPVAX_TYPE))
    ins = read_inspvax(p, "/novatel_data/inspvax")
    np.testing.assert_allclose(ins.stamps, [T0, T0 + 2.0])  # GPS 2158/95593 s = 1621218775 UTC; NONE skipped
    np.testing.assert_allclose(ins.h, 0.5)


def test_foreign_message_definition_is_a_bag_error(tmp_path: Path) -> None:
    from rosbags.rosbag1 import Writer

    ts: Any = _foreign_store({"std_msgs/msg/Header": "uint32 seq\ntime stamp\nstring frame_id\n",
                              "sensor_msgs/msg/Imu": "std_msgs/Header header\nfloat64 value\n"}, base=False)
    T = ts.types
    p = tmp_path / "foreign.bag"
    with Writer(p) as w:
        c = w.add_connection("/imu/data", IMU, typestore=ts)
        hdr = T["std_msgs/msg/Header"](seq=0, stamp=T["builtin_interfaces/msg/Time"](sec=1, nanosec=0), frame_id="")
        w.write(c, 1_000_000_000, ts.serialize_ros1(T["sensor_msgs/msg/Imu"](header=hdr, value=1.0), IMU))
    with pytest.raises(BagError, match=r"foreign\.bag: topic '/imu/data': a sensor_msgs/msg/Imu message lacks"):
        read_imu(p, get_profile("urbannav").imu)


@pytest.mark.parametrize("ros2", [False, True])
def test_image_stamps_from_the_header_bytes_match_deserialized(tmp_path: Path, rng: np.random.Generator,
                                                               ros2: bool) -> None:
    """Image stamps are read from the serialized header (ROS1 and CDR) without deserializing frames:
    they must be the stamps the full deserialization gives, to the nanosecond."""
    cam = get_profile("urbannav").camera.model_copy(update={"width": 8, "height": 6})
    b = BagBuilder(ros2=ros2)
    stamps = [T0 + 0.066666667 * k + 1e-9 * k for k in range(5)]
    imgs = [rng.integers(0, 255, (6, 8, 3), dtype=np.uint8) for _ in stamps]
    for t, img in zip(stamps, imgs, strict=True):
        b.add(cam.topic, "sensor_msgs/msg/Image", t, b.image(t, img))
    path = b.write(tmp_path / ("cam_ros2" if ros2 else "cam.bag"))
    st = image_stamps(path, cam)
    full = [f.stamp for f in iter_images(path, cam)]
    np.testing.assert_array_equal(st, np.asarray(full))
    np.testing.assert_allclose(st, stamps, atol=1e-9)
    (frame,) = list(iter_images(path, cam, stamps=[st[3]]))
    np.testing.assert_array_equal(frame.image, imgs[3])


def test_truncated_image_message_names_the_bag_and_topic(tmp_path: Path) -> None:
    """A camera message too short to hold its header is a BagError naming the bag and the topic."""
    from rosbags.rosbag1 import Writer

    from agloc.io.msgdefs import typestore

    cam = get_profile("urbannav").camera
    path = tmp_path / "short.bag"
    with Writer(path) as w:
        conn = w.add_connection(cam.topic, "sensor_msgs/msg/Image", typestore=typestore())
        w.write(conn, int(T0 * 1e9), b"\x00\x01\x02\x03\x04")
    with pytest.raises(BagError, match=r"short\.bag.*image_raw.*too short for its header"):
        image_stamps(path, cam)


# --------------------------------------------------------------------------------------------
# windowed LiDAR reads (odometry chunks): the seek gives exactly the whole topic filtered by stamp

_N_SWEEPS = 300  # 30 s at 10 Hz
_LAGS = {  # receive (record) time of a sweep stamped s, relative to T0
    "latency": lambda s, j: s + 0.1 + 0.05 * j,  # stamped at sweep start, received after its end
    "clock offset": lambda s, j: s + 3600.12,  # recorded on a clock an hour ahead
    "stamps ahead": lambda s, j: s - 7.0,  # stamped on a clock ahead of the recorder's
    "lag shrinks": lambda s, j: s + 3.0 - 0.2 * s,  # 3 s to -3 s: the first seek lands too late
}


def _lagged_lidar_bag(path: Path, rng: np.random.Generator, livox: bool, ros2: bool,
                      recv: Any) -> tuple[Path, Any]:
    prof = get_profile("helmet" if livox else "urbannav")
    b = BagBuilder(ros2=ros2)
    jitter = rng.uniform(0.0, 1.0, _N_SWEEPS)
    for k in range(_N_SWEEPS):
        s = 0.1 * k
        r = T0 + recv(s, jitter[k])
        if livox:
            xyz = rng.uniform(-20, 20, (12, 3)).astype(np.float32)
            off = np.sort(rng.integers(0, 100_000_000, 12)).astype(np.uint32)
            msg = b.livox(T0 + s, xyz, off, rng.integers(0, 4, 12))
        else:
            msg = b.pointcloud2(T0 + s, _velodyne_columns(rng, 40))
        b.add(prof.lidar.topic, prof.lidar.msgtype, T0 + s, msg, recv=r)
        b.add(prof.imu.topic, IMU, T0 + s, b.imu(T0 + s, (0.0, 0.0, 9.8), (0.0, 0.0, 0.0)), recv=r)
    return b.write(path), prof.lidar


def _assert_same_scans(got: list[Any], want: list[Any]) -> None:
    assert [s.stamp for s in got] == [s.stamp for s in want]
    for g, w in zip(got, want, strict=True):
        np.testing.assert_array_equal(g.points_lidar, w.points_lidar)
        np.testing.assert_array_equal(g.time_offset, w.time_offset)
        np.testing.assert_array_equal(g.ring, w.ring)
        np.testing.assert_array_equal(g.intensity, w.intensity)


@pytest.mark.parametrize("ros2", [False, True])
@pytest.mark.parametrize("livox", [False, True])
def test_windowed_scans_equal_the_filtered_whole_topic(tmp_path: Path, rng: np.random.Generator, livox: bool,
                                                       ros2: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    """For receive times behind, ahead of and drifting against the header stamps, a read of a window
    gives exactly the scans (stamps, points, times) of the whole topic filtered by header stamp, and
    decodes only those; a window at the end reads far fewer than all messages."""
    from agloc.io import rosbag

    calls = {"header": 0, "decode": 0}

    def counting(name: str, fn: Any) -> Any:
        def wrapped(*a: Any, **k: Any) -> Any:
            calls[name] += 1
            return fn(*a, **k)
        return wrapped

    lags = _LAGS if not ros2 else {k: _LAGS[k] for k in ("latency", "lag shrinks")}  # (ROS2 opens slower)
    for name, recv in lags.items():
        path, lidar = _lagged_lidar_bag(tmp_path / f"{name.replace(' ', '_')}{'' if ros2 else '.bag'}", rng,
                                        livox, ros2, recv)
        full = list(iter_scans(path, lidar))
        assert len(full) == _N_SWEEPS
        t = [s.stamp for s in full]
        windows = [(t[100], t[120]), (None, t[5]), (t[270], None), (T0 + 25.0, T0 + 31.0), (T0 - 5.0, T0 + 3.0),
                   (T0 + 15.03, T0 + 15.07), (T0 + 40.0, T0 + 50.0), (t[-1], t[-1])]
        for start, end in windows:
            want = [s for s in full if (start is None or s.stamp >= start) and (end is None or s.stamp <= end)]
            got = list(iter_scans(path, lidar, start=start, end=end))
            _assert_same_scans(got, want)
        _assert_same_scans(list(iter_scans(path, lidar, start=t[100], end=t[120], seek=False)), full[100:121])

        with monkeypatch.context() as m:
            m.setattr(rosbag, "_header_stamp", counting("header", rosbag._header_stamp))
            m.setattr(rosbag, "decode_livox_custom", counting("decode", rosbag.decode_livox_custom))
            m.setattr(rosbag, "decode_pointcloud2", counting("decode", rosbag.decode_pointcloud2))
            for start, end, n in [(t[270], None, 30), (None, t[30], 31), (t[150], t[160], 11)]:
                calls["header"] = calls["decode"] = 0
                assert len(list(iter_scans(path, lidar, start=start, end=end))) == n
                assert calls["decode"] == n, name
                # guards of 2 s each side (20 sweeps) and a few seek probes: about n + 60, not 300
                assert calls["header"] <= n + 80, (name, start, end, calls["header"])


def test_windowed_read_stamp_step_back_and_outlier(tmp_path: Path, rng: np.random.Generator,
                                                  caplog: pytest.LogCaptureFixture) -> None:
    """Stamps that step back by more than the guard break the windowed read's assumption: it says so.
    One sweep's wrong stamp (far past the window, inside it in receive order) does not end the read."""
    lidar = get_profile("urbannav").lidar
    b = BagBuilder()
    for k in range(100):
        s = T0 + 0.1 * k - (5.0 if k >= 60 else 0.0) + (100.0 if k == 53 else 0.0)  # a 5 s reset, one outlier
        b.add(lidar.topic, PC2, s, b.pointcloud2(s, _velodyne_columns(rng, 20)), recv=T0 + 0.1 * k + 0.1)
    path = b.write(tmp_path / "reset.bag")
    with caplog.at_level("WARNING", logger="agloc.io.rosbag"):
        got = list(iter_scans(path, lidar, start=T0 + 5.0, end=T0 + 6.0))
    assert "header stamps step back" in caplog.text and "reset.bag" in caplog.text
    want = [s for s in iter_scans(path, lidar) if T0 + 5.0 <= s.stamp <= T0 + 6.0]
    _assert_same_scans(got, want)
    assert [round(s.stamp - T0, 3) for s in got] == [5.0, 5.1, 5.2, 5.4, 5.5, 5.6, 5.7, 5.8, 5.9]


def _imu_reference(path: Path, topic: str) -> tuple[np.ndarray, bool]:
    """Every Imu message of ``topic`` through rosbags' message objects, in receive order."""
    from agloc.io.rosbag import _Bag

    rows, has_q = [], True
    with _Bag(path) as bag:
        for conn, _t, raw in bag.messages(bag.connections(topic, [IMU], "imu"), topic):
            m = bag.deserialize(raw, conn.msgtype, topic)
            q, a, w = m.orientation, m.linear_acceleration, m.angular_velocity
            rows.append((m.header.stamp.sec + m.header.stamp.nanosec * 1e-9, a.x, a.y, a.z, w.x, w.y, w.z,
                         q.x, q.y, q.z, q.w))
            has_q &= m.orientation_covariance[0] != -1.0
    return np.asarray(rows, dtype=np.float64), has_q


@pytest.mark.parametrize("which", ["real", "synthetic", "no orientation"])
def test_ros1_imu_decoded_as_arrays_equals_rosbags(which: str, realdata: Path, urbannav_bag: tuple[Path, dict],
                                                    tmp_path: Path) -> None:
    """read_imu decodes ROS1 Imu messages as arrays (the fast path): value for value what rosbags'
    messages hold, on a real recording's /imu/data, a simulated bag's, and messages without orientation."""
    from agloc.config import ImuSensor
    from agloc.io.rosbag import _Bag, _ros1_imu_rows

    if which == "real":
        path, topic = realdata / "bags" / "robot_localization_test1.bag", "/imu/data"
    elif which == "synthetic":
        path, topic = urbannav_bag[0], urbannav_bag[1]["profile"].imu.topic
    else:
        b = BagBuilder()
        for k in range(50):
            t = T0 + k / 400
            b.add("/imu", IMU, t, b.imu(t, (0.1 * k, 0, 9.8), (0, 0.01 * k, 0), has_orientation=False))
        path, topic = b.write(tmp_path / "noq.bag"), "/imu"
    want, want_q = _imu_reference(path, topic)
    with _Bag(path) as bag:
        raws = [raw for _c, _t, raw in bag.messages(bag.connections(topic, [IMU], "imu"), topic)]
        got, got_q = _ros1_imu_rows(raws, bag, topic)
        assert np.array_equal(got, want) and got_q == want_q
        # a message of the wrong size goes through rosbags, whose error names the bag and the topic
        with pytest.raises(BagError, match=rf"{path.name}: topic '{topic}': a sensor_msgs/msg/Imu message does not"):
            _ros1_imu_rows([*raws[:3], raws[3][:-8], *raws[4:]], bag, topic)
    d = read_imu(path, ImuSensor(topic=topic, rate_hz=30.0, max_gap_s=1.0))
    ordered = want[np.argsort(want[:, 0], kind="stable")]
    ordered = ordered[np.concatenate([[True], np.diff(ordered[:, 0]) > 0])]  # read_imu drops repeated stamps
    assert np.array_equal(d.stamps, ordered[:, 0]) and np.array_equal(d.acc, ordered[:, 1:4])
    assert np.array_equal(d.gyro, ordered[:, 4:7])
    assert (d.orientation is not None) == (which != "no orientation")
