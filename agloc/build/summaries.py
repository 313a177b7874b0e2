"""What each stage of a build reports: one frozen record per stage, from the stage to the report, the
command line, the Prefect tasks and the release; and what the build of a sequence and of a release
hand back (:class:`SequenceResult`, :class:`ReleaseResult`).

Each stage summary is also written to the work folder as JSON (``to_json``: the keys in this order, as
the files have always had them). Times are seconds of wall clock; counts are of the stage's own items.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING

from agloc.build.records import OdometryChunk
from agloc.types import JsonObject

if TYPE_CHECKING:
    from agloc.frontend.chunks import Junction
    from agloc.release.package import SequenceSummary
    from agloc.release.storage import PublishReport
    from agloc.release.tree import VerifyReport


@dataclass(frozen=True)
class IngestSummary:
    """The bag's small streams: sample counts, where the initial trajectory came from (``gnss``,
    ``inspvax`` or ``span``), the IMU's time span and the initial trajectory's length."""

    bag: str
    imu_samples: int
    gnss_fixes: int
    gnss_no_fix: int
    camera_frames: int
    initial_source: str
    duration_s: float
    length_m: float
    time_s: float

    def to_json(self) -> JsonObject:
        return asdict(self)


@dataclass(frozen=True)
class AlsSummary:
    """The corridor's ALS: tiles read, points kept, feature points made (of which façade and roof), and
    the feature regions taken from the region cache and computed (``agloc.als.region_cache``)."""

    tiles: int
    points: int
    feature_points: int
    facade_points: int
    roof_points: int
    time_s: float
    cached_regions: int = 0
    computed_regions: int = 0

    def to_json(self) -> JsonObject:
        return asdict(self)


@dataclass(frozen=True)
class ChunkFiles:
    """The files of one odometry chunk (their content keys the join's cache)."""

    keyframes: str
    scans: str
    edges: str
    clouds_index: str


@dataclass(frozen=True)
class OdometryChunkSummary:
    """One chunk's odometry: keyframes and edges made, its time, the run's statistics (``scans``,
    ``not_converged``, ``large_corrections``, ``redeskewed``, ``scans_per_s``, ...: numbers and
    strings of ``OdometryResult.stats``) and its files."""

    chunk: OdometryChunk
    keyframes: int
    edges: int
    time_s: float
    files: ChunkFiles
    stats: Mapping[str, int | float | str] = field(default_factory=dict)

    def count(self, name: str) -> int:
        """A counter of the run's statistics (0 where the run did not report it)."""
        return int(self.stats.get(name, 0))

    def to_json(self) -> JsonObject:
        return {"chunk": self.chunk.to_json(), "keyframes": self.keyframes, "edges": self.edges,
                "time_s": self.time_s, **self.stats, "files": asdict(self.files)}


@dataclass(frozen=True)
class OdometrySummary:
    """The joined odometry: keyframes, edges and scans, its chunks (each one's time, the counters summed
    over them), the odometry's critical path with a worker per chunk (the longest chunk, then the
    join), each junction, and the largest disagreement of two chunks over an overlap (None for one
    chunk)."""

    keyframes: int
    edges: int
    scans: int
    chunks: int
    time_s: float
    critical_path_s: float
    chunk_time_s: list[float]
    chunk_scans: int
    chunk_not_converged: int
    chunk_large_corrections: int
    chunk_redeskewed: int
    junctions: list[Junction]
    overlap_position_m: float | None = None
    overlap_rotation_deg: float | None = None

    def to_json(self) -> JsonObject:
        out: JsonObject = {
            "keyframes": self.keyframes, "edges": self.edges, "scans": self.scans, "chunks": self.chunks,
            "time_s": self.time_s, "critical_path_s": self.critical_path_s, "chunk_time_s": list(self.chunk_time_s),
            "chunk_scans": self.chunk_scans, "chunk_not_converged": self.chunk_not_converged,
            "chunk_large_corrections": self.chunk_large_corrections, "chunk_redeskewed": self.chunk_redeskewed,
            "junctions": [j.to_json() for j in self.junctions]}
        if self.overlap_position_m is not None:
            out["overlap_position_m"] = self.overlap_position_m
        if self.overlap_rotation_deg is not None:
            out["overlap_rotation_deg"] = self.overlap_rotation_deg
        return out


@dataclass(frozen=True)
class GraphSummary:
    """The factor graph: keyframes, aerial and loop factors used, images flagged and spans found by the
    quality check (count by kind), submaps whose registration was rejected, the Levenberg-Marquardt
    run (iterations, error before and after, time), every factor kind's count, and the a-posteriori
    variance factor applied to each factor group's covariances (``GraphParams.variance_components``;
    1 where a group fits its noise model, above 1 where its residuals say the drive was worse, e.g. a
    vibrating MEMS drive's odometry; empty when the components are off). An operator reads here why a
    drive's released sigmas are wider than its neighbours'."""

    keyframes: int
    aerial_factors: int
    loop_factors: int
    flagged_images: int
    spans: dict[str, int]
    rejected_submaps: int
    iterations: int
    initial_error: float
    final_error: float
    time_s: float
    factor_counts: dict[str, int]
    variance_factors: dict[str, float] = field(default_factory=dict)

    def to_json(self) -> JsonObject:
        return asdict(self)


@dataclass(frozen=True)
class SequenceResult:
    """What the build of one sequence hands the release: its packaged summary, its accuracy against a
    reference (the evaluation's JSON document; None without one), its timings, its tiles' ``release.json``
    input entries (``agloc.release.tree.tile_inputs``), its graph, how many submaps registered and were
    accepted, and which stages an earlier run's cache supplied (stage -> True, or "cached/items" for a
    mapped stage: ``agloc.build.stages.reused_text``)."""

    city: str
    sequence: str
    package: SequenceSummary
    accuracy: JsonObject | None
    timings: dict[str, float]
    tiles: list[JsonObject]
    graph: GraphSummary
    submaps: int
    accepted_submaps: int
    reused: dict[str, bool | str]


@dataclass(frozen=True)
class ReleaseResult:
    """What the build of a release hands back: where it is, its manifest's sha256, its verification,
    where it was published (None: not published) and every sequence's result."""

    release: str
    version: str
    manifest_sha256: str
    verify: VerifyReport
    published: PublishReport | None
    sequences: list[SequenceResult]
