"""Where a build keeps its intermediate files: one layout that owns every path.

Every stage reads and writes only paths named here, so the stage graph (``agloc.build.stages``) can
say which files each stage reads, and a cache key can be the content of exactly those files.
A new stage adds its files here, never a path literal of its own.

Work folder of one build (``work_root``)::

    cache/tiles/            downloaded ALS tiles, keyed by URL and checksum (shared by every sequence)
    cache/als-regions/      ALS features of streaming regions, keyed by content (agloc.als.region_cache)
    logs/                   command-line build logs
    prefect-results/        Prefect's persisted task results (resume)
    <city>/<sequence>/      one sequence: the folders below

Work folder of one sequence::

    .generation             id of this folder's life (a deleted folder starts a new one)
    ingest/     imu.npz gnss.npz camera_stamps.npz initial_lidar.tum summary.json
    als/        points/ features/ (cell stores, agloc.als.cells: index.npz + one .bin a column) summary.json
    odometry/   keyframes.tum scans.tum edges.npz clouds.json summary.json   (the chunks joined)
                chunks/<k>/ keyframes.tum scans.tum edges.npz clouds/*.npz clouds.json summary.json
    submaps/    <sha256>.npz index.json
    registration/<submap id>.json
    loops/      <i>-<j>.json
    graph/      lidar.tum scans.tum lidar_at_camera.tum sigmas.npz summary.json ablation.json
    package/    <city>/<sequence>/ (the released tree of the sequence, copied into each release) summary.json
    evaluation/ accuracy.json trajectory.png error_histogram.png
    timings.json
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class WorkRoot:
    """The folders a build shares between its sequences."""

    root: Path

    @property
    def tile_cache(self) -> Path:
        return self.root / "cache" / "tiles"

    @property
    def als_region_cache(self) -> Path:
        """ALS feature regions by content key (:mod:`agloc.als.region_cache`), shared by every sequence."""
        return self.root / "cache" / "als-regions"

    @property
    def logs(self) -> Path:
        return self.root / "logs"

    @property
    def prefect_results(self) -> Path:
        return self.root / "prefect-results"

    def sequence(self, city: str, sequence: str) -> WorkLayout:
        return WorkLayout(self.root / city / sequence)


@dataclass(frozen=True)
class WorkLayout:
    """Every intermediate file of one sequence, by name (see the module docstring for the tree)."""

    root: Path

    # -- bookkeeping
    @property
    def generation(self) -> Path:
        return self.root / ".generation"

    @property
    def timings(self) -> Path:
        return self.root / "timings.json"

    # -- ingest
    @property
    def ingest(self) -> Path:
        return self.root / "ingest"

    @property
    def imu(self) -> Path:
        return self.ingest / "imu.npz"

    @property
    def gnss(self) -> Path:
        return self.ingest / "gnss.npz"

    @property
    def camera_stamps(self) -> Path:
        return self.ingest / "camera_stamps.npz"

    @property
    def initial(self) -> Path:
        """The initial LiDAR trajectory (INS or GNSS), TUM."""
        return self.ingest / "initial_lidar.tum"

    @property
    def ingest_summary(self) -> Path:
        return self.ingest / "summary.json"

    # -- ALS
    @property
    def als(self) -> Path:
        return self.root / "als"

    @property
    def als_points(self) -> Path:
        """Index of the corridor's ALS points by cell (``agloc.als.cells``), city ENU, with classes,
        intensity and returns."""
        return self.als / "points" / "index.npz"

    @property
    def als_features(self) -> Path:
        """Index of the registration features by cell (``agloc.als.cells``)."""
        return self.als / "features" / "index.npz"

    @property
    def als_summary(self) -> Path:
        return self.als / "summary.json"

    # -- odometry
    @property
    def odometry(self) -> Path:
        return self.root / "odometry"

    @property
    def keyframes(self) -> Path:
        return self.odometry / "keyframes.tum"

    @property
    def odometry_scans(self) -> Path:
        """Every scan's odometry pose (TUM), for image poses between scans."""
        return self.odometry / "scans.tum"

    @property
    def edges(self) -> Path:
        return self.odometry / "edges.npz"

    @property
    def clouds_index(self) -> Path:
        """The keyframe cloud files of the joined keyframes, in order (they live in the chunks' folders)."""
        return self.odometry / "clouds.json"

    @property
    def odometry_summary(self) -> Path:
        return self.odometry / "summary.json"

    def odometry_chunk(self, index: int) -> ChunkLayout:
        """The files of one odometry chunk (``agloc.frontend.chunks``), before the join."""
        return ChunkLayout(self.odometry / "chunks" / f"{index:03d}")

    # -- submaps, registration, loops
    @property
    def submaps(self) -> Path:
        return self.root / "submaps"

    @property
    def submap_index(self) -> Path:
        return self.submaps / "index.json"

    @property
    def registration(self) -> Path:
        return self.root / "registration"

    def registration_record(self, submap_id: int) -> Path:
        return self.registration / f"{submap_id:05d}.json"

    @property
    def loops(self) -> Path:
        return self.root / "loops"

    def loop_record(self, i: int, j: int) -> Path:
        return self.loops / f"{i:05d}-{j:05d}.json"

    # -- graph
    @property
    def graph(self) -> Path:
        return self.root / "graph"

    @property
    def lidar(self) -> Path:
        """Optimised keyframe poses ``T_map_lidar`` (TUM)."""
        return self.graph / "lidar.tum"

    @property
    def graph_scans(self) -> Path:
        """Optimised pose of every scan (TUM)."""
        return self.graph / "scans.tum"

    @property
    def lidar_at_camera(self) -> Path:
        """``T_map_lidar`` at every camera frame (TUM, keyed by the frame's header stamp)."""
        return self.graph / "lidar_at_camera.tum"

    @property
    def sigmas(self) -> Path:
        return self.graph / "sigmas.npz"

    @property
    def graph_summary(self) -> Path:
        return self.graph / "summary.json"

    @property
    def quality(self) -> Path:
        """Gap and degraded spans of the sequence, every camera frame's sigmas and flag (``agloc.graph.quality``)."""
        return self.graph / "quality.json"

    @property
    def ablation(self) -> Path:
        return self.graph / "ablation.json"

    # -- packaging
    @property
    def package(self) -> Path:
        """Where the package stage writes the sequence's released tree (``package/<city>/<sequence>/``),
        once per content: every release that holds the sequence gets a copy (incremental releases)."""
        return self.root / "package"

    @property
    def package_tree(self) -> Path:
        """The sequence's released tree as packaged (a folder; this layout's root is ``<city>/<sequence>``)."""
        return self.package / self.root.parent.name / self.root.name

    @property
    def package_summary(self) -> Path:
        """The tree's ``SequenceSummary`` (JSON), written after the tree: a release's row of the sequence."""
        return self.package / "summary.json"

    # -- evaluation
    @property
    def evaluation(self) -> Path:
        return self.root / "evaluation"

    @property
    def accuracy(self) -> Path:
        return self.evaluation / "accuracy.json"


@dataclass(frozen=True)
class ChunkLayout:
    """One odometry chunk's folder: the same files as a single odometry run; ``summary`` is written last."""

    root: Path

    @property
    def keyframes(self) -> Path:
        return self.root / "keyframes.tum"

    @property
    def scans(self) -> Path:
        return self.root / "scans.tum"

    @property
    def edges(self) -> Path:
        return self.root / "edges.npz"

    @property
    def clouds(self) -> Path:
        return self.root / "clouds"

    @property
    def clouds_index(self) -> Path:
        return self.root / "clouds.json"

    @property
    def summary(self) -> Path:
        return self.root / "summary.json"

    def files(self) -> list[Path]:
        """What a finished chunk has written (a cached chunk whose files are gone runs again)."""
        return [self.keyframes, self.scans, self.edges, self.clouds_index, self.summary]


FILES = ("imu", "gnss", "camera_stamps", "initial", "ingest_summary", "als_points", "als_features", "als_summary",
         "keyframes", "odometry_scans", "edges", "clouds_index", "odometry_summary", "submap_index", "lidar",
         "graph_scans", "lidar_at_camera", "sigmas", "graph_summary", "quality", "ablation", "package_tree",
         "package_summary", "accuracy", "timings")
"""The layout's single files by name (the stage graph refers to them)."""
