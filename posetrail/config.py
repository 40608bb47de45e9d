"""TOML configuration → ``CorrectConfig``; unknown keys and wrong types are named.

```toml
method = "auto"          # auto | two_point | lsq5 | lsq6 | z_rotation | translation
lock = []                # parameters held at 0, among A, C, B, px, py, pz
max_condition = 1e6      # ill-conditioned fits above this are degenerate

[tolerances]
max_translation_mm = 5.0
max_rotation_deg = 2.0
max_fit_rms_mm = 0.05
max_fit_max_mm = 0.1
max_path_max_mm = 0.5

[programs."PRG-7"]       # per program ...
method = "lsq5"

[fixtures.F2]            # ... and per fixture (a fixture's settings win)
method = "lsq6"
lock = ["pz"]
```
Top-level keys map onto ``CorrectConfig`` fields; tables onto nested dataclass fields;
``programs`` / ``fixtures`` tables map ids onto ``MethodOverride``.

The same file maps a cell's own log (``[frames]``, ``[[channels]]``, and the nominal
geometry ``features`` / ``features_file`` of ``[programs.*]``): those keys are read by
:func:`ingest.mapping.parse_mapping` into a :class:`~ingest.mapping.LogMapping`.
"""

from __future__ import annotations

import dataclasses
import os
import tomllib
import types
import typing
from enum import Enum
from pathlib import Path
from typing import Any

from correct import CorrectConfig
from ingest.errors import MappingError
from ingest.mapping import PROGRAM_GEOMETRY_KEYS, LogMapping, parse_mapping

from .errors import ConfigError

_MAPPING_KEYS = ("frames", "channels")


@dataclasses.dataclass(frozen=True)
class Settings:
    """Everything one configuration file says: the method settings and the log mapping."""

    correct: CorrectConfig
    mapping: LogMapping


def _build(cls: type, data: dict[str, Any], where: str) -> Any:
    hints = typing.get_type_hints(cls)
    known = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise ConfigError(
            f"{where}: unknown setting(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}"
        )
    kwargs: dict[str, Any] = {}
    for name, value in data.items():
        kwargs[name] = _coerce(hints[name], value, f"{where}.{name}" if where else name)
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where or 'config'}: {exc}") from exc


def _coerce(hint: Any, value: Any, where: str) -> Any:
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        options = [a for a in typing.get_args(hint) if a is not type(None)]
        if value is None:
            return None
        hint = options[0] if len(options) == 1 else hint
        if len(options) > 1:
            return value
        origin = typing.get_origin(hint)
    if origin is typing.Literal:
        choices = typing.get_args(hint)
        if value not in choices:
            raise ConfigError(
                f"{where}: {value!r} is not one of {', '.join(str(a) for a in choices)}"
            )
        return value
    if origin is tuple:
        args = typing.get_args(hint)
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        item = args[0] if args else Any
        return tuple(_coerce(item, v, f"{where}[{i}]") for i, v in enumerate(value))
    if origin is dict:
        key_hint, value_hint = typing.get_args(hint)
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a table, got {value!r}")
        return {
            _coerce(key_hint, k, where): _coerce(value_hint, v, f"{where}.{k}")
            for k, v in value.items()
        }
    if dataclasses.is_dataclass(hint) and isinstance(hint, type):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a table, got {value!r}")
        return _build(hint, value, where)
    if isinstance(hint, type) and issubclass(hint, Enum):
        try:
            return hint(value)
        except ValueError as exc:
            allowed = ", ".join(str(m.value) for m in hint)
            raise ConfigError(f"{where}: {value!r} is not one of {allowed}") from exc
    if hint is float and isinstance(value, int | float) and not isinstance(value, bool):
        return float(value)
    if hint is int and isinstance(value, int) and not isinstance(value, bool):
        return value
    if hint is bool and isinstance(value, bool):
        return value
    if hint is str and isinstance(value, str):
        return value
    if hint in (float, int, bool, str):
        raise ConfigError(f"{where}: expected {hint.__name__}, got {value!r}")
    return value


def load_settings(path: Path) -> Settings:
    """The configuration file: ``correct``'s settings and the mapping of a cell's log."""
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise ConfigError(f"{path}: no such configuration file") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc
    try:
        mapping = parse_mapping(data, path.parent)
    except MappingError as exc:
        raise ConfigError(f"{path}: {exc}") from exc
    method_data = {k: v for k, v in data.items() if k not in _MAPPING_KEYS}
    programs = method_data.get("programs")
    if isinstance(programs, dict):
        method_data["programs"] = {
            pid: {k: v for k, v in s.items() if k not in PROGRAM_GEOMETRY_KEYS}
            if isinstance(s, dict)
            else s
            for pid, s in programs.items()
        }
    try:
        config: CorrectConfig = _build(CorrectConfig, method_data, "")
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from exc
    return Settings(config, mapping)


def load_config(path: Path) -> CorrectConfig:
    """``correct``'s settings of a configuration file (the mapping is checked too)."""
    return load_settings(path).correct


def default_jobs() -> int:
    """The cores this process may use (``--jobs`` unset)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)
