"""agloc: an aerial-ground cross-modal localization dataset builder.

Nothing is imported eagerly beyond the error types: the heavy libraries (open3d, gtsam, laspy)
load only in the modules that need them.
"""

from __future__ import annotations

import logging
import os

# One OpenBLAS thread unless the user says otherwise (before numpy loads it): agloc's BLAS calls
# are skinny (N, 3) x (3, 3) products, and right after open3d's or small_gicp's parallel regions,
# whose threads still spin, a two-thread OpenBLAS call measured 15x slower (75 vs 4.9 ms for five
# 60k-point rotations on the 2-core build machine). Large linear algebra (GTSAM, COLMAP) has its own
# threads and is not affected.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from agloc.errors import AglocError  # noqa: E402

__version__ = "0.1.0"
__all__ = ["AglocError", "__version__"]

logging.getLogger(__name__).addHandler(logging.NullHandler())
