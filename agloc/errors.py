"""Exceptions of agloc.

Every error a user can cause (a bad file, a wrong CRS, a missing topic) is an ``AglocError``
subclass whose message names the file or field, the rule it broke, and what to do about it.
The library raises; only the CLI turns these into one line and exit code 1.
"""

from __future__ import annotations


class AglocError(Exception):
    """Root of every error agloc raises on purpose."""


class ConfigError(AglocError):
    """A city file or configuration value breaks a rule."""


class GeoError(AglocError):
    """A coordinate reference system cannot be resolved or a transform is invalid."""


class TileError(AglocError):
    """An ALS tile or tile index is missing, corrupt, or inconsistent with its index."""


class DownloadError(TileError):
    """A tile could not be fetched or verified."""


class BagError(AglocError):
    """A ROS bag is missing topics, empty, or holds malformed messages."""


class CalibrationError(AglocError):
    """An extrinsic or intrinsic calibration is invalid (not a rigid transform, bad shape)."""


class RegistrationError(AglocError):
    """Point cloud registration failed or its result was rejected."""


class GraphError(AglocError):
    """The pose graph could not be built or solved."""


class ReleaseError(AglocError):
    """A release tree or manifest is invalid, or a publish would break immutability."""


class StorageError(AglocError):
    """A storage target (directory or S3) refused an operation."""


class SecurityError(AglocError):
    """An input tried to escape its folder, exceed a limit, or use a scheme that is not allowed."""
