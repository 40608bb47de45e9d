"""Arrow arrays and tables built from their buffers, without pyarrow's pandas probe.

``pa.array``, ``pa.scalar``, ``Table.from_pylist`` / ``from_pydict`` and
``Schema.empty_table`` look for pandas objects at their first call, which imports pandas:
0.2-0.3 s, a third of a whole ``posetrail ingest`` of a million messages. The paths that
every ingest takes build their arrays here instead, from numpy buffers.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt
import pyarrow as pa

Mask = npt.NDArray[np.bool_]
I64 = npt.NDArray[np.int64]

__all__ = [
    "bools",
    "empty_table",
    "int64_values",
    "numbers",
    "strings_of",
    "table_from_columns",
    "table_from_rows",
]


def int64_values(column: pa.ChunkedArray | pa.Array) -> I64:
    """An int64 column without nulls as numpy (``to_numpy`` probes for pandas too);
    read-only where it is a view of one chunk."""
    chunks = column.chunks if isinstance(column, pa.ChunkedArray) else [column]
    if column.type != pa.int64() or column.null_count:
        raise TypeError(f"int64_values: {column.type} with {column.null_count} null(s)")
    parts = [
        np.frombuffer(c.buffers()[1], dtype=np.int64, count=len(c), offset=8 * c.offset)
        for c in chunks
        if len(c)
    ]
    if not parts:
        return np.empty(0, dtype=np.int64)
    return parts[0] if len(parts) == 1 else np.concatenate(parts)


def empty_table(schema: pa.Schema) -> pa.Table:
    """``schema.empty_table()`` without the pandas import."""
    return pa.Table.from_batches([], schema=schema)


def _validity(mask: Mask | None) -> tuple[pa.Buffer | None, int]:
    if mask is None or not mask.any():
        return None, 0
    return pa.py_buffer(np.packbits(~mask, bitorder="little").tobytes()), int(mask.sum())


def bools(values: Mask, mask: Mask | None = None) -> pa.Array:
    """A boolean array; ``mask`` marks nulls."""
    values = np.ascontiguousarray(values, dtype=np.bool_)
    bits = pa.py_buffer(np.packbits(values, bitorder="little").tobytes())
    validity, nulls = _validity(mask)
    return pa.Array.from_buffers(pa.bool_(), values.size, [validity, bits], nulls)


def numbers(values: npt.ArrayLike, kind: pa.DataType, mask: Mask | None = None) -> pa.Array:
    """A fixed-width numeric array of ``kind`` (its numpy dtype) from ``values``."""
    data = np.ascontiguousarray(values, dtype=kind.to_pandas_dtype())
    validity, nulls = _validity(mask)
    return pa.Array.from_buffers(kind, data.size, [validity, pa.py_buffer(data)], nulls)


def strings_of(values: Sequence[str | None]) -> pa.Array:
    """A string array of Python strings (``None`` → null)."""
    encoded = [b"" if v is None else v.encode("utf-8") for v in values]
    offsets = np.zeros(len(encoded) + 1, dtype=np.int64)
    np.cumsum([len(b) for b in encoded], out=offsets[1:])
    if offsets[-1] >= 2**31:
        raise ValueError("more than 2 GiB of strings in one array")
    mask = np.fromiter((v is None for v in values), dtype=np.bool_, count=len(values))
    validity, nulls = _validity(mask)
    return pa.Array.from_buffers(
        pa.string(),
        len(encoded),
        [validity, pa.py_buffer(offsets.astype(np.int32)), pa.py_buffer(b"".join(encoded))],
        nulls,
    )


def _column(values: list[Any], kind: pa.DataType) -> pa.Array:
    mask = np.fromiter((v is None for v in values), dtype=np.bool_, count=len(values))
    if pa.types.is_string(kind):
        return strings_of(values)
    if pa.types.is_boolean(kind):
        return bools(np.array([bool(v) for v in values], dtype=np.bool_), mask)
    if pa.types.is_integer(kind) or pa.types.is_floating(kind):
        fill = [0 if v is None else v for v in values]
        return numbers(np.array(fill, dtype=kind.to_pandas_dtype()), kind, mask)
    raise TypeError(f"no buffer builder for {kind}")  # callers fall back to pyarrow


def _flat_table(columns: dict[str, list[Any]], schema: pa.Schema) -> pa.Table:
    """TypeError where a field is not flat (string, number, boolean)."""
    return pa.Table.from_arrays([_column(columns[f.name], f.type) for f in schema], schema=schema)


def table_from_columns(columns: dict[str, list[Any]], schema: pa.Schema) -> pa.Table:
    """``pa.Table.from_pydict(columns, schema=schema)`` for flat schemas (strings,
    numbers, booleans); any other field type goes through pyarrow's own converter."""
    try:
        return _flat_table(columns, schema)
    except TypeError:
        return pa.Table.from_pydict(columns, schema=schema)


def table_from_rows(rows: Sequence[dict[str, Any]], schema: pa.Schema) -> pa.Table:
    """``pa.Table.from_pylist(rows, schema=schema)`` for flat schemas (strings, numbers,
    booleans); any other field type goes through pyarrow's own converter."""
    try:
        return _flat_table({f.name: [r.get(f.name) for r in rows] for f in schema}, schema)
    except TypeError:
        return pa.Table.from_pylist(list(rows), schema=schema)
