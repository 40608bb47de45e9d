"""Exceptions of the correct stage.

The library raises; only the CLI turns these into messages and exit codes. Every
message quotes what was received so that a user can find the bad input.
"""

from __future__ import annotations

__all__ = [
    "ConfigError",
    "CorrectError",
    "InputShapeError",
    "TableSchemaError",
]


class CorrectError(Exception):
    """Base class of every error raised by :mod:`correct`."""


class InputShapeError(CorrectError, ValueError):
    """An array handed to a solver has the wrong shape, dtype or contents."""

    def __init__(self, name: str, expected: str, received: object) -> None:
        self.name = name
        self.expected = expected
        self.received = received
        super().__init__(f"{name}: expected {expected}, received {received}")


class TableSchemaError(CorrectError, ValueError):
    """A canonical input table lacks columns or has columns of the wrong type."""

    def __init__(self, role: str, problem: str) -> None:
        self.role = role
        self.problem = problem
        super().__init__(f"{role} table: {problem}")


class ConfigError(CorrectError, ValueError):
    """A :class:`correct.config.CorrectConfig` value is out of range."""

    def __init__(self, option: str, value: object, requirement: str) -> None:
        self.option = option
        self.value = value
        self.requirement = requirement
        super().__init__(f"config {option}={value!r}: {requirement}")
