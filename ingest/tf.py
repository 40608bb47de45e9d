"""The TF tree of a log, with tf2's lookup semantics, column-wise over the TRANSFORMS table.

Every row of the canonical ``TRANSFORMS`` table (mm, quaternion ``qw, qx, qy, qz``) feeds
one tree. A row ``(parent_frame, child_frame, x…qz)`` is ``T_parent_child``:
``p_parent = R · p_child + t``, as in tf2. A link (parent, child) published on a topic
ending in ``tf_static``, or published exactly once in the log, is static and holds at
every time; other links are dynamic and are interpolated at a query time between their
two neighbouring samples by ``log_time_ns`` (linear in translation, slerp in rotation
along the shorter arc). A time outside a dynamic link's samples gives no sample: tf2
calls extrapolation an error, so lookups return a validity mask instead of guessing.

Rules where tf2's own behaviour decides (shared/notes/cell-logs.md):

- A frame has one parent. A frame published under two parents cannot be resolved
  without guessing; it is listed in :attr:`TfTree.conflicts` and any lookup that walks
  through it raises :class:`~ingest.errors.FrameConflictError`. Frames elsewhere in the
  log are unaffected, so one stray publisher does not stop a cell's TCP.
- A static link published several times on ``tf_static`` keeps its newest value (tf2's
  static cache is overwritten). A link that also appears on another topic stays static.
- Two samples of a dynamic link at the same ``log_time`` keep the first (tf2 ignores
  ``TF_REPEATED_DATA``); the dropped rows are counted in :attr:`Link.repeated`.
- Rows with a non-finite value or a zero quaternion are dropped (tf2 rejects
  ``TF_NAN_INPUT``) and counted in :attr:`Link.rejected`; quaternions are renormalised.
- An all-static chain gives one constant pose: :meth:`TfTree.lookup` is valid at every
  time, :meth:`TfTree.sample_times` gives a single time (the newest ``log_time`` among
  the chain's links, when the whole chain is first known) and :meth:`TfTree.static_pose`
  returns it. ``world == target`` is the identity with no sample times.

Everything per sample is numpy over arrays: one ``searchsorted`` per dynamic link, then
batched slerp and quaternion products over chunks that stay in cache. Python loops run
per link and per chunk only.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import NamedTuple

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.compute as pc

from ingest.errors import (
    DynamicChainError,
    FrameConflictError,
    FrameCycleError,
    FrameNotConnectedError,
)
from ingest.schema import TRANSFORMS as TRANSFORMS_SCHEMA

__all__ = [
    "STATIC_TOPIC_SUFFIX",
    "Chain",
    "Link",
    "LinkKind",
    "LinkRows",
    "Pose",
    "PoseColumns",
    "Poses",
    "Samples",
    "Step",
    "TfTree",
    "Tree",
    "clean_quaternions",
]

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
Bool = npt.NDArray[np.bool_]

STATIC_TOPIC_SUFFIX = "tf_static"
_VALUES = ("x_mm", "y_mm", "z_mm", "qw", "qx", "qy", "qz")
_COLUMNS = ("log_time_ns", "parent_frame", "child_frame", *_VALUES, "topic")
_CHUNK = 1 << 13  # samples per pass: 64 kB temporaries stay in cache and off mmap
_ARGSORT_LINKS = 32  # above this many links, one argsort beats a mask per link
_TINY_ANGLE = 1e-9  # below this half-angle slerp's weights are the lerp weights to 1e-18

# One link's samples from one source: log times, on a static topic, values (7, m), clean
_Piece = tuple[I64, Bool, F64, bool]
# A pose as seven component arrays (x, y, z in mm, qw, qx, qy, qz), 0-d for a constant.
_P = tuple[F64, F64, F64, F64, F64, F64, F64]


class LinkKind(StrEnum):
    STATIC = "static"
    DYNAMIC = "dynamic"


@dataclass(frozen=True)
class Link:
    """One (parent, child) link of the tree, as ``posetrail inspect`` prints it."""

    parent: str
    child: str
    kind: LinkKind
    samples: int  # rows kept (1 for a static link)
    published: int  # rows in the log
    repeated: int  # dynamic rows dropped: same log_time as an earlier row
    rejected: int  # rows dropped: non-finite value or zero quaternion
    first_ns: int
    last_ns: int

    @property
    def rate_hz(self) -> float | None:
        """Mean sample rate of a dynamic link; None for a static one or a single instant."""
        span = self.last_ns - self.first_ns
        if self.kind is LinkKind.STATIC or span <= 0:
            return None
        return (self.samples - 1) * 1e9 / span


class LinkRows(NamedTuple):
    """Samples of one link that come without a TRANSFORMS table
    (``ingest.cdr_tf.decode_tf_links``, :meth:`TfTree.tail_parts`)."""

    parent: str
    child: str
    log_time: I64  # (m,)
    v: F64  # (7, m): x, y, z (mm), qw, qx, qy, qz (rows may be strided)
    on_static: bool  # published on a ``tf_static`` topic
    owned: bool = False  # the tree may keep these arrays and clean them in place
    # already cleaned (:func:`clean_quaternions`) and every value finite: not again
    clean: bool = False


class Tree(NamedTuple):
    """A connected tree of frames: its root, then every frame breadth-first (root first)."""

    root: str
    frames: tuple[str, ...]


class Step(NamedTuple):
    """One link of a chain; ``inverted`` when walked child → parent (up from world)."""

    parent: str
    child: str
    inverted: bool
    kind: LinkKind


@dataclass(frozen=True)
class Chain:
    """``T_world_target = S1 · S2 · … · Sk`` over ``steps``, through ``ancestor``."""

    world: str
    target: str
    ancestor: str
    steps: tuple[Step, ...]

    @property
    def nearest_dynamic(self) -> Step | None:
        """The dynamic link nearest ``target``: its log_times are the chain's samples."""
        return next((s for s in reversed(self.steps) if s.kind is LinkKind.DYNAMIC), None)


class Poses(NamedTuple):
    """Lookup results; rows where ``valid`` is False are NaN."""

    valid: Bool  # (n,)
    xyz_mm: F64  # (n, 3)
    quat_wxyz: F64  # (n, 4)


class Samples(NamedTuple):
    """The valid samples of a chain at its sample times."""

    t_ns: I64  # (n,) log_time_ns
    xyz_mm: F64  # (n, 3)
    quat_wxyz: F64  # (n, 4)


class Pose(NamedTuple):
    xyz_mm: F64  # (3,)
    quat_wxyz: F64  # (4,)


@dataclass(frozen=True)
class _Data:
    times: I64  # (m,) strictly increasing log_time_ns
    v: F64  # (7, m): x, y, z, qw, qx, qy, qz (rows contiguous, or strided over samples)


class _Dyn(NamedTuple):
    data: _Data
    inverted: bool
    at: int | None  # the query times are the link's own samples from this index on


class PoseColumns(NamedTuple):
    """Lookup results as component rows; columns where ``valid`` is False are NaN."""

    valid: Bool  # (n,)
    v: F64  # (7, n): x, y, z (mm), qw, qx, qy, qz, each row contiguous


class TfTree:
    """The TF tree of one log. Build with :meth:`from_table`."""

    def __init__(
        self,
        links: dict[tuple[str, str], Link],
        data: dict[tuple[str, str], _Data],
    ) -> None:
        self._links = links
        self._data = data
        by_child: dict[str, list[Link]] = defaultdict(list)
        for link in links.values():
            by_child[link.child].append(link)
        self._parent = {c: ls[0] for c, ls in by_child.items() if len(ls) == 1}
        self._conflicts = {
            c: tuple(sorted((lk.parent, lk.published) for lk in ls))
            for c, ls in by_child.items()
            if len(ls) > 1
        }
        self._frames = frozenset(f for key in links for f in key)

    # --- building -----------------------------------------------------------------

    @classmethod
    def from_table(cls, transforms: pa.Table) -> TfTree:
        """Group a TRANSFORMS table (ingest.schema) into links, sorted by log_time.

        Batch by batch, without combining chunks: each batch's frame names are coded
        against the names seen so far, then every link's rows are gathered straight into
        that link's own arrays (a batch holding one link is a plain slice copy)."""
        return cls.from_parts((), transforms)

    @classmethod
    def from_parts(cls, parts: Sequence[LinkRows], transforms: pa.Table | None = None) -> TfTree:
        """The tree of ``parts`` (each one link's samples) followed by the rows of a
        TRANSFORMS table, as :meth:`from_table` would build it from all of them in that
        order: each link's samples are copied once, into its own arrays."""
        per_link: dict[tuple[str, str], list[_Piece]] = defaultdict(list)
        owned: set[tuple[str, str]] = set()
        for part in parts:
            static = np.full(part.log_time.size, part.on_static)
            per_link[part.parent, part.child].append((part.log_time, static, part.v, part.clean))
            if part.owned:
                owned.add((part.parent, part.child))
        if transforms is not None:
            missing = [c for c in _COLUMNS if c not in transforms.column_names]
            if missing:
                raise ValueError(
                    f"transforms table lacks column(s) {missing}; has {transforms.column_names}"
                )
            if transforms.num_rows:
                names: dict[tuple[str, str], int] = {}
                selected = transforms.select(list(_COLUMNS)).to_batches()
                batches = [b for b in (_Batch.of(x, names) for x in selected) if b.code.size]
                counts = np.zeros(len(names), np.int64)
                for b in batches:
                    counts[b.present] += b.counts
                filled = _gather(batches, counts)
                for name, code in names.items():
                    per_link[name].append((*filled[code], False))
        links: dict[tuple[str, str], Link] = {}
        data: dict[tuple[str, str], _Data] = {}
        for name, got in per_link.items():
            if len(got) == 1 and (name in owned or (transforms is not None and not parts)):
                t, static, v, clean = got[0]  # this tree's own arrays: cleaned in place
                good = np.ones(t.size, np.bool_) if clean else _clean_blocks(v)
            else:
                t, static, v, good = _joined(got)
            if t.size == 0:
                continue
            built = _build(name, t, static, v, good)
            if built is not None:
                links[name], data[name] = built
        return cls(dict(sorted(links.items())), data)

    # --- structure ----------------------------------------------------------------

    @property
    def frames(self) -> tuple[str, ...]:
        return tuple(sorted(self._frames))

    @property
    def links(self) -> tuple[Link, ...]:
        return tuple(self._links.values())

    @property
    def conflicts(self) -> dict[str, tuple[tuple[str, int], ...]]:
        """Frames with more than one parent: frame → ((parent, rows published), …)."""
        return dict(self._conflicts)

    def trees(self) -> list[Tree]:
        """Every connected tree, by root name. A conflicted frame heads its own tree."""
        children: dict[str, list[str]] = defaultdict(list)
        for child, link in self._parent.items():
            children[link.parent].append(child)
        roots = sorted(f for f in self._frames if f not in self._parent)
        seen: set[str] = set()
        out: list[Tree] = []
        # Frames on a cycle have no root; they are picked up, smallest name first, last.
        for root in [*roots, *sorted(self._frames)]:
            if root in seen:
                continue
            order, queue = [], [root]
            seen.add(root)
            while queue:
                f = queue.pop(0)
                order.append(f)
                for c in sorted(children[f]):
                    if c not in seen:
                        seen.add(c)
                        queue.append(c)
            out.append(Tree(root, tuple(order)))
        return out

    def chain(self, world: str, target: str) -> Chain:
        """The links from ``world`` to ``target`` through their common ancestor."""
        for frame in (world, target):
            if frame not in self._frames:
                what = "the world frame" if frame == world else "the target frame"
                raise FrameNotConnectedError(
                    frame, world, self._summary(), f"({what}) is not in the TF tree"
                )
        up_w, up_t = self._up(world), self._up(target)
        if up_w[-1] != up_t[-1]:
            raise FrameNotConnectedError(
                target,
                world,
                self._summary(),
                f"is not connected to world frame '{world}': it hangs below '{up_t[-1]}', "
                f"the world frame below '{up_w[-1]}'",
            )
        at_w = {f: i for i, f in enumerate(up_w)}
        j = next(k for k, f in enumerate(up_t) if f in at_w)
        i = at_w[up_t[j]]
        steps = [
            Step(up_w[k + 1], up_w[k], True, self._links[up_w[k + 1], up_w[k]].kind)
            for k in range(i)
        ]
        steps += [
            Step(up_t[k], up_t[k - 1], False, self._links[up_t[k], up_t[k - 1]].kind)
            for k in range(j, 0, -1)
        ]
        return Chain(world, target, up_t[j], tuple(steps))

    # --- lookups ------------------------------------------------------------------

    def lookup(self, world: str, target: str, t_ns: npt.ArrayLike) -> Poses:
        """``T_world_target`` at each time; ``valid`` is False outside a dynamic link."""
        t = np.asarray(t_ns)
        if t.ndim != 1 or not np.issubdtype(t.dtype, np.integer):
            raise ValueError(f"t_ns must be 1-D integer nanoseconds, got {t.dtype} {t.shape}")
        return self._evaluate(self.chain(world, target), t.astype(np.int64, copy=False))

    def lookup_columns(
        self,
        world: str,
        target: str,
        t_ns: npt.ArrayLike,
        *,
        last_use: bool = False,
        compiled: bool = False,
    ) -> PoseColumns:
        """:meth:`lookup` as seven contiguous component rows, without the (n, 3) and
        (n, 4) copies: what a columnar table is built from. With ``last_use`` (the
        tree is not used afterwards) the rows are written over the samples of a link
        read at its own sample times, when there is one: no fresh (7, n) array. With
        ``compiled``, a chain whose dynamic links are all read at their own samples is
        composed sample by sample once ``ingest.cdr_tf_kernel`` has loaded its kernel
        in the background (the same functions, the same rows bit for bit)."""
        t = np.asarray(t_ns)
        if t.ndim != 1 or not np.issubdtype(t.dtype, np.integer):
            raise ValueError(f"t_ns must be 1-D integer nanoseconds, got {t.dtype} {t.shape}")
        chain = self.chain(world, target)
        t = t.astype(np.int64, copy=False)
        return self._compose(chain, t, last_use=last_use, compiled=compiled)

    def sample_times(self, world: str, target: str) -> I64:
        """The log_times of the dynamic link nearest ``target`` (see the module notes)."""
        chain = self.chain(world, target)
        near = chain.nearest_dynamic
        if near is not None:
            return self._data[near.parent, near.child].times.copy()
        if not chain.steps:
            return np.empty(0, np.int64)
        return np.array([max(self._links[s.parent, s.child].last_ns for s in chain.steps)])

    def samples(self, world: str, target: str) -> Samples:
        """``T_world_target`` at :meth:`sample_times`, only where every link has data."""
        chain = self.chain(world, target)
        t = self.sample_times(world, target)
        poses = self._evaluate(chain, t)
        if poses.valid.all():
            return Samples(t, poses.xyz_mm, poses.quat_wxyz)
        ok = poses.valid
        return Samples(t[ok], poses.xyz_mm[ok], poses.quat_wxyz[ok])

    def tail(self, before_ns: int | None = None) -> pa.Table:
        """What a later stretch of the same log needs from this one, as TRANSFORMS rows:
        every static link's value (on a ``tf_static`` topic, so it stays static) and the
        last sample before ``before_ns`` of every dynamic link (all samples when None), so
        that interpolation reaches across a cut between two stretches."""
        rows: dict[str, list[object]] = {c: [] for c in _COLUMNS}
        for part in self.tail_parts(before_ns):
            rows["log_time_ns"].append(int(part.log_time[0]))
            rows["parent_frame"].append(part.parent)
            rows["child_frame"].append(part.child)
            for j, c in enumerate(_VALUES):
                rows[c].append(float(part.v[j, 0]))
            rows["topic"].append("/" + STATIC_TOPIC_SUFFIX if part.on_static else "/tf")
        rows["stamp_ns"] = list(rows["log_time_ns"])
        return pa.table(rows, schema=TRANSFORMS_SCHEMA)

    def tail_parts(self, before_ns: int | None = None) -> list[LinkRows]:
        """:meth:`tail` as :class:`LinkRows`, for :meth:`from_parts`."""
        out: list[LinkRows] = []
        for (parent, child), link in self._links.items():
            d = self._data[(parent, child)]
            if link.kind is LinkKind.STATIC:
                # Static by its topic stays so; static for being published once here may
                # be a slow dynamic link: a plain topic lets later samples say which.
                i, static = 0, link.published > 1
            else:
                n = (
                    d.times.size
                    if before_ns is None
                    else int(np.searchsorted(d.times, before_ns, side="left"))
                )
                if n == 0:
                    continue
                i, static = n - 1, False
            # copies: the tree's own samples may be written over (lookup_columns)
            t, v = d.times[i : i + 1].copy(), d.v[:, i : i + 1].copy()
            out.append(LinkRows(parent, child, t, v, static))
        return out

    def static_pose(self, world: str, target: str) -> Pose:
        """The constant ``T_world_target`` of an all-static chain (e.g. ``T_W_O``)."""
        chain = self.chain(world, target)
        near = chain.nearest_dynamic
        if near is not None:
            raise DynamicChainError(world, target, (near.parent, near.child))
        poses = self._evaluate(chain, np.zeros(1, np.int64))
        return Pose(poses.xyz_mm[0], poses.quat_wxyz[0])

    # --- internals ----------------------------------------------------------------

    def _up(self, frame: str) -> list[str]:
        """``frame``, its parent, … up to its root."""
        path, seen = [frame], {frame}
        while True:
            f = path[-1]
            if f in self._conflicts:
                raise FrameConflictError(f, list(self._conflicts[f]))
            link = self._parent.get(f)
            if link is None:
                return path
            if link.parent in seen:
                cycle = [*path[path.index(link.parent) :], link.parent]
                raise FrameCycleError(cycle[::-1])  # parent → child order, as links read
            path.append(link.parent)
            seen.add(link.parent)

    def _summary(self) -> list[tuple[str, tuple[str, ...]]]:
        return [(t.root, t.frames) for t in self.trees()]

    def _evaluate(self, chain: Chain, t: I64) -> Poses:
        valid, out = self._compose(chain, t)
        return Poses(valid, np.ascontiguousarray(out[:3].T), np.ascontiguousarray(out[3:].T))

    def _compose(
        self, chain: Chain, t: I64, *, last_use: bool = False, compiled: bool = False
    ) -> PoseColumns:
        """Compose the chain at ``t``. A dynamic link whose own samples ``t`` are (the
        chain's sample times, or a link published in the same messages) is read as is;
        the others are interpolated. ``last_use``: see :meth:`lookup_columns` (a chunk
        of such a link's samples is read before its poses are written over it, and no
        other chunk reads them)."""
        plan: list[_P | _Dyn] = []
        for step in chain.steps:
            d = self._data[step.parent, step.child]
            if step.kind is LinkKind.DYNAMIC:
                plan.append(_Dyn(d, step.inverted, _own_samples(d.times, t)))
                continue
            p = _const(d.v[:, 0])
            p = _inv(p) if step.inverted else p
            last = plan[-1] if plan else None
            if last is None or isinstance(last, _Dyn):
                plan.append(p)
            else:  # consecutive static links fold into one constant before any batch work
                plan[-1] = _mul(last, p)
        n = len(t)
        own = [
            p.data.v[:, p.at : p.at + n]
            for p in plan
            if isinstance(p, _Dyn) and p.at is not None and p.data.v.strides[1] == p.data.v.itemsize
        ]
        out = own[-1] if last_use and own else np.empty((7, n))
        valid = np.ones(n, np.bool_)
        if compiled and n and _compose_compiled(plan, out):
            return PoseColumns(valid, out)
        for s in range(0, n, _CHUNK):
            e = min(s + _CHUNK, n)
            tc, ok = t[s:e], valid[s:e]
            acc: _P | None = None
            for item in plan:
                if isinstance(item, _Dyn):
                    if item.at is not None:
                        rows = item.data.v[:, item.at + s : item.at + e]
                        if rows.strides[1] != rows.itemsize:  # samples of a store, strided:
                            rows = np.ascontiguousarray(rows)  # one transposing copy a chunk
                        p = _rows(rows)
                    else:
                        p, inside = _interp(item.data, tc)
                        ok &= inside
                    p = _inv(p) if item.inverted else p
                else:
                    p = item
                acc = p if acc is None else _mul(acc, p)
            acc = _const(np.array([0.0, 0, 0, 1, 0, 0, 0])) if acc is None else acc
            for j in range(7):
                out[j, s:e] = acc[j]
        if not valid.all():
            out[:, ~valid] = np.nan
        return PoseColumns(valid, out)


def _compose_compiled(plan: list[_P | _Dyn], out: F64) -> bool:
    """The plan composed into ``out`` by ``ingest.cdr_tf_kernel``'s compiled loop, when
    every dynamic link is read at its own samples (one to four of them) and the kernel
    has loaded; False when it was not."""
    dyn = [p for p in plan if isinstance(p, _Dyn)]
    if not 1 <= len(dyn) <= 4 or any(p.at is None for p in dyn):
        return False
    from ingest import cdr_tf_kernel

    run = cdr_tf_kernel.compose_kernel_soon()
    if run is None:
        return False
    kinds, which, inverted, at = [], [], [], []
    arrays: list[F64] = []
    consts: list[list[float]] = []
    for p in plan:
        if isinstance(p, _Dyn):
            kinds.append(1)
            which.append(len(arrays))
            inverted.append(int(p.inverted))
            arrays.append(p.data.v)
            at.append(p.at)
        else:  # a folded constant: 1-element arrays, as the chunked loop broadcasts them
            kinds.append(0)
            which.append(len(consts))
            inverted.append(0)
            consts.append([float(np.asarray(c).reshape(-1)[0]) for c in p])
    arrays += [arrays[0]] * (4 - len(arrays))  # unused slots: any array of the same kind
    d0, d1, d2, d3 = arrays
    k, w, inv, a = (np.asarray(x, np.int64) for x in (kinds, which, inverted, at))
    run(k, w, inv, d0, d1, d2, d3, a, np.asarray(consts, np.float64).reshape(-1, 7), out)
    return True


def _own_samples(times: I64, t: I64) -> int | None:
    """``i`` when ``t`` is ``times[i : i + len(t)]``: tf2 gives a link's own sample at
    its own time, so there is nothing to search or interpolate."""
    n, m = t.size, times.size
    if n == 0 or n > m:
        return None
    i = int(np.searchsorted(times, t[0], side="left"))
    if i + n > m or times[i + n - 1] != t[-1] or not np.array_equal(times[i : i + n], t):
        return None
    return i


# --- building helpers ---------------------------------------------------------------


def _np(col: pa.ChunkedArray | pa.Array) -> npt.NDArray[np.generic]:
    if isinstance(col, pa.ChunkedArray):
        col = col.combine_chunks() if col.num_chunks != 1 else col.chunk(0)
    out: npt.NDArray[np.generic] = col.to_numpy(zero_copy_only=False)
    return out


def _local_codes(col: pa.Array) -> tuple[I64, list[str]]:
    """Integer codes of one batch's string column and the names they index."""
    if not pa.types.is_dictionary(col.type):
        col = pc.dictionary_encode(col)
    names: list[str] = col.dictionary.to_pylist()
    codes = col.indices.to_numpy(zero_copy_only=False)
    return codes.astype(np.int64, copy=False), names


def _on_static(col: pa.Array) -> Bool:
    """Rows published on a topic ending in ``tf_static``."""
    if pa.types.is_dictionary(col.type):
        hit = _np(pc.ends_with(col.dictionary, STATIC_TOPIC_SUFFIX)).astype(np.bool_)
        out: Bool = hit[col.indices.to_numpy(zero_copy_only=False)]
        return out
    return _np(pc.ends_with(col, STATIC_TOPIC_SUFFIX)).astype(np.bool_, copy=False)


class _Batch(NamedTuple):
    """One record batch of a TRANSFORMS table as numpy views, its rows coded by link."""

    code: npt.NDArray[np.int32]  # (n,) link code of each row
    present: I64  # the link codes in this batch
    counts: I64  # rows of each present link
    log_time: I64
    on_static: Bool
    values: list[F64]  # x, y, z, qw, qx, qy, qz

    @classmethod
    def of(cls, batch: pa.RecordBatch, names: dict[tuple[str, str], int]) -> _Batch:
        pcode, pnames = _local_codes(batch.column(1))
        ccode, cnames = _local_codes(batch.column(2))
        key = pcode * len(cnames) + ccode
        span = len(pnames) * len(cnames)
        if span <= 1 << 20:
            per_key = np.bincount(key, minlength=span)
            keys = np.flatnonzero(per_key)
            counts = per_key[keys]
        else:
            keys, counts = np.unique(key, return_counts=True)
        lut = {
            int(k): names.setdefault(
                (pnames[k // len(cnames)], cnames[k % len(cnames)]), len(names)
            )
            for k in keys.tolist()
        }
        present = np.array([lut[int(k)] for k in keys.tolist()], np.int64)
        if keys.size == 1:
            code = np.full(key.size, present[0], np.int32)
        elif span <= 1 << 20:
            table = np.zeros(span, np.int32)
            table[keys] = present
            code = table[key]
        else:
            code = present[np.searchsorted(keys, key)].astype(np.int32)
        log_time = _np(batch.column(0)).astype(np.int64, copy=False)
        values = [
            _np(batch.column(3 + j)).astype(np.float64, copy=False) for j in range(len(_VALUES))
        ]
        return cls(code, present, counts, log_time, _on_static(batch.column(10)), values)


def _gather(batches: list[_Batch], counts: I64) -> list[tuple[I64, Bool, F64]]:
    """Every link's (log_time, on_static, (7, m) values) in table order, one write each."""
    out = [
        (np.empty(int(n), np.int64), np.empty(int(n), np.bool_), np.empty((7, int(n))))
        for n in counts.tolist()
    ]
    at = np.zeros(counts.size, np.int64)
    for b in batches:
        if b.present.size == 1:  # one link in the batch: copies of the whole columns
            code, n = int(b.present[0]), b.code.size
            t, st, v = out[code]
            a = int(at[code])
            t[a : a + n] = b.log_time
            st[a : a + n] = b.on_static
            for j, col in enumerate(b.values):
                v[j, a : a + n] = col
            at[code] += n
            continue
        if b.present.size <= _ARGSORT_LINKS:
            groups = [(int(c), np.flatnonzero(b.code == c)) for c in b.present.tolist()]
        else:
            order = np.argsort(b.code, kind="stable")
            bounds = np.cumsum(np.bincount(b.code, minlength=counts.size)[np.sort(b.present)])
            groups = [(int(b.code[r[0]]), r) for r in np.split(order, bounds[:-1]) if r.size]
        for code, rows in groups:
            t, st, v = out[code]
            a, n = int(at[code]), rows.size
            np.take(b.log_time, rows, out=t[a : a + n])
            np.take(b.on_static, rows, out=st[a : a + n])
            for j, col in enumerate(b.values):
                np.take(col, rows, out=v[j, a : a + n])
            at[code] += n
    return out


def clean_quaternions(v: F64) -> None:
    """The quaternions (rows 3–6) of samples ``v`` (7, m) renormalised in place, as the
    tree cleans every link's samples (``ingest.cdr_tf`` does it as it decodes)."""
    w, x, y, z = v[3:]
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        # in this order: what einsum("ij,ij->j") sums for rows, whatever their strides
        v[3:] /= np.sqrt(((w * w + x * x) + y * y) + z * z)


def _clean(v: F64) -> Bool:
    """Quaternions (rows 3–6) renormalised in place; which columns are all finite."""
    clean_quaternions(v)
    good: Bool = np.asarray(np.isfinite(v).all(axis=0), np.bool_)
    return good


_JOIN_BLOCK = 1 << 14  # columns cleaned at a time: they stay in cache


def _clean_blocks(v: F64) -> Bool:
    """:func:`_clean` a block of columns at a time (no full-size temporaries)."""
    good = np.empty(v.shape[1], np.bool_)
    for s in range(0, v.shape[1], _JOIN_BLOCK):
        good[s : s + _JOIN_BLOCK] = _clean(v[:, s : s + _JOIN_BLOCK])
    return good


def _joined(got: list[_Piece]) -> tuple[I64, Bool, F64, Bool]:
    """One link's pieces end to end, each cleaned (:func:`_clean`, unless it is clean
    already) as it is copied in: no full-size temporaries."""
    n = sum(g[0].size for g in got)
    t, static, v = np.empty(n, np.int64), np.empty(n, np.bool_), np.empty((7, n))
    good = np.empty(n, np.bool_)
    a = 0
    for gt, gs, gv, clean in got:
        b = a + gt.size
        t[a:b], static[a:b], v[:, a:b] = gt, gs, gv
        if clean:
            good[a:b] = True
            a = b
            continue
        for s in range(a, b, _JOIN_BLOCK):
            e = min(s + _JOIN_BLOCK, b)
            good[s:e] = _clean(v[:, s:e])
        a = b
    return t, static, v, good


def _build(
    name: tuple[str, str], t: I64, on_static: Bool, v: F64, good: Bool
) -> tuple[Link, _Data] | None:
    """One link from its rows in table order, cleaned (``good``: all finite): sorted,
    the bad rows dropped, static or dynamic."""
    published = t.size
    if not (t[1:] >= t[:-1]).all():
        order = np.argsort(t, kind="stable")
        t, on_static, v, good = t[order], on_static[order], v[:, order], good[order]
    rejected = published - int(np.count_nonzero(good))
    if rejected:
        t, on_static, v = t[good], on_static[good], v[:, good]
    if t.size == 0:
        return None
    repeated = 0
    if on_static.any() or published == 1:
        kind = LinkKind.STATIC
        keep = np.flatnonzero(on_static)[-1:] if on_static.any() else np.array([0])
        t, v = t[keep], v[:, keep]
    else:
        kind = LinkKind.DYNAMIC
        first = np.ones(len(t), np.bool_)
        np.not_equal(t[1:], t[:-1], out=first[1:])
        repeated = len(t) - int(np.count_nonzero(first))
        if repeated:
            t, v = t[first], v[:, first]
    link = Link(
        *name,
        kind=kind,
        samples=len(t),
        published=published,
        repeated=repeated,
        rejected=rejected,
        first_ns=int(t[0]),
        last_ns=int(t[-1]),
    )
    # v as given: a strided (7, m) view of (m, 7) samples is read in place
    return link, _Data(np.ascontiguousarray(t), v)


# --- batched rigid-body algebra (components, scalar-first quaternions) -----------------


def _const(v: F64) -> _P:
    return _rows(v.reshape(7, 1))


def _rows(v: F64) -> _P:
    return (v[0], v[1], v[2], v[3], v[4], v[5], v[6])


def _rotate(w: F64, x: F64, y: F64, z: F64, vx: F64, vy: F64, vz: F64) -> tuple[F64, F64, F64]:
    """``R(q) · v`` as ``v + w·t + u × t`` with ``t = 2 u × v`` (u the vector part)."""
    tx = 2.0 * (y * vz - z * vy)
    ty = 2.0 * (z * vx - x * vz)
    tz = 2.0 * (x * vy - y * vx)
    return (
        vx + w * tx + (y * tz - z * ty),
        vy + w * ty + (z * tx - x * tz),
        vz + w * tz + (x * ty - y * tx),
    )


def _mul(a: _P, b: _P) -> _P:
    """``T_a · T_b``: rotation ``q_a ⊗ q_b`` (Hamilton), translation ``R_a t_b + t_a``."""
    ax, ay, az, aw, ai, aj, ak = a
    bx, by, bz, bw, bi, bj, bk = b
    rx, ry, rz = _rotate(aw, ai, aj, ak, bx, by, bz)
    return (
        rx + ax,
        ry + ay,
        rz + az,
        aw * bw - ai * bi - aj * bj - ak * bk,
        aw * bi + ai * bw + aj * bk - ak * bj,
        aw * bj - ai * bk + aj * bw + ak * bi,
        aw * bk + ai * bj - aj * bi + ak * bw,
    )


def _inv(a: _P) -> _P:
    """``T⁻¹ = (q*, −R(q*) t)``."""
    x, y, z, w, i, j, k = a
    rx, ry, rz = _rotate(w, -i, -j, -k, x, y, z)
    return (-rx, -ry, -rz, w, -i, -j, -k)


def _interp(d: _Data, t: I64) -> tuple[_P, Bool]:
    """A dynamic link at ``t``: lerp + slerp between the neighbouring samples, and
    whether ``t`` lies within the link's samples."""
    times = d.times
    m = len(times)
    inside = (t >= times[0]) & (t <= times[-1])
    if m == 1:
        return _const(d.v[:, 0]), inside
    i = np.searchsorted(times, t, side="right") - 1
    np.clip(i, 0, m - 2, out=i)
    t0 = times[i]
    a = (t - t0) / (times[i + 1] - t0)
    x0, y0, z0, w0, i0, j0, k0 = d.v[:, i]
    x1, y1, z1, w1, i1, j1, k1 = d.v[:, i + 1]
    dot = w0 * w1 + i0 * i1 + j0 * j1 + k0 * k1
    # q and −q are one rotation: flip the far neighbour so slerp takes the shorter arc.
    sign = np.copysign(1.0, dot)
    # θ from arccos loses digits near 0, but sin(aθ)/sin(θ) ≈ a·(1 + (1−a²)θ²/6) hardly
    # depends on θ there, so the weights stay exact to rounding.
    theta = np.arccos(np.minimum(np.abs(dot), 1.0))
    small = theta < _TINY_ANGLE
    sin_t = np.where(small, 1.0, np.sin(theta))
    s0 = np.where(small, 1.0 - a, np.sin((1.0 - a) * theta) / sin_t)
    s1 = np.where(small, a, np.sin(a * theta) / sin_t) * sign
    pose = (
        x0 + a * (x1 - x0),
        y0 + a * (y1 - y0),
        z0 + a * (z1 - z0),
        s0 * w0 + s1 * w1,
        s0 * i0 + s1 * i1,
        s0 * j0 + s1 * j1,
        s0 * k0 + s1 * k1,
    )
    return pose, inside
