"""What a newcomer needs to map a cell's own log: channels, field trees, first values, TF.

:func:`inspect_logs` reads each MCAP file's summary section (channels, schemas, message
counts, time span) and only the first message of each channel; the TF channels are
decoded with ingest's own decoders, in full up to :data:`TF_SAMPLE` messages per channel
and sampled beyond (the report says so). A file without a summary is scanned once.
:func:`render_report` is what ``posetrail inspect`` prints and :func:`suggest_config` a
starting ``posetrail.toml`` (shared/CONTRACT.md, "Mapping a cell's own log").
"""

from __future__ import annotations

import os
import re
from collections import defaultdict
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np
import pyarrow as pa

from . import wellknown as wk
from .decode import decode_channel, parser_for
from .errors import IngestError, MessageFieldError, UnreadableLogError
from .msgpath import (
    Kind,
    Node,
    as_time_ns,
    compile_path,
    decode_first,
    schema_tree,
    walk_nodes,
)
from .reader import bag_files
from .schema import TRANSFORMS, Role
from .tf import LinkKind, TfTree

__all__ = [
    "TF_SAMPLE",
    "ChannelInfo",
    "FieldValue",
    "LogInfo",
    "Report",
    "TfLinkInfo",
    "inspect_logs",
    "render_report",
    "suggest_config",
]

TF_SAMPLE: Final = 5000  # TF messages decoded per channel; beyond, counts are scaled
TF_SCHEMAS: Final = frozenset(
    {"tf2_msgs/msg/TFMessage", "foxglove.FrameTransform", "foxglove.FrameTransforms"}
)
_MAX_ROWS: Final = 200  # field rows printed per channel


@dataclass(frozen=True)
class FieldValue:
    """One row of a channel's field tree and its value in the channel's first message."""

    path: str
    type_name: str
    node: Node
    value: Any  # the decoded leaf (str, number, bool, list); None for a message or missing
    shown: str  # what the text rendering prints


@dataclass(frozen=True)
class ChannelInfo:
    topic: str
    schema_name: str
    schema_encoding: str
    message_encoding: str
    messages: int
    rate_hz: float | None
    tree: Node | None
    fields: tuple[FieldValue, ...]
    role: str  # the contract role its schema name gives, "" when none
    problem: str = ""  # why there is no tree or no first value


@dataclass(frozen=True)
class TfLinkInfo:
    parent: str
    child: str
    static: bool
    samples: int
    rate_hz: float | None
    topics: tuple[str, ...]
    estimated: bool  # samples scaled from a sample of the channel's messages


@dataclass(frozen=True)
class LogInfo:
    source: str
    channels: tuple[ChannelInfo, ...]
    tf_links: tuple[TfLinkInfo, ...]
    tf_trees: tuple[tuple[str, tuple[str, ...]], ...]
    start_ns: int | None
    end_ns: int | None
    from_summary: bool
    tf_note: str = ""
    problems: tuple[str, ...] = ()

    @property
    def duration_s(self) -> float:
        if self.start_ns is None or self.end_ns is None:
            return 0.0
        return (self.end_ns - self.start_ns) / 1e9


@dataclass(frozen=True)
class Report:
    logs: tuple[LogInfo, ...]


# --------------------------------------------------------------------------- reading
@dataclass
class _Chan:
    topic: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes
    message_encoding: str
    count: int = 0
    first: bytes | None = None
    tf: list[tuple[int, bytes]] = field(default_factory=list)

    @property
    def is_tf(self) -> bool:
        return self.schema_name in TF_SCHEMAS


@dataclass
class _Scan:
    chans: dict[tuple[str, str], _Chan] = field(default_factory=dict)
    start: int | None = None
    end: int | None = None
    from_summary: bool = True
    problems: list[str] = field(default_factory=list)

    def span(self, t: int) -> None:
        self.start = t if self.start is None else min(self.start, t)
        self.end = t if self.end is None else max(self.end, t)


def _chan(scan: _Scan, schema: Any, channel: Any) -> _Chan:
    key = (channel.topic, schema.name if schema is not None else "")
    got = scan.chans.get(key)
    if got is None:
        got = scan.chans[key] = _Chan(
            channel.topic,
            schema.name if schema is not None else "",
            schema.encoding if schema is not None else "",
            bytes(schema.data) if schema is not None else b"",
            channel.message_encoding,
        )
    return got


def _take(c: _Chan, log_time: int, data: bytes) -> None:
    if c.first is None:
        c.first = bytes(data)
    if c.is_tf and len(c.tf) < TF_SAMPLE:
        c.tf.append((log_time, bytes(data)))


def _read_file(path: Path, scan: _Scan) -> None:
    from mcap.reader import NonSeekingReader, make_reader

    try:
        fh = path.open("rb")
    except OSError as exc:
        raise UnreadableLogError(str(path), f"cannot open: {exc.strerror}") from exc
    with fh:
        summary = None
        try:
            reader = make_reader(fh)
            summary = reader.get_summary()
        except Exception as exc:
            scan.problems.append(f"{path.name}: no readable summary ({type(exc).__name__})")
        if summary is not None and summary.statistics is not None and summary.chunk_indexes:
            st = summary.statistics
            if st.message_count:
                scan.span(st.message_start_time)
                scan.span(st.message_end_time)
            try:
                for cid, channel in summary.channels.items():
                    c = _chan(scan, summary.schemas.get(channel.schema_id), channel)
                    c.count += st.channel_message_counts.get(cid, 0)
                    want = TF_SAMPLE if c.is_tf else 1
                    if not st.channel_message_counts.get(cid, 0):
                        continue
                    taken = 0
                    for _s, ch, msg in reader.iter_messages(topics=[channel.topic]):
                        if ch.id != cid:
                            continue
                        _take(c, msg.log_time, msg.data)
                        taken += 1
                        if taken >= want:
                            break
                return
            except Exception as exc:  # a damaged chunk: count by scanning instead
                scan.problems.append(f"{path.name}: indexed read failed ({exc}); scanned")
                for key in list(scan.chans):
                    scan.chans[key].count = 0
        scan.from_summary = False
        fh.seek(0)
        try:
            for schema, channel, msg in NonSeekingReader(fh).iter_messages(log_time_order=False):
                c = _chan(scan, schema, channel)
                c.count += 1
                scan.span(msg.log_time)
                _take(c, msg.log_time, msg.data)
        except Exception as exc:  # truncated or damaged: what was read so far stands
            scan.problems.append(f"{path.name}: scan stopped early ({type(exc).__name__}: {exc})")


def _sources(path: Path) -> list[Path]:
    if path.is_dir():
        return bag_files(path)
    if not path.exists():
        raise UnreadableLogError(str(path), "no such file")
    return [path]


# --------------------------------------------------------------------------- fields
def _shown(value: Any, node: Node) -> str:
    if node.is_time:
        try:
            ns = as_time_ns(value)
        except MessageFieldError:
            return ""
        return f"{ns // 1_000_000_000}.{ns % 1_000_000_000:09d} s"
    if node.kind is Kind.MESSAGE:
        return ""
    if node.kind is Kind.ARRAY:
        items = list(value[:4]) if hasattr(value, "__getitem__") else []
        n = len(value) if hasattr(value, "__len__") else 0
        head = (
            ", ".join(_short(v) for v in items)
            if node.element is not None and node.element.kind in (Kind.SCALAR, Kind.STRING)
            else ""
        )
        more = ", …" if n > len(items) else ""
        return (
            f"[{head}{more}] ({n} item{'s' if n != 1 else ''})"
            if head
            else f"({n} item{'s' if n != 1 else ''})"
        )
    return _short(value)


def _short(v: Any) -> str:
    if isinstance(v, float | np.floating):
        return f"{float(v):.9g}"
    r = repr(v.item() if isinstance(v, np.generic) else v)
    return r if len(r) <= 60 else r[:57] + "…"


def _fields(tree: Node, msg: Any) -> tuple[FieldValue, ...]:
    rows = []
    for path, node in walk_nodes(tree)[:_MAX_ROWS]:
        if isinstance(msg, str):
            rows.append(FieldValue(path, node.type_name, node, None, ""))
            continue
        try:
            value = compile_path(path)(msg)
        except IngestError:
            rows.append(FieldValue(path, node.type_name, node, None, "(absent)"))
            continue
        leaf = node.kind in (Kind.SCALAR, Kind.STRING)
        plain = value.item() if isinstance(value, np.generic) else value
        rows.append(
            FieldValue(path, node.type_name, node, plain if leaf else None, _shown(value, node))
        )
    return tuple(rows)


def _channel_info(c: _Chan, span_s: float) -> ChannelInfo:
    role = wk.role_of(c.schema_encoding, c.schema_name)
    rate = (c.count - 1) / span_s if c.count > 1 and span_s > 0 else None
    problem = ""
    tree: Node | None = None
    msg: Any = "no message"
    if c.first is not None:
        try:
            msg = decode_first(
                parser_for(c.message_encoding, c.schema_name, c.schema_data), c.first
            )
        except KeyError:
            msg = f"message encoding {c.message_encoding!r} is not one ingest decodes"
        except Exception as exc:
            msg = f"schema unusable ({type(exc).__name__}: {exc})"
    try:
        tree = schema_tree(c.schema_name, c.schema_encoding, c.schema_data, first_message=c.first)
    except IngestError as exc:
        problem = str(exc)
    if isinstance(msg, str) and not problem:
        problem = f"first message: {msg}"
    fields = _fields(tree, msg) if tree is not None else ()
    return ChannelInfo(
        c.topic,
        c.schema_name,
        c.schema_encoding,
        c.message_encoding,
        c.count,
        rate,
        tree,
        fields,
        role.value if role is not None else "",
        problem,
    )


# --------------------------------------------------------------------------- TF
def _pieces(rows: list[tuple[int, bytes]]) -> list[Any]:
    payloads = [p for _, p in rows]
    lengths = np.array([len(p) for p in payloads], dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    buf = np.frombuffer(b"".join(payloads), dtype=np.uint8)
    return [(buf, starts, lengths, np.array([t for t, _ in rows], dtype=np.int64))]


def _frame_transforms(c: _Chan) -> pa.Table:
    """foxglove.FrameTransforms (not a contract role): its transforms as TRANSFORMS rows."""
    parse = parser_for(c.message_encoding, c.schema_name, c.schema_data)
    cols: dict[str, list[Any]] = {f.name: [] for f in TRANSFORMS}
    for t, payload in c.tf:
        msg = decode_first(parse, payload)
        if isinstance(msg, str):
            continue
        try:
            items = list(compile_path("transforms")(msg))
        except IngestError:
            continue
        for tr in items:
            try:
                parent = compile_path("parent_frame_id").read_str(tr)
                child = compile_path("child_frame_id").read_str(tr)
            except IngestError:
                continue
            for name, v in zip(
                TRANSFORMS.names,
                [t, t, parent, child, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, c.topic],
                strict=True,
            ):
                cols[name].append(v)
    return pa.Table.from_pydict(cols, schema=TRANSFORMS)


def _tf(chans: Iterable[_Chan]) -> tuple[list[TfLinkInfo], list[tuple[str, tuple[str, ...]]], str]:
    tables: list[pa.Table] = []
    scale: dict[str, float] = {}
    notes = []
    for c in chans:
        if not c.is_tf or not c.tf:
            continue
        if c.schema_name == "foxglove.FrameTransforms":
            table = _frame_transforms(c)
        else:
            table = decode_channel(
                Role.TRANSFORM,
                c.message_encoding,
                c.schema_name,
                c.schema_data,
                c.topic,
                _pieces(c.tf),
            ).table
        tables.append(table)
        if c.count > len(c.tf):
            scale[c.topic] = c.count / len(c.tf)
            notes.append(f"{c.topic}: first {len(c.tf)} of {c.count} messages decoded")
    if not tables:
        return [], [], ""
    table = pa.concat_tables(tables)
    tree = TfTree.from_table(table)
    topics: dict[tuple[str, str], set[str]] = defaultdict(set)
    for p, ch, tp in zip(
        table.column("parent_frame").to_pylist(),
        table.column("child_frame").to_pylist(),
        table.column("topic").to_pylist(),
        strict=True,
    ):
        topics[p, ch].add(tp)
    links = []
    for lk in tree.links:
        tps = tuple(sorted(topics[lk.parent, lk.child]))
        k = max((scale.get(t, 1.0) for t in tps), default=1.0)
        static = lk.kind is LinkKind.STATIC
        samples = lk.samples if static or k == 1.0 else round(lk.samples * k)
        links.append(
            TfLinkInfo(
                lk.parent, lk.child, static, samples, lk.rate_hz, tps, k != 1.0 and not static
            )
        )
    note = "sampled: " + "; ".join(notes) + " (sample counts scaled)" if notes else ""
    return links, [(t.root, t.frames) for t in tree.trees()], note


# --------------------------------------------------------------------------- entry points
def inspect_logs(paths: Iterable[str | os.PathLike[str]]) -> Report:
    """Inspect each log (an MCAP file or a rosbag2 directory of MCAP files)."""
    logs = []
    for p in paths:
        path = Path(p)
        scan = _Scan()
        for f in _sources(path):
            _read_file(f, scan)
        if not scan.chans and scan.problems and not path.is_dir():
            raise UnreadableLogError(str(path), "; ".join(scan.problems))
        span_s = (
            (scan.end - scan.start) / 1e9
            if scan.start is not None and scan.end is not None
            else 0.0
        )
        chans = sorted(scan.chans.values(), key=lambda c: (c.topic, c.schema_name))
        links, trees, note = _tf(chans)
        logs.append(
            LogInfo(
                str(path),
                tuple(_channel_info(c, span_s) for c in chans),
                tuple(links),
                tuple(trees),
                scan.start,
                scan.end,
                scan.from_summary,
                note,
                tuple(scan.problems),
            )
        )
    return Report(tuple(logs))


def _rate(hz: float | None) -> str:
    return f"{hz:.3g} Hz" if hz is not None else "-"


def render_report(report: Report) -> str:
    """The text ``posetrail inspect LOG...`` prints."""
    out: list[str] = []
    for log in report.logs:
        how = "summary section" if log.from_summary else "full scan (no summary)"
        out.append(f"{log.source}: {len(log.channels)} channels, {log.duration_s:.3f} s ({how})")
        for p in log.problems:
            out.append(f"  ! {p}")
        w = max([len(c.topic) for c in log.channels] + [5])
        sw = max([len(c.schema_name) for c in log.channels] + [6])
        out.append(f"  {'topic':<{w}}  {'schema':<{sw}}  {'encoding':<18}  {'messages':>8}  rate")
        for c in log.channels:
            enc = f"{c.message_encoding}/{c.schema_encoding}"
            row = f"  {c.topic:<{w}}  {c.schema_name:<{sw}}  {enc:<18}  {c.messages:>8}"
            out.append(f"{row}  {_rate(c.rate_hz)}")
        for c in log.channels:
            role = f" — contract role {c.role}" if c.role else ""
            out.append("")
            out.append(f"  {c.topic} ({c.schema_name}){role}")
            if c.tree is not None and c.tree.note:
                out.append(f"    ({c.tree.note})")
            if c.problem:
                out.append(f"    ! {c.problem}")
            pw = max([len(f.path) for f in c.fields] + [4])
            tw = max([len(f.type_name) for f in c.fields] + [4])
            for f in c.fields:
                out.append(f"    {f.path:<{pw}}  {f.type_name:<{tw}}  {f.shown}".rstrip())
        out.append("")
        if not log.tf_links:
            out.append("  TF: no transforms")
            continue
        out.append(f"  TF links ({len(log.tf_links)}){': ' + log.tf_note if log.tf_note else ''}")
        lw = max(len(f"{lk.parent} → {lk.child}") for lk in log.tf_links)
        for lk in log.tf_links:
            name = f"{lk.parent} → {lk.child}"
            kind = "static" if lk.static else "dynamic"
            n = f"{'~' if lk.estimated else ''}{lk.samples}"
            row = f"    {name:<{lw}}  {kind:<7}  {n:>8} samples  {_rate(lk.rate_hz):>9}"
            out.append(f"{row}  {', '.join(lk.topics)}")
        out.append("  TF trees:")
        for root, frames in log.tf_trees:
            below = [f for f in frames if f != root]
            out.append(f"    {root}" + (f" → {', '.join(below)}" if below else ""))
    return "\n".join(out).rstrip() + "\n"


# --------------------------------------------------------------------------- suggestion
_TCP_NAME: Final = re.compile(r"tcp|tool|flange|ee_|end_?eff|tip|torch|gripper", re.I)
_FIXTURE_NAME: Final = re.compile(r"fixture|fixt|station|jig|clamp|workpiece|pallet|nest", re.I)
_EVENT_FIELD: Final = re.compile(
    r"^(event|state|status|phase|action|edge|trigger|step|kind|type)$", re.I
)
_PART_FIELD: Final = re.compile(r"serial|part|barcode|^sn$|dmc|workpiece", re.I)
_PROGRAM_FIELD: Final = re.compile(r"program|recipe", re.I)
_FIXTURE_FIELD: Final = re.compile(r"fixture|station|nest|jig|clamp", re.I)
_JOB_FIELD: Final = re.compile(r"job|order|batch|lot", re.I)
_ID_FIELD: Final = re.compile(r"feature|name|label|tag|point_id|^id$", re.I)
_SIGMA_FIELD: Final = re.compile(r"sigma|std|uncert|accuracy", re.I)
_START_END: Final = {
    "start": "end",
    "begin": "end",
    "in": "out",
    "load": "unload",
    "enter": "exit",
    "open": "close",
}


def _basic(s: str) -> str:
    """A TOML basic string: quote, backslash and control characters escaped."""
    out = []
    for ch in s:
        if ch in '"\\':
            out.append("\\" + ch)
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _literal(s: str) -> str:
    """A TOML literal string (regexes read as written) when it can be one."""
    if "'" in s or any(ord(ch) < 0x20 or ord(ch) == 0x7F for ch in s):
        return _basic(s)
    return f"'{s}'"


def _comment(s: str) -> str:
    return re.sub(r"[\x00-\x1f\x7f]", " ", s)


def _leaves(c: ChannelInfo) -> list[FieldValue]:
    """Fields outside lists and outside the header (its frame_id is not an id)."""
    return [f for f in c.fields if "[" not in f.path and not f.path.startswith("header.")]


def _first(
    fields: list[FieldValue], pattern: re.Pattern[str], kind: Kind, taken: set[str]
) -> FieldValue | None:
    for f in fields:
        last = f.path.rsplit(".", 1)[-1]
        if f.node.kind is kind and f.path not in taken and pattern.search(last):
            return f
    return None


def _text_pattern(value: Any) -> tuple[str, str]:
    """A `pattern` with named groups for a text event like the one seen, and a comment."""
    generic = (
        r"^(?P<event>START|END)\s+(?P<part_id>\S+)"
        r"(?:\s+(?P<program_id>\S+)\s+(?P<fixture_id>\S+))?$"
    )
    if not isinstance(value, str) or not value.strip():
        return generic, "the first message was not text: the contract's example pattern"
    seps = [(r"\s+", r"\S+"), (";", "[^;]+"), (",", "[^,]+"), (r"\|", r"[^|]+"), (":", "[^:]+")]
    split = [(sep, token, re.split(sep, value.strip())) for sep, token in seps]
    sep, token, parts = next((x for x in split if len(x[2]) > 1), split[0])
    if len(parts) == 1:
        return generic, f"the first message, {value[:40]!r}, has one word: edit the pattern"
    at = next((i for i, p in enumerate(parts) if p.lower() in _START_END), None)
    names = iter(["part_id", "program_id", "fixture_id", "job_id"])
    groups = []
    for i, p in enumerate(parts[:5]):
        if i == at:
            end = _START_END[p.lower()]
            end = end.upper() if p.isupper() else end
            groups.append(f"(?P<event>{re.escape(p)}|{re.escape(end)})")
        else:
            groups.append(
                f"(?P<{next(names)}>{token})" if at is not None or i else f"(?P<event>{token})"
            )
    sep_re = sep
    need = 2 if len(groups) >= 2 else 1
    pattern, tail = "^" + sep_re.join(groups[:need]), ""
    for g in reversed(groups[need:]):  # each later word optional after the one before
        tail = f"(?:{sep_re}{g}{tail})?"
    pattern += tail
    pattern += f"(?:{sep_re}.*)?$"
    note = f"built from the first message {value[:60]!r}"
    if at is None:
        note += "; no START/END word in it: set start = [...] and end = [...]"
    if re.match(pattern, value.strip()) is None:
        return generic, f"the first message {value[:40]!r} fits no simple pattern: edit it"
    return pattern, note


def _common(names: list[str]) -> str:
    first = names[0]
    n = next(
        (i for i in range(len(first)) if any(x[i : i + 1] != first[i] for x in names)), len(first)
    )
    return first[:n]


def _template(names: list[str], ids: set[str]) -> str:
    """``fixture_{fixture_id}`` from frames that differ by an id: a fixture id seen in the
    first messages decides where the id sits, else the name's separators do."""
    for v in sorted(ids, key=len, reverse=True):
        for n in names:
            if v and v in n:
                head, _, tail = n.partition(v)
                fit = [x for x in names if x.startswith(head) and x.endswith(tail)]
                if len(fit) > 1 or len(names) == 1:  # others (a "workpiece" frame) stay out
                    return head + "{fixture_id}" + tail
    if len(names) == 1:
        return names[0]
    prefix, suffix = _common(names), _common([n[::-1] for n in names])[::-1]
    prefix = prefix[: max(prefix.rfind(c) for c in "_/.") + 1]
    suffix = suffix[min((suffix.find(c) for c in "_/." if c in suffix), default=len(suffix)) :]
    if all(len(n) > len(prefix) + len(suffix) for n in names):
        return prefix + "{fixture_id}" + suffix
    return names[0]


def _fixture_ids(channels: list[ChannelInfo]) -> set[str]:
    ids: set[str] = set()
    for c in channels:
        for f in _leaves(c):
            if isinstance(f.value, str) and (f.path == "data" or _FIXTURE_FIELD.search(f.path)):
                ids.update(f.value.split() if f.path == "data" else [f.value])
    return ids


def _frames(links: list[TfLinkInfo]) -> tuple[str | None, str | None, list[str], list[str]]:
    """(world, tcp, fixture frames, comments) guessed from the TF links."""
    parent = {lk.child: lk for lk in links}
    children: dict[str, list[str]] = defaultdict(list)
    for lk in links:
        children[lk.parent].append(lk.child)
    frames = sorted({lk.parent for lk in links} | {lk.child for lk in links})

    def up(f: str) -> list[str]:
        out = [f]
        while out[-1] in parent and len(out) <= len(frames):
            out.append(parent[out[-1]].parent)
        return out

    def moving(f: str) -> bool:
        return any(not parent[x].static for x in up(f)[:-1] if x in parent)

    leaves = [f for f in frames if not children[f] and moving(f)]
    named = [f for f in leaves if _TCP_NAME.search(f)]
    pool = named or leaves
    tcp = max(pool, key=lambda f: (f in ("tool0", "tcp"), len(up(f)))) if pool else None
    notes = []
    chain = up(tcp) if tcp else []
    world = next((f for n in ("base_link", "base") for f in chain if f == n), None)
    if world is None and chain:
        world = next((f for f in chain if "base" in f.lower()), chain[-1])
        notes.append(f"world: no base_link/base above {tcp}; took {world}")
    if world is None and frames:
        world = next((f for f in frames if f in ("base_link", "base")), None)
    fixtures = [
        f
        for f in frames
        if f in parent and parent[f].static and _FIXTURE_NAME.search(f) and f not in chain
    ]
    return world, tcp, fixtures, notes


def _event_entry(c: ChannelInfo) -> list[str] | None:
    strings = [f for f in _leaves(c) if f.node.kind is Kind.STRING]
    if not strings or c.role or c.schema_name in TF_SCHEMAS:
        return None
    head = [f"topic = {_basic(c.topic)}", 'role = "part_event"']
    data = next((f for f in strings if f.path == "data"), None)
    if data is not None and len(strings) == 1:
        pattern, note = _text_pattern(data.value)
        return [*head, 'text = "data"', f"pattern = {_literal(pattern)}  # {_comment(note)}"]
    taken: set[str] = set()
    event = _first(strings, _EVENT_FIELD, Kind.STRING, taken)
    if event is None:
        return None
    taken.add(event.path)
    part = _first(strings, _PART_FIELD, Kind.STRING, taken)
    if part is None:
        return None
    taken.add(part.path)
    lines = [*head, f"event = {_basic(event.path)}", f"part_id = {_basic(part.path)}"]
    for key, pat in (
        ("program_id", _PROGRAM_FIELD),
        ("fixture_id", _FIXTURE_FIELD),
        ("job_id", _JOB_FIELD),
    ):
        got = _first(strings, pat, Kind.STRING, taken)
        if got is not None:
            taken.add(got.path)
            lines.append(f"{key} = {_basic(got.path)}  # guessed from the field name")
    seen = event.value if isinstance(event.value, str) else ""
    if seen and seen.lower() not in ("start", "end"):
        end = _START_END.get(seen.lower(), "END")
        end = end.upper() if seen.isupper() else end
        lines.append(f"start = [{_basic(seen)}]  # the first message's {event.path}")
        lines.append(f"end = [{_basic(end)}]  # guessed: the value that ends a part")
    return lines


def _feature_entry(
    c: ChannelInfo, world: str, fixture: str | None, fixtures: list[str]
) -> list[str] | None:
    if c.role or c.schema_name in TF_SCHEMAS:
        return None
    leaves = _leaves(c)
    point = next((f for f in leaves if f.node.is_xyz and not f.node.is_time), None)
    taken: set[str] = set()
    part = _first(leaves, _PART_FIELD, Kind.STRING, taken)
    if part is not None:
        taken.add(part.path)
    ident = _first(leaves, _ID_FIELD, Kind.STRING, taken)
    if point is None or ident is None:
        return None
    lines = [f"topic = {_basic(c.topic)}", 'role = "feature"', f"feature_id = {_basic(ident.path)}"]
    if part is not None:
        lines.append(f"part_id = {_basic(part.path)}")
    lines.append(f"point = {_basic(point.path)}")
    if "mm" in point.path.lower() or "mm" in c.schema_name.lower():
        lines.append('unit = "mm"  # guessed from the name')
    elif c.message_encoding == wk.ENCODING_CDR:
        lines.append('unit = "m"  # guessed: ROS standard (REP 103)')
    else:
        lines.append('unit = "m"  # guessed: check whether the probe reports m or mm')
    frame_f = next((f for f in c.fields if f.path in ("header.frame_id", "frame_id")), None)
    said = frame_f.value if frame_f is not None and isinstance(frame_f.value, str) else ""
    if said and said == world:
        lines.append(
            f"frame = {_basic(world)}  # the first message's {frame_f.path if frame_f else ''}"
        )
    elif said and fixture is not None and said in fixtures:
        lines.append(f"frame = {_basic(fixture)}  # the first message says {_comment(repr(said))}")
    else:
        why = f"the first message says {said!r}" if said else "no frame field"
        lines.append(
            f"frame = {_basic(world)}  # guessed ({_comment(why)}): frames.world or frames.fixture"
        )
    sigma = _first(leaves, _SIGMA_FIELD, Kind.SCALAR, taken)
    if sigma is not None:
        lines.append(f"sigma = {_basic(sigma.path)}")
    stamp = next((f for f in c.fields if f.node.is_time and "[" not in f.path), None)
    if stamp is not None:
        lines.append(f"time = {_basic(stamp.path)}")
    return lines


def suggest_config(report: Report) -> str:
    """A starting ``posetrail.toml`` (CONTRACT.md, "Mapping a cell's own log") for the
    logs in ``report``: frames guessed from the TF tree, candidate channels per role."""
    links = [lk for log in report.logs for lk in log.tf_links]
    uniq: dict[tuple[str, str], ChannelInfo] = {}
    for log in report.logs:
        for c in log.channels:
            uniq.setdefault((c.topic, c.schema_name), c)
    channels = list(uniq.values())
    world, tcp, fixtures, notes = _frames(links)
    out = [
        "# posetrail.toml, suggested by `posetrail inspect --suggest` from "
        + _comment(", ".join(Path(log.source).name for log in report.logs)),
        "# Every value is a guess from names and first messages: check each one.",
        "",
        "[frames]",
    ]
    out.append(
        f"world = {_basic(world)}  # guessed: the robot base above the moving chain"
        if world
        else '# world = "base"  # no TF frames in the log'
    )
    out += [f"# {_comment(n)}" for n in notes]
    out.append(
        f"tcp = {_basic(tcp)}  # guessed: a leaf below the moving links"
        if tcp
        else '# tcp = "tool0"  # no moving TF chain found'
    )
    fixture = _template(fixtures, _fixture_ids(channels)) if fixtures else None
    if fixture is not None:
        listed = _comment(", ".join(fixtures))
        out.append(f"fixture = {_basic(fixture)}  # static frames: {listed}")
    else:
        out.append('# fixture = "fixture_{fixture_id}"  # no static frame named like a fixture')
    roles = [c for c in channels if c.role]
    if roles:
        out += ["", "# Read by schema name already (no entry needed):"]
        out += [f"#   {_comment(c.topic)}  {_comment(c.schema_name)} → {c.role}" for c in roles]
    found = 0
    for c in channels:
        entry = _feature_entry(c, world or wk.BASE_FRAME, fixture, fixtures)
        role = "feature"
        if entry is None:
            entry, role = _event_entry(c), "part_event"
        if entry is None:
            continue
        found += 1
        out += ["", f"[[channels]]  # {_comment(c.schema_name)}: candidate {role}", *entry]
    if not found:
        out += [
            "",
            "# No channel looks like part events or feature measurements: see",
            "# CONTRACT.md and add [[channels]] entries by hand.",
        ]
    return "\n".join(out) + "\n"
