"""A tiny packaged release for the package/release/storage/benchmark tests.

A 40 m drive with a stop, 48x32 px random images, an ALS cloud of boxes on a ground plane (with
intensity and return numbers), patches of 20 m: three passes of 21 images (two at once, one a quarter of an hour later), a
city map of 4 m lattice items, the drive's last 14 m a held-out test region (queries there, the
train split west of its 16 m guard band), built in about a second.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from agloc.config import CityConfig, city_from_dict
from agloc.sensors.data import ImageFrame
from agloc.trajectory import Trajectory, make_T

W, H = 48, 32
TEST_REGION = [[26.0, -20.0], [60.0, -20.0], [60.0, 20.0], [26.0, 20.0]]
"""The held-out place of the tiny city: the drive's last 14 m (train images end 16 m before it)."""


def tiny_city(name: str = "testcity") -> CityConfig:
    return city_from_dict({
        "name": name,
        "crs": "EPSG:2326",
        "enu_origin": {"lat": 22.3, "lon": 114.171, "h": 0.0},
        "als": {"tile_index": "als/index.geojson", "source": "Test survey office", "license": "CC-BY-4.0"},
        "sensors": {"profile": "urbannav",
                    "camera": {"width": W * 2, "height": H * 2, "fx": 60.0, "fy": 60.0, "cx": 47.5, "cy": 31.5,
                               "downscale": 0.5, "distortion": [-0.05, 0.01, 0.0, 0.0, 0.0]}},
        "sequences": [{"name": "loop1", "bag": "bags/a.bag", "split": "train", "license": "CC-BY-NC-SA-4.0",
                       "source": "Test ground dataset"},
                      {"name": "loop2", "bag": "bags/b.bag", "split": "train"},
                      {"name": "loop3", "bag": "bags/c.bag", "split": "train"}],
        "processing": {"packaging": {"image_spacing_m": 2.0, "als_patch_size_m": 20.0, "als_resolution_m": 0.5},
                       "splits": {"query_spacing_m": 6.0, "positive_radius_m": 8.0, "negative_radius_m": 16.0,
                                  "train_query_spacing_m": 2.0, "database_spacing_m": 4.0,
                                  "database_reach_m": 6.0, "item_radius_m": 10.0, "camera_radius_m": 15.0,
                                  "regions": [{"name": "east", "split": "test", "polygon_m": TEST_REGION}]}},
        "release": {"version": "1.0.0"},
    }, where="tiny-city")


def boxes_als(rng: np.random.Generator, n_ground: int = 6000) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) ENU points of a ground plane (class 2) with box buildings (class 6), and classes."""
    g = np.column_stack([rng.uniform(-10, 50, n_ground), rng.uniform(-15, 15, n_ground),
                         rng.normal(0, 0.02, n_ground)])
    parts = [g]
    cls = [np.full(n_ground, 2)]
    for cx, cy in ((5, 9), (20, -9), (35, 9)):
        n = 800
        b = np.column_stack([rng.uniform(cx - 3, cx + 3, n), rng.uniform(cy - 3, cy + 3, n), rng.uniform(0, 8, n)])
        parts.append(b)
        cls.append(np.full(n, 6))
    return np.vstack(parts), np.concatenate(cls).astype(np.uint8)


def drive(offset_y: float = 0.0, t0: float = 1000.0) -> Trajectory:
    """Camera-stamp LiDAR poses: 10 Hz along +x for 40 m with a 1 s stop in the middle, small yaw wiggle."""
    x = np.concatenate([np.linspace(0, 20, 41), np.full(10, 20.0), np.linspace(20.5, 40, 40)])
    n = len(x)
    yaw = 0.05 * np.sin(np.arange(n) / 7.0)
    poses = []
    for i in range(n):
        c, s = np.cos(yaw[i]), np.sin(yaw[i])
        R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
        poses.append(make_T(R, np.array([x[i], offset_y, 1.8])))
    return Trajectory(t0 + 0.1 * np.arange(n), np.asarray(poses), "lidar")


def images_for(traj: Trajectory, rng: np.random.Generator) -> list[ImageFrame]:
    return [ImageFrame(float(t), rng.integers(0, 256, (H * 2, W * 2, 3), dtype=np.uint8)) for t in traj.stamps]


SEQUENCES = (("loop1", 0.0, 1000.0), ("loop2", 1.0, 1000.0), ("loop3", -1.0, 1900.0))
"""(name, lateral offset m, first stamp s) of the tiny release's sequences."""


def als_attributes(n: int, seed: int = 11) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(intensity (n,) uint16, return_number, number_of_returns (n,) uint8) of the boxes' ALS."""
    r = np.random.default_rng(seed)
    nret = r.integers(1, 4, n).astype(np.uint8)
    ret = np.minimum(r.integers(1, 4, n), nret).astype(np.uint8)
    return r.integers(0, 4096, n).astype(np.uint16), ret, nret


def write_work_plots(work: Path) -> list[str]:
    """Two small PNGs where a build's evaluation writes them (absolute paths, like the build's)."""
    from PIL import Image

    out = []
    for name in ("trajectory.png", "error_histogram.png"):
        p = work / "evaluation" / name
        p.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(np.full((8, 8, 3), 200, np.uint8)).save(p)
        out.append(str(p.resolve()))
    return out


def build_release(root: Path, seed: int = 7, version: str = "1.0.0", *, degraded: bool = False) -> Path:
    """Package the sequences, write splits and release metadata; returns the release folder.

    The accuracy figures name plots and a reference under ``root/work`` (a build's work folder),
    which the release must copy or drop, never reference. ``degraded``: loop1 has a GNSS outage over
    its images 3-5 (``quality.txt`` and ``spans.json``, as a build of a degraded drive writes them).
    """
    from agloc.release.citymap import write_city_map
    from agloc.release.package import array_reader, package_sequence, select_image_stamps
    from agloc.release.splits import write_splits
    from agloc.release.tree import write_release

    rng = np.random.default_rng(seed)
    city = tiny_city()
    als, cls = boxes_als(rng)
    inten, ret, nret = als_attributes(len(als))
    release = root / f"agloc-{version}"
    summaries = []
    for name, dy, t0 in SEQUENCES:
        full = drive(dy, t0)
        idx = select_image_stamps(full, city.processing.packaging.image_spacing_m)
        traj = Trajectory(full.stamps[idx], full.poses[idx])
        imgs = [images_for(full, rng)[i] for i in idx]
        sig = np.column_stack([np.full(len(idx), 0.05), np.full(len(idx), 0.1)])
        gnss = traj.positions + rng.normal(0, 2.0, (len(idx), 3))
        quality, spans = None, None
        if degraded and name == "loop1":
            flags = np.isin(np.arange(len(idx)), [3, 4, 5])
            quality = (flags, [["gnss_outage"] if f else [] for f in flags])
            spans = {"gnss_outage": [[float(traj.stamps[3]), float(traj.stamps[5])]]}
        summaries.append(package_sequence(release, city=city, sequence=name, lidar_poses=traj, sigmas=sig,
                                          images=imgs, als_points_enu=als, als_classification=cls,
                                          gnss_prior_enu=gnss, sample_projections=3, als_intensity=inten,
                                          als_return_number=ret, als_number_of_returns=nret, quality=quality,
                                          spans=spans))
    write_city_map(release, city, [s for s, _, _ in SEQUENCES],
                   array_reader(als, cls, intensity=inten, return_number=ret, number_of_returns=nret))
    write_splits(release, [city])
    inputs = [{"kind": "tile", "city": "testcity", "url": "https://example.org/tiles/a.laz", "sha256": "0" * 64},
              {"kind": "bag", "city": "testcity", "sequence": "loop1", "path": "a.bag", "sha256": "1" * 64},
              {"kind": "bag", "city": "testcity", "sequence": "loop3", "path": "c.bag", "sha256": "2" * 64}]
    work = root / "work" / "testcity" / "loop1"
    accuracy = {"testcity/loop1": {"position_error_m": {"mean": 0.05}, "plots": write_work_plots(work),
                                   "reference": str((root / "truth" / "loop1" / "T_map_lidar.tum").resolve())}}
    write_release(release, version=version, cities=[city], summaries=summaries, inputs=inputs, accuracy=accuracy)
    return release
