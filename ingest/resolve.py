"""Resolution of a mapped log, segment by segment: parts, nominal geometry, frames, TCP.

A mapped message alone does not say everything a canonical row needs. Once per segment
(``ingest.reader.LogReader`` cuts segments just before part starts), :class:`Resolver`

- gives each mapped feature its part (its ``part_id`` path, else the part whose window
  ``[start, end]`` holds its ``log_time``), its nominal point and normal from
  ``[programs.<program_id>]``, and its coordinates in ``{O}``: ``p_O = T_W_O⁻¹ · p_W`` for
  points measured in ``frames.world``, with ``T_W_O`` the part's fixture at its start;
- overrides the nominal point of posetrail's own FeatureMeasurement rows whose feature
  the program defines (the definition wins; differences over 1e-6 mm are noted);
- with ``[frames]``: computes the TCP ``world → tcp`` from the TF tree at the contract's
  sample times, and replaces the raw TF rows by one ``T_W_O`` row per part start (parent
  ``base``, child the part's fixture id), which ``correct`` reads as any calibration.

The TF tree of a segment is built from the static links seen so far, the last sample of
every dynamic link before the segment (``TfTree.tail``, so interpolation crosses the
cut) and the rows already read past the cut. With ``[frames]`` the raw TF rows are not
kept, so a log's CDR ``/tf`` channels come here undecoded (:meth:`Resolver.take_tf`):
their links' samples go straight into the tree (``ingest.cdr_tf.decode_tf_links``,
``TfTree.from_parts``) without a TRANSFORMS table in between. Everything per row is an
Arrow or numpy operation; Python loops run per fixture and per distinct reason only.
"""

from __future__ import annotations

import sys
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Final

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.compute as pc

from . import wellknown as wk
from .arrowbuild import numbers
from .cdr_tf import Layouts, decode_tf_links
from .columnar import repeat_str
from .errors import TfError
from .mapping import Frames, LogMapping
from .schema import SCHEMAS, Role
from .tf import STATIC_TOPIC_SUFFIX, LinkRows, TfTree, clean_quaternions

Piece = tuple[
    npt.NDArray[np.uint8], npt.NDArray[np.int64], npt.NDArray[np.int64], npt.NDArray[np.int64]
]

__all__ = ["Resolver"]

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
Bool = npt.NDArray[np.bool_]

NOMINAL_NOTE_MM: Final = 1e-6
_MAX_EXPECTED: Final = 1 << 25  # samples a store reserves at most on the summary's word
# TF messages on a channel from which its decoding (and TCP samples from which their
# composition) is compiled (ingest.cdr_tf_kernel). numba's load, once a process, is
# ~0.55 s (its import and the first compiled call's set-up, mostly holding the GIL: a
# load in the background slows the read about as much), against 110-200 ns saved a
# message: a fresh process reading the 8-hour cell log (2.2M /tf messages, 4.5M links)
# took 4.94-5.49 s with it and 4.65-5.30 s without (4 each, interleaved). From
# _COMPILED_FROM, or from _COMPILED_LOADED_FROM once numba is in this process anyway
# (a JSON or solver kernel paid its load).
_COMPILED_FROM: Final = 5_000_000
_COMPILED_LOADED_FROM: Final = 1_000_000


def _worth_compiling(n: int) -> bool:
    return n >= _COMPILED_FROM or (n >= _COMPILED_LOADED_FROM and "numba" in sys.modules)


_SEP: Final = "\x00"
_XYZ: Final = ("x", "y", "z")

REASON_OUTSIDE: Final = "feature outside every part's window (no part_id path)"
REASON_NO_START: Final = "feature measured for a part that never started"


def _np(table: pa.Table, name: str) -> npt.NDArray[Any]:
    return np.asarray(table.column(name).to_numpy(zero_copy_only=False))


def _rotate_inverse(q: F64, v: F64) -> F64:
    """``R(q)ᵀ · v`` row-wise for unit quaternions ``q`` (n, 4) wxyz and vectors (n, 3)."""
    w, u = q[:, :1], -q[:, 1:]
    t = 2.0 * np.cross(u, v)
    out: F64 = v + w * t + np.cross(u, t)
    return out


def _index(values: pa.Array | pa.ChunkedArray, universe: Sequence[str]) -> I64:
    """Position of each value in ``universe``; -1 for null or absent."""
    idx = pc.index_in(values, value_set=pa.array(list(universe), pa.string()))
    return np.asarray(pc.fill_null(idx, -1).to_numpy(zero_copy_only=False), np.int64)


@dataclass(frozen=True)
class _Defs:
    """Every configured feature definition as arrays, keyed ``program \\x00 feature``."""

    keys: tuple[str, ...]
    points: F64  # (m, 3)
    normals: F64  # (m, 3), NaN for a point feature
    sigmas: F64  # (m,), NaN when not given
    programs: frozenset[str]

    @classmethod
    def of(cls, mapping: LogMapping) -> _Defs:
        keys, points, normals, sigmas = [], [], [], []
        for program, defs in mapping.programs.items():
            for fid, d in defs.items():
                keys.append(f"{program}{_SEP}{fid}")
                points.append(d.point)
                normals.append(d.normal or (np.nan, np.nan, np.nan))
                sigmas.append(np.nan if d.sigma_mm is None else d.sigma_mm)
        return cls(
            tuple(keys),
            np.asarray(points, np.float64).reshape(-1, 3),
            np.asarray(normals, np.float64).reshape(-1, 3),
            np.asarray(sigmas, np.float64),
            frozenset(mapping.programs),
        )


@dataclass(frozen=True)
class _Starts:
    """The part starts of one segment, with each part's ``T_W_O`` where it is known."""

    t: I64
    part_id: pa.Array
    program_id: pa.Array
    fixture_id: pa.Array
    xyz: F64  # (n, 3) T_W_O translation, mm
    quat: F64  # (n, 4) T_W_O rotation, wxyz
    known: Bool  # (n,)


@dataclass
class Resolver:
    """Resolves one log's mapped rows, segment by segment (see the module docstring)."""

    mapping: LogMapping
    problems: list[str] = field(default_factory=list)
    _tail: pa.Table | None = None  # TfTree.tail of the segments so far
    _tail_parts: list[LinkRows] = field(default_factory=list)  # ... with [frames]
    _stores: dict[tuple[str, str, bool], _LinkStore] = field(default_factory=dict)  # take_tf's
    _layouts: dict[str, Layouts] = field(default_factory=dict)  # ... and each topic's layouts
    # messages on each topic, from the file's summary (a capacity hint for take_tf's stores)
    expected: dict[str, int] = field(default_factory=dict)
    _part_index: dict[str, int] = field(default_factory=dict)
    _part_programs: list[str] = field(default_factory=list)
    _said: set[str] = field(default_factory=set)
    _defs: _Defs | None = None

    def __post_init__(self) -> None:
        self._defs = _Defs.of(self.mapping)

    @property
    def frames(self) -> Frames:
        return self.mapping.frames or Frames()

    def _problem(self, text: str) -> None:
        if text not in self._said:
            self._said.add(text)
            self.problems.append(text)

    # ------------------------------------------------------------------ one segment
    def resolve(
        self,
        out: dict[Role, pa.Table],
        mapped: pa.Table,
        *,
        lo: int | None,
        cut: int | None,
        ahead_tf: pa.Table | None = None,
    ) -> Counter[tuple[str, str]]:
        """Replace ``out``'s rows by resolved ones in place; the lost rows by (topic, reason)."""
        lost: Counter[tuple[str, str]] = Counter()
        events = out[Role.PART_EVENT]
        starts = self._starts(events)
        in_world = bool(mapped.num_rows) and bool(np.any(_np(mapped, "in_world")))
        if self.mapping.frames is not None or in_world:
            tree = self._tree(out[Role.TRANSFORM], ahead_tf, cut)
            starts = self._fixtures(tree, starts)
            if self.mapping.frames is not None:
                out[Role.TRANSFORM] = _calibration_rows(starts)
                if self.frames.tcp is not None:
                    out[Role.TCP_POSE] = self._tcp(tree, lo, cut)
        native = out[Role.FEATURE]
        if native.num_rows and self.mapping.programs:
            out[Role.FEATURE] = self._override(native)
        if mapped.num_rows:
            rows = self._features(mapped, events, starts, lost)
            if rows.num_rows:
                both = pa.concat_tables([out[Role.FEATURE], rows])
                out[Role.FEATURE] = both.sort_by("log_time_ns")
        return lost

    def _starts(self, events: pa.Table) -> _Starts:
        is_start = pc.equal(events.column("event"), wk.EVENT_START)
        sel = events.filter(is_start) if events.num_rows else events
        part = sel.column("part_id").combine_chunks()
        program = sel.column("program_id").combine_chunks()
        # the parts seen so far, so that a feature finds its part's program later on
        for pid, prog in zip(part.to_pylist(), program.to_pylist(), strict=True):
            if pid not in self._part_index:
                self._part_index[pid] = len(self._part_programs)
                self._part_programs.append(prog)
            else:
                self._part_programs[self._part_index[pid]] = prog
        n = sel.num_rows
        return _Starts(
            _np(sel, "log_time_ns").astype(np.int64),
            part,
            program,
            sel.column("fixture_id").combine_chunks(),
            np.zeros((n, 3)),
            np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)),
            np.zeros(n, bool),
        )

    # ------------------------------------------------------------------ the TF tree
    @property
    def tf_sink(self) -> Callable[[list[Piece], str], tuple[Counter[str], list[Piece]]] | None:
        """:meth:`take_tf` when this log's TF rows feed the tree alone (``[frames]``)."""
        return self.take_tf if self.mapping.frames is not None else None

    def take_tf(self, pieces: list[Piece], topic: str) -> tuple[Counter[str], list[Piece]]:
        """A CDR TF channel's messages, for the tree alone (``[frames]`` set): the reasons
        of those lost, and the pieces of those left to the per-message decoder (whose
        rows come back as TRANSFORMS rows)."""
        static = topic.endswith(STATIC_TOPIC_SUFFIX)
        expected = self.expected.get(topic, 0)

        def sink_for(parent: str, child: str) -> _LinkStore:
            key = (parent, child, static)
            store = self._stores.get(key)
            if store is None:
                store = self._stores[key] = _LinkStore(*key, expected)
            return store

        known = self._layouts.setdefault(topic, Layouts())
        # compiled (once loaded) for a channel large enough to pay numba's load
        compiled = None if _worth_compiling(expected) else False
        _, lost, rest = decode_tf_links(pieces, sink_for, known, compiled=compiled)
        return lost, rest

    def _tree(self, tf: pa.Table, ahead: pa.Table | None, cut: int | None) -> TfTree:
        """This segment's tree: what earlier segments left (static links, the last sample
        of each dynamic link), its own rows and those already read past the cut."""
        if self.mapping.frames is not None:
            tables = [x for x in (tf, ahead) if x is not None and x.num_rows]
            rows = pa.concat_tables(tables) if tables else None
            # the last (or only) segment's tree keeps the stores' arrays as they are
            stored = [s.rows(owned=cut is None) for s in self._stores.values()]
            tree = TfTree.from_parts([*self._tail_parts, *stored], rows)
            self._tail_parts = tree.tail_parts(cut)
            kept = [] if cut is None else _samples_from(stored, cut)
            before, self._stores = self._stores, {}
            for part in kept:
                key = (part.parent, part.child, part.on_static)
                store = self._stores.get(key)
                if store is None:
                    store = self._stores[key] = _LinkStore(*key, before[key].expected)
                store.add(part.log_time, part.v, clean=part.clean)
            return tree
        pieces = [x for x in (self._tail, tf, ahead) if x is not None and x.num_rows]
        rows = pa.concat_tables(pieces) if pieces else SCHEMAS[Role.TRANSFORM].empty_table()
        tree = TfTree.from_table(rows)
        self._tail = tree.tail(cut)
        return tree

    def _lookup(self, tree: TfTree, target: str, t_ns: I64) -> tuple[Bool, F64, F64] | None:
        try:
            got = tree.lookup(self.frames.world, target, t_ns)
        except TfError as exc:
            self._problem(str(exc))
            return None
        return got.valid, got.xyz_mm, got.quat_wxyz

    def _fixtures(self, tree: TfTree, s: _Starts) -> _Starts:
        """``T_W_O`` of every part start: ``world → frames.fixture`` (the template) with a
        ``[frames]`` table, else the contract's child-frame rule (fixture id, then
        ``workpiece``). A part whose fixture frame is unknown keeps identity."""
        xyz, quat, known = s.xyz.copy(), s.quat.copy(), s.known.copy()
        fixtures = np.asarray(s.fixture_id.to_pylist(), dtype=object)
        templated = self.mapping.frames is not None and self.frames.fixture is not None
        for fixture in sorted(set(fixtures.tolist())):  # per fixture, a handful per log
            sel = np.flatnonzero(fixtures == fixture)
            names = (
                [self.frames.fixture_frame(fixture)] if templated else [fixture, wk.WORKPIECE_FRAME]
            )
            name = next((n for n in names if n and n in tree.frames), None)
            got = None if name is None else self._lookup(tree, name, s.t[sel])
            if got is None:
                if self.mapping.frames is not None:
                    self._problem(
                        f"fixture frame {names[0]!r} is not in the TF tree: the parts on"
                        f" fixture {fixture!r} are corrected with identity"
                    )
                continue
            valid, p, q = got
            xyz[sel[valid]] = p[valid]
            quat[sel[valid]] = q[valid]
            known[sel[valid]] = True
        return _Starts(s.t, s.part_id, s.program_id, s.fixture_id, xyz, quat, known)

    def _tcp(self, tree: TfTree, lo: int | None, cut: int | None) -> pa.Table:
        world, tcp = self.frames.world, self.frames.tcp
        assert tcp is not None
        empty = SCHEMAS[Role.TCP_POSE].empty_table()
        try:
            t = tree.sample_times(world, tcp)
        except TfError as exc:
            self._problem(f"TCP {world} → {tcp}: {exc}")
            return empty
        # the segment's stretch [lo, cut) of the sorted sample times: a slice, no copy
        a = 0 if lo is None else int(np.searchsorted(t, lo, side="left"))
        b = t.size if cut is None else int(np.searchsorted(t, cut, side="left"))
        t = t[a : max(a, b)]
        if not t.size:
            return empty
        try:
            big = _worth_compiling(t.size)
            got = tree.lookup_columns(world, tcp, t, last_use=True, compiled=big)  # last use
        except TfError as exc:
            self._problem(str(exc))
            return empty
        valid, v = got
        if not valid.all():
            t, v = t[valid], v[:, valid]
        n = t.size
        # From numpy buffers: pa.repeat's fresh Arrow memory costs 0.1 s a column here
        time_ns = numbers(t, pa.int64())
        columns = [
            time_ns,
            time_ns,
            repeat_str(world, n),
            *(numbers(v[j], pa.float64()) for j in range(7)),
            repeat_str(f"tf:{world}->{tcp}", n),
        ]
        return pa.Table.from_arrays(columns, schema=SCHEMAS[Role.TCP_POSE])

    # ------------------------------------------------------------------ features
    def _programs_of(self, parts: pa.Array | pa.ChunkedArray) -> tuple[I64, pa.Array]:
        """Index of each part among the parts seen (-1: never started), and its program."""
        idx = _index(parts, list(self._part_index))
        programs = pa.array(self._part_programs, pa.string())
        prog = pc.take(programs, pa.array(np.where(idx >= 0, idx, 0))) if len(programs) else None
        if prog is None:
            return idx, pa.nulls(len(idx), pa.string())
        return idx, pc.if_else(pa.array(idx >= 0), prog, pa.scalar(None, pa.string()))

    def _definitions(self, programs: pa.Array, features: pa.Array | pa.ChunkedArray) -> I64:
        defs = self._defs
        assert defs is not None
        keys = pc.binary_join_element_wise(programs, features, _SEP)
        return _index(keys, defs.keys)

    def _override(self, native: pa.Table) -> pa.Table:
        """posetrail's own measurements: a configured definition replaces the nominal."""
        defs = self._defs
        assert defs is not None
        _, programs = self._programs_of(native.column("part_id"))
        d = self._definitions(programs, native.column("feature_id"))
        hit = d >= 0
        if not hit.any():
            return native
        old = np.column_stack([_np(native, f"nominal_{k}_mm") for k in _XYZ])
        new = np.where(hit[:, None], defs.points[np.where(hit, d, 0)], old)
        diff = np.abs(new - old).max(axis=1)
        n_diff = int(np.count_nonzero(diff > NOMINAL_NOTE_MM))
        if n_diff:
            self._problem(
                f"{n_diff} measured feature(s) logged a nominal point that differs from its"
                f" definition in [programs] by up to {diff.max():.6g} mm: the definition wins"
            )
        normal = np.where(hit[:, None], defs.normals[np.where(hit, d, 0)], np.nan)
        for i, k in enumerate(_XYZ):
            col = native.schema.get_field_index(f"nominal_{k}_mm")
            native = native.set_column(col, f"nominal_{k}_mm", pa.array(new[:, i]))
            col = native.schema.get_field_index(f"normal_{k}")
            native = native.set_column(
                col, f"normal_{k}", pa.array(normal[:, i], mask=np.isnan(normal[:, i]))
            )
        return native

    def _features(
        self,
        mapped: pa.Table,
        events: pa.Table,
        starts: _Starts,
        lost: Counter[tuple[str, str]],
    ) -> pa.Table:
        defs = self._defs
        assert defs is not None
        t = _np(mapped, "log_time_ns").astype(np.int64)
        # A feature without a part id belongs to the part whose window holds its log_time.
        part = pc.coalesce(mapped.column("part_id"), _window_parts(events, t))
        part_idx, programs = self._programs_of(part)
        d = self._definitions(programs, mapped.column("feature_id"))
        has_part = np.asarray(pc.is_valid(part).to_numpy(zero_copy_only=False), bool)
        started = part_idx >= 0
        program_defined = np.asarray(
            pc.is_in(programs, value_set=pa.array(sorted(defs.programs), pa.string()))
            .fill_null(False)
            .to_numpy(zero_copy_only=False),
            bool,
        )
        keep = has_part & started & (d >= 0)
        if not keep.all():
            self._count_lost(mapped, programs, has_part, started, program_defined, keep, lost)
        di = np.where(keep, d, 0)
        meas = np.column_stack([_np(mapped, f"{k}_mm") for k in _XYZ])
        # Points measured in {W}: into {O} with their part's T_W_O (at its start).
        world = _np(mapped, "in_world").astype(bool) & keep
        if world.any() and starts.t.size:
            at = _index(part, starts.part_id.to_pylist())
            pose_ok = world & (at >= 0)
            at = np.where(pose_ok, at, 0)
            pose_ok &= starts.known[at]
            if pose_ok.any():
                meas[pose_ok] = _rotate_inverse(
                    starts.quat[at[pose_ok]], meas[pose_ok] - starts.xyz[at[pose_ok]]
                )
        sigma = np.asarray(
            mapped.column("sigma_mm").to_numpy(zero_copy_only=False), np.float64
        )  # null → NaN
        sigma = np.where(np.isnan(sigma), defs.sigmas[di], sigma)
        sigma = np.where(np.isnan(sigma), 0.0, sigma)  # 0 = unknown, as the contract says
        k = np.flatnonzero(keep)
        nominal, normal = defs.points[di[k]], defs.normals[di[k]]
        cols: dict[str, Any] = {
            "log_time_ns": t[k],
            "stamp_ns": _np(mapped, "stamp_ns")[k],
            "part_id": pc.take(part, pa.array(k)),
            "feature_id": pc.take(mapped.column("feature_id"), pa.array(k)),
        }
        for i, c in enumerate(_XYZ):
            cols[f"nominal_{c}_mm"] = nominal[:, i]
        for i, c in enumerate(_XYZ):
            cols[f"measured_{c}_mm"] = meas[k, i]
        cols["sigma_mm"] = sigma[k]
        for i, c in enumerate(_XYZ):
            cols[f"normal_{c}"] = pa.array(normal[:, i], mask=np.isnan(normal[:, i]))
        cols["sensor_id"] = pc.take(mapped.column("sensor_id"), pa.array(k))
        cols["topic"] = pc.take(mapped.column("topic"), pa.array(k))
        return pa.table(cols, schema=SCHEMAS[Role.FEATURE])

    @staticmethod
    def _count_lost(
        mapped: pa.Table,
        programs: pa.Array,
        has_part: Bool,
        started: Bool,
        program_defined: Bool,
        keep: Bool,
        lost: Counter[tuple[str, str]],
    ) -> None:
        """The reason of every dropped row, counted per (topic, reason)."""
        gone = np.flatnonzero(~keep)
        topic = np.asarray(pc.take(mapped.column("topic"), pa.array(gone)).to_pylist(), object)
        fid = pc.take(mapped.column("feature_id"), pa.array(gone)).to_pylist()
        prog = pc.take(programs, pa.array(gone)).to_pylist()
        for j, row in enumerate(gone.tolist()):  # lost rows only: the reasons are text
            if not has_part[row]:
                why = REASON_OUTSIDE
            elif not started[row]:
                why = REASON_NO_START
            elif not program_defined[row]:
                why = (
                    f"program {prog[j]!r} has no feature definitions"
                    f" ([programs.{prog[j]!r}] features or features_file)"
                )
            else:
                why = f"feature {fid[j]!r} is not defined for program {prog[j]!r}"
            lost[(topic[j], why)] += 1


class _LinkStore:
    """One link's samples from one kind of topic, in arrival order, as the tree reads
    them: log times (cap,) and values (7, cap), each row contiguous, filled in place by
    the decoder (:class:`ingest.cdr_tf.LinkSink`) with their quaternions cleaned
    already. Once a link outgrows its first room, the store takes the channel's
    expected message count at once (the file summary's, or the reader's guess: pages
    never written cost nothing); past that it grows fourfold."""

    def __init__(self, parent: str, child: str, on_static: bool, expected: int = 0) -> None:
        self.parent, self.child, self.on_static = parent, child, on_static
        self.t = np.empty(0, np.int64)
        self.v = np.empty((7, 0))
        self.n = 0  # samples committed
        self._pending: list[int] = []  # sizes of the reservations not committed yet
        self._moved = 0  # how far the oldest reservation sits past ``n``
        self.expected = min(max(expected, 0), _MAX_EXPECTED)

    def reserve(self, m: int) -> tuple[I64, F64]:
        """Room for ``m`` more samples after those reserved already: their times (m,)
        and values (7, m)."""
        start = self.n + self._moved + sum(self._pending)
        end = start + m
        if end > self.t.size:
            # Room never written costs no memory: grow by four, copying seldom; the
            # expected count once a link has outgrown its first room (a link seldom
            # published beside busy ones keeps small rows, not huge pages per row)
            cap = max(end, 4 * self.t.size, self.expected if self.t.size else 1 << 12)
            try:
                t, v = np.empty(cap, np.int64), np.empty((7, cap))
            except MemoryError:  # an expected count too large to reserve
                cap = max(end, 2 * self.t.size)
                t, v = np.empty(cap, np.int64), np.empty((7, cap))
            t[:start] = self.t[:start]
            v[:, :start] = self.v[:, :start]
            self.t, self.v = t, v
        self._pending.append(m)
        return self.t[start:end], self.v[:, start:end]

    def commit(self, m: int, keep: Bool | None) -> None:
        """The oldest reservation (``m`` samples) is written; ``keep`` those kept (None:
        all). The samples kept move up to the last committed one."""
        assert self._pending and self._pending[0] == m
        self._pending.pop(0)
        a = self.n
        src = a + self._moved
        if keep is None:
            if src != a:
                self.t[a : a + m] = self.t[src : src + m]
                self.v[:, a : a + m] = self.v[:, src : src + m]
            k = m
        else:
            k = int(np.count_nonzero(keep))
            self.t[a : a + k] = self.t[src : src + m][keep]
            self.v[:, a : a + k] = self.v[:, src : src + m][:, keep]
        self.n += k
        # the next reservation sits where it was reserved: this one's dropped samples on
        self._moved = 0 if not self._pending else self._moved + m - k

    def add(self, t: I64, v: F64, *, clean: bool) -> None:
        """Append samples ``t`` with values ``v`` (7, m), cleaning them unless ``clean``."""
        rt, rv = self.reserve(t.size)
        rt[...] = t
        rv[...] = v
        if not clean:
            clean_quaternions(rv)
        self.commit(t.size, None)

    def rows(self, *, owned: bool) -> LinkRows:
        """The samples so far; the store must not grow afterwards (views of its buffers)."""
        n = self.n
        return LinkRows(
            self.parent, self.child, self.t[:n], self.v[:, :n], self.on_static, owned, True
        )


def _samples_from(parts: list[LinkRows], cut: int) -> list[LinkRows]:
    """The samples at or after ``cut``: the next segment's (read ahead of its start)."""
    out = []
    for p in parts:
        keep = p.log_time >= cut
        if keep.all():
            out.append(p)
        elif keep.any():
            out.append(p._replace(log_time=p.log_time[keep], v=p.v[:, keep]))
    return out


def _window_parts(events: pa.Table, t: I64) -> pa.Array:
    """The part whose window ``[start, end]`` holds each time; null outside every window."""
    n = t.size
    if events.num_rows == 0 or n == 0:
        return pa.nulls(n, pa.string())
    ev = events.sort_by("log_time_ns")
    et = _np(ev, "log_time_ns").astype(np.int64)
    is_start = np.asarray(pc.equal(ev.column("event"), wk.EVENT_START).to_numpy(), bool)
    # the latest event at or before t: inside when it is a start, or an end exactly at t
    j = np.searchsorted(et, t, side="right") - 1
    ok = j >= 0
    jj = np.where(ok, j, 0)
    inside = ok & (is_start[jj] | (et[jj] == t))
    parts = pc.take(ev.column("part_id"), pa.array(jj))
    return pc.if_else(pa.array(inside), parts, pa.scalar(None, pa.string())).combine_chunks()


def _calibration_rows(s: _Starts) -> pa.Table:
    """One ``T_W_O`` row per part start whose fixture frame is known, as ``correct`` reads."""
    k = np.flatnonzero(s.known)
    n = k.size
    return pa.table(
        {
            "log_time_ns": s.t[k],
            "stamp_ns": s.t[k],
            "parent_frame": pa.repeat(wk.BASE_FRAME, n) if n else pa.array([], pa.string()),
            "child_frame": pc.take(s.fixture_id, pa.array(k)),
            "x_mm": s.xyz[k, 0],
            "y_mm": s.xyz[k, 1],
            "z_mm": s.xyz[k, 2],
            "qw": s.quat[k, 0],
            "qx": s.quat[k, 1],
            "qy": s.quat[k, 2],
            "qz": s.quat[k, 3],
            "topic": pa.repeat("tf:fixture", n) if n else pa.array([], pa.string()),
        },
        schema=SCHEMAS[Role.TRANSFORM],
    )
