"""agloc: an aerial-ground cross-modal localization dataset builder.

Nothing is imported eagerly beyond the error types: the heavy libraries (open3d, gtsam, laspy)
load only in the modules that need them. Importing agloc sets nothing in the environment; a process
that runs it applies ``agloc.runtime.configure_process()`` where it starts.
"""

from __future__ import annotations

import logging

from agloc.errors import AglocError

__version__ = "0.1.0"
__all__ = ["AglocError", "__version__"]

logging.getLogger(__name__).addHandler(logging.NullHandler())
