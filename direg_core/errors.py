"""Project exception types.

Every problem with user-supplied input (a cloud, a file, a message, a parameter) is raised as a
``DiregInputError`` naming the offending thing, so callers at the edge (CLI, nodes) can report it
and carry on. Code past the edge assumes validated inputs.
"""

from __future__ import annotations


class DiregError(Exception):
    """Base class of every error direg raises on purpose."""


class DiregInputError(DiregError, ValueError):
    """Bad input: a malformed cloud or message, an unreadable file, an invalid parameter."""


class ConfigError(DiregInputError):
    """A configuration file or value that does not fit its schema."""


class PointCloud2Error(DiregInputError):
    """A sensor_msgs/PointCloud2 message that cannot be decoded or encoded."""


class CheckpointError(DiregInputError):
    """A checkpoint file that is missing, corrupt or incompatible."""
