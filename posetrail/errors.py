"""posetrail's own errors: the CLI turns these into one line and an exit code."""

from __future__ import annotations


class PosetrailError(Exception):
    """Base of posetrail's conductor errors."""


class UsageError(PosetrailError):
    """The user asked for something that cannot be done as asked (exit code 2)."""


class ConfigError(UsageError):
    """The configuration file is malformed or names unknown settings."""
