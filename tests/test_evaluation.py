"""Evaluation metrics against known perturbations, release/truth readers, plots and ``agloc eval``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from agloc.bench.evaluation import (
    evaluate,
    evaluate_release_sequence,
    load_checkpoints,
    load_release_trajectory,
    plot_error_histogram,
    plot_trajectory,
    rpe,
)
from agloc.errors import AglocError, ReleaseError
from agloc.trajectory import Trajectory, make_T


def _track(n: int = 400, step: float = 1.0, seed: int = 0) -> Trajectory:
    """A smooth 2D drive with a turn, poses facing along the motion, 1 m apart."""
    rng = np.random.default_rng(seed)
    yaw = np.cumsum(np.r_[0.0, np.full(n - 1, np.radians(0.3)) + rng.normal(0, 1e-3, n - 1)])
    pos = np.cumsum(np.column_stack([np.cos(yaw), np.sin(yaw), np.zeros(n)]) * step, axis=0)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.from_euler("z", yaw[:, None]).as_matrix()
    poses[:, :3, 3] = pos
    return Trajectory(np.arange(n) * 0.1, poses)


def test_identical_trajectories_score_zero() -> None:
    ref = _track()
    m = evaluate(ref, ref, checkpoints=ref.positions[::50] + [0.0, 5.0, 2.0])
    assert m["position_error_m"]["max"] == pytest.approx(0.0, abs=1e-12)
    assert m["rotation_error_deg"]["max"] == pytest.approx(0.0, abs=1e-5)
    assert m["rpe_100m"]["translation_pct"] == pytest.approx(0.0, abs=1e-9)
    assert m["checkpoint_error_m"]["max"] == pytest.approx(0.0, abs=1e-9)


def test_constant_offset_is_absolute_not_relative() -> None:
    ref = _track()
    off = np.array([0.3, -0.4, 0.0])
    est = Trajectory(ref.stamps, make_T(np.eye(3), off) @ ref.poses)
    cps = ref.positions[::40] + [0.0, 8.0, 3.0]
    m = evaluate(est, ref, checkpoints=cps)
    for k in ("mean", "median", "max", "rmse"):
        assert m["position_error_m"][k] == pytest.approx(0.5, abs=1e-9)
    assert m["rpe_100m"]["translation_pct"] == pytest.approx(0.0, abs=1e-9)
    assert m["rpe_100m"]["n_pairs"] > 100
    # every observing scan carries the checkpoint by the same offset
    assert m["checkpoint_error_m"]["avg"] == pytest.approx(0.5, abs=1e-9)
    assert m["checkpoint_error_m"]["n_observed"] == len(cps)


def test_rotation_error_and_rpe_of_a_heading_drift() -> None:
    ref = _track()
    n = len(ref)
    # heading drifts 1 degree per 100 m about each pose's own origin
    drift = np.radians(np.arange(n) * 0.01)
    est_poses = ref.poses.copy()
    est_poses[:, :3, :3] = ref.poses[:, :3, :3] @ Rotation.from_euler("z", drift[:, None]).as_matrix()
    est = Trajectory(ref.stamps, est_poses)
    m = evaluate(est, ref)
    assert m["rotation_error_deg"]["max"] == pytest.approx((n - 1) * 0.01, rel=1e-6)
    assert m["position_error_m"]["max"] == pytest.approx(0.0, abs=1e-12)
    r = rpe(est, ref)
    assert r["rotation_deg_per_100m"] == pytest.approx(1.0, rel=0.02)


def test_checkpoint_error_averages_observing_scans_and_skips_unseen() -> None:
    ref = _track(n=200)
    # the estimate is rotated by 0.1 deg about each pose: a checkpoint 10 m to the side moves ~1.7 cm
    R = Rotation.from_euler("z", 0.1, degrees=True).as_matrix()
    est = Trajectory(ref.stamps, ref.poses @ make_T(R, np.zeros(3)))
    side = ref.poses[100, :3, :3] @ np.array([0.0, 10.0, 0.0])
    cps = np.vstack([ref.positions[100] + side, [1e4, 1e4, 0.0]])
    m = evaluate(est, ref, checkpoints=cps, observe_radius_m=15.0)
    cp = m["checkpoint_error_m"]
    assert cp["n_observed"] == 1 and cp["n_total"] == 2
    assert cp["avg"] == pytest.approx(10.0 * np.radians(0.1), rel=0.05)


def test_mismatched_stamps_are_rejected() -> None:
    ref = _track()
    with pytest.raises(AglocError, match="interpolate"):
        evaluate(Trajectory(ref.stamps[:-1], ref.poses[:-1]), ref)
    with pytest.raises(AglocError, match="stamps differ"):
        evaluate(Trajectory(ref.stamps + 0.05, ref.poses), ref)


def _write_release(seq_dir: Path, traj: Trajectory) -> None:
    seq_dir.mkdir(parents=True)
    np.savetxt(seq_dir / "poses.txt", traj.poses.reshape(-1, 16), fmt="%.9f")
    np.savetxt(seq_dir / "times.txt", traj.stamps, fmt="%.9f")


def test_release_and_checkpoint_readers(tmp_path: Path) -> None:
    ref = _track(n=50)
    _write_release(tmp_path / "seq", ref)
    back = load_release_trajectory(tmp_path / "seq")
    np.testing.assert_allclose(back.poses, ref.poses, atol=1e-8)
    (tmp_path / "seq" / "times.txt").write_text("0.0\n0.1\n")
    with pytest.raises(ReleaseError, match="must match"):
        load_release_trajectory(tmp_path / "seq")
    with pytest.raises(ReleaseError, match="missing"):
        load_release_trajectory(tmp_path / "nothing")
    cp = tmp_path / "checkpoints.csv"
    cp.write_text("id,kind,x,y,z\nc1,roof_corner,1.0,2.0,3.0\nc2,pole,4,5,6\n")
    ids, kinds, xyz = load_checkpoints(cp)
    assert ids == ["c1", "c2"] and kinds == ["roof_corner", "pole"]
    np.testing.assert_allclose(xyz, [[1, 2, 3], [4, 5, 6]])
    cp.write_text("id,kind,x,y,z\nc1,pole,1.0,oops,3.0\n")
    with pytest.raises(AglocError, match="checkpoints.csv:2"):
        load_checkpoints(cp)


def test_plots_are_written(tmp_path: Path) -> None:
    ref = _track(n=120)
    est = Trajectory(ref.stamps, make_T(np.eye(3), np.array([0.1, 0.0, 0.0])) @ ref.poses)
    before = Trajectory(ref.stamps, make_T(np.eye(3), np.array([2.0, 1.0, 0.0])) @ ref.poses)
    plot_trajectory(before, est, ref, tmp_path / "p" / "traj.png")
    plot_error_histogram(est, ref, tmp_path / "p" / "hist.png", before=before)
    for f in ("traj.png", "hist.png"):
        data = (tmp_path / "p" / f).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
    assert sorted(p.name for p in (tmp_path / "p").iterdir()) == ["hist.png", "traj.png"]


def test_cli_eval_prints_table_and_writes_json_and_plots(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from agloc.cli import app

    truth_dense = _track(n=600)  # 10 Hz truth
    img = np.arange(5, 590, 3) * 0.1 + 0.03  # image stamps between truth samples
    ref = truth_dense.interpolate(img)
    est = Trajectory(img, make_T(np.eye(3), np.array([0.0, 0.02, 0.0])) @ ref.poses)
    _write_release(tmp_path / "release" / "seq01", est)
    (tmp_path / "truth" / "seq01").mkdir(parents=True)
    truth_dense.save_tum(tmp_path / "truth" / "seq01" / "T_map_lidar.tum")
    (tmp_path / "truth" / "checkpoints.csv").write_text(
        "id,kind,x,y,z\n" + "".join(f"c{i},roof_corner,{p[0]:.4f},{p[1] + 6:.4f},{p[2] + 4:.4f}\n"
                                    for i, p in enumerate(truth_dense.positions[::100])))
    out = tmp_path / "metrics.json"
    res = CliRunner().invoke(app, ["eval", str(tmp_path / "release" / "seq01"), "--truth", str(tmp_path / "truth"),
                                   "--json", str(out), "--plots", str(tmp_path / "plots")])
    assert res.exit_code == 0, res.output
    assert "position_error_m" in res.output and "checkpoint_error_m" in res.output
    m = json.loads(out.read_text())
    assert m["sequence"] == "seq01"
    assert m["position_error_m"]["mean"] == pytest.approx(0.02, abs=1e-4)
    assert m["checkpoint_error_m"]["avg"] == pytest.approx(0.02, abs=1e-4)
    assert set(m["rpe_100m"]) == {"translation_pct", "rotation_deg_per_100m", "n_pairs"}
    assert (tmp_path / "plots" / "trajectory.png").is_file()
    assert (tmp_path / "plots" / "error_histogram.png").is_file()
    # a sequence without truth is one error line and exit code 1
    _write_release(tmp_path / "release" / "seq02", est)
    res = CliRunner().invoke(app, ["eval", str(tmp_path / "release" / "seq02"), "--truth", str(tmp_path / "truth")])
    assert res.exit_code == 1
    assert "T_map_lidar.tum" in res.output


def test_reference_at_images_uses_the_camera_truth_and_the_als_offset(tmp_path: Path) -> None:
    """At image stamps the reference is the camera truth (its pose at capture time, keyed by header
    stamp) moved into the LiDAR frame, shifted by the ALS offset; elsewhere T_map_lidar is
    interpolated, also shifted."""
    import yaml

    from agloc.bench.evaluation import als_offset, reference_at
    from agloc.trajectory import invert_T

    truth = tmp_path / "truth"
    (truth / "s").mkdir(parents=True)
    lidar = _track(50)
    lidar = Trajectory(1000.0 + np.arange(50) * 0.1, lidar.poses)
    lidar.save_tum(truth / "s" / "T_map_lidar.tum")
    T_cam_lidar = make_T(Rotation.from_euler("xyz", [90, 0, 90], degrees=True).as_matrix(), np.array([0.1, 0, 0]))
    # frames captured 0.02 s after their header stamps: the camera truth holds the capture poses
    stamps = 1000.0 + np.arange(2, 40) * 0.1 + 0.03
    cam = lidar.interpolate(stamps + 0.02).transformed(invert_T(T_cam_lidar), "camera")
    Trajectory(stamps, cam.poses, "camera").save_tum(truth / "s" / "T_map_camera.tum")
    (truth / "extrinsics.yaml").write_text(yaml.safe_dump({"T_cam_lidar": T_cam_lidar.tolist()}))
    off = [1.5, -1.0, 0.25]
    (truth / "als.yaml").write_text(yaml.safe_dump({"als_offset_enu_m": off}))
    np.testing.assert_allclose(als_offset(truth), off)
    ref = reference_at(truth, "s", stamps[::3])
    want = lidar.interpolate(stamps[::3] + 0.02).poses
    np.testing.assert_allclose(ref.poses[:, :3, :3], want[:, :3, :3], atol=1e-6)
    np.testing.assert_allclose(ref.positions, want[:, :3, 3] + off, atol=1e-5)
    np.testing.assert_allclose(ref.stamps, stamps[::3])
    other = reference_at(truth, "s", np.array([1001.0, 1002.05]))  # not camera frames
    np.testing.assert_allclose(other.positions, lidar.interpolate(np.array([1001.0, 1002.05])).positions + off,
                               atol=1e-5)
    (truth / "als.yaml").write_text(yaml.safe_dump({"als_offset_enu_m": [1.0, 2.0]}))
    with pytest.raises(AglocError, match="three finite numbers"):
        als_offset(truth)


def test_reference_between_sweeps_comes_from_the_dense_body_truth(tmp_path: Path) -> None:
    """Keyframe and scan stamps (the ablation's) take the reference from T_map_imu.tum (the simulator's
    dense motion) through T_imu_lidar, shifted by the ALS offset: the 10 Hz T_map_lidar.tum, interpolated
    between sweeps, cuts the turn's chords (3 mm here; up to 0.2 deg where the yaw rate changes). Without the dense truth (a survey's
    reference folder) T_map_lidar.tum is interpolated, and stamps outside the reference are named."""
    import yaml

    from agloc.bench.evaluation import reference_lidar

    truth = tmp_path / "truth"
    (truth / "s").mkdir(parents=True)
    t = 1000.0 + np.arange(0, 4001) * 0.0025  # 400 Hz, a 10 s turn of 10 m radius at 5 m/s
    yaw = 0.5 * (t - 1000.0)
    R = Rotation.from_euler("z", yaw[:, None]).as_matrix()
    body = np.stack([make_T(R[k], np.array([10 * np.sin(yaw[k]), 10 * (1 - np.cos(yaw[k])), 0.0]))
                     for k in range(len(t))])
    T_imu_lidar = make_T(Rotation.from_euler("xyz", [0.3, -0.4, 1.2], degrees=True).as_matrix(), np.array([0.1, 0, 1.0]))
    Trajectory(t, body, "imu").save_tum(truth / "s" / "T_map_imu.tum")
    Trajectory(t[::40], body[::40] @ T_imu_lidar, "lidar").save_tum(truth / "s" / "T_map_lidar.tum")
    off = [1.5, -1.0, 0.25]
    (truth / "als.yaml").write_text(yaml.safe_dump({"als_offset_enu_m": off}))
    q = 1000.0 + np.arange(3, 90) * 0.1 + 0.05  # between the sweeps' stamps
    want = Trajectory(t, body, "imu").interpolate(q).poses @ T_imu_lidar
    sparse = reference_lidar(truth, "s", q)  # no extrinsics yet: the 10 Hz file
    (truth / "extrinsics.yaml").write_text(yaml.safe_dump({"T_imu_lidar": T_imu_lidar.tolist()}))
    ref = reference_lidar(truth, "s", q)
    np.testing.assert_allclose(ref.positions, want[:, :3, 3] + off, atol=1e-4)
    np.testing.assert_allclose(ref.poses[:, :3, :3], want[:, :3, :3], atol=1e-6)
    # the sweep-rate file alone is off between sweeps by more than the errors measured
    d_sparse = np.linalg.norm(sparse.positions - (want[:, :3, 3] + off), axis=1)
    assert d_sparse.max() > 2e-3, d_sparse.max()
    with pytest.raises(AglocError, match="T_map_imu.tum: the reference spans"):
        reference_lidar(truth, "s", np.array([999.0]))


def test_an_initial_trajectory_shorter_than_the_images_still_plots(tmp_path: Path) -> None:
    """A span file or INS log that starts after the first image (a later drive of the benchmark city
    did: its 1 Hz span file began 0.37 s after the first frame) is plotted where it has poses; the
    evaluation used to fail on 'interpolation stamps ... leave the trajectory span'."""
    truth_dense = _track(n=600)
    img = np.arange(5, 590, 3) * 0.1 + 0.03
    ref = truth_dense.interpolate(img)
    est = Trajectory(img, make_T(np.eye(3), np.array([0.0, 0.02, 0.0])) @ ref.poses)
    _write_release(tmp_path / "release" / "seq01", est)
    (tmp_path / "truth" / "seq01").mkdir(parents=True)
    truth_dense.save_tum(tmp_path / "truth" / "seq01" / "T_map_lidar.tum")
    late = truth_dense.interpolate(np.arange(10, 590) * 0.1)  # starts after the first image (0.53 s)
    m = evaluate_release_sequence(tmp_path / "release" / "seq01", tmp_path / "truth", plots_dir=tmp_path / "plots",
                                  before=late)
    assert m["position_error_m"]["mean"] == pytest.approx(0.02, abs=1e-4)
    assert (tmp_path / "plots" / "error_histogram.png").stat().st_size > 5000
