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
from typing import Any, Final, cast

import numpy as np
import numpy.typing as npt

from . import tf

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

ComposeKernel = Callable[[I64, I64, I64, F64, F64, F64, F64, I64, F64, F64], None]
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
_loading: list[Future[tuple[Kernel | None, ComposeKernel | None]]] = []


def _load_both() -> tuple[Kernel | None, ComposeKernel | None]:
    return kernel(), compose_kernel()


def _loaded() -> tuple[Kernel | None, ComposeKernel | None]:
    """Both kernels once loaded, else Nones: the first call starts loading them on a
    thread of their own (numba's import and the cached code: ~0.5 s, once a process),
    so that a read goes on with numpy meanwhile."""
    with _lock:
        if not _loading:
            pool = ThreadPoolExecutor(1, thread_name_prefix="tf-kernels")
            _loading.append(pool.submit(_load_both))
    loading = _loading[0]
    if not loading.done() or loading.exception() is not None:
        return None, None  # numpy meanwhile (and if they cannot load: the reference path)
    return loading.result()


def kernel_soon() -> Kernel | None:
    """The compiled decoding once it has loaded in the background (:func:`_loaded`)."""
    return _loaded()[0]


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


def _compose_own(
    kinds: I64,
    which: I64,
    inverted: I64,
    d0: F64,
    d1: F64,
    d2: F64,
    d3: F64,
    at: I64,
    consts: F64,
    out: F64,
) -> None:
    """``ingest.tf``'s chain composition, sample by sample, for a chain whose dynamic
    links are all read at their own samples: item ``k`` of the plan is the constant
    ``consts[which[k]]`` (``kinds[k] == 0``) or dynamic link ``which[k]`` (``d0``…``d3``,
    its samples from ``at[which[k]]`` on), inverted where ``inverted[k]``. The same
    functions as the numpy path (``ingest.tf._mul`` / ``_inv``, compiled as they are),
    so the same operations in the same order. ``out`` may be one link's own samples:
    each sample is read before its pose is written."""
    n = out.shape[1]
    for i in range(n):
        acc = (0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)
        first = True
        for k in range(kinds.size):
            w = which[k]
            if kinds[k] == 0:
                c = consts[w]
                p = (c[0], c[1], c[2], c[3], c[4], c[5], c[6])
            else:
                d = d0 if w == 0 else d1 if w == 1 else d2 if w == 2 else d3
                j = at[w] + i
                p = (d[0, j], d[1, j], d[2, j], d[3, j], d[4, j], d[5, j], d[6, j])
                if inverted[k]:
                    p = _inv(p)
            acc = p if first else _mul(acc, p)
            first = False
        for r in range(7):
            out[r, i] = acc[r]


# the numpy path's own algebra, called on scalars here (numba: registered as jitable)
_inv: Any = tf._inv
_mul: Any = tf._mul


def compose_kernel_soon() -> ComposeKernel | None:
    """:func:`_compose_own` once it has loaded in the background (:func:`_loaded`)."""
    return _loaded()[1]


def compose_kernel() -> ComposeKernel | None:
    """:func:`_compose_own` compiled and loaded (cached on disk), or None without numba."""
    with _compiling:
        return _compose_compiled()


@functools.cache
def _compose_compiled() -> ComposeKernel | None:
    try:
        import numba
    except ImportError:  # pragma: no cover - numba is a dependency
        return None
    from numba.extending import register_jitable

    for callee in (tf._rotate, tf._mul, tf._inv):  # the numpy path's own algebra
        register_jitable(error_model="numpy")(callee)
    run = cast(
        ComposeKernel,
        numba.njit(nogil=True, cache=True, boundscheck=False, error_model="numpy")(_compose_own),
    )
    i64 = np.zeros(1, np.int64)
    for d in (np.zeros((7, 1)), np.zeros((7, 2))[:, :1]):  # own arrays, a store's rows
        run(i64, i64, i64, d, d, d, d, i64, np.zeros((1, 7)), np.zeros((7, 0)))
    return run
