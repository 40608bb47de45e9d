"""Column-wise TFMessage decoding gives what ROS 2's own decoder reads, message for message."""

from __future__ import annotations

import itertools
import math
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from mcap_ros2.writer import Writer

from ingest import wellknown as wk
from ingest.cdr_tf import decode_tf_columnar, decode_tf_links
from ingest.reader import read_log
from ingest.schema import Role

T0 = 1_765_000_000 * 1_000_000_000
NAME = "tf2_msgs/msg/TFMessage"


def _tf(parent: str, child: str, t: int, xyz: Any, q: Any) -> dict[str, Any]:
    return {
        "header": {"stamp": {"sec": t // 10**9, "nanosec": t % 10**9}, "frame_id": parent},
        "child_frame_id": child,
        "transform": {
            "translation": dict(zip("xyz", xyz, strict=True)),
            "rotation": dict(zip("xyzw", q, strict=True)),
        },
    }


def _write(path: Path, messages: list[tuple[str, int, list[dict[str, Any]]]]) -> None:
    with path.open("wb") as f:
        w = Writer(f)
        schema = w.register_msgdef(NAME, wk.ROS2_MSGDEFS[NAME])
        for topic, t, transforms in messages:
            w.write_message(topic, schema, {"transforms": transforms}, log_time=t, publish_time=t)
        w.finish()


def _reference(path: Path) -> list[tuple[Any, ...]]:
    """Rows read with mcap_ros2's decoder, one per transform, or None for a bad message."""
    rows: list[tuple[Any, ...]] = []
    with path.open("rb") as f:
        for _s, _c, message, ros in make_reader(
            f, decoder_factories=[DecoderFactory()]
        ).iter_decoded_messages():
            out = []
            for ts in ros.transforms:
                tr, q = ts.transform.translation, ts.transform.rotation
                n = math.sqrt(q.w**2 + q.x**2 + q.y**2 + q.z**2)
                xyz = (tr.x * 1000, tr.y * 1000, tr.z * 1000)
                if not all(math.isfinite(v) for v in xyz) or not abs(n - 1) <= 1e-3:
                    out = None
                    break
                stamp = ts.header.stamp.sec * 10**9 + ts.header.stamp.nanosec
                out.append(
                    (
                        message.log_time,
                        stamp,
                        ts.header.frame_id,
                        ts.child_frame_id,
                        *xyz,
                        q.w / n,
                        q.x / n,
                        q.y / n,
                        q.z / n,
                    )
                )
            if out is not None:
                rows.extend(out)
    return sorted(rows)


def _rows(path: Path) -> tuple[list[tuple[Any, ...]], Any]:
    res = read_log(path)
    t = res.tables[Role.TRANSFORM]
    cols = [
        "log_time_ns",
        "stamp_ns",
        "parent_frame",
        "child_frame",
        "x_mm",
        "y_mm",
        "z_mm",
        "qw",
        "qx",
        "qy",
        "qz",
    ]
    d = t.select(cols).to_pydict()
    return sorted(zip(*(d[c] for c in cols), strict=True)), res.report


def _unit(rng: np.random.Generator) -> list[float]:
    q = rng.normal(size=4)
    return list(q / np.linalg.norm(q))


def test_mixed_layouts_bad_messages_and_odd_names_match_the_ros2_decoder(tmp_path: Path) -> None:
    rng = np.random.default_rng(7)
    msgs: list[tuple[str, int, list[dict[str, Any]]]] = []
    for i in range(400):
        t = T0 + i * 4_000_000
        arm = [
            _tf("base_link", "link_a", t, rng.normal(size=3), _unit(rng)),
            _tf("link_a", "flange", t, rng.normal(size=3), _unit(rng)),
        ]
        if i == 17:
            arm[1]["transform"]["translation"]["y"] = float("nan")  # lost whole
        if i == 33:
            arm[0]["transform"]["rotation"]["w"] = 3.0  # not a unit quaternion: lost
        msgs.append(("/tf", t, arm))
        if i % 50 == 0:  # a second layout on the same topic
            msgs.append(("/tf", t + 1, [_tf("map", "odom", t, rng.normal(size=3), _unit(rng))]))
        if i % 97 == 0:  # names of every length: layouts never seen before
            msgs.append(
                (
                    "/tf",
                    t + 2,
                    [_tf("w" * (i % 7 + 1), "ch" * (i % 5 + 1), t, rng.normal(size=3), _unit(rng))],
                )
            )
        if i == 200:
            msgs.append(("/tf", t + 3, []))  # an empty message: the per-message path
    path = tmp_path / "tf.mcap"
    _write(path, msgs)
    got, report = _rows(path)
    want = _reference(path)
    assert len(got) == len(want) > 700
    for a, b in zip(got, want, strict=True):
        assert a[:4] == b[:4]
        assert a[4:] == pytest.approx(b[4:], abs=1e-12)
    tf = next(t for t in report.topics if t.topic == "/tf")
    assert tf.messages_lost == 2
    assert dict(tf.reasons) == {
        "non-finite coordinates": 1,
        "orientation is not a unit quaternion": 1,
    }
    assert tf.messages_read == tf.messages_decoded + tf.messages_lost
    # ... and all of it column-wise but the one empty message
    with path.open("rb") as f:
        payloads = [(m.data, m.log_time) for _s, _c, m in make_reader(f).iter_messages()]
    buf = np.frombuffer(b"".join(p for p, _ in payloads), np.uint8)
    lengths = np.array([len(p) for p, _ in payloads], np.int64)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    log_times = np.array([t for _, t in payloads], np.int64)
    table, lost, rest = decode_tf_columnar([(buf, starts, lengths, log_times)], "/tf")
    assert sum(r[1].size for r in rest) == 1
    assert sum(lost.values()) == 2
    assert table.num_rows == len(want)


def test_link_blocks_are_the_columnar_rows_grouped_by_link(tmp_path: Path) -> None:
    """decode_tf_links (the TF tree's own path) decodes, loses and leaves the same
    messages as decode_tf_columnar, its samples grouped by link."""
    rng = np.random.default_rng(3)
    msgs: list[tuple[str, int, list[dict[str, Any]]]] = []
    for i in range(300):
        t = T0 + i * 4_000_000
        arm = [
            _tf("base_link", "link_a", t, rng.normal(size=3), _unit(rng)),
            _tf("link_a", "flange", t, rng.normal(size=3), _unit(rng)),
        ]
        if i in (5, 71):
            arm[i % 2]["transform"]["translation"]["x"] = float("inf")
        if i == 40:
            arm[1]["transform"]["rotation"]["x"] = 2.0
        msgs.append(("/tf", t, arm))
        if i % 40 == 0:
            msgs.append(("/tf", t + 1, [_tf("map", "odom", t, rng.normal(size=3), _unit(rng))]))
        if i == 150:
            msgs.append(("/tf", t + 3, []))
    path = tmp_path / "tf.mcap"
    _write(path, msgs)
    with path.open("rb") as f:
        payloads = [(m.data, m.log_time) for _s, _c, m in make_reader(f).iter_messages()]
    buf = np.frombuffer(b"".join(p for p, _ in payloads), np.uint8)
    lengths = np.array([len(p) for p, _ in payloads], np.int64)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    log_times = np.array([t for _, t in payloads], np.int64)
    half = len(payloads) // 2  # two pieces
    pieces = [
        (buf, starts[:half], lengths[:half], log_times[:half]),
        (buf, starts[half:], lengths[half:], log_times[half:]),
    ]
    table, lost, rest = decode_tf_columnar(pieces, "/tf")
    blocks, lost_b, rest_b = decode_tf_links(pieces)
    assert (
        lost_b == lost == {"non-finite coordinates": 2, "orientation is not a unit quaternion": 1}
    )
    assert [r[1].tolist() for r in rest_b] == [r[1].tolist() for r in rest]
    cols = ("x_mm", "y_mm", "z_mm", "qw", "qx", "qy", "qz")
    for link in {(b.parent, b.child) for b in blocks}:
        mine = [b for b in blocks if (b.parent, b.child) == link]
        got_t = np.concatenate([b.log_time for b in mine])
        got_v = np.concatenate([b.v for b in mine], axis=1)
        rows = table.filter(
            (np.asarray(table.column("parent_frame").to_pylist()) == link[0])
            & (np.asarray(table.column("child_frame").to_pylist()) == link[1])
        )
        order = np.argsort(got_t, kind="stable")
        np.testing.assert_array_equal(got_t[order], rows.column("log_time_ns").to_numpy())
        want = np.vstack([rows.column(c).to_numpy() for c in cols])
        np.testing.assert_array_equal(got_v[:, order], want)


def _pieces(path: Path, cuts: int = 3) -> list[Any]:
    with path.open("rb") as f:
        payloads = [(m.data, m.log_time) for _s, _c, m in make_reader(f).iter_messages()]
    buf = np.frombuffer(b"".join(p for p, _ in payloads), np.uint8)
    lengths = np.array([len(p) for p, _ in payloads], np.int64)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    log_times = np.array([t for _, t in payloads], np.int64)
    bounds = np.linspace(0, len(payloads), cuts + 1).astype(int)
    return [
        (buf, starts[a:b], lengths[a:b], log_times[a:b])
        for a, b in itertools.pairwise(bounds.tolist())
    ]


@pytest.mark.parametrize("compiled", [True, False])
def test_sinks_hold_the_blocks_cleaned_in_their_order(tmp_path: Path, compiled: bool) -> None:
    """decode_tf_links into the resolver's link stores (a store reserved small, so that
    it grows mid-piece; a layout that holds one link twice; lost messages among them),
    in one compiled pass a layout or column-wise, keeps each link's samples in the
    order and with the values of the blocks, cleaned as the tree cleans them; the tree
    built from the stores is the blocks' tree."""
    from ingest import cdr_tf_kernel

    assert cdr_tf_kernel.kernel() is not None  # numba is a dependency
    from ingest.cdr_tf import Layouts
    from ingest.resolve import _LinkStore
    from ingest.tf import LinkRows, TfTree, clean_quaternions

    rng = np.random.default_rng(5)
    msgs: list[tuple[str, int, list[dict[str, Any]]]] = []
    for i in range(400):
        t = T0 + i * 4_000_000
        arm = [
            _tf("base_link", "link_a", t, rng.normal(size=3), _unit(rng)),
            _tf("link_a", "flange", t, rng.normal(size=3), _unit(rng)),
        ]
        if i in (7, 130, 131):
            arm[i % 2]["transform"]["translation"]["y"] = float("nan")
        if i == 250:
            arm[0]["transform"]["rotation"]["w"] = 3.0
        msgs.append(("/tf", t, arm))
        if i % 9 == 0:  # one link twice in a message, the second a later sample
            twice = [
                _tf("map", "odom", t + 1, rng.normal(size=3), _unit(rng)),
                _tf("map", "odom", t + 2, rng.normal(size=3), _unit(rng)),
            ]
            if i == 45:
                twice[1]["transform"]["rotation"]["x"] = 5.0
            msgs.append(("/tf", t + 1, twice))
    path = tmp_path / "tf.mcap"
    _write(path, msgs)
    pieces = _pieces(path)
    blocks, lost, rest = decode_tf_links(pieces)
    stores: dict[tuple[str, str], _LinkStore] = {}

    def sink_for(parent: str, child: str) -> _LinkStore:
        return stores.setdefault((parent, child), _LinkStore(parent, child, False, 50))

    known = Layouts()
    sunk, lost_s, rest_s = [], Counter[str](), []
    for piece in pieces:  # one call a piece, as the reader makes them
        b, lo, re = decode_tf_links([piece], sink_for, known, compiled=compiled)
        sunk += b
        lost_s.update(lo)
        rest_s += re
    assert sunk == []
    assert (
        lost_s
        == lost
        == {
            "non-finite coordinates": 3,
            "orientation is not a unit quaternion": 2,
        }
    )
    assert [r[1].tolist() for r in rest_s] == [r[1].tolist() for r in rest]
    assert set(stores) == {(b.parent, b.child) for b in blocks}
    parts, want_parts = [], []
    for link, store in stores.items():
        mine = [b for b in blocks if (b.parent, b.child) == link]
        want_t = np.concatenate([b.log_time for b in mine])
        want_v = np.concatenate([b.v for b in mine], axis=1)
        clean_quaternions(want_v)
        got = store.rows(owned=False)
        assert got.clean
        np.testing.assert_array_equal(got.log_time, want_t)
        np.testing.assert_array_equal(got.v, want_v)  # bit for bit, order included
        parts.append(got)
        uncleaned = np.concatenate([b.v for b in mine], axis=1)
        want_parts.append(
            LinkRows(*link, np.concatenate([b.log_time for b in mine]), uncleaned, False)
        )
    assert stores["map", "odom"].t.size > 50  # grew past its reservation
    a, b = TfTree.from_parts(parts), TfTree.from_parts(want_parts)
    assert a.links == b.links
    t = a.sample_times("base_link", "flange")
    np.testing.assert_array_equal(
        a.lookup_columns("base_link", "flange", t).v, b.lookup_columns("base_link", "flange", t).v
    )
    t = a.sample_times("map", "odom")
    np.testing.assert_array_equal(
        a.lookup_columns("map", "odom", t).v, b.lookup_columns("map", "odom", t).v
    )


def test_the_kernel_loads_in_the_background_for_reads_that_go_on_meanwhile() -> None:
    """kernel_soon gives nothing until the kernel has loaded, then the same kernel."""
    import time

    from ingest import cdr_tf_kernel

    want = cdr_tf_kernel.kernel()
    assert want is not None
    deadline = time.monotonic() + 60
    while (got := cdr_tf_kernel.kernel_soon()) is None and time.monotonic() < deadline:
        time.sleep(0.01)
    assert got is want


def test_compiled_and_column_wise_sinks_agree_on_hostile_messages(tmp_path: Path) -> None:
    """Names of the same length that differ, zero and NaN quaternions, translations that
    overflow in mm, corrupted counts and names: the compiled pass keeps, loses (with
    the same reasons) and leaves to the per-message decoder exactly what the
    column-wise path does, with the same values bit for bit."""
    from ingest.cdr_tf import Layouts
    from ingest.resolve import _LinkStore

    rng = np.random.default_rng(13)
    msgs: list[tuple[str, int, list[dict[str, Any]]]] = []
    for i in range(600):
        t = T0 + i * 4_000_000
        child = ("link_a", "link_b", "link_c")[i % 3]  # same length, other names
        q = _unit(rng)
        xyz = list(rng.normal(size=3))
        if i % 17 == 0:
            q = [0.0, 0.0, 0.0, 0.0]
        if i % 23 == 0:
            q[2] = float("nan")
        if i % 29 == 0:
            xyz[1] = 1e306  # finite in m, inf in mm
        if i % 31 == 0:
            xyz[0] = float("-inf")
        arm = [
            _tf("base_link", child, t, xyz, q),
            _tf(child, "flange", t, rng.normal(size=3), _unit(rng)),
        ]
        msgs.append(("/tf", t, arm if i % 5 else arm[:1]))
    path = tmp_path / "tf.mcap"
    _write(path, msgs)
    pieces = _pieces(path, cuts=4)
    corrupt = []
    for buf, starts, lengths, times in pieces:  # bytes flipped in counts and names
        b = buf.copy()
        for s in starts[rng.choice(starts.size, 25, replace=False)].tolist():
            b[s + int(rng.integers(4, 40))] ^= 0xFF
        corrupt.append((b, starts, lengths, times))

    def run(compiled: bool) -> tuple[Any, ...]:
        stores: dict[tuple[str, str], _LinkStore] = {}

        def sink_for(parent: str, child: str) -> _LinkStore:
            return stores.setdefault((parent, child), _LinkStore(parent, child, False, 100))

        known, lost, rest = Layouts(), Counter[str](), []
        for piece in corrupt:
            b, lo, re = decode_tf_links([piece], sink_for, known, compiled=compiled)
            assert b == []
            lost.update(lo)
            rest += [r[1].tolist() for r in re]
        return {k: s.rows(owned=False) for k, s in stores.items()}, lost, rest

    got, lost, rest = run(True)
    want, lost_w, rest_w = run(False)
    assert lost == lost_w
    assert lost["non-finite coordinates"] > 0 and lost["orientation is not a unit quaternion"] > 0
    assert rest == rest_w and sum(map(len, rest)) > 0
    assert got.keys() == want.keys()
    for k in got:
        np.testing.assert_array_equal(got[k].log_time, want[k].log_time)
        np.testing.assert_array_equal(got[k].v, want[k].v)


def test_numba_is_loaded_for_tf_only_where_it_pays(monkeypatch: pytest.MonkeyPatch) -> None:
    """A fresh process loading numba costs more than it saves below _COMPILED_FROM /tf
    messages (measured on the 8-hour cell log); once numba is in the process anyway, a
    channel of _COMPILED_LOADED_FROM messages is worth the compiled pass."""
    import sys

    from ingest import resolve

    monkeypatch.delitem(sys.modules, "numba", raising=False)
    assert not resolve._worth_compiling(resolve._COMPILED_FROM - 1)
    assert resolve._worth_compiling(resolve._COMPILED_FROM)
    monkeypatch.setitem(sys.modules, "numba", object())
    assert not resolve._worth_compiling(resolve._COMPILED_LOADED_FROM - 1)
    assert resolve._worth_compiling(resolve._COMPILED_LOADED_FROM)
    assert resolve._COMPILED_LOADED_FROM < resolve._COMPILED_FROM
