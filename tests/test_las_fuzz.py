"""Fuzzing the LAS/LAZ reader with damaged real-format files: only AglocError subclasses come out.

CI runs a bounded number of examples; ``AGLOC_FUZZ_EXAMPLES=5000`` (or ``AGLOC_FUZZ_PROFILE=...-long``)
runs many more locally.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agloc.errors import AglocError
from agloc.geo import EnuFrame
from agloc.io.las import read_las_enu, write_las

# CI: a bounded run of fixed examples (derandomized: a failure is a change, not chance). Long local run: AGLOC_FUZZ_EXAMPLES=<n> (as the other fuzz tests), or
# AGLOC_FUZZ_PROFILE=...-long (3000 examples).
_LONG = os.environ.get("AGLOC_FUZZ_EXAMPLES")
settings.register_profile("agloc-las-ci", max_examples=60, deadline=None, derandomize=True,
                          suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("agloc-las-long", max_examples=int(_LONG or 3000), deadline=None,
                          suppress_health_check=[HealthCheck.too_slow])
_LONG_RUN = bool(_LONG) or os.environ.get("AGLOC_FUZZ_PROFILE", "").endswith("long")
PROFILE = settings.get_profile("agloc-las-long" if _LONG_RUN else "agloc-las-ci")
FRAME = EnuFrame(22.30, 114.17, 0.0)
_SEEDS: dict[str, bytes] = {}


def _seed(suffix: str) -> bytes:
    if suffix not in _SEEDS:
        rng = np.random.default_rng(7)
        centre = FRAME.enu_to_crs(np.zeros((1, 3)), "EPSG:32650")[0]
        pts = centre + rng.uniform(-50, 50, (300, 3))
        with tempfile.TemporaryDirectory() as tmp:
            f = Path(tmp) / f"seed{suffix}"
            write_las(f, pts, rng.integers(0, 7, 300).astype(np.uint8), crs="EPSG:32650")
            _SEEDS[suffix] = f.read_bytes()
    return _SEEDS[suffix]


@settings(PROFILE)
@given(suffix=st.sampled_from([".las", ".laz"]),
       edits=st.lists(st.tuples(st.one_of(st.integers(0, 400), st.integers(0, 20_000)), st.integers(0, 255)),
                      max_size=8),
       cut=st.one_of(st.none(), st.integers(0, 20_000)))
def test_damaged_files_give_agloc_errors(tmp_path_factory, suffix: str, edits: list[tuple[int, int]],
                                         cut: int | None) -> None:
    data = bytearray(_seed(suffix))
    for pos, val in edits:
        data[pos % len(data)] = val
    if cut is not None:
        data = data[: cut % (len(data) + 1)]
    f = tmp_path_factory.mktemp("fuzz") / f"t{suffix}"
    f.write_bytes(bytes(data))
    try:
        cloud = read_las_enu(f, FRAME, crs_fallback="EPSG:32650")
    except AglocError as exc:
        assert str(f) in str(exc)
        return
    assert cloud.points_enu.shape[1] == 3 and len(cloud) <= 300
