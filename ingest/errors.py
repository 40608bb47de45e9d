"""ingest's exception hierarchy: messages name the file, topic or field and what is wrong."""

from __future__ import annotations

from typing import Any


def _rebuild(cls: type[IngestError], args: tuple[Any, ...], state: dict[str, Any]) -> IngestError:
    exc = cls.__new__(cls)
    exc.args = args
    exc.__dict__.update(state)
    return exc


class IngestError(Exception):
    """Base of every error ingest raises. Pickled by its message and attributes, not by
    its constructor's arguments, so that every subclass crosses a process boundary
    (``ingest.child``) intact."""

    def __reduce__(self) -> tuple[Any, ...]:
        return (_rebuild, (type(self), self.args, dict(self.__dict__)))


class UnreadableLogError(IngestError):
    """An input could not be read at all (not MCAP, missing, empty)."""

    def __init__(self, source: str, reason: str) -> None:
        self.source = source
        self.reason = reason
        super().__init__(f"{source}: {reason}")


class TfError(IngestError):
    """The TF tree cannot answer a lookup (a missing frame, a conflict, a cycle)."""


def _tree_list(trees: list[tuple[str, tuple[str, ...]]], shown: int = 4) -> str:
    parts = []
    for root, frames in trees:
        below = [f for f in frames if f != root]
        head = ", ".join(below[:shown]) + (", …" if len(below) > shown else "")
        parts.append(f"{root} → {{{head}}}" if below else root)
    return "; ".join(parts) if parts else "none (the log has no transforms)"


class FrameNotConnectedError(TfError):
    """A frame is not in the TF tree, or is in a tree that does not hold the world frame."""

    def __init__(
        self, frame: str, world: str, trees: list[tuple[str, tuple[str, ...]]], reason: str
    ) -> None:
        self.frame = frame
        self.world = world
        self.trees = trees
        super().__init__(f"frame '{frame}' {reason}; trees found: {_tree_list(trees)}")


class FrameConflictError(TfError):
    """A frame has more than one parent in the log (tf2 keeps one parent per frame)."""

    def __init__(self, frame: str, parents: list[tuple[str, int]]) -> None:
        self.frame = frame
        self.parents = parents
        listed = ", ".join(f"'{p}' ({n} sample{'s' if n != 1 else ''})" for p, n in parents)
        super().__init__(
            f"frame '{frame}' has {len(parents)} parents in the log: {listed}; "
            "a TF frame has exactly one parent, so no lookup passes through it"
        )


class FrameCycleError(TfError):
    """Walking up from a frame comes back to it (a → b → … → a)."""

    def __init__(self, cycle: list[str]) -> None:
        self.cycle = cycle
        super().__init__(f"the TF links form a cycle: {' → '.join(cycle)}")


class DynamicChainError(TfError):
    """A constant pose was asked of a chain that holds a moving link."""

    def __init__(self, world: str, target: str, link: tuple[str, str]) -> None:
        self.world = world
        self.target = target
        self.link = link
        super().__init__(
            f"{world} → {target} is not static: it passes through the dynamic link "
            f"{link[0]} → {link[1]}; look it up at a time instead"
        )


class MappingError(IngestError):
    """The configuration's mapping of a cell's log (``[frames]``, ``[[channels]]``,
    ``[programs.*]`` geometry) is malformed: a usage error, found before any output."""


class SchemaTreeError(IngestError):
    """A channel's schema cannot be read as a tree of fields (unparsable, hostile)."""

    def __init__(self, schema_name: str, reason: str) -> None:
        self.schema_name = schema_name
        self.reason = reason
        super().__init__(f"schema '{schema_name}': {reason}")


def _path_message(path: str, reason: str) -> str:
    return f"'{path}' {reason}" if reason.startswith("is ") else f"path '{path}': {reason}"


class MessagePathError(IngestError):
    """A message path is malformed or names a field the channel's schema lacks."""

    def __init__(self, path: str, reason: str) -> None:
        self.path = path
        self.reason = reason
        super().__init__(_path_message(path, reason))


class MessageFieldError(IngestError):
    """A decoded message lacks a path's field or index, or the value has the wrong kind."""

    def __init__(self, path: str, reason: str) -> None:
        self.path = path
        self.reason = reason
        super().__init__(_path_message(path, reason))
