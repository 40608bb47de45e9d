"""One compiled pass over a TF channel's messages of one layout (``ingest.cdr_tf``).

For the messages of one payload size, :func:`_fit_and_decode` checks each message's
counts and frame names against its layout a word at a time, reads every transform's seven
doubles in place (unaligned, through a byte-strided view of the chunk), converts metres
to mm, normalises the quaternion, checks it as :func:`ingest.cdr_tf.decode_tf_links`
does and cleans it once more as the TF tree does (``ingest.tf.clean_quaternions``),
writing the messages kept one after another. The arithmetic is numpy's, operation for
operation and in the same order (no fused multiply-add, no reassociation): the values
are bit for bit those of the numpy path, which stays the reference and the fallback
without numba.

Status of each message: ``NO_FIT`` (another layout's, or the per-message decoder's),
``KEPT``, or lost as ``NON_FINITE`` / ``NOT_UNIT`` (its first failing transform's
reason).
"""

from __future__ import annotations

import functools
import math
import threading
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Final, cast

import numpy as np
import numpy.typing as npt

__all__ = ["KEPT", "NON_FINITE", "NOT_UNIT", "NO_FIT", "kernel", "kernel_soon"]

NO_FIT: Final = 0
KEPT: Final = 1
NON_FINITE: Final = 2
NOT_UNIT: Final = 3

U8 = npt.NDArray[np.uint8]
I8 = npt.NDArray[np.int8]
I64 = npt.NDArray[np.int64]
F64 = npt.NDArray[np.float64]

U64 = npt.NDArray[np.uint64]

Kernel = Callable[[U8, F64, U64, I64, I64, U64, U64, I64, I64, float, float, I64, F64, I8], int]


def _fit_and_decode(
    buf: U8,
    f8: F64,
    w8: U64,
    starts: I64,
    check_at: I64,
    check_mask: U64,
    check_want: U64,
    values_at: I64,
    log_times: I64,
    mm_per_m: float,
    tol: float,
    out_t: I64,
    out_v: F64,
    status: I8,
) -> int:
    """``status`` of each message at ``starts`` (all of one payload size); the kept
    ones' log times and values (7 rows a transform) written to ``out_t`` / ``out_v``
    one after another; returns how many were kept. ``f8[i]`` / ``w8[i]`` are the
    double / the little-endian word at byte ``i`` of ``buf``; the checked bytes are
    the ``check_mask`` bytes of the words at payload offsets ``check_at``, which must
    be ``check_want``."""
    kept = 0
    n = buf.size
    for i in range(starts.size):
        s = starts[i]
        fit = True
        for c in range(check_at.size):
            a = s + check_at[c]
            if a + 8 <= n:
                word = w8[a]
            else:  # the last word of the buffer: its bytes one by one
                word = np.uint64(0)
                for k in range(n - a):
                    word |= np.uint64(buf[a + k]) << np.uint64(8 * k)
            if (word & check_mask[c]) != check_want[c]:
                fit = False
                break
        if not fit:
            status[i] = NO_FIT
            continue
        why = KEPT
        for j in range(values_at.size):
            b = s + values_at[j]
            x = f8[b] * mm_per_m
            y = f8[b + 8] * mm_per_m
            z = f8[b + 16] * mm_per_m
            qx = f8[b + 24]
            qy = f8[b + 32]
            qz = f8[b + 40]
            qw = f8[b + 48]
            norm = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
            w1 = qw / norm
            x1 = qx / norm
            y1 = qy / norm
            z1 = qz / norm
            finite = math.isfinite(x) and math.isfinite(y) and math.isfinite(z)
            if why == KEPT and not (finite and abs(norm - 1.0) <= tol):
                why = NOT_UNIT if finite else NON_FINITE
            again = math.sqrt(((w1 * w1 + x1 * x1) + y1 * y1) + z1 * z1)
            r = 7 * j
            out_v[r, kept] = x
            out_v[r + 1, kept] = y
            out_v[r + 2, kept] = z
            out_v[r + 3, kept] = w1 / again
            out_v[r + 4, kept] = x1 / again
            out_v[r + 5, kept] = y1 / again
            out_v[r + 6, kept] = z1 / again
        status[i] = why
        if why == KEPT:
            out_t[kept] = log_times[i]
            kept += 1
    return kept


_lock = threading.Lock()
_loading: list[Future[Kernel | None]] = []


def kernel_soon() -> Kernel | None:
    """The compiled kernel once it is loaded, else None: the first call starts loading
    it on a thread of its own (numba's import and the cached code: ~0.5 s, once a
    process), so that a read goes on column-wise meanwhile."""
    with _lock:
        if not _loading:
            _loading.append(ThreadPoolExecutor(1, thread_name_prefix="tf-kernel").submit(kernel))
    loading = _loading[0]
    if not loading.done() or loading.exception() is not None:
        return None  # column-wise meanwhile (and if it cannot load: the reference path)
    return loading.result()


def kernel() -> Kernel | None:
    """:func:`_fit_and_decode` compiled (cached on disk next to this module) and loaded
    for the argument types a read passes, or None without numba. numpy's error model:
    a zero quaternion gives NaN, as in numpy."""
    with _compiling:  # the loading thread and a caller at once: one load
        return _compiled()


_compiling = threading.Lock()


@functools.cache
def _compiled() -> Kernel | None:
    try:
        import numba
    except ImportError:  # pragma: no cover - numba is a dependency; a platform without it
        return None
    run = cast(
        Kernel,
        numba.njit(nogil=True, cache=True, boundscheck=False, error_model="numpy")(_fit_and_decode),
    )
    # load (or compile) it now, for the types of a read: a chunk's read-only bytes and
    # their unaligned views, index and output arrays of the reader's own making
    buf = np.frombuffer(bytes(16), np.uint8)
    f8 = np.ndarray(shape=(9,), dtype="<f8", buffer=buf, strides=(1,))
    w8 = np.ndarray(shape=(9,), dtype="<u8", buffer=buf, strides=(1,))
    i64, u64 = np.zeros(0, np.int64), np.zeros(0, np.uint64)
    run(
        buf,
        f8,
        w8,
        i64,
        i64,
        u64,
        u64,
        i64,
        i64,
        1.0,
        1.0,
        i64,
        np.zeros((0, 0)),
        np.zeros(0, np.int8),
    )
    return run
