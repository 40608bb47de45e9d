"""Parquet / Arrow tables → rerun recordings; the only package that imports rerun."""

from __future__ import annotations

from replay.errors import MissingColumnsError, ReplayError
from replay.recording import (
    DEFAULT_RESIDUAL_SCALE,
    REQUIRED_COLUMNS,
    RecordingSummary,
    default_blueprint,
    fixture_entity_path,
    part_entity_path,
    write_recording,
)

__all__ = [
    "DEFAULT_RESIDUAL_SCALE",
    "REQUIRED_COLUMNS",
    "MissingColumnsError",
    "RecordingSummary",
    "ReplayError",
    "default_blueprint",
    "fixture_entity_path",
    "part_entity_path",
    "write_recording",
]
