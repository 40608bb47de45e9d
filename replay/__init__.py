"""Parquet / Arrow tables → rerun recordings; the only package that imports rerun.

``replay.recording`` (and with it rerun, a third of a second to import) is loaded on
first use of one of its names, so that ``replay.columns`` and ``replay.errors`` stay
cheap for the commands that search a store before they write a recording;
``replay.columns`` (and with it pyarrow) is loaded on first use of ``REQUIRED_COLUMNS``,
so that ``replay.spawn`` can start the recording worker before pyarrow is imported.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from replay.errors import MissingColumnsError, ReplayError

if TYPE_CHECKING:
    from replay.columns import REQUIRED_COLUMNS
    from replay.recording import (
        DEFAULT_RESIDUAL_SCALE,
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

_FROM_RECORDING = frozenset(
    {
        "DEFAULT_RESIDUAL_SCALE",
        "RecordingSummary",
        "default_blueprint",
        "fixture_entity_path",
        "part_entity_path",
        "write_recording",
    }
)


def __getattr__(name: str) -> Any:
    if name in _FROM_RECORDING or name == "REQUIRED_COLUMNS":
        where = "replay.columns" if name == "REQUIRED_COLUMNS" else "replay.recording"
        value = getattr(importlib.import_module(where), name)
        globals()[name] = value  # once loaded, a plain module attribute
        return value
    raise AttributeError(f"module 'replay' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
