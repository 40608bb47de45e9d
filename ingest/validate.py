"""Cross-message checks that no single payload can fail: feature measurements that
belong to no part, and the same feature measured twice within one part.

Both are counted as lost on the measurement's topic, with the reason; the rows are
removed from the canonical table so that correct never sees them.
"""

from __future__ import annotations

from collections import Counter

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from . import wellknown as wk
from .schema import Role

REASON_NO_PART = "feature measured for a part that never started"
REASON_DUPLICATE = "duplicate feature measurement in one part (superseded by a later one)"


def _codes(values: pa.ChunkedArray, universe: pa.Array) -> np.ndarray:
    return np.asarray(pc.fill_null(pc.index_in(values, value_set=universe), -1), dtype=np.int64)


def check_features(tables: dict[Role, pa.Table]) -> tuple[pa.Table, Counter[tuple[str, str]]]:
    """The feature table without orphan and superseded rows, and the losses per topic."""
    feats = tables[Role.FEATURE]
    lost: Counter[tuple[str, str]] = Counter()
    if feats.num_rows == 0:
        return feats, lost
    events = tables[Role.PART_EVENT]
    starts = events.filter(pc.equal(events.column("event"), wk.EVENT_START))
    universe = pc.unique(feats.column("part_id"))
    f_code = _codes(feats.column("part_id"), universe)
    s_code = _codes(starts.column("part_id"), universe)
    f_time = feats.column("log_time_ns").to_numpy()
    s_time = starts.column("log_time_ns").to_numpy()
    n_f, n_s = f_code.size, s_code.size
    # One sequence of starts and features, ordered by part, then time, starts first at a
    # tie; the latest start before each feature (same part) is its window.
    code = np.concatenate([s_code, f_code])
    time = np.concatenate([s_time, f_time])
    kind = np.concatenate([np.zeros(n_s, np.int8), np.ones(n_f, np.int8)])
    order = np.lexsort((kind, time, code))
    pos = np.arange(order.size)
    is_start = kind[order] == 0
    last_start = np.maximum.accumulate(np.where(is_start, pos, -1))
    sorted_code = code[order]
    group_first = np.r_[0, np.flatnonzero(np.diff(sorted_code)) + 1]
    group_of = np.repeat(group_first, np.diff(np.r_[group_first, order.size]))
    has_window = (last_start >= group_of) & (sorted_code >= 0)
    feature_rows = order[~is_start] - n_s
    window = np.full(n_f, -1, dtype=np.int64)
    window[feature_rows] = np.where(has_window[~is_start], last_start[~is_start], -1)
    orphan = window < 0

    fid_universe = pc.unique(feats.column("feature_id"))
    fid = _codes(feats.column("feature_id"), fid_universe)
    by = np.lexsort((f_time, fid, window))
    same_next = np.zeros(n_f, dtype=bool)
    same_next[by[:-1]] = (window[by[:-1]] == window[by[1:]]) & (fid[by[:-1]] == fid[by[1:]])
    superseded = same_next & ~orphan

    topics = np.asarray(feats.column("topic").to_pylist(), dtype=object)
    for mask, reason in ((orphan, REASON_NO_PART), (superseded, REASON_DUPLICATE)):
        if mask.any():
            for topic, k in Counter(topics[mask].tolist()).items():
                lost[(topic, reason)] += k
    keep = ~(orphan | superseded)
    return feats.filter(pa.array(keep)), lost
