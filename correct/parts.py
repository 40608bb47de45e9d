"""Part events of one log → the parts, each with its time window.

Association rule (shared/CONTRACT.md, refined where the contract is silent): events
are ordered per ``part_id`` by ``log_time_ns`` (log order on ties). A ``start``
immediately followed, in its part's sequence, by an ``end`` makes a complete part with
window ``[start, end]`` (both inclusive). A ``start`` followed by another ``start`` of
the same part, or by nothing, is ``incomplete``: ``end_ns`` is null and its window runs
up to just before the next ``start`` event of *any* part (the robot has moved on) or,
if there is none, to the last log time of the log. An ``end`` not preceded by its
part's ``start`` is no part; it is reported in ``CorrectResult.warnings``.
``part_seq`` is the order of the start events in the log; metadata (``job_id``,
``program_id``, ``fixture_id``) comes from the start event.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from correct.tables import I64, Bool, _codes, _i, _string, _take

EVENT_START = "start"
EVENT_END = "end"
_MAX_NAMED = 10  # part ids quoted in one warning


def _name_list(names: list[str], total: int | None = None) -> str:
    quoted = ", ".join(repr(s) for s in names[:_MAX_NAMED])
    more = (len(names) if total is None else total) - _MAX_NAMED
    return quoted + (f" and {more} more" if more > 0 else "")


@dataclass(frozen=True)
class _Parts:
    """Per-part arrays, in ``part_seq`` order."""

    start_row: I64  # row of the start event
    start_ns: I64
    end_ns: I64
    complete: Bool
    window_end_ns: I64  # inclusive


def _find_parts(events: pa.Table, last_log_ns: int, warnings: list[str]) -> _Parts:
    n_ev = events.num_rows
    time = _i(events, "log_time_ns")
    kind = _string(events.column("event"))
    is_start = np.asarray(pc.equal(kind, EVENT_START).to_numpy(zero_copy_only=False), dtype=bool)
    is_end = np.asarray(pc.equal(kind, EVENT_END).to_numpy(zero_copy_only=False), dtype=bool)
    other = ~(is_start | is_end)
    if np.any(other):
        values = pc.unique(kind.filter(pa.array(other))).to_pylist()
        warnings.append(
            f"{int(other.sum())} part event(s) with an unknown event value ignored: "
            f"{_name_list([str(v) for v in values])}"
        )
    (pid,) = _codes(events.column("part_id"))
    rows = np.flatnonzero(~other)
    order = rows[np.lexsort((rows, time[rows], pid[rows]))]
    sp, ss, se = pid[order], is_start[order], is_end[order]
    same_next = np.zeros(order.size, dtype=bool)
    same_next[:-1] = sp[:-1] == sp[1:]
    next_end = np.zeros(order.size, dtype=bool)
    next_end[:-1] = se[1:]
    prev_start = np.zeros(order.size, dtype=bool)
    prev_start[1:] = ss[:-1] & same_next[:-1]
    closed = ss & same_next & next_end
    orphan = se & ~prev_start
    if np.any(orphan):
        orphan_rows = order[orphan]
        names = _take(events.column("part_id"), orphan_rows[:_MAX_NAMED]).to_pylist()
        warnings.append(
            f"{orphan_rows.size} end event(s) without a start event ignored, part_id "
            f"{_name_list([str(s) for s in names], orphan_rows.size)}"
        )
    start_pos = np.flatnonzero(ss)
    end_pos = np.clip(start_pos + 1, 0, max(order.size - 1, 0))
    start_row = order[start_pos]
    complete = closed[start_pos]
    end_row = np.where(complete, order[end_pos] if order.size else 0, -1)
    # part_seq: the order of the start events in the log.
    seq = np.lexsort((start_row, time[start_row]))
    start_row, complete, end_row = start_row[seq], complete[seq], end_row[seq]
    start_ns = time[start_row]
    end_ns = np.where(complete, time[np.clip(end_row, 0, max(n_ev - 1, 0))], 0)
    next_start = np.full(start_ns.size, np.iinfo(np.int64).max, dtype=np.int64)
    next_start[:-1] = start_ns[1:]
    open_end = np.where(next_start == np.iinfo(np.int64).max, last_log_ns, next_start - 1)
    window_end = np.where(complete, end_ns, np.maximum(open_end, start_ns))
    return _Parts(
        start_row=start_row.astype(np.int64),
        start_ns=start_ns.astype(np.int64),
        end_ns=end_ns.astype(np.int64),
        complete=complete,
        window_end_ns=window_end.astype(np.int64),
    )
