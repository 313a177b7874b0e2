"""Settings a process running agloc makes once, where it starts: the command line (``agloc.cli.main``),
the flows package (a Prefect worker's flow-run process), the test suite and the benchmarks.

Importing agloc changes nothing in the environment; these are applied by whoever owns the process.
"""

from __future__ import annotations

import os

BLAS_THREADS = "1"
"""OpenBLAS threads unless the user says otherwise. agloc's BLAS calls are skinny (N, 3) x (3, 3)
products, and right after open3d's or small_gicp's parallel regions, whose threads still spin, a
two-thread OpenBLAS call measured 15x slower (75 vs 4.9 ms for five 60k-point rotations on the
2-core build machine). Large linear algebra (GTSAM, COLMAP) has its own threads and is not affected."""


def configure_process() -> None:
    """Apply agloc's process settings; a value the user set wins. Effective for numpy only when called
    before numpy is first imported (OpenBLAS reads it when it loads), and for every child process
    started afterwards (they inherit the environment)."""
    os.environ.setdefault("OPENBLAS_NUM_THREADS", BLAS_THREADS)
