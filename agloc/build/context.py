"""One sequence's build context: where its inputs come from and its intermediate files go.

Every stage function (``agloc.build.steps``) takes a :class:`SequenceContext` first. It is small and
picklable (three paths), so it travels to Prefect tasks, worker processes and Dask workers; the
city file behind it is read once per context.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

from agloc.build.work import WorkLayout, WorkRoot
from agloc.config import CityConfig, SequenceConfig
from agloc.errors import AglocError
from agloc.geo import EnuFrame, frame_from_config
from agloc.io.atomic import write_bytes_atomic


@dataclass(frozen=True)
class SequenceContext:
    """Where one sequence's inputs come from and its intermediate files go.

    The city file is read and validated once per context (the first time a stage asks), so every
    stage of a build sees the same configuration even if the file is edited while it runs; the
    stage caches key on :attr:`config_digest`, this sequence's part of it (``tasks/caching.py``), so a
    sequence added to the city, or a new release version, leaves the other sequences' work valid.
    """

    city_file: Path
    sequence: str
    work_root: Path

    @cached_property
    def city(self) -> CityConfig:
        from agloc.config import load_city

        return load_city(self.city_file)

    @cached_property
    def city_digest(self) -> str:
        """sha256 of the city file as it was read (cache keys include it)."""
        from agloc.io.digest import sha256_file

        _ = self.city  # read once: the digest and the configuration are of the same moment
        return sha256_file(self.city_file)

    @cached_property
    def config_digest(self) -> str:
        """sha256 of the configuration this sequence's stages are built from (:func:`sequence_config_digest`):
        what the stage caches key on instead of the whole city file."""
        return sequence_config_digest(self.city, self.sequence)

    @property
    def seq(self) -> SequenceConfig:
        return self.city.sequence(self.sequence)

    @property
    def scope(self) -> str:
        """``<city>/<sequence>``: the scope of this sequence's progress events (``agloc.build.progress``)."""
        return f"{self.city.name}/{self.sequence}"

    @property
    def work(self) -> Path:
        return self.layout.root

    @property
    def layout(self) -> WorkLayout:
        """Every intermediate file of this sequence (``agloc.build.work``)."""
        return WorkRoot(self.work_root).sequence(self.city.name, self.sequence)

    @property
    def frame(self) -> EnuFrame:
        return frame_from_config(self.city.enu_origin)

    @property
    def bag(self) -> Path:
        return Path(self.city.resolve(self.seq.bag))

    @property
    def tile_cache(self) -> Path:
        return WorkRoot(self.work_root).tile_cache

    @property
    def generation(self) -> str:
        """Id of this work folder's life: a new one once the folder is deleted (resume caches key on it)."""
        try:
            return self.layout.generation.read_text().strip()
        except (OSError, AglocError):
            return ""

    def ensure_generation(self) -> str:
        """Create the work folder's generation id if it has none; returns it."""
        import uuid

        if not self.generation:
            self.work.mkdir(parents=True, exist_ok=True)
            write_bytes_atomic(self.layout.generation, uuid.uuid4().hex.encode())
        return self.generation


def sequence_config_digest(city: CityConfig, sequence: str) -> str:
    """sha256 of the validated city configuration as one sequence's stages read it: every section
    (CRS, ENU origin, ALS source, sensors, processing, with the defaults filled in) and this
    sequence's own entry, without the other sequences, the ``release`` section (version, output
    root, S3 target: read by the release flow only) and ``processing.splits`` (the held-out regions
    and the map lattice: read by the release's splits and city map only, never by a stage).

    So adding a sequence or a city to a release, reordering the sequences, or building it under a
    new version keeps every other sequence's cache keys; changing anything a stage reads (a
    processing parameter, the sensors, this sequence's bag or split) does not. The inputs' content
    (bag, INS file, tile index, tiles) is keyed separately, by the files' digests."""
    import hashlib
    import json

    doc = city.model_dump(mode="json")
    doc.pop("release", None)
    doc.get("processing", {}).pop("splits", None)
    doc["sequences"] = [city.sequence(sequence).model_dump(mode="json")]
    blob = json.dumps(doc, sort_keys=True, separators=(",", ":")).encode()
    return hashlib.sha256(blob).hexdigest()
