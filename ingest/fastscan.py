"""A record walker over a memory-mapped MCAP file that keeps messages as arrays.

Top-level records are walked one by one (a log has few: chunks, their message indexes,
schemas, channels, the summary). Inside a chunk, the message records are located from
the chunk's MessageIndex records and their headers gathered with numpy; only the gaps
between indexed messages (schemas, channels, anything unindexed) are walked in Python.
A chunk without indexes, or whose indexes do not agree with its bytes, is walked record
by record. Payloads are never copied out per message: each channel keeps, per chunk,
the decompressed buffer and the offsets and lengths of its payloads.
"""

from __future__ import annotations

import mmap
import struct
import zlib
from pathlib import Path

import numpy as np
import numpy.typing as npt
import zstandard
from mcap.records import Channel, Schema

OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE = 0x01, 0x02, 0x03, 0x04, 0x05
OP_CHUNK, OP_MESSAGE_INDEX, OP_DATA_END = 0x06, 0x07, 0x0F
_MAGIC = b"\x89MCAP0\r\n"
_U8 = np.uint8
I64 = npt.NDArray[np.int64]
U8 = npt.NDArray[np.uint8]

_u16 = struct.Struct("<H").unpack_from
_u32 = struct.Struct("<I").unpack_from
_u64 = struct.Struct("<Q").unpack_from
_rec = struct.Struct("<BQ").unpack_from
_msg_head = struct.Struct("<HIQQ").unpack_from


class ChunkError(Exception):
    """A chunk that cannot be used: the reason is counted for its messages."""


def _string(buf: bytes | mmap.mmap | memoryview, off: int) -> tuple[str, int]:
    (n,) = _u32(buf, off)
    end = off + 4 + n
    if end > len(buf):
        raise ValueError("string runs past its record")
    return bytes(buf[off + 4 : end]).decode("utf-8"), end


def parse_schema(buf: bytes | mmap.mmap | memoryview, off: int) -> Schema:
    (sid,) = _u16(buf, off)
    name, off = _string(buf, off + 2)
    encoding, off = _string(buf, off)
    (n,) = _u32(buf, off)
    return Schema(id=sid, name=name, encoding=encoding, data=bytes(buf[off + 4 : off + 4 + n]))


def parse_channel(buf: bytes | mmap.mmap | memoryview, off: int) -> Channel:
    cid, sid = struct.unpack_from("<HH", buf, off)
    topic, off = _string(buf, off + 4)
    encoding, off = _string(buf, off)
    (n,) = _u32(buf, off)
    meta: dict[str, str] = {}
    p, end = off + 4, off + 4 + n
    while p < end:
        k, p = _string(buf, p)
        v, p = _string(buf, p)
        meta[k] = v
    return Channel(id=cid, schema_id=sid, topic=topic, message_encoding=encoding, metadata=meta)


def decompress_chunk(mm: mmap.mmap, body: int, length: int) -> bytes:
    """The records of the chunk whose body starts at ``body``; raises ChunkError."""
    try:
        _start, _end, usize, crc = struct.unpack_from("<QQQI", mm, body)
        compression, off = _string(mm, body + 28)
        (n,) = _u64(mm, off)
        data_off = off + 8
        if data_off + n > body + length:
            raise ChunkError("chunk records run past the chunk")
        raw = mm[data_off : data_off + n]
        if compression == "zstd":
            data = zstandard.ZstdDecompressor().decompress(raw, max_output_size=usize)
        elif compression == "lz4":
            import lz4.frame

            data = lz4.frame.decompress(raw)
        elif compression == "":
            data = raw
        else:
            raise ChunkError(f"unsupported chunk compression {compression!r}")
    except ChunkError:
        raise
    except Exception as exc:
        raise ChunkError(f"chunk does not decompress ({type(exc).__name__})") from exc
    if len(data) != usize:
        raise ChunkError("chunk decompresses to the wrong size")
    if crc and zlib.crc32(data) != crc:
        raise ChunkError("chunk CRC mismatch")
    return data


def decompress_partial_chunk(mm: mmap.mmap, body: int, size: int) -> bytes:
    """What can be decompressed of a chunk cut off by the end of the file (a recorder
    killed mid-write): the records it starts with, the last one possibly incomplete."""
    try:
        compression, off = _string(mm, body + 28)
        data_off = off + 8
        raw = mm[data_off:size]
        if compression == "zstd":
            return bytes(zstandard.ZstdDecompressor().decompressobj().decompress(raw))
        if compression == "lz4":
            import lz4.frame

            out = lz4.frame.LZ4FrameDecompressor()
            return bytes(out.decompress(raw))
        if compression == "":
            return bytes(raw)
    except Exception:
        return b""
    return b""


def complete_records(data: bytes) -> list[tuple[int, int, int]]:
    """(opcode, body offset, body length) of the complete records at the start of data."""
    out = []
    pos = 0
    while pos + 9 <= len(data):
        op, length = _rec(data, pos)
        body = pos + 9
        if body + length > len(data):
            break
        out.append((op, body, length))
        pos = body + length
    return out


def message_index_entries(mm: mmap.mmap, body: int, length: int) -> tuple[int, I64, I64]:
    """(channel id, log times, offsets) of one MessageIndex record."""
    (cid,) = _u16(mm, body)
    (n,) = _u32(mm, body + 2)
    if n % 16 or body + 6 + n > body + length:
        raise ValueError("malformed message index")
    entries = np.frombuffer(mm, dtype="<u8", count=n // 8, offset=body + 6).reshape(-1, 2)
    return cid, entries[:, 0].astype(np.int64), entries[:, 1].astype(np.int64)


def gather_rows(buf: U8, starts: I64, width: int) -> U8:
    """``buf[starts[i] : starts[i] + width]`` for every i, as an (n, width) array.

    Records of one channel in a chunk usually sit at a constant stride: then this is a
    strided view and one contiguous copy; otherwise one row copy per start.
    """
    n = starts.size
    if n == 0:
        return np.empty((0, width), dtype=_U8)
    if n > 1:
        d = np.diff(starts)
        stride = int(d[0])
        if stride > 0 and np.all(d == stride):
            view = np.lib.stride_tricks.as_strided(
                buf[int(starts[0]) :], shape=(n, width), strides=(stride, 1), writeable=False
            )
            return np.ascontiguousarray(view)
    if 0 < width <= buf.size:
        # Every window of ``width`` bytes as one opaque item (a void dtype at a stride of
        # one byte): fancy indexing then copies each row with one memcpy (out-of-range
        # starts raise IndexError). 2-3× indexing a sliding-window view, which copies
        # byte by byte, and 10-40× an (n, width) element index.
        windows = np.ndarray(
            shape=(buf.size - width + 1,),
            dtype=np.dtype((np.void, width)),
            buffer=buf,
            strides=(1,),
        )
        rows: U8 = windows[starts].view(_U8).reshape(n, width)
        return rows
    gathered: U8 = buf[starts[:, None] + np.arange(width)]
    return gathered


def indexed_messages(data: bytes, offsets: I64) -> tuple[I64, I64, I64, I64] | None:
    """Headers of the message records at ``offsets`` (sorted): channel, log time, payload
    start and length; None when the offsets do not point at message records."""
    buf = np.frombuffer(data, dtype=_U8)
    size = buf.size
    if offsets.size == 0:
        return (np.empty(0, np.int64),) * 4
    if offsets[0] < 0 or offsets[-1] + 31 > size or np.any(np.diff(offsets) <= 0):
        return None
    if not np.all(buf[offsets] == OP_MESSAGE):
        return None
    head = gather_rows(buf, offsets + 1, 30)
    rec_len = np.ascontiguousarray(head[:, 0:8]).view("<u8").ravel().astype(np.int64)
    channel = np.ascontiguousarray(head[:, 8:10]).view("<u2").ravel().astype(np.int64)
    log_time = np.ascontiguousarray(head[:, 14:22]).view("<u8").ravel().astype(np.int64)
    ends = offsets + 9 + rec_len
    if np.any(rec_len < 22) or np.any(ends > size) or np.any(ends[:-1] > offsets[1:]):
        return None
    return channel, log_time, offsets + 31, rec_len - 22


def walk_records(data: bytes, start: int, stop: int) -> list[tuple[int, int, int]]:
    """(opcode, body offset, body length) of every record in data[start:stop]."""
    out = []
    pos = start
    while pos < stop:
        if pos + 9 > stop:
            raise ValueError("partial record header inside a chunk")
        op, length = _rec(data, pos)
        body = pos + 9
        if body + length > stop:
            raise ValueError("record runs past the end of its chunk")
        out.append((op, body, length))
        pos = body + length
    return out


def loose_message(data: bytes | mmap.mmap, body: int, length: int) -> tuple[int, int, int, int]:
    """(channel, log time, payload start, payload length) of one message record."""
    cid, _seq, log_time, _pub = _msg_head(data, body)
    return cid, log_time, body + 22, length - 22


def open_map(path: Path) -> tuple[mmap.mmap, int]:
    fh = path.open("rb")
    try:
        size = path.stat().st_size
        mm = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) if size else None
    finally:
        fh.close()
    if mm is None:
        raise ValueError("empty file")
    return mm, size


_FOOTER = struct.Struct("<BQQQI")  # opcode, length, summary start, summary offset start, crc
OP_STATISTICS, OP_SUMMARY_OFFSET = 0x0B, 0x0E
_MAX_GROUPS = 64  # summary offset records looked at (a writer has one per record kind)


def channel_message_counts(mm: mmap.mmap, size: int) -> dict[int, int]:
    """Messages per channel id as the file's summary states them (its Statistics record,
    found through the summary offsets); empty when the file has none or it does not
    parse. A hint only: nothing read depends on it being true."""
    try:
        at = size - len(_MAGIC) - _FOOTER.size
        if at < len(_MAGIC) or mm[size - len(_MAGIC) : size] != _MAGIC:
            return {}
        op, length, summary, offsets, _crc = _FOOTER.unpack_from(mm, at)
        if op != OP_FOOTER or length != _FOOTER.size - 9 or not 0 < offsets < at:
            return {}
        pos, stats, looked = offsets, None, 0
        while pos + 9 <= at and stats is None and looked < _MAX_GROUPS:  # summary offsets
            looked += 1
            op, length = _rec(mm, pos)
            if op != OP_SUMMARY_OFFSET:
                return {}
            group, start, _n = struct.unpack_from("<BQQ", mm, pos + 9)
            if group == OP_STATISTICS:
                stats = start
            pos += 9 + length
        if stats is None or not summary <= stats < at:
            return {}
        op, length = _rec(mm, stats)
        body = stats + 9
        if op != OP_STATISTICS or body + length > at or length < 46:
            return {}
        (n,) = _u32(mm, body + 42)
        if n % 10 or 46 + n > length:
            return {}
        pairs = np.dtype([("cid", "<u2"), ("n", "<u8")])
        entries = np.frombuffer(mm, dtype=pairs, count=n // 10, offset=body + 46)
        return {
            int(c): int(k)
            for c, k in zip(entries["cid"].tolist(), entries["n"].tolist(), strict=True)
        }
    except (struct.error, ValueError):
        return {}
