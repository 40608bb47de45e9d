"""Arrow ↔ numpy helpers of the correct stage: columns in, lookups, columns out.

Input tables cast to their canonical schemas, columns as numpy arrays (points,
quaternions, string codes over one shared dictionary), the as-of join of keyed time
series, group/position indices, nullable output columns and the output tables with
their provenance columns.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import numpy.typing as npt
import pyarrow as pa

from correct.errors import TableSchemaError
from correct.schema import Provenance
from ingest.schema import SCHEMAS as IN_SCHEMAS
from ingest.schema import Role

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
Bool = npt.NDArray[np.bool_]


def _canonical(role: Role, table: pa.Table | None) -> pa.Table:
    target: pa.Schema = IN_SCHEMAS[role]
    if table is None:
        return target.empty_table()
    missing = [name for name in target.names if name not in table.column_names]
    if missing:
        raise TableSchemaError(
            role.value, f"missing columns {missing}; received columns {table.column_names}"
        )
    selected = table.select(target.names)
    if selected.schema.equals(target, check_metadata=True):
        return selected  # canonical already (as ingest writes it): no cast
    try:
        return selected.cast(target)
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError, pa.ArrowTypeError) as exc:
        raise TableSchemaError(role.value, f"cannot cast to the canonical schema: {exc}") from exc


def _np(table: pa.Table, name: str) -> npt.NDArray[np.generic]:
    column = table.column(name)
    if column.num_chunks == 0:
        return np.asarray(pa.array([], type=column.type).to_numpy(zero_copy_only=False))
    # Chunks joined by Arrow (faster than numpy's join, into Arrow's pool), then viewed.
    return np.asarray(column.combine_chunks().to_numpy(zero_copy_only=False))


def _f(table: pa.Table, name: str) -> F64:
    return np.asarray(_np(table, name), dtype=np.float64)


def _i(table: pa.Table, name: str) -> I64:
    return np.asarray(_np(table, name), dtype=np.int64)


def _xyz(table: pa.Table, prefix: str = "") -> F64:
    return np.stack([_f(table, f"{prefix}{c}_mm") for c in "xyz"], axis=-1).reshape(-1, 3)


def _planes(table: pa.Table, rows: I64, prefix: str = "") -> F64:
    """``(3, len(rows))``: the x, y and z coordinates of ``rows``, each contiguous."""
    out = np.empty((3, rows.size))
    for i, c in enumerate("xyz"):
        np.take(_f(table, f"{prefix}{c}_mm"), rows, out=out[i], mode="clip")  # rows valid
    return out


def _quat(table: pa.Table, prefix: str = "") -> F64:
    return np.stack([_f(table, f"{prefix}{c}") for c in ("qw", "qx", "qy", "qz")], -1).reshape(
        -1, 4
    )


def _string(values: pa.ChunkedArray | pa.Array) -> pa.Array:
    if isinstance(values, pa.ChunkedArray):
        values = values.combine_chunks()
    return values.cast(pa.string())


def _codes(*columns: pa.ChunkedArray | pa.Array) -> list[I64]:
    """Integer codes of string columns over one shared dictionary."""
    arrays = [_string(c) for c in columns]
    joined = pa.concat_arrays(arrays) if arrays else pa.array([], pa.string())
    codes = np.asarray(
        joined.dictionary_encode().indices.to_numpy(zero_copy_only=False), dtype=np.int64
    )
    bounds = np.cumsum([len(a) for a in arrays])[:-1]
    return list(np.split(codes, bounds))


def _take(values: pa.ChunkedArray | pa.Array, rows: I64) -> pa.Array:
    return _string(values).take(pa.array(rows, type=pa.int64()))


def _asof(
    key_code: I64,
    key_time: I64,
    q_code: I64,
    q_time: I64,
    *,
    earliest_fallback: bool,
) -> I64:
    """For each query, the key row with the same code and the latest time <= the query.

    Ties go to the later row. With ``earliest_fallback`` a query earlier than all keys
    of its code gets the earliest of them. -1 where no key of that code exists.
    """
    n = key_code.size
    if n == 0 or q_code.size == 0:
        return np.full(q_code.size, -1, dtype=np.int64)
    order = np.lexsort((np.arange(n), key_time, key_code))
    sc, st = key_code[order], key_time[order]
    # Rank the times jointly so that (code, rank) packs into one sortable int64.
    _, inverse = np.unique(np.concatenate([st, q_time]), return_inverse=True)
    m = int(inverse.max()) + 2
    packed_k = sc * m + inverse[:n]
    packed_q = q_code * m + inverse[n:]
    pos = np.searchsorted(packed_k, packed_q, side="right") - 1
    safe = np.clip(pos, 0, n - 1)
    found = (pos >= 0) & (sc[safe] == q_code)
    if earliest_fallback:
        first = np.searchsorted(sc, q_code, side="left")
        first_safe = np.clip(first, 0, n - 1)
        has = (first < n) & (sc[first_safe] == q_code)
        pos = np.where(found, pos, np.where(has, first_safe, -1))
        found = found | has
    return np.where(found, order[np.clip(pos, 0, n - 1)], -1).astype(np.int64)


def _segments_of(counts: I64) -> tuple[I64, I64]:
    """Flattened (group, position-in-group) indices for groups of the given sizes."""
    total = int(counts.sum())
    group = np.repeat(np.arange(counts.size, dtype=np.int64), counts)
    starts = np.cumsum(counts) - counts
    within = np.arange(total, dtype=np.int64) - np.repeat(starts, counts)
    return group, within


def _f64_col(values: F64) -> pa.Array:
    v = np.asarray(values, dtype=np.float64)
    nan = np.isnan(v)
    # Without a NaN no mask: the same array (no validity bitmap either way), built faster.
    return pa.array(v, type=pa.float64(), mask=nan if nan.any() else None)


def _i64_col(values: I64, valid: Bool | None = None) -> pa.Array:
    mask = None if valid is None else ~valid
    return pa.array(np.asarray(values, dtype=np.int64), type=pa.int64(), mask=mask)


def _table(
    schema: pa.Schema, columns: Mapping[str, pa.Array], n: int, prov: Provenance
) -> pa.Table:
    cols = dict(columns)
    for name in ("source_file", "source_sha256", "posetrail_version", "config_hash"):
        cols[name] = _repeat(getattr(prov, name), n)
    return pa.Table.from_arrays([cols[f.name] for f in schema], schema=schema)


def _repeat(text: str, n: int) -> pa.Array:
    """``n`` times ``text``: ``pa.repeat``'s array, written as two buffers.

    A path table's provenance columns are some 15 MB a segment: the value bytes are
    copied in doubling blocks (a few large copies), into Arrow's pool, which keeps its
    pages from one segment to the next."""
    data = text.encode()
    size = n * len(data)
    if size >= 1 << 31:  # beyond 32-bit offsets: pyarrow's own way
        return pa.repeat(pa.scalar(text, pa.string()), n)
    offsets = pa.allocate_buffer(4 * (n + 1))
    np.multiply(
        np.arange(n + 1, dtype=np.int32),
        np.int32(len(data)),
        out=np.frombuffer(offsets, dtype=np.int32),
    )
    values = pa.allocate_buffer(size)
    if size:
        out = np.frombuffer(values, dtype=np.uint8)
        out[: len(data)] = np.frombuffer(data, dtype=np.uint8)
        done = len(data)
        while done < size:
            step = min(done, size - done)
            out[done : done + step] = out[:step]
            done += step
    return pa.StringArray.from_buffers(n, offsets, values)


def _reason_column(parts: list[tuple[Bool, npt.NDArray[np.str_]]], n: int) -> pa.Array:
    """Join per-part findings (in order) with "; "; "" where a part has none."""
    joined = np.full(n, "", dtype=object)
    for flag, text in parts:
        head = joined[flag]
        sep = np.where(head == "", "", "; ").astype(object)
        joined[flag] = head + sep + np.asarray(text, dtype=object)
    return pa.array(joined, type=pa.string())
