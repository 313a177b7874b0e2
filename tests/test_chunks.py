"""The odometry as chunks (agloc.frontend.chunks): the plan, the join, chunked against one chain on a street."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from _scene_frontend import Drive, SpinningLidar, make_street, offset_trajectory, scans, simulate_imu
from scipy.spatial.transform import Rotation

from agloc.build.records import OdometryChunk, RelativePose
from agloc.config import OdometryParams
from agloc.errors import AglocError
from agloc.frontend.chunks import join_chunks, plan_chunks
from agloc.frontend.odometry import OdometryResult, run_odometry
from agloc.sensors.data import LidarScan
from agloc.trajectory import Trajectory, invert_T


def _straight(length_m: float, speed: float = 5.0, t0: float = 100.0) -> Trajectory:
    t = t0 + np.arange(0.0, length_m / speed + 1e-9, 0.1)
    T = np.tile(np.eye(4), (len(t), 1, 1))
    T[:, 0, 3] = (t - t0) * speed
    return Trajectory(t, T, "lidar")


def test_plan_cuts_equal_travel_with_overlap() -> None:
    traj = _straight(1000.0)
    plan = plan_chunks(traj, 250.0, 25.0)
    assert [c.index for c in plan] == [0, 1, 2, 3]
    assert plan[0].start is None and plan[0].cut is None and plan[-1].end is None
    for prev, cur in zip(plan, plan[1:], strict=False):
        assert cur.cut == prev.end, "a chunk ends where the next one's own part begins"
        assert cur.start is not None and cur.cut is not None
        assert 5.0 * (cur.cut - cur.start) >= 25.0, "at least the overlap's travel before the cut"
        assert 5.0 * (cur.cut - cur.start) <= 25.0 + 1.0
    cuts = [c.cut for c in plan[1:]]
    assert np.allclose(np.diff([traj.stamps[0], *cuts, traj.stamps[-1]]) * 5.0, 250.0, atol=0.6)
    # unchunked: the setting 0, or a sequence shorter than 1.5 chunks
    assert plan_chunks(traj, 0.0, 25.0) == [OdometryChunk(0, None, None, None)]
    assert len(plan_chunks(_straight(300.0), 250.0, 25.0)) == 1
    assert len(plan_chunks(_straight(400.0), 250.0, 25.0)) == 2


def test_chunk_settings_are_checked() -> None:
    with pytest.raises(ValueError, match="chunk_overlap_m"):
        OdometryParams(chunk_length_m=100.0, chunk_overlap_m=150.0)
    with pytest.raises(ValueError, match="chunk_overlap_m"):
        OdometryParams(chunk_length_m=100.0, chunk_overlap_m=1.0)
    assert OdometryParams(chunk_length_m=0.0, chunk_overlap_m=1.0).chunk_length_m == 0.0


def _pose(x: float, yaw: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", yaw).as_matrix()
    T[:3, 3] = [x, 0.3 * np.sin(x / 7.0), 0.01 * x]
    return T


def _chunk_result(stamps: np.ndarray, truth: np.ndarray, frame: np.ndarray, every: int) -> OdometryResult:
    """A chunk's odometry of exact motion, in its own map frame ``frame`` (its first pose wrong)."""
    P = frame[None] @ truth
    kf = np.arange(0, len(stamps), every)
    edges = [RelativePose(k, k + 1, invert_T(P[a]) @ P[b], np.eye(6) * (k + 1.0))
             for k, (a, b) in enumerate(zip(kf[:-1], kf[1:], strict=True))]
    return OdometryResult(Trajectory(stamps[kf], P[kf], "lidar"), edges, [Path(f"c{frame[0, 3]:.1f}_{k}.npz")
                                                                           for k in range(len(kf))],
                          {}, Trajectory(stamps, P, "lidar"))


def test_join_recovers_one_chain_from_chunks_in_their_own_frames() -> None:
    t = 10.0 + 0.1 * np.arange(300)
    truth = np.array([_pose(0.5 * k, 0.004 * k) for k in range(300)])
    spans = [(0, 110), (90, 210), (195, 300)]  # overlaps of 20 and 15 scans
    frames = [_pose(0.0, 0.0), _pose(7.0, 0.4), _pose(-3.0, -1.1)]
    parts = [_chunk_result(t[a:b], truth[a:b], F, every=3) for (a, b), F in zip(spans, frames, strict=True)]
    joined, junctions = join_chunks(parts)

    assert np.all(np.diff(joined.keyframes.stamps) > 0)
    assert joined.scans is not None and np.allclose(joined.scans.stamps, t)
    # one frame (chunk 0's) for every pose: the truth moved by chunk 0's frame
    assert np.allclose(joined.scans.poses, frames[0][None] @ truth, atol=1e-9)
    assert [(e.i, e.j) for e in joined.edges] == [(k, k + 1) for k in range(len(joined.keyframes) - 1)]
    for e in joined.edges:  # every edge is the motion between its keyframes
        P = joined.keyframes.poses
        assert np.allclose(invert_T(P[e.i]) @ P[e.j], e.T_i_j, atol=1e-9)
    assert len(joined.keyframe_clouds) == len(joined.keyframes)
    assert joined.keyframe_clouds[0].name.startswith("c0.0") and joined.keyframe_clouds[-1].name.startswith("c-3.0")
    # the junctions: the last keyframe of the chain that the next chunk also registered
    assert [j.chunk for j in junctions] == [1, 2]
    assert [round(j.stamp, 6) for j in junctions] == [round(float(t[108]), 6), round(float(t[207]), 6)]
    assert junctions[0].overlap_scans == 19 and junctions[0].overlap_position_m < 1e-9

    # a single chunk is the chain itself
    alone, none = join_chunks(parts[:1])
    assert none == [] and np.allclose(alone.keyframes.poses, parts[0].keyframes.poses)


def test_join_refuses_chunks_without_overlap() -> None:
    t = 0.1 * np.arange(100)
    truth = np.array([_pose(0.5 * k, 0.0) for k in range(100)])
    parts = [_chunk_result(t[:50], truth[:50], np.eye(4), 3), _chunk_result(t[50:], truth[50:], np.eye(4), 3)]
    with pytest.raises(AglocError, match="share no keyframe scan"):
        join_chunks(parts)


# --------------------------------------------------------------------------------------------
# chunked against one chain on a ray-cast street


def _drifting(traj: Trajectory) -> Trajectory:
    """An initial trajectory whose error grows with time (an INS/GNSS guess that drifts)."""
    t = traj.stamps - traj.stamps[0]
    E = np.tile(np.eye(4), (len(t), 1, 1))
    E[:, :3, :3] = Rotation.from_euler("z", np.radians(0.4) * t[:, None]).as_matrix()
    E[:, 1, 3] = 0.3 * t
    return Trajectory(traj.stamps.copy(), traj.poses @ E, traj.frame)


def test_chunked_odometry_matches_one_chain_on_a_street(tmp_path: Path) -> None:
    """50 sweeps at 10 m/s (50 m) with the IMU from an initial guess 5 m and 3 deg off (and drifting by
    0.3 m/s and 0.4 deg/s, so each chunk starts in a frame of its own), as one chain and
    as three chunks of ~16 m with 6 m overlaps: the joined keyframes follow the truth as closely as
    the single run's, and the two runs agree within centimetres."""
    street = make_street(seed=3, grade=0.06, grade_start_m=25.0)
    drive = Drive(street, speed_m_s=10.0)
    n = 50
    T_il = np.eye(4)
    T_il[:3, 3] = [0.1, 0.2, -0.3]
    initial = _drifting(offset_trajectory(drive.trajectory(np.arange(-1.0, n / 10.0 + 1.0, 0.1)), 3.0, 4.0, 3.0))
    imu = simulate_imu(drive, -1.0, n / 10.0 + 1.0, T_il, gyro_noise=1e-3, seed=1)
    sweeps: list[LidarScan] = list(scans(street, drive, n, SpinningLidar(columns=256), seed=4))
    params = OdometryParams(keyframe_distance_m=2.0, chunk_length_m=16.0, chunk_overlap_m=6.0, num_threads=1)

    def run(chunk: OdometryChunk) -> OdometryResult:
        part = [s for s in sweeps if (chunk.start is None or s.stamp >= chunk.start)
                and (chunk.end is None or s.stamp <= chunk.end)]
        return run_odometry(part, imu=imu, T_imu_lidar=T_il, initial=initial, params=params,
                            keyframe_dir=tmp_path / f"chunk{chunk.index}")

    one = run(OdometryChunk(0, None, None, None))
    inside = (initial.stamps >= sweeps[0].stamp) & (initial.stamps <= sweeps[-1].stamp)
    plan = plan_chunks(Trajectory(initial.stamps[inside], initial.poses[inside], "lidar"), params.chunk_length_m,
                       params.chunk_overlap_m)
    assert len(plan) == 3
    joined, junctions = join_chunks([run(c) for c in plan])
    assert len(junctions) == 2 and all(j.overlap_scans >= 6 for j in junctions)

    def error(res: OdometryResult) -> tuple[float, float]:
        """Worst keyframe error against the truth, both aligned at the first keyframe (m, deg)."""
        truth = drive.trajectory(res.keyframes.stamps).poses
        E = invert_T(truth[0] @ invert_T(res.keyframes.poses[0]) @ res.keyframes.poses) @ truth
        return (float(np.linalg.norm(E[:, :3, 3], axis=1).max()),
                float(np.degrees(Rotation.from_matrix(E[:, :3, :3]).magnitude().max())))

    e_one, e_joined = error(one), error(joined)
    assert e_one[0] < 0.15 and e_one[1] < 0.3
    assert e_joined[0] < max(1.5 * e_one[0], 0.05) and e_joined[1] < max(1.5 * e_one[1], 0.1), (e_one, e_joined)
    # same span, keyframes in one chain, and the scans of both runs within centimetres of each other
    assert joined.scans is not None and one.scans is not None
    assert np.allclose(joined.scans.stamps, one.scans.stamps)
    assert np.all(np.diff(joined.keyframes.stamps) > 0)
    assert abs(len(joined.keyframes) - len(one.keyframes)) <= 2
    d = np.linalg.norm(joined.scans.poses[:, :3, 3] - one.scans.poses[:, :3, 3], axis=1)
    assert d.max() < 0.02, d.max()
    assert all(p.is_file() for p in joined.keyframe_clouds)
