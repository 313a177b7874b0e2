"""The small records the stages hand each other: an odometry chunk, a submap, a registration, a loop closure.

They travel between processes (Prefect results, Dask workers) and live on disk as JSON in the work
folder (``registration/<id>.json``, ``loops/<i>-<j>.json``, ``submaps/index.json``), so each has an
exact JSON round trip; arrays are (4, 4) and (6, 6) float64 in memory, nested lists on disk.
Frames: ``T_map_anchor`` maps the submap's anchor keyframe frame to the city ENU map frame;
``T_i_j`` maps submap j's anchor frame to submap i's. Information matrices are in GTSAM Pose3
tangent order [rot_x, rot_y, rot_z, t_x, t_y, t_z] (rad, m).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from agloc.types import JsonObject


def _mat(value: Any, shape: tuple[int, int], what: str) -> np.ndarray:
    m = np.asarray(value, dtype=np.float64)
    if m.shape != shape or not np.all(np.isfinite(m)):
        raise ValueError(f"{what}: expected a finite {shape} matrix, got shape {m.shape}")
    return m


@dataclass(eq=False)
class RelativePose:
    """A relative LiDAR pose constraint between keyframes i and j (odometry edges and loop closures).

    T_i_j: (4, 4) maps keyframe j's LiDAR frame into keyframe i's (``T_map_i^-1 @ T_map_j``).
    information: (6, 6) in GTSAM Pose3 tangent order [rot_x, rot_y, rot_z, t_x, t_y, t_z]
    (radians, metres), right perturbation ``T_i_j * Exp(xi)``.
    """

    i: int
    j: int
    T_i_j: np.ndarray
    information: np.ndarray


@dataclass(eq=False)
class SubmapRecord:
    """One submap: its id, anchor keyframe, keyframes, pose prior, points file, length, footprint."""

    id: int
    anchor: int
    keyframes: list[int]
    T_map_anchor: np.ndarray
    path: str
    length_m: float
    footprint_wkt: str

    def to_json(self) -> JsonObject:
        return {"id": int(self.id), "anchor": int(self.anchor), "keyframes": [int(k) for k in self.keyframes],
                "T_map_anchor": np.asarray(self.T_map_anchor).tolist(), "path": str(self.path),
                "length_m": float(self.length_m), "footprint_wkt": self.footprint_wkt}

    @classmethod
    def from_json(cls, d: JsonObject) -> SubmapRecord:
        return cls(int(d["id"]), int(d["anchor"]), [int(k) for k in d["keyframes"]],
                   _mat(d["T_map_anchor"], (4, 4), f"submap {d.get('id')} T_map_anchor"), str(d["path"]),
                   float(d["length_m"]), str(d["footprint_wkt"]))


@dataclass(eq=False)
class RegistrationRecord:
    """One submap's MLS->ALS registration (``agloc.frontend.registration.register_submap``): accepted or not,
    with the reason, the registered pose and its information, and the registration's diagnostics.

    submap, anchor: the submap's id and anchor keyframe (-1 until the build names them).
    T_map_anchor: (4, 4) float64, the submap's anchor frame into the city ENU map frame.
    information: (6, 6) float64, GTSAM Pose3 tangent order [rot_x, rot_y, rot_z, t_x, t_y, t_z] (rad,
    m), right perturbation; weak directions already shrunk. eigenvalues: (6,) ascending, of the
    information with rotations scaled by ``degeneracy_length_m``. rmse_m, inlier_ratio,
    structure_inlier_ratio: the fit at the finest level (all points, the non-ground ones).
    correction_m: how far the registration moved the prior. extras: further diagnostics, JSON values.
    """

    submap: int
    anchor: int
    accepted: bool
    reason: str
    T_map_anchor: np.ndarray
    information: np.ndarray
    rmse_m: float
    inlier_ratio: float
    degenerate: bool = False
    weak_directions: list[str] = field(default_factory=list)
    eigenvalues: np.ndarray = field(default_factory=lambda: np.full(6, np.nan))
    iterations: int = 0
    time_s: float = float("nan")
    structure_inlier_ratio: float = float("nan")
    correction_m: float = float("nan")
    extras: dict[str, bool | int | float | str] = field(default_factory=dict)

    def to_json(self) -> JsonObject:
        return {"eigenvalues": np.asarray(self.eigenvalues).tolist(), "iterations": int(self.iterations),
                "time_s": float(self.time_s), "structure_inlier_ratio": float(self.structure_inlier_ratio),
                "correction_m": float(self.correction_m), "extras": dict(self.extras),
                "submap": int(self.submap), "anchor": int(self.anchor),
                "accepted": bool(self.accepted), "reason": str(self.reason),
                "T_map_anchor": np.asarray(self.T_map_anchor).tolist(),
                "information": np.asarray(self.information).tolist(), "rmse_m": float(self.rmse_m),
                "inlier_ratio": float(self.inlier_ratio), "degenerate": bool(self.degenerate),
                "weak_directions": list(self.weak_directions)}

    @classmethod
    def from_json(cls, d: JsonObject) -> RegistrationRecord:
        where = f"registration of submap {d.get('submap')}"
        nan = float("nan")
        return cls(int(d["submap"]), int(d["anchor"]), bool(d["accepted"]), str(d.get("reason", "")),
                   _mat(d["T_map_anchor"], (4, 4), f"{where} T_map_anchor"),
                   _mat(d["information"], (6, 6), f"{where} information"),
                   float(d.get("rmse_m", nan)), float(d.get("inlier_ratio", nan)),
                   bool(d.get("degenerate", False)), [str(w) for w in d.get("weak_directions", [])],
                   np.asarray(d.get("eigenvalues", [nan] * 6), dtype=np.float64), int(d.get("iterations", 0)),
                   float(d.get("time_s", nan)), float(d.get("structure_inlier_ratio", nan)),
                   float(d.get("correction_m", nan)), dict(d.get("extras", {})))


@dataclass(eq=False)
class LoopRecord:
    """One loop closure between submaps i and j (``agloc.frontend.loops.register_loop``): ``T_i_j`` with its
    information, fit and verdict.

    anchor_i, anchor_j: the submaps' anchor keyframes (-1 until the build names them).
    T_i_j: (4, 4) float64, submap j's anchor frame into submap i's. information: (6, 6) float64, GTSAM
    Pose3 tangent order, right perturbation. fitness: the share of j's points with a point of i within
    the correspondence distance; rmse: point-to-plane, m. method: the hypothesis that won ("prior",
    "prior-only" or "fpfh-ransac"; "" in records written before it was kept).
    """

    i: int
    j: int
    anchor_i: int
    anchor_j: int
    T_i_j: np.ndarray
    information: np.ndarray
    fitness: float
    rmse: float
    accepted: bool
    reason: str
    method: str = ""

    def to_json(self) -> JsonObject:
        return {"i": int(self.i), "j": int(self.j), "anchor_i": int(self.anchor_i),
                "anchor_j": int(self.anchor_j), "T_i_j": np.asarray(self.T_i_j).tolist(),
                "information": np.asarray(self.information).tolist(), "fitness": float(self.fitness),
                "rmse": float(self.rmse), "accepted": bool(self.accepted), "reason": str(self.reason),
                "method": str(self.method)}

    @classmethod
    def from_json(cls, d: JsonObject) -> LoopRecord:
        where = f"loop {d.get('i')}-{d.get('j')}"
        return cls(int(d["i"]), int(d["j"]), int(d["anchor_i"]), int(d["anchor_j"]),
                   _mat(d["T_i_j"], (4, 4), f"{where} T_i_j"), _mat(d["information"], (6, 6), f"{where} information"),
                   float(d["fitness"]), float(d["rmse"]), bool(d["accepted"]), str(d.get("reason", "")),
                   str(d.get("method", "")))

    def with_verdict(self, accepted: bool, reason: str) -> LoopRecord:
        return replace(self, accepted=accepted, reason=reason)


@dataclass(frozen=True)
class OdometryChunk:
    """One chunk of a sequence's odometry (``agloc.frontend.chunks``): the LiDAR scans with header stamps in
    [start, end] (None: from the sequence's first scan / to its last), of which those before ``cut``
    are its overlap with the chunk before (None for the first chunk: no overlap). Stamps in s, the
    bag's clock."""

    index: int
    start: float | None
    cut: float | None
    end: float | None

    def to_json(self) -> JsonObject:
        return {"index": int(self.index), "start": self.start, "cut": self.cut, "end": self.end}

    @classmethod
    def from_json(cls, d: JsonObject) -> OdometryChunk:
        def stamp(v: Any) -> float | None:
            return None if v is None else float(v)

        return cls(int(d["index"]), stamp(d.get("start")), stamp(d.get("cut")), stamp(d.get("end")))
