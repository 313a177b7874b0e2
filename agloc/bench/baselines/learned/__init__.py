"""A LIP-Loc-style learned global-localization baseline, trained from scratch on a release's ``train``
split on a CPU (docs/learned-baseline.md).

- ``rendering``: a map item's ALS crop as a depth image from street level (numpy);
- ``inputs``: the item views, query images and training pairs made from the release, cached;
- ``model``: the two CNN encoders and the InfoNCE loss (torch);
- ``training``: ``train_global``, what ``agloc bench train-global`` runs (torch).

PyTorch is optional (the ``learned`` extra): this package and ``rendering`` / ``inputs`` import
without it; ``is_available()`` tells, and ``require_torch()`` raises an error naming the extra.
"""

from __future__ import annotations

import importlib.util

from agloc.errors import AglocError

TORCH_REQUIREMENT = "torch==2.13.0"


def is_available() -> bool:
    """True when PyTorch can be imported (the ``learned`` extra is installed)."""
    return importlib.util.find_spec("torch") is not None


def require_torch() -> None:
    """Raise an ``AglocError`` naming what to install where PyTorch is missing."""
    if not is_available():
        raise AglocError(f"the learned baseline needs PyTorch: install the agloc[learned] extra "
                         f"(pip install 'agloc[learned]', or pip install '{TORCH_REQUIREMENT}'; the CPU wheel "
                         "is enough)")
