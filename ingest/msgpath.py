"""Message paths over any channel schema, in the three encodings posetrail reads.

A schema is parsed into a tree of :class:`Node` (a field: its name, type, kind and
children) by the parsers that already exist: ``rosbags.typesys`` for ROS 2 ``ros2msg`` and
``ros2idl`` text, the protobuf runtime's descriptor pool for a ``FileDescriptorSet``, and
a small walk over JSON Schema ``properties`` / ``items`` / ``$ref`` (falling back to the
first message's keys when the schema says nothing). Names are the schema's own.

A message path is the dot-and-index subset of Foxglove's syntax: ``header.stamp``,
``position.x``, ``transforms[0].child_frame_id``, ``points[-1].z``.
:func:`check_path` resolves a path against a tree (a configuration error names the
fields that do exist); :func:`compile_path` gives a :class:`Getter` that reads the value
from a message as ingest's decoders produce them (mcap_ros2 objects, JSON dicts,
protobuf messages, rosbags dataclasses).

Hostile input is bounded: trees stop at :data:`MAX_DEPTH` levels and
:data:`MAX_NODES` nodes, a type that contains itself is not expanded (its node says so),
and payload decoding goes through :func:`decode_first`, which turns any decoder failure
(including ``RecursionError`` from deeply nested JSON) into a reason.
"""

from __future__ import annotations

import dataclasses
import json
import math
import numbers
import re
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import Any, Final

from .errors import MessageFieldError, MessagePathError, SchemaTreeError

__all__ = [
    "MAX_DEPTH",
    "MAX_NODES",
    "Getter",
    "Kind",
    "Node",
    "as_float",
    "as_str",
    "as_time_ns",
    "as_xyz",
    "check_path",
    "compile_path",
    "decode_first",
    "field_rows",
    "parse_path",
    "schema_tree",
    "walk_nodes",
]

MAX_DEPTH: Final = 32  # message nesting levels; real schemas stay under ten
MAX_NODES: Final = 20_000  # a schema whose tree passes this is hostile (a type fan-out)
_NS: Final = 1_000_000_000
_ROS2_SEP: Final = "=" * 80
_TIME_FIELDS: Final = (
    frozenset({"sec", "nanosec"}),
    frozenset({"sec", "nsec"}),
    frozenset({"seconds", "nanos"}),
)
_TIME_TYPES: Final = frozenset(
    {"builtin_interfaces/msg/Time", "builtin_interfaces/Time", "google.protobuf.Timestamp"}
)


class Kind(StrEnum):
    SCALAR = "scalar"  # a number or a bool
    STRING = "string"
    MESSAGE = "message"
    ARRAY = "array"


@dataclass(frozen=True)
class Node:
    """One field of a schema; the root is the message itself (``name == ""``).

    An array's ``element`` is the node of its items (named ``[i]``); ``length`` is a fixed
    array's size and ``bound`` a bounded sequence's (or bounded string's) limit.
    ``note`` says why a message node has no children (a recursive type).
    """

    name: str
    type_name: str
    kind: Kind
    children: tuple[Node, ...] = ()
    element: Node | None = None
    length: int | None = None
    bound: int | None = None
    note: str = ""

    def child(self, name: str) -> Node | None:
        return next((c for c in self.children if c.name == name), None)

    @property
    def field_names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.children)

    @property
    def is_time(self) -> bool:
        """A well-known time: ``{sec,nanosec}``, ``{sec,nsec}`` or ``{seconds,nanos}``."""
        if self.kind is not Kind.MESSAGE:
            return False
        return self.type_name in _TIME_TYPES or frozenset(self.field_names) in _TIME_FIELDS

    @property
    def is_xyz(self) -> bool:
        """A message whose fields include numeric ``x``, ``y`` and ``z``."""
        if self.kind is not Kind.MESSAGE:
            return False
        kids = [self.child(k) for k in "xyz"]
        return all(c is not None and c.kind is Kind.SCALAR for c in kids)


# --------------------------------------------------------------------------- building
class _Budget:
    def __init__(self, schema_name: str) -> None:
        self.schema_name = schema_name
        self.nodes = 0

    def take(self, depth: int, where: str) -> None:
        self.nodes += 1
        if depth > MAX_DEPTH:
            raise SchemaTreeError(
                self.schema_name, f"nested deeper than {MAX_DEPTH} levels at '{where}'"
            )
        if self.nodes > MAX_NODES:
            raise SchemaTreeError(
                self.schema_name, f"expands to more than {MAX_NODES} fields (at '{where}')"
            )


def _array(name: str, element: Node, length: int | None, bound: int | None) -> Node:
    size = str(length) if length else (f"<={bound}" if bound else "")
    return Node(name, f"{element.type_name}[{size}]", Kind.ARRAY, (), element, length, bound)


def _cycle_note(stack: Sequence[str], type_name: str) -> str:
    loop = [*stack[stack.index(type_name) :], type_name]
    return "recursive type, not expanded: " + " → ".join(loop)


# --- ROS 2 -----------------------------------------------------------------------
_ROS2_STRINGS: Final = frozenset({"string", "wstring"})


def _ros2_typedefs(schema_name: str, encoding: str, text: str) -> dict[str, Any]:
    from rosbags.typesys import TypesysError, get_types_from_idl, get_types_from_msg

    try:
        if encoding == "ros2idl":
            types: dict[str, Any] = {}
            for section in re.split(r"^={80}\n(?:IDL: \S+\n)?", text, flags=re.M):
                if section.strip():
                    types.update(get_types_from_idl(section))
            return types
        return dict(get_types_from_msg(text, schema_name))
    except (TypesysError, RecursionError, ValueError, KeyError, IndexError) as exc:
        raise SchemaTreeError(schema_name, f"{encoding} text does not parse: {exc}") from exc


def _ros2_norm(name: str) -> str:
    parts = name.split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else name


def _ros2_tree(schema_name: str, encoding: str, data: bytes) -> Node:
    text = data.decode("utf-8", "replace")
    types = _ros2_typedefs(schema_name, encoding, text)
    root_name = _ros2_norm(schema_name)
    if root_name not in types:
        raise SchemaTreeError(schema_name, f"the text defines {sorted(types)[:8]} only")
    store = None
    budget = _Budget(schema_name)

    def fields_of(type_name: str) -> list[Any] | None:
        nonlocal store
        if type_name in types:
            return list(types[type_name][1])
        if store is None:  # dependencies left out of the text: the standard definitions
            from rosbags.typesys import Stores, get_typestore

            store = get_typestore(Stores.LATEST)
        got = store.fielddefs.get(type_name)
        return None if got is None else list(got[1])

    def desc(name: str, d: Any, depth: int, stack: list[str]) -> Node:
        kind, spec = d[0].value if hasattr(d[0], "value") else d[0], d[1]
        if kind == 1:  # BASE: (type, string bound)
            base, bound = spec
            k = Kind.STRING if base in _ROS2_STRINGS else Kind.SCALAR
            tname = f"{base}<={bound}" if bound else str(base)
            return Node(name, tname, k, bound=bound or None)
        if kind == 2:  # NAME
            return message(name, str(spec), depth, stack)
        if kind in (3, 4):  # ARRAY (fixed), SEQUENCE (bounded if > 0)
            inner, size = spec
            budget.take(depth + 1, f"{name}[]")
            element = desc("[i]", inner, depth + 1, stack)
            return _array(name, element, size if kind == 3 else None, size if kind == 4 else None)
        raise SchemaTreeError(schema_name, f"field '{name}' has an unknown kind {kind!r}")

    def message(name: str, type_name: str, depth: int, stack: list[str]) -> Node:
        budget.take(depth, name or type_name)
        if type_name in stack:
            return Node(name, type_name, Kind.MESSAGE, note=_cycle_note(stack, type_name))
        fields = fields_of(type_name)
        if fields is None:
            return Node(name, type_name, Kind.MESSAGE, note="definition not in the schema text")
        stack.append(type_name)
        kids = tuple(desc(fname, fd, depth + 1, stack) for fname, fd in fields)
        stack.pop()
        return Node(name, type_name, Kind.MESSAGE, kids)

    return message("", root_name, 0, [])


# --- protobuf --------------------------------------------------------------------
def _protobuf_tree(schema_name: str, data: bytes) -> Node:
    from google.protobuf import descriptor_pb2, descriptor_pool
    from google.protobuf.descriptor import FieldDescriptor as FD

    try:
        fds = descriptor_pb2.FileDescriptorSet.FromString(data)
        pool = descriptor_pool.DescriptorPool()
        for fd in fds.file:
            pool.Add(fd)
        top = pool.FindMessageTypeByName(schema_name)
    except Exception as exc:  # any failure of the protobuf runtime: the schema is unusable
        raise SchemaTreeError(schema_name, f"FileDescriptorSet unusable: {exc}") from exc
    budget = _Budget(schema_name)
    scalar_names = {
        getattr(FD, n): n[5:].lower()
        for n in dir(FD)
        if n.startswith("TYPE_") and n != "TYPE_GROUP"
    }

    def field(f: Any, depth: int, stack: list[str]) -> Node:
        if f.type in (FD.TYPE_MESSAGE, FD.TYPE_GROUP):
            node = message(f.name, f.message_type, depth, stack)
        elif f.type == FD.TYPE_ENUM:
            node = Node(f.name, f.enum_type.full_name, Kind.SCALAR)
        else:
            base = scalar_names.get(f.type, "bytes")
            node = Node(f.name, base, Kind.STRING if base == "string" else Kind.SCALAR)
        if f.is_repeated:
            budget.take(depth, f.name)
            return _array(f.name, dataclasses.replace(node, name="[i]"), None, None)
        return node

    def message(name: str, d: Any, depth: int, stack: list[str]) -> Node:
        budget.take(depth, name or d.full_name)
        if d.full_name in stack:
            return Node(name, d.full_name, Kind.MESSAGE, note=_cycle_note(stack, d.full_name))
        stack.append(d.full_name)
        kids = tuple(field(f, depth + 1, stack) for f in d.fields)
        stack.pop()
        return Node(name, d.full_name, Kind.MESSAGE, kids)

    return message("", top, 0, [])


# --- JSON ------------------------------------------------------------------------
_JSON_SCALARS: Final = {"number": "float64", "integer": "int64", "boolean": "bool"}


def _json_schema_tree(schema_name: str, schema: dict[str, Any]) -> Node:
    budget = _Budget(schema_name)
    defs: dict[str, Any] = {}
    for key in ("$defs", "definitions"):
        if isinstance(schema.get(key), dict):
            defs.update({f"#/{key}/{k}": v for k, v in schema[key].items()})

    def node(name: str, s: Any, depth: int, stack: list[str], tname: str) -> Node:
        budget.take(depth, name or schema_name)
        if not isinstance(s, dict):
            return Node(name, "any", Kind.SCALAR)
        ref = s.get("$ref")
        if isinstance(ref, str):
            if ref in stack:
                return Node(name, ref, Kind.MESSAGE, note=_cycle_note(stack, ref))
            if ref == "#":
                target: Any = schema
            elif ref in defs:
                target = defs[ref]
            else:
                return Node(name, ref, Kind.MESSAGE, note=f"unresolved $ref {ref!r}")
            stack.append(ref)
            got = node(name, target, depth, stack, ref.rsplit("/", 1)[-1])
            stack.pop()
            return got
        types = s.get("type")
        if isinstance(types, list):  # ["number", "null"]: the non-null one
            types = next((t for t in types if t != "null"), None)
        if types == "object" or (types is None and isinstance(s.get("properties"), dict)):
            props = s.get("properties")
            props = props if isinstance(props, dict) else {}
            kids = tuple(node(str(k), v, depth + 1, stack, str(k)) for k, v in props.items())
            return Node(name, str(s.get("title") or tname or "object"), Kind.MESSAGE, kids)
        if types == "array":
            element = node("[i]", s.get("items"), depth + 1, stack, "item")
            fixed = s.get("minItems") if s.get("minItems") == s.get("maxItems") else None
            bound = s.get("maxItems") if isinstance(s.get("maxItems"), int) else None
            return _array(name, element, fixed if isinstance(fixed, int) else None, bound)
        if types == "string":
            return Node(name, "string", Kind.STRING)
        if isinstance(types, str) and types in _JSON_SCALARS:
            return Node(name, _JSON_SCALARS[types], Kind.SCALAR)
        return Node(name, "any", Kind.SCALAR)

    return node("", schema, 0, ["#"], schema_name)


def _value_tree(schema_name: str, value: Any) -> Node:
    """A tree inferred from one decoded JSON value (a list takes its first item's shape)."""
    budget = _Budget(schema_name)

    def node(name: str, v: Any, depth: int) -> Node:
        budget.take(depth, name or schema_name)
        if isinstance(v, dict):
            kids = tuple(node(str(k), x, depth + 1) for k, x in v.items())
            return Node(name, "object", Kind.MESSAGE, kids)
        if isinstance(v, list):
            element = node("[i]", v[0] if v else None, depth + 1)
            return _array(name, element, None, None)
        if isinstance(v, str):
            return Node(name, "string", Kind.STRING)
        if isinstance(v, bool):
            return Node(name, "bool", Kind.SCALAR)
        if isinstance(v, int):
            return Node(name, "int64", Kind.SCALAR)
        if isinstance(v, float):
            return Node(name, "float64", Kind.SCALAR)
        return Node(name, "null", Kind.SCALAR)

    root = node("", value, 0)
    return Node(
        root.name,
        schema_name or root.type_name,
        root.kind,
        root.children,
        root.element,
        note="fields inferred from the first message: the schema lists none",
    )


def _json_tree(schema_name: str, data: bytes, first_message: bytes | None) -> Node:
    schema: Any = None
    if data.strip():
        try:
            schema = json.loads(data)
        except (ValueError, RecursionError):
            schema = None
    tree = _json_schema_tree(schema_name, schema) if isinstance(schema, dict) else None
    if tree is not None and tree.kind is Kind.MESSAGE and tree.children:
        return tree
    if first_message is None:
        raise SchemaTreeError(
            schema_name, "the JSON schema lists no properties and there is no message to read"
        )
    value = decode_first(json.loads, first_message)
    if isinstance(value, str):
        raise SchemaTreeError(schema_name, f"the JSON schema lists no properties and {value}")
    return _value_tree(schema_name, value)


def schema_tree(
    schema_name: str,
    schema_encoding: str,
    schema_data: bytes,
    *,
    first_message: bytes | None = None,
) -> Node:
    """The field tree of a channel's schema (``ros2msg``, ``ros2idl``, ``protobuf``,
    ``jsonschema``; an empty or unusable JSON schema falls back to ``first_message``).

    Raises :class:`SchemaTreeError` with the reason when no tree can be built.
    """
    if schema_encoding in ("ros2msg", "ros2idl"):
        return _ros2_tree(schema_name, schema_encoding, schema_data)
    if schema_encoding == "protobuf":
        return _protobuf_tree(schema_name, schema_data)
    if schema_encoding in ("jsonschema", ""):
        return _json_tree(schema_name, schema_data, first_message)
    raise SchemaTreeError(schema_name, f"schema encoding {schema_encoding!r} is not supported")


def decode_first(parse: Callable[[bytes], Any], payload: bytes) -> Any | str:
    """``parse(payload)``, or a reason (a ``str``) when the decoder fails in any way.

    Deeply nested JSON makes ``json.loads`` raise ``RecursionError``; a length prefix
    past the payload makes the CDR decoder raise; both come back as reasons.
    """
    try:
        return parse(payload)
    except RecursionError:
        return "the payload is nested too deeply to decode (RecursionError)"
    except MemoryError:
        return "the payload claims more memory than is available (MemoryError)"
    except Exception as exc:
        return f"undecodable payload ({type(exc).__name__}: {str(exc)[:120]})"


# --------------------------------------------------------------------------- paths
_TOKEN = re.compile(r"\.?([^.\[\]\s]+)|\[(-?\d{1,18})\]")

Step = str | int


def parse_path(path: str) -> tuple[Step, ...]:
    """``"a.b[2].c"`` → ``("a", "b", 2, "c")``; raises :class:`MessagePathError`."""
    if not path or not path.strip():
        raise MessagePathError(path, "is empty")
    steps: list[Step] = []
    pos = 0
    while pos < len(path):
        m = _TOKEN.match(path, pos)
        if m is None or (pos == 0 and path[0] in ".[") or (m.group(1) and pos and path[pos] != "."):
            raise MessagePathError(path, f"is not a message path: unexpected {path[pos:]!r}")
        steps.append(m.group(1) if m.group(1) is not None else int(m.group(2)))
        pos = m.end()
    return tuple(steps)


def _show(steps: Sequence[Step]) -> str:
    out = ""
    for s in steps:
        out += f"[{s}]" if isinstance(s, int) else (f".{s}" if out else s)
    return out


def check_path(tree: Node, path: str) -> Node:
    """The node ``path`` names in ``tree``, or :class:`MessagePathError` saying where the
    path leaves the schema and which fields exist there."""
    steps = parse_path(path)
    node = tree
    for i, step in enumerate(steps):
        here = _show(steps[: i + 1])
        if isinstance(step, int):
            if node.kind is not Kind.ARRAY or node.element is None:
                raise MessagePathError(
                    path,
                    f"'{_show(steps[:i]) or '(message)'}' has type {node.type_name}, not a list",
                )
            if node.length is not None and not -node.length <= step < node.length:
                raise MessagePathError(
                    path,
                    f"index {step} is out of range for '{_show(steps[:i])}' "
                    f"(a fixed array of {node.length})",
                )
            node = node.element
            continue
        if node.kind is Kind.ARRAY:
            raise MessagePathError(
                path,
                f"'{_show(steps[:i])}' is a list ({node.type_name}): "
                f"index it first, e.g. '{_show(steps[:i])}[0].{step}'",
            )
        if node.kind is not Kind.MESSAGE:
            raise MessagePathError(
                path, f"'{_show(steps[:i])}' has type {node.type_name} and has no field '{step}'"
            )
        found = node.child(step)
        if found is None:
            if node.note:
                raise MessagePathError(path, f"'{here}': {node.type_name} is a {node.note}")
            fields = ", ".join(node.field_names) or "none"
            raise MessagePathError(
                path, f"'{step}' is not a field of {node.type_name}; fields: {fields}"
            )
        node = found
    return node


def field_rows(tree: Node) -> list[tuple[str, str]]:
    """(path, type) of every message and leaf node, depth first; arrays show ``[0]``."""
    return [(p, n.type_name) for p, n in _walk(tree, "")]


def _walk(node: Node, prefix: str) -> Iterator[tuple[str, Node]]:
    if prefix:
        yield prefix, node
    if node.kind is Kind.MESSAGE:
        for c in node.children:
            yield from _walk(c, f"{prefix}.{c.name}" if prefix else c.name)
    elif node.kind is Kind.ARRAY and node.element is not None:
        el = node.element
        if el.kind in (Kind.MESSAGE, Kind.ARRAY):
            yield from _walk(el, f"{prefix}[0]") if prefix else iter(())


def walk_nodes(tree: Node) -> list[tuple[str, Node]]:
    """(path, node) pairs as :func:`field_rows` lists them."""
    return list(_walk(tree, ""))


# --------------------------------------------------------------------------- reading
def _fields_of(msg: Any) -> list[str]:
    if isinstance(msg, dict):
        return [str(k) for k in msg]
    desc = getattr(msg, "DESCRIPTOR", None)
    if desc is not None and hasattr(desc, "fields"):
        return [f.name for f in desc.fields]
    for attr in ("__dataclass_fields__", "__slots__"):
        names = getattr(msg, attr, None)
        if names:
            return [str(n) for n in names if not str(n).startswith("_")]
    return [k for k in getattr(msg, "__dict__", {}) if not k.startswith("_")]


def _is_list(v: Any) -> bool:
    if isinstance(v, str | bytes | dict) or not hasattr(v, "__len__"):
        return isinstance(v, bytes)
    return hasattr(v, "__getitem__") and not hasattr(v, "DESCRIPTOR")


class Getter:
    """Reads one message path from decoded messages. Build with :func:`compile_path`."""

    def __init__(self, path: str, steps: tuple[Step, ...]) -> None:
        self.path = path
        self.steps = steps

    def __repr__(self) -> str:
        return f"Getter({self.path!r})"

    def __call__(self, msg: Any) -> Any:
        v = msg
        for i, step in enumerate(self.steps):
            if isinstance(step, int):
                if not _is_list(v):
                    raise MessageFieldError(self.path, f"'{_show(self.steps[:i])}' is not a list")
                n = len(v)
                if not -n <= step < n:
                    raise MessageFieldError(
                        self.path,
                        f"index {step} is out of range: "
                        f"'{_show(self.steps[:i])}' has {n} item{'s' if n != 1 else ''}",
                    )
                v = v[step]
                continue
            v = self._field(v, step, i)
        return v

    def _field(self, v: Any, step: str, i: int) -> Any:
        where = _show(self.steps[:i]) or "the message"
        if isinstance(v, dict):
            if step in v:
                return v[step]
        elif not step.startswith("_") and not _is_list(v) and v is not None:
            desc = getattr(v, "DESCRIPTOR", None)
            if desc is not None and hasattr(desc, "fields_by_name"):
                if step in desc.fields_by_name:
                    return getattr(v, step)
            elif not isinstance(v, str | int | float):
                got = getattr(v, step, _MISSING)
                if got is not _MISSING and not callable(got):
                    return got
        names = _fields_of(v) if not _is_list(v) else []
        listed = f"; fields: {', '.join(names)}" if names else f" ({type(v).__name__})"
        raise MessageFieldError(self.path, f"'{where}' has no field '{step}'{listed}")

    def read_float(self, msg: Any) -> float:
        return as_float(self(msg), self.path)

    def read_str(self, msg: Any) -> str:
        return as_str(self(msg), self.path)

    def read_xyz(self, msg: Any) -> tuple[float, float, float]:
        return as_xyz(self(msg), self.path)

    def read_time_ns(self, msg: Any) -> int:
        return as_time_ns(self(msg), self.path)


_MISSING: Final = object()


def compile_path(path: str) -> Getter:
    """A :class:`Getter` for ``path``; raises :class:`MessagePathError` on bad syntax."""
    return Getter(path, parse_path(path))


def _get(v: Any, name: str) -> Any:
    if isinstance(v, dict):
        return v.get(name, _MISSING)
    return getattr(v, name, _MISSING) if not name.startswith("_") else _MISSING


def _kind_of(v: Any) -> str:
    return "a list" if _is_list(v) else f"a {type(v).__name__} ({_short(v)})"


def _short(v: Any) -> str:
    r = repr(v)
    return r if len(r) <= 40 else r[:37] + "..."


def as_float(value: Any, path: str = "value") -> float:
    """A finite number; bools, strings, NaN and infinities are refused with the reason."""
    if (
        isinstance(value, bool)
        or not isinstance(value, numbers.Real)
        or type(value).__name__ == "bool_"
    ):
        raise MessageFieldError(path, f"is not a number: got {_kind_of(value)}")
    f = float(value)
    if math.isnan(f):
        raise MessageFieldError(path, "is NaN")
    if math.isinf(f):
        raise MessageFieldError(path, f"is {'+' if f > 0 else '-'}infinite")
    return f


def as_str(value: Any, path: str = "value") -> str:
    if not isinstance(value, str):
        raise MessageFieldError(path, f"is not a string: got {_kind_of(value)}")
    return value


def as_xyz(value: Any, path: str = "value") -> tuple[float, float, float]:
    """``{x, y, z}`` (an object or dict with those fields) or a list of three numbers."""
    if _is_list(value) and not isinstance(value, bytes):
        if len(value) != 3:
            raise MessageFieldError(path, f"is a list of {len(value)}, not an {{x, y, z}} value")
        a, b, c = (as_float(value[i], f"{path}[{i}]") for i in range(3))
        return a, b, c
    got = [_get(value, k) for k in "xyz"]
    if any(g is _MISSING for g in got):
        missing = [k for k, g in zip("xyz", got, strict=True) if g is _MISSING]
        raise MessageFieldError(
            path, f"is not an {{x, y, z}} value: no {', '.join(missing)} in {_kind_of(value)}"
        )
    x, y, z = (as_float(g, f"{path}.{k}") for k, g in zip("xyz", got, strict=True))
    return x, y, z


def _int(v: Any, path: str) -> int:
    if isinstance(v, bool) or not isinstance(v, numbers.Integral):
        raise MessageFieldError(path, f"is not an integer: got {_kind_of(v)}")
    return int(v)


def _ns_in_range(ns: int, path: str) -> int:
    """Nanoseconds an int64 column holds (1677..2262); beyond is damage, not a time."""
    if not -(2**63) <= ns < 2**63:
        raise MessageFieldError(path, "is a time out of range (past the year 2262)")
    return ns


def as_time_ns(value: Any, path: str = "value") -> int:
    """Nanoseconds from ``{sec, nanosec}``, ``{sec, nsec}``, ``{seconds, nanos}`` or an
    integer of nanoseconds."""
    if isinstance(value, numbers.Integral) and not isinstance(value, bool):
        return _ns_in_range(int(value), path)
    for sec_name, ns_name in (("sec", "nanosec"), ("sec", "nsec"), ("seconds", "nanos")):
        sec, ns = _get(value, sec_name), _get(value, ns_name)
        if sec is _MISSING or ns is _MISSING:
            continue
        s, n = _int(sec, f"{path}.{sec_name}"), _int(ns, f"{path}.{ns_name}")
        if not 0 <= n < _NS:
            raise MessageFieldError(f"{path}.{ns_name}", f"is {n}, outside 0..999999999")
        return _ns_in_range(s * _NS + n, path)
    raise MessageFieldError(
        path,
        "is not a time: need {sec, nanosec}, {sec, nsec}, {seconds, nanos} or integer "
        f"nanoseconds, got {_kind_of(value)}",
    )
