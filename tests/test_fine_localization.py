"""Fine-localization scoring: both RRE definitions, registration recall, the sweep, the wrong-frame
check, the protocol's window queries and the written outputs (the tiny release's test split)."""

from __future__ import annotations

import csv
import io
import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from agloc.bench import fine_localization as fl
from agloc.cli import app
from agloc.errors import ReleaseError
from agloc.io import release_files as rf
from agloc.trajectory import make_T


def _random_poses(rng: np.random.Generator, n: int) -> np.ndarray:
    R = Rotation.random(n, random_state=rng).as_matrix()
    return np.asarray([make_T(r, rng.uniform(-50, 50, 3)) for r in R])


# ----------------------------------------------------------------------------------------------
# Errors, recall and sweep


def test_the_euler_sum_exceeds_the_geodesic_angle_off_axis():
    """About one axis both RREs are the angle; about a diagonal the Euler sum is larger (up to √3)."""
    T = make_T(np.eye(3), np.zeros(3))
    one = make_T(Rotation.from_euler("y", 3.0, degrees=True).as_matrix(), np.zeros(3))
    assert fl.pose_errors(T, one)[0] == pytest.approx(3.0) and fl.geodesic_rre(T, one) == pytest.approx(3.0)
    diag = make_T(Rotation.from_rotvec(np.deg2rad(3.0) * np.ones(3) / np.sqrt(3)).as_matrix(), np.zeros(3))
    rre, _ = fl.pose_errors(T, diag)
    assert fl.geodesic_rre(T, diag) == pytest.approx(3.0)
    assert rre == pytest.approx(3.0 * np.sqrt(3), rel=1e-2)  # each Euler angle about 3/√3 deg


def test_geodesic_rre_is_invariant_to_a_common_frame_change():
    rng = np.random.default_rng(3)
    G, E = _random_poses(rng, 5), _random_poses(rng, 5)
    A = _random_poses(rng, 1)[0]
    for g, e in zip(G, E, strict=True):
        assert fl.geodesic_rre(A @ g, A @ e) == pytest.approx(fl.geodesic_rre(g, e), abs=1e-9)
        assert fl.geodesic_rre(g, e) == pytest.approx(fl.geodesic_rre(e, g), abs=1e-9)


def test_registration_recall_is_strict_and_needs_both_thresholds():
    rre = np.array([1.0, 4.9, 5.0, 1.0, 9.0])
    rte = np.array([0.5, 1.9, 0.5, 2.0, 0.1])
    assert fl.registration_recall(rre, rte) == pytest.approx(2 / 5)  # 2 m / 5 deg, both strict
    assert fl.registration_recall(rre, rte, rre_max_deg=10.0, rte_max_m=2.5) == 1.0
    assert np.isnan(fl.registration_recall(np.zeros(0), np.zeros(0)))


def test_the_sweep_rises_to_the_share_under_both_and_keeps_the_ratio():
    rng = np.random.default_rng(5)
    rte = rng.uniform(0, 12, 200)
    rre = rng.uniform(0, 30, 200)
    geo = rre / 1.3
    rows = fl.threshold_sweep(rre, geo, rte)
    rec = np.array([r["recall"] for r in rows])
    assert rec[0] == 0.0 and np.all(np.diff(rec) >= 0)
    assert all(r["recall"] <= min(r["rte_only"], r["rre_only"]) for r in rows)
    assert all(r["recall"] <= r["recall_geodesic"] for r in rows)  # geodesic RRE is the smaller here
    at = next(r for r in rows if r["rte_threshold_m"] == 2.0)
    assert at["rre_threshold_deg"] == pytest.approx(5.0)
    assert at["recall"] == pytest.approx(fl.registration_recall(rre, rte))


# ----------------------------------------------------------------------------------------------
# Wrong frame


def test_frame_check_flags_camera_poses_scored_as_lidar_and_nothing_else():
    rng = np.random.default_rng(9)
    X = make_T(np.array([[0.0, -1, 0], [0, 0, -1], [1, 0, 0]]), np.array([0.1, -0.3, -0.2]))  # T_cam_lidar
    G = _random_poses(rng, 30)  # true T_map_lidar
    noise = [make_T(Rotation.from_rotvec(rng.normal(0, 0.01, 3)).as_matrix(), rng.normal(0, 0.3, 3))
             for _ in G]
    cam = np.asarray([n @ g @ np.linalg.inv(X) for n, g in zip(noise, G, strict=True)])  # T_map_cam, noisy
    chk = fl.frame_check(G, cam, X)
    assert chk["suspect"] and chk["direction"] == "times_T_cam_lidar"
    assert chk["median_rre_geodesic_deg"] > 80 and "--frame camera" in chk["message"]
    # the other way round: LiDAR poses scored as camera poses
    chk = fl.frame_check(G @ np.linalg.inv(X), np.asarray([n @ g for n, g in zip(noise, G, strict=True)]), X,
                         frame="camera")
    assert chk["suspect"] and chk["direction"] == "times_T_lidar_cam" and "--frame lidar" in chk["message"]
    # right frame, noisy or wildly wrong: never flagged
    assert not fl.frame_check(G, np.asarray([n @ g for n, g in zip(noise, G, strict=True)]), X)["suspect"]
    assert not fl.frame_check(G, _random_poses(rng, 30), X)["suspect"]
    # an offset without rotation is judged by the position alone
    lever = make_T(np.eye(3), np.array([0.0, 1.5, -2.0]))
    near = np.asarray([make_T(np.eye(3), rng.normal(0, 0.2, 3)) @ g for g in G])
    assert fl.frame_check(G, near @ np.linalg.inv(lever), lever)["suspect"]
    assert not fl.frame_check(G, near, lever)["suspect"]


# ----------------------------------------------------------------------------------------------
# On the tiny release


def _test_keys(release):
    return [k for k, _ in rf.read_key_lists(release / "splits" / "test" / "images.txt")]


def _write(path, poses: dict[str, np.ndarray]):
    path.write_text("".join(k + " " + " ".join(f"{v:.12f}" for v in T.reshape(16)) + "\n" for k, T in poses.items()))
    return path


def _truth(release, frame="lidar"):
    out = {}
    for s in ("loop1", "loop2", "loop3"):
        seq = release / "testcity" / s
        P = rf.read_poses(seq / "poses.txt")
        if frame == "camera":
            P = P @ np.linalg.inv(rf.read_calibration(seq / "calib").T_cam_lidar)
        for r, T in zip(rf.read_patch_index(seq / "patch_index.txt"), P, strict=True):
            out[f"testcity/{s}/{r.image[:-4]}"] = T
    return out


def test_camera_poses_submitted_as_lidar_poses_are_warned_about(release, tmp_path):
    cam = _truth(release, "camera")
    sub = _write(tmp_path / "cam.txt", {k: cam[k] for k in _test_keys(release)})
    res = fl.score_fine(release, sub)
    assert res["overall"]["rre_geodesic_deg"]["mean"] > 80
    assert res["frame_check"]["suspect"] and len(res["warnings"]) == 1 and "T_map_cam" in res["warnings"][0]
    out = CliRunner().invoke(app, ["bench", "fine", "--release", str(release), "--poses", str(sub)])
    assert out.exit_code == 0 and "warning: the poses sit a constant T_cam_lidar away" in out.output, out.output
    assert not fl.score_fine(release, sub, frame="camera")["warnings"]


def test_protocol_windows_are_recognised_and_scored_without_allow_partial(release, tmp_path):
    """One window per drive's run of test images (8 images, 14 m: one query in the middle); a file
    of exactly those queries is scored over them, not refused as 3 of 24 images."""
    proto = fl.WindowProtocol(spacing_m=100.0, radius_m=15.0, max_images=15)
    seqs = fl.split_sequences(release, "test")
    assert [s.path for s in seqs] == ["testcity/loop1", "testcity/loop2", "testcity/loop3"]
    queries = []
    for s in seqs:
        wins = fl.protocol_windows(s, proto)
        assert len(wins) == 1
        q, members = wins[0]
        assert s.members[members].all() and q in members and len(members) == 8
        queries.append(f"{s.path}/{s.stems[q]}")
    gt = _truth(release)
    sub = _write(tmp_path / "win.txt", {k: gt[k] @ make_T(np.eye(3), np.array([0.5, 0, 0])) for k in queries})
    res = fl.score_fine(release, sub)
    assert res["queries"] == "windows" and not res["partial"] and res["coverage"]["expected"] == 3
    assert res["overall"]["rte_m"]["mean"] == pytest.approx(0.5) and res["overall"]["recall"] == 1.0
    assert res["protocol"]["spacing_m"] == 100.0
    with pytest.raises(ReleaseError, match="3 of 24 images submitted"):
        fl.score_fine(release, sub, queries="images")
    other = _write(tmp_path / "other.txt", {k: gt[k] for k in _test_keys(release)[:1]})
    with pytest.raises(ReleaseError, match="1 of 24 images submitted"):  # not the windows: scored as images
        fl.score_fine(release, other)


def test_outputs_per_image_csv_sweep_and_curve(release, tmp_path):
    gt = _truth(release)
    keys = _test_keys(release)
    rng = np.random.default_rng(2)
    est = {k: gt[k] @ make_T(Rotation.from_rotvec(rng.normal(0, 0.05, 3)).as_matrix(), rng.normal(0, 1.5, 3))
           for k in keys}
    sub = _write(tmp_path / "noisy.txt", est)
    out = CliRunner().invoke(app, ["bench", "fine", "--release", str(release), "--poses", str(sub),
                                   "--out-dir", str(tmp_path / "res"), "--rte-threshold-m", "1.5",
                                   "--rre-definition", "geodesic"])
    assert out.exit_code == 0, out.output
    assert "recall: RTE < 1.5 m and geodesic RRE < 5 deg" in out.output
    res = json.loads((tmp_path / "res" / "fine.json").read_text())
    rows = list(csv.DictReader(io.StringIO((tmp_path / "res" / "fine_images.csv").read_text())))
    assert [r["key"] for r in rows] == sorted(keys)
    for r in rows:
        rre, rte = fl.pose_errors(gt[r["key"]], est[r["key"]])
        assert float(r["rre_euler_deg"]) == pytest.approx(rre, abs=1e-5)
        assert float(r["rte_m"]) == pytest.approx(rte, abs=1e-5)
        assert float(r["rre_geodesic_deg"]) == pytest.approx(fl.geodesic_rre(gt[r["key"]], est[r["key"]]), abs=1e-5)
        assert r["success"] == str(int(rte < 1.5 and float(r["rre_geodesic_deg"]) < 5.0))
    assert res["overall"]["recall"] == pytest.approx(np.mean([r["success"] == "1" for r in rows]))
    sweep = list(csv.DictReader(io.StringIO((tmp_path / "res" / "fine_sweep.csv").read_text())))
    assert len(sweep) == len(fl.SWEEP_RTE_M) and float(sweep[-1]["rte_threshold_m"]) == 10.0
    md = (tmp_path / "res" / "fine.md").read_text()
    assert "| overall | 24/24 |" in md and "geodesic RRE < 5°" in md
    pytest.importorskip("matplotlib")
    png = (tmp_path / "res" / "fine_sweep.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
