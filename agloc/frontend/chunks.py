"""A sequence's odometry as chunks: planned along the initial trajectory, run apart, joined at keyframes.

Scan-to-map odometry is a serial chain (each sweep registers to the map of the sweeps before it), so
one long sequence is one long task. Cut into chunks, each chunk is an independent odometry run (its
own local map, started from the initial INS/GNSS pose at its first scan like a whole sequence is),
so chunks run on as many workers as there are and a killed build keeps the chunks that finished.

Plan (:func:`plan_chunks`): ``N = round(travel / chunk_length_m)`` chunks of equal travel along the
initial trajectory; chunk k >= 1 starts ``chunk_overlap_m`` of travel before its cut, chunk k - 1
ends at that cut, so the scans between chunk k's start and its cut are registered by both.

Join (:func:`join_chunks`): the junction of chunks k - 1 and k is the last keyframe ``a`` of the
joined chain so far whose scan chunk k also registered (normally chunk k - 1's last keyframe, about
``chunk_overlap_m`` into chunk k's run, so chunk k's local map is built by then). Chunk k's poses
are moved into the joined frame by the rigid ``T_align = P_a @ Q_a^-1`` (P: the chain's pose of
that scan, Q: chunk k's pose of the same scan); the chain keeps its keyframes up to ``a`` and takes
chunk k's keyframes after ``a``; the edge between ``a`` and chunk k's first keyframe ``b`` after it
is chunk k's own motion ``Q_a^-1 @ Q_b`` with the information of chunk k's edge into ``b``. So the
joined result is one chain of keyframes with strictly increasing stamps, consecutive edges and one
frame (chunk 0's, the initial trajectory's at the first scan), exactly what a single run gives:
submaps, registration, loops, the graph and packaging read it unchanged. The overlap scans' poses
in both chunks, relative to the junction, say how far the two runs agree (``overlap_*`` in the
summary): the warm-up of chunk k's local map.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from agloc.build.records import OdometryChunk, RelativePose
from agloc.errors import AglocError
from agloc.frontend.odometry import OdometryResult
from agloc.trajectory import Trajectory, invert_T
from agloc.types import JsonObject

_STAMP_MATCH_S = 1e-6
"""Two chunks' poses are of the same scan when their (mid-sweep) stamps agree this closely."""


def plan_chunks(initial: Trajectory, chunk_length_m: float, overlap_m: float) -> list[OdometryChunk]:
    """The chunks of a sequence from its initial trajectory ``T_map_lidar`` (stamps in the bag's clock).

    ``chunk_length_m`` <= 0, or a sequence shorter than 1.5 chunks, gives one chunk over everything
    (the unchunked odometry). Cuts are placed at equal travel; chunk k >= 1 starts ``overlap_m`` of
    travel before its cut (at a stamp of the initial trajectory at or before that point).
    """
    stamps = np.asarray(initial.stamps, dtype=np.float64)
    if chunk_length_m <= 0 or len(stamps) < 2:
        return [OdometryChunk(0, None, None, None)]
    steps = np.linalg.norm(np.diff(initial.poses[:, :3, 3], axis=0), axis=1)
    travel = np.concatenate([[0.0], np.cumsum(steps)])
    n = max(1, int(round(float(travel[-1]) / chunk_length_m)))
    if n == 1:
        return [OdometryChunk(0, None, None, None)]
    cut_d = travel[-1] * np.arange(1, n) / n
    cuts = stamps[np.searchsorted(travel, cut_d, side="left")]
    starts = stamps[np.maximum(np.searchsorted(travel, cut_d - overlap_m, side="left") - 1, 0)]
    out = [OdometryChunk(0, None, None, float(cuts[0]))]
    for k in range(1, n):
        out.append(OdometryChunk(k, float(starts[k - 1]), float(cuts[k - 1]),
                                 float(cuts[k]) if k < n - 1 else None))
    return out


@dataclass
class Junction:
    """Where chunk ``chunk`` joined the chain: at keyframe ``keyframe`` (joined index, stamp ``stamp``),
    with ``overlap_scans`` scans registered by both runs, which differ by at most
    ``overlap_position_m`` / ``overlap_rotation_deg`` relative to the junction scan."""

    chunk: int
    keyframe: int
    stamp: float
    overlap_scans: int
    overlap_position_m: float
    overlap_rotation_deg: float

    def to_json(self) -> JsonObject:
        return {"chunk": self.chunk, "keyframe": self.keyframe, "stamp": self.stamp,
                "overlap_scans": self.overlap_scans, "overlap_position_m": self.overlap_position_m,
                "overlap_rotation_deg": self.overlap_rotation_deg}


def _matches(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Indices (ia, ib) of the stamps of sorted ``a`` that ``b`` (sorted) also has."""
    j = np.clip(np.searchsorted(b, a), 0, max(len(b) - 1, 0))
    jl = np.clip(j - 1, 0, max(len(b) - 1, 0))
    best = np.where(np.abs(b[jl] - a) < np.abs(b[j] - a), jl, j)
    ok = np.abs(b[best] - a) <= _STAMP_MATCH_S if len(b) else np.zeros(len(a), bool)
    return np.flatnonzero(ok), best[ok]


def join_chunks(parts: list[OdometryResult]) -> tuple[OdometryResult, list[Junction]]:
    """One odometry result (the frame of ``parts[0]``) from chunk results in order (see the module
    docstring). Each part needs its scan poses (``scans``). Raises AglocError when two consecutive
    chunks share no keyframe scan (their overlap is empty: a LiDAR gap at the cut, or an overlap
    shorter than a keyframe distance) or a chunk has no keyframe after the junction."""
    if not parts:
        raise AglocError("odometry: no chunks to join")
    first = parts[0]
    kf_t, kf_T = list(first.keyframes.stamps), list(first.keyframes.poses)
    edges = list(first.edges)
    clouds = list(first.keyframe_clouds)
    if len(parts) > 1 and first.scans is None:
        raise AglocError("odometry chunk 0 has no scan poses (scans.tum); run its odometry again")
    sc_t = list(first.scans.stamps) if first.scans is not None else []
    sc_T = list(first.scans.poses) if first.scans is not None else []
    junctions: list[Junction] = []
    for k, cur in enumerate(parts[1:], start=1):
        if cur.scans is None or len(cur.keyframes) < 2:
            raise AglocError(f"odometry chunk {k} has {len(cur.keyframes)} keyframes and "
                             f"{'no' if cur.scans is None else 'its'} scan poses; it needs at least two keyframes "
                             "and its scans.tum to be joined (a longer odometry.chunk_length_m, or 0 for one chain)")
        q_t, q_T = np.asarray(cur.scans.stamps), np.asarray(cur.scans.poses)
        ia, iq = _matches(np.asarray(kf_t), q_t)
        if len(ia) == 0:
            raise AglocError(f"odometry chunks {k - 1} and {k} share no keyframe scan (the overlap before "
                             f"{cur.scans.stamps[0]:.3f} s is empty: a LiDAR gap at the cut?); raise "
                             "processing.odometry.chunk_overlap_m or set chunk_length_m: 0")
        a, qa = int(ia[-1]), int(iq[-1])
        t_a = float(kf_t[a])
        later = np.flatnonzero(cur.keyframes.stamps > t_a + _STAMP_MATCH_S)
        if len(later) == 0:
            raise AglocError(f"odometry chunk {k} has no keyframe after its junction at {t_a:.3f} s; "
                             "raise processing.odometry.chunk_length_m")
        m = int(later[0])
        P_a, Q_a = np.asarray(kf_T[a]), q_T[qa]
        T_align = P_a @ invert_T(Q_a)
        # agreement over the overlap: both runs' scan poses relative to the junction scan
        js, jq = _matches(np.asarray(sc_t), q_t)
        keep = np.asarray(sc_t)[js] <= t_a + _STAMP_MATCH_S if len(js) else np.zeros(0, bool)
        js, jq = js[keep], jq[keep]
        dp, dr = 0.0, 0.0
        if len(js):
            A = invert_T(P_a)[None] @ np.asarray(sc_T)[js]
            B = invert_T(Q_a)[None] @ q_T[jq]
            D = np.linalg.inv(A) @ B
            dp = float(np.linalg.norm(D[:, :3, 3], axis=1).max())
            dr = float(np.degrees(Rotation.from_matrix(D[:, :3, :3]).magnitude().max()))
        junctions.append(Junction(k, a, t_a, int(len(js)), dp, dr))

        # the chain up to the junction keyframe, then chunk k after it
        n_scans = int(np.searchsorted(np.asarray(sc_t), t_a + _STAMP_MATCH_S))
        del kf_t[a + 1:], kf_T[a + 1:], sc_t[n_scans:], sc_T[n_scans:]
        edges = [e for e in edges if e.j <= a]
        clouds = clouds[:a + 1] if clouds else clouds
        into_m = [e for e in cur.edges if e.j == m]
        info = into_m[0].information if into_m else cur.edges[0].information
        edges.append(RelativePose(a, a + 1, invert_T(Q_a) @ cur.keyframes.poses[m], np.asarray(info)))
        shift = a + 1 - m
        edges += [RelativePose(e.i + shift, e.j + shift, e.T_i_j, e.information) for e in cur.edges if e.i >= m]
        kf_t += list(cur.keyframes.stamps[m:])
        kf_T += list(T_align[None] @ cur.keyframes.poses[m:])
        if cur.keyframe_clouds:
            clouds += list(cur.keyframe_clouds[m:])
        after = q_t > t_a + _STAMP_MATCH_S
        sc_t += list(q_t[after])
        sc_T += list(T_align[None] @ q_T[after])

    stats: dict[str, int] = {"chunks": len(parts), "keyframes": len(kf_t)}
    scans = Trajectory(np.asarray(sc_t), np.asarray(sc_T).reshape(-1, 4, 4), "lidar") if sc_t else None
    joined = OdometryResult(Trajectory(np.asarray(kf_t), np.asarray(kf_T).reshape(-1, 4, 4), "lidar"), edges,
                            clouds, stats, scans)
    return joined, junctions
